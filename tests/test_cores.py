"""The registered process cores satisfy the Protocols of :mod:`bridge.model.cores` (the lockstep runner's contract).

Two checks: at run time, the modules the ``caws.cores`` entry points name are instances of the
runtime-checkable module Protocols and their factories build working cores; statically, mypy accepts
each module as its Protocol (with the module's own input classes as type arguments) and rejects a
module assigned to the wrong Protocol, so the check can fail.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
from importlib.metadata import entry_points
from pathlib import Path

import pytest

from bridge.can.codec import CanCodec
from bridge.model.cores import FollowerModule, PlannerModule, VcuModule
from bridge.model.vehicle import load_vehicle
from sim.closed_loop import core_module

ROOT = Path(__file__).resolve().parent.parent
PROTOCOLS = {"vcu": VcuModule, "follower": FollowerModule, "planner": PlannerModule}


def test_every_registered_core_has_a_protocol() -> None:
    assert {ep.name for ep in entry_points(group="caws.cores")} == set(PROTOCOLS)


@pytest.mark.parametrize("name", sorted(PROTOCOLS))
def test_registered_core_is_an_instance_of_its_protocol_and_of_no_other(name: str) -> None:
    module = core_module(name)
    assert isinstance(module, PROTOCOLS[name])
    for other, proto in PROTOCOLS.items():
        if other != name:
            assert not isinstance(module, proto), f"core {name!r} also looks like {other!r}: the check is too weak"


def test_unknown_core_name_is_one_clear_error() -> None:
    with pytest.raises(LookupError, match="no 'nope' core registered"):
        core_module("nope")  # type: ignore[call-overload]


def test_vcu_factories_build_a_core_whose_cycle_puts_out_its_status_frame() -> None:
    vcu = core_module("vcu")
    vehicle = load_vehicle("baggage_carrier")
    codec = CanCodec()
    core = vcu.VcuCore(vehicle, None, codec)
    out = core.step(vcu.CommandInput(twists=(vcu.TwistCommand(0.5, 0.0, 0.0, 0.0, False),)),
                    vcu.FeedbackInput(frames=()), 0.0)
    ids = {msg.arbitration_id for msg in out.frames}
    assert codec.message_id("VCU_STATUS") in ids


def test_follower_factories_build_a_core_that_is_idle_before_a_trajectory() -> None:
    fol = core_module("follower")
    core = fol.FollowerCore(load_vehicle("baggage_carrier"), fol.FollowerParams())
    out = core.step(0.0, fol.PoseSample(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    assert out.twist is None and out.state == "idle"


def _mypy(tmp_path: Path, source: str) -> subprocess.CompletedProcess[str]:
    check = tmp_path / "check_cores.py"
    check.write_text(textwrap.dedent(source))
    return subprocess.run(
        [sys.executable, "-m", "mypy", "--no-error-summary", "--follow-imports=silent", str(check)],
        cwd=ROOT, capture_output=True, text=True, timeout=600,
    )


def test_mypy_accepts_each_registered_module_as_its_protocol_and_rejects_a_mismatch(tmp_path: Path) -> None:
    ok = _mypy(tmp_path, """
        import planner.follower
        import planner.methods
        import vcu.core
        from bridge.model.cores import FollowerModule, PlannerModule, VcuModule

        v: VcuModule[vcu.core.TwistCommand, vcu.core.RxFrame, vcu.core.CommandInput, vcu.core.FeedbackInput]
        v = vcu.core
        f: FollowerModule[planner.follower.FollowerParams, planner.follower.PoseSample] = planner.follower
        p: PlannerModule = planner.methods
    """)
    assert ok.returncode == 0, ok.stdout + ok.stderr
    bad = _mypy(tmp_path, """
        import vcu.core
        from bridge.model.cores import VcuModule

        v: VcuModule[vcu.core.TwistCommand, vcu.core.RxFrame, vcu.core.FeedbackInput, vcu.core.CommandInput]
        v = vcu.core
    """)
    assert bad.returncode == 1 and "CommandInput" in bad.stdout, bad.stdout + bad.stderr
