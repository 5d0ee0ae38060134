"""A 6-wheel robot is two files: its bus's DBC (named by ``$CAWS_DBC``) and its vehicle file.

ARCHITECTURE.md walks through this change; these tests hold the walk true. The wheel modules come
from the DBC (``WHEEL_CMD_<w>`` with ``WHEEL_FB_<w>``), the planner, follower, VCU and plant work
for N wheels, and the VCU and the wheel modules refuse a vehicle whose wheels are not the bus's.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cantools
import pytest

from bridge.can.dbc_model import wheel_modules
from bridge.can.errors import DbcContractError
from tests.helpers.six_wheels import six_wheel_dbc, write_six_wheeler

ROOT = Path(__file__).resolve().parent.parent

LOCKSTEP = r"""
import json, sys
from bridge.can.codec import WHEELS, WHEEL_CMD, CanCodec
from bridge.model.vehicle import load_vehicle
from sim.closed_loop import run_lockstep
from tests.helpers.trajectories import crab_arc_trajectory

six = load_vehicle(sys.argv[1])
traj = crab_arc_trajectory(duration=4.0, heading=0.4, vehicle=six)
r = run_lockstep(six, traj, keep_frames=True)
codec = CanCodec()
ids = sorted({f.arbitration_id for f in r.frames})
cmd_ids = {codec.message_id(WHEEL_CMD[w]): w for w in WHEELS}
moving = sorted({cmd_ids[f.arbitration_id] for f in r.frames
                 if f.arbitration_id in cmd_ids and abs(codec.decode(f)["WHEEL_SPEED"]) > 0.2})
refused = ""
try:
    run_lockstep(load_vehicle("baggage_carrier"), crab_arc_trajectory(duration=1.0))
except Exception as exc:
    refused = f"{type(exc).__name__}: {exc}"
print(json.dumps({"wheels": WHEELS, "state": r.follower_state, "reason": r.follower_reason,
                  "violations": r.limit_violations, "moving": moving, "refused": refused,
                  "final": [float(v) for v in r.record.pose[-1]], "goal": [float(v) for v in traj.pose[-1]]}))
"""


def _run(code: str, *args: str, dbc: Path | str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "CAWS_DBC": str(dbc)}
    return subprocess.run([sys.executable, "-c", code, *args], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=600)


def test_the_wheel_modules_are_the_dbcs(tmp_path: Path) -> None:
    (tmp_path / "six.dbc").write_text(six_wheel_dbc())
    db = cantools.database.load_file(str(tmp_path / "six.dbc"), strict=True)
    assert wheel_modules(db) == ("FL", "FR", "RL", "RR", "ML", "MR")
    from dbc import load_database

    assert wheel_modules(load_database()) == ("FL", "FR", "RL", "RR")


def test_a_wheel_module_without_its_feedback_message_is_refused_by_name(tmp_path: Path) -> None:
    (tmp_path / "bad.dbc").write_text(six_wheel_dbc(drop=("WHEEL_FB_MR",)))
    db = cantools.database.load_file(str(tmp_path / "bad.dbc"), strict=True)
    with pytest.raises(DbcContractError, match=r"unpaired: MR"):
        wheel_modules(db)


def test_a_six_wheel_robot_drives_in_lockstep_on_its_own_dbc(tmp_path: Path) -> None:
    dbc, vehicle = write_six_wheeler(tmp_path)
    out = _run(LOCKSTEP, str(vehicle), dbc=dbc)
    assert out.returncode == 0, out.stderr[-3000:]
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["wheels"] == ["FL", "FR", "RL", "RR", "ML", "MR"]
    assert r["state"] == "arrived", r["reason"]
    assert r["violations"] == 0
    assert r["moving"] == sorted(r["wheels"])  # every module, the middle ones too, was driven
    dx, dy = (r["final"][i] - r["goal"][i] for i in (0, 1))
    assert (dx * dx + dy * dy) ** 0.5 < 0.1
    # the 4-wheel preset does not fit this bus, and says so
    assert "ML" in r["refused"] and "MR" in r["refused"], r["refused"]


def test_a_missing_caws_dbc_file_is_one_line_not_a_traceback(tmp_path: Path) -> None:
    missing = tmp_path / "nope.dbc"
    for cmd in ([sys.executable, "-m", "bridge.cli", "vcu", "--help"], [sys.executable, "-m", "vcu", "--help"]):
        out = subprocess.run(cmd, cwd=ROOT, env={**os.environ, "CAWS_DBC": str(missing)}, capture_output=True,
                             text=True, timeout=120)
        assert out.returncode == 2, (cmd, out.stdout, out.stderr)
        assert "Traceback" not in out.stderr
        assert f"CAWS_DBC={missing}: no such DBC file" in out.stderr
