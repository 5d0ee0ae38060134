"""`caws twist`, `caws estop`, `caws status` against the real VCU + sim processes, and the loop closed
through them: a constant twist for 5 s moves the pose as integrated by hand."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from typing import Any

import pytest

from bridge.tools.status import format_status

pytestmark = pytest.mark.integration


def _caws(port: int, *args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, CAWS_ZENOH_PORT=str(port))
    return subprocess.run([sys.executable, "-m", "bridge.cli", *args], capture_output=True, text=True,
                          timeout=timeout, env=env)


class _Latest:
    def __init__(self) -> None:
        self.msgs: list[dict[str, Any]] = []

    def __call__(self, sample: Any) -> None:
        self.msgs.append(json.loads(sample.payload.to_bytes()))


def _poll(cond: Any, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.05)
    return False


def test_twist_drives_the_sim_along_the_hand_integrated_arc(caws_stack) -> None:  # type: ignore[no-untyped-def]
    stack = caws_stack(nodes=("vcu", "sim"))
    poses = _Latest()
    sub = stack.session.declare_subscriber(stack.keys.pose, poses)
    try:
        assert _poll(lambda: poses.msgs, 30)
        vx, wz, secs = 0.6, 0.15, 5.0
        out = _caws(stack.port, "twist", str(vx), "0", str(wz), "--for", str(secs))
        assert out.returncode == 0, out.stderr
        assert "sent" in out.stderr
        # wait until the robot is at rest again
        assert _poll(lambda: len(poses.msgs) > 10 and all(
            abs(p["vx"]) < 1e-3 and abs(p["wz"]) < 1e-3 for p in poses.msgs[-10:]), 30)
        end = poses.msgs[-1]
        # by hand: an arc of radius vx/wz; the distance driven is vx·T give or take the ramps
        # (0.24 s up and down at 2.5 m/s²) and the command latency: compare the end point against
        # the closed-form arc for the distance actually driven
        radius = vx / wz
        heading = end["yaw"]
        x_arc, y_arc = radius * math.sin(heading), radius * (1 - math.cos(heading))
        assert math.hypot(end["x"] - x_arc, end["y"] - y_arc) < 0.05  # on the circle
        driven = radius * heading
        assert vx * (secs - 0.5) < driven < vx * (secs + 0.5)
        assert end["max_lateral_slip"] < 0.05
    finally:
        sub.undeclare()


def test_twist_align_points_the_wheels_without_moving_the_robot(caws_stack) -> None:  # type: ignore[no-untyped-def]
    """``--align``: the wheel frames on the bus turn to the twist's angle (60°, closed form) at a
    wheel speed of zero, and the simulated robot does not move."""
    stack = caws_stack(nodes=("vcu", "sim"))
    poses = _Latest()
    sub = stack.session.declare_subscriber(stack.keys.pose, poses)
    bus = stack.bus()
    env = dict(os.environ, CAWS_ZENOH_PORT=str(stack.port))
    a = math.radians(60)
    proc = subprocess.Popen([sys.executable, "-m", "bridge.cli", "twist", f"{0.01 * math.cos(a):.6f}",
                             f"{0.01 * math.sin(a):.6f}", "0", "--align", "--for", "6"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        assert _poll(lambda: poses.msgs, 30)
        start = poses.msgs[-1]
        frame = stack.wait_frame("WHEEL_CMD_FL", lambda s: abs(s["STEER_ANGLE"] - 60.0) < 0.02, timeout=30, bus=bus)
        assert frame["WHEEL_SPEED"] == 0.0
        _, err = proc.communicate(timeout=60)
        assert proc.returncode == 0 and "align commands" in err, err
        end = poses.msgs[-1]
        assert math.hypot(end["x"] - start["x"], end["y"] - start["y"]) < 1e-3
        assert abs(end["yaw"] - start["yaw"]) < 1e-3
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        sub.undeclare()


def test_estop_and_clear_confirmed_and_status(caws_stack) -> None:  # type: ignore[no-untyped-def]
    stack = caws_stack(nodes=("vcu", "sim"))
    out = _caws(stack.port, "estop", "--wait", "20")
    assert out.returncode == 0 and "engaged; VCU mode ESTOP" in out.stderr, out.stderr
    status = _caws(stack.port, "status", "--once", "--timeout", "2")
    assert status.returncode == 0
    assert "mode ESTOP" in status.stdout and "sim" in status.stdout and "vcu" in status.stdout
    out = _caws(stack.port, "estop", "--clear", "--wait", "20")
    assert out.returncode == 0 and "cleared" in out.stderr, out.stderr


def test_estop_without_a_vcu_says_so() -> None:
    from tests.helpers.net import free_port

    port = free_port()
    from bridge.net.session import host_router

    with host_router(port):
        out = _caws(port, "estop", "--wait", "1")
    assert out.returncode == 1 and "not confirmed" in out.stderr


def test_twist_refuses_bad_numbers_and_no_router() -> None:
    from tests.helpers.net import free_port

    port = free_port()
    out = _caws(port, "twist", "nan", "0", "0")
    assert out.returncode == 2 and "not finite" in out.stderr
    out = _caws(port, "twist", "0.1", "0", "0", "--for", "0.1")
    assert out.returncode == 2 and "router" in out.stderr and "Traceback" not in out.stderr


def test_format_status_is_readable() -> None:
    text = format_status({"vcu", "sim"}, {"mode": "TIMEOUT", "limits": {"steer_rate": True}, "faults": {},
                                         "cmd_age_s": 0.5, "counters": {"rejected": 2}, "wheels": []}, None)
    assert "nodes alive: sim, vcu" in text and "mode TIMEOUT" in text and "steer_rate" in text
    assert "rejected=2" in text
    assert "no status" in format_status(set(), None, None)


# ------------------------------------------------------------------ issue 16: status readiness


def test_not_ready_names_each_missing_node_and_stream() -> None:
    from bridge.tools.status import FRESH_S, not_ready

    now = 100.0
    assert not_ready(("vcu",), {"vcu"}, {"vcu": now - 0.1}, now) == []
    assert not_ready(("vcu", "sim", "planner"), {"vcu", "planner"}, {"vcu": now - 0.1}, now) == [
        "sim (no liveliness token)"]
    stale = not_ready(("vcu", "sim"), {"vcu", "sim"}, {"vcu": now - FRESH_S - 0.1}, now)
    assert stale == [f"vcu (alive, but no status on vcu/status within {FRESH_S:g} s)",
                     f"sim (alive, but no pose on state/pose within {FRESH_S:g} s)"]
    assert not_ready(("planner", "follower"), {"planner", "follower"}, {}, now) == []  # tokens only


def test_status_once_and_wait_exit_3_without_the_vcu_and_name_it() -> None:
    from bridge.net.session import host_router
    from tests.helpers.net import free_port

    port = free_port()
    out = _caws(port, "status", "--wait", "2")  # no router at all: waited for, then not ready
    assert out.returncode == 3 and "not ready" in out.stderr and "router" in out.stderr
    out = _caws(port, "status", "--once", "--need", "vcu,teleporter")
    assert out.returncode == 2 and "unknown node 'teleporter'" in out.stderr
    with host_router(port):
        out = _caws(port, "status", "--once", "--timeout", "1")
        assert out.returncode == 3 and "vcu: no status received" in out.stdout
        assert "not ready: vcu (no liveliness token)" in out.stderr
        out = _caws(port, "status", "--wait", "2", "--need", "vcu,sim")
        assert out.returncode == 3 and "vcu (no liveliness token), sim (no liveliness token)" in out.stderr
        out = _caws(port, "status", "--once", "--timeout", "0.5", "--need", "")  # nothing needed: 0
        assert out.returncode == 0, out.stderr


def test_status_wait_returns_0_once_the_nodes_report(caws_stack) -> None:  # type: ignore[no-untyped-def]
    stack = caws_stack(nodes=("vcu", "sim"))
    out = _caws(stack.port, "status", "--wait", "60", "--need", "vcu,sim")
    assert out.returncode == 0, out.stderr
    assert "ready after" in out.stderr and "vcu: mode" in out.stdout and "sim: pose" in out.stdout
    out = _caws(stack.port, "status", "--once", "--need", "vcu,sim,planner")
    assert out.returncode == 3 and "not ready: planner (no liveliness token)" in out.stderr
