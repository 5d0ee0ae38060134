"""Follower: which MPC follows which method (issue 12), and the real-time shell's clocks (issue 13).

The clock invariants here are what made the real-time loop differ from lockstep
(benchmarks/realtime_vs_lockstep.py measured them): a pose is used as of when it was measured, not
when it arrived, and a status says the progress at its own stamp.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import replace
from types import SimpleNamespace
from typing import Any

import pytest

from bridge.model.messages import Outbox
from bridge.model.methods import REGISTRY
from bridge.model.vehicle import load_vehicle
from bridge.net.topics import Keys
from planner.follower import (
    FollowerCore,
    FollowerOutput,
    FollowerParams,
    PoseSample,
    _Inputs,
    _Outputs,
    predict_pose,
)
from planner.mpc import MpcParams
from tests.helpers.trajectories import crab_arc_trajectory

V = load_vehicle("baggage_carrier")
P = FollowerParams(mpc=MpcParams(max_wall_s=60.0))


def _expected_rate_rows(vehicle: Any, params: MpcParams, lead: float) -> int:
    """One row per wheel at each knot k = 1..N whose turn bound ω·(k·dt − lead) is below 90°."""
    knots = 0
    for k in range(1, params.horizon + 1):
        turn = max(params.margin * vehicle.max_steer_rate * (k * params.dt - lead), params.steer_floor_rad)
        knots += turn < 0.5 * math.pi
    return knots * vehicle.n_wheels


def test_only_methods_that_skip_the_rate_check_lose_the_mpc_rate_rows() -> None:
    core = FollowerCore(V, P)
    full = _expected_rate_rows(V, P.mpc, P.command_lead_s)
    assert full == 40  # 10 knots × 4 wheels: every bound of this horizon is below 90°
    for method in REGISTRY:
        skips = method.optimizer is not None and "steer_rate" in method.optimizer.verify_skip
        mpc = core.mpc_for(method.name)
        assert mpc.rate_rows == (0 if skips else full), method.name
        assert (mpc.params.steer_lead_s is None) == skips
    assert core.mpc_for("omni").rate_rows == 0 and core.mpc_for("c-aws").rate_rows == full
    assert core.mpc_for("s-aws") is core.mpc_for("c-aws")  # built once, shared
    # a trajectory labelled with no known method keeps the vehicle's rate limit
    assert core.mpc_for("from-elsewhere").rate_rows == full


def test_start_follows_with_the_trajectory_methods_mpc() -> None:
    traj = crab_arc_trajectory()
    core = FollowerCore(V, P)
    core.start(replace(traj, method="omni"), 0.0)
    assert core.mpc.rate_rows == 0
    core.start(replace(traj, method="c-aws"), 0.0)
    assert core.mpc.rate_rows == 40


def test_a_pose_is_moved_on_to_the_step_time_with_its_own_twist() -> None:
    # straight ahead at 1.3 m/s, heading 90°: 20 ms later it is 26 mm further along +y
    p = PoseSample(1.0, 2.0, math.pi / 2, 1.3, 0.0, 0.0, 10.0)
    q = predict_pose(p, 10.02)
    assert (q.x, q.y, q.yaw, q.t) == pytest.approx((1.0, 2.026, math.pi / 2, 10.02), abs=1e-12)
    # crabbing left (body vy) with heading 0 moves along +y; a yaw rate turns the heading
    q = predict_pose(PoseSample(0.0, 0.0, 0.0, 0.0, 0.5, 0.4, 0.0), 0.01)
    assert q.yaw == pytest.approx(0.004)
    assert q.x == pytest.approx(-math.sin(0.002) * 0.005) and q.y == pytest.approx(math.cos(0.002) * 0.005)
    # the age is capped (clock offset between hosts), and a pose from the future stays as it is
    assert predict_pose(p, 11.0, max_age_s=0.05).y == pytest.approx(2.0 + 1.3 * 0.05)
    assert predict_pose(p, 9.99) == p
    assert predict_pose(p, 10.0) == p  # lockstep: the pose shares the step's tick


def test_the_node_dates_a_pose_by_its_stamp_not_its_arrival() -> None:
    """A pose stamped 15 ms before it arrives is used as measured 15 ms before the arrival."""
    wall = {"t": time.time()}  # real wall time: the inbox may check a stamp window
    mono = {"t": 50.0}
    inputs = _Inputs(Keys("robot0"), V, lambda: mono["t"], lambda: wall["t"])
    payload = Outbox("caws.pose/1", clock=lambda: wall["t"] - 0.015).make(x=1.0, y=2.0, yaw=0.1, vx=1.0, vy=0.0, wz=0.0)
    inputs.on_pose(SimpleNamespace(payload=payload))  # type: ignore[arg-type]  # a Sample's one field used
    _traj, pose = inputs.take()
    assert pose is not None and pose.t == pytest.approx(50.0 - 0.015)
    # a stamp ahead of this host's clock (offset) is dated at arrival, never after it
    ahead = Outbox("caws.pose/1", clock=lambda: wall["t"] + 0.2).make(x=1.0, y=2.0, yaw=0.1, vx=1.0, vy=0.0, wz=0.0)
    inputs.on_pose(SimpleNamespace(payload=ahead))  # type: ignore[arg-type]
    assert inputs.take()[1].t == pytest.approx(50.0)  # type: ignore[union-attr]


class _Pub:
    def __init__(self) -> None:
        self.sent: list[dict[str, Any]] = []

    def put(self, payload: bytes) -> None:
        self.sent.append(json.loads(payload))


def test_a_status_is_stamped_with_its_step_time_not_after_the_solve() -> None:
    """``stamp − progress·duration`` is the trajectory's time 0 (what sim.realtime infers), so the
    stamp must be the instant ``progress`` was computed at, however long the solve took."""
    twist, status = _Pub(), _Pub()
    outputs = _Outputs(twist, status, 0.1)  # type: ignore[arg-type]
    step_t = time.time() - 0.03  # the step began 30 ms ago (a slow solve)
    out = FollowerOutput((0.5, 0.0, 0.0), "tracking", 0.25, 0.01, 0.0, solve_s=0.03)
    outputs.publish(out, True, step_t)
    assert status.sent[-1]["stamp"] == step_t and status.sent[-1]["progress"] == 0.25
    assert twist.sent[-1]["vx"] == 0.5
