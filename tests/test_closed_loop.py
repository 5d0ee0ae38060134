"""The closed loop: lockstep (cores in one process) and real time (processes) agree."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bridge.model.vehicle import load_vehicle
from sim.closed_loop import run_lockstep
from sim.metrics import evaluate
from tests.helpers.trajectories import crab_arc_trajectory

V = load_vehicle("baggage_carrier")


def test_lockstep_follows_reaches_and_respects_the_bus_limits() -> None:
    traj = crab_arc_trajectory()
    r = run_lockstep(V, traj, keep_frames=True)
    assert r.follower_state == "arrived", r.follower_reason
    assert r.limit_violations == 0, r.bus_violations
    m = evaluate(V, r.record, traj.t, traj.pose, tuple(traj.pose[-1]))
    assert m.reached and m.final_position_error_m < 0.1 and m.final_heading_error_rad < 0.05
    assert m.tracking_error_m < 0.1
    assert r.sim_time_s > traj.duration  # simulated, not skipped
    assert any(f.arbitration_id == 0x100 for f in r.frames)
    # the plan leaves rest crabbing at 0.5 rad: the follower first aligned the wheels (align
    # commands, before the trajectory's time 0), then drove with plain twists only
    align = r.commands[:, 4] == 1.0
    assert align.any() and np.all(r.commands[align, 0] < 0.0) and np.all(r.commands[~align, 0] >= -0.1)
    assert np.allclose(r.record.pose[0], 0.0, atol=1e-3)  # it had not moved while aligning


def test_lockstep_is_deterministic() -> None:
    traj = crab_arc_trajectory(duration=3.0)
    a = run_lockstep(V, traj)
    b = run_lockstep(V, traj)
    assert np.array_equal(a.record.pose, b.record.pose)
    assert np.array_equal(a.commands, b.commands)


def test_lockstep_reports_a_perturbed_start() -> None:
    traj = crab_arc_trajectory()
    r = run_lockstep(V, traj, start_pose=(0.3, -0.3, 0.1))
    assert r.follower_state == "arrived"
    assert r.limit_violations == 0


@pytest.mark.integration
def test_real_time_matches_lockstep(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from sim.realtime import run_realtime

    traj = crab_arc_trajectory()
    lock = run_lockstep(V, traj)
    rt = run_realtime(V, trajectory=traj.to_json(), start_pose=(0.0, 0.0, 0.0), can="zenoh:vcan0",
                      candump_path=tmp_path / "candump.log", timeout_s=120)
    assert rt.follower_state == "arrived", rt.follower_reason
    assert rt.limit_violations == 0, rt.bus_violations
    m_lock = evaluate(V, lock.record, traj.t, traj.pose, tuple(traj.pose[-1]))
    m_rt = evaluate(V, rt.record, traj.t, traj.pose, tuple(traj.pose[-1]))
    # same end point within the goal tolerance, and comparable tracking (real time has jitter)
    assert m_rt.reached and m_lock.reached
    assert math.hypot(*(rt.record.pose[-1, :2] - lock.record.pose[-1, :2])) < 0.1
    assert abs(m_rt.tracking_error_m - m_lock.tracking_error_m) < 0.05
    # and the pose at the same trajectory times agrees along the way
    t = np.linspace(0.5, traj.duration, 10)
    for i in range(2):
        a = np.interp(t, lock.record.t, lock.record.pose[:, i])
        b = np.interp(t, rt.record.t, rt.record.pose[:, i])
        assert np.max(np.abs(a - b)) < 0.15
    lines = (tmp_path / "candump.log").read_text().splitlines()
    assert len(lines) > 500 and lines[0].startswith("(")
