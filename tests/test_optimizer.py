"""Trajectory optimizer: constraint satisfaction, exact start/goal, obstacles, and the paper's cases.

Every optimized trajectory is checked twice: by :func:`planner.verify.verify` (dense, between
knots) and by :func:`recheck`, an independent recomputation from the knots written here
(wheel angles from atan2 with the flip, knot-to-knot steering rate from the commanded angles,
wheel speed, mean contact acceleration per interval).

The synthetic paths and obstacle fields come from :mod:`sim.synthetic_paths`.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from bridge.errors import PlannerError, SolverError
from bridge.model.kinematics import wheel_states
from bridge.model.trajectory import Trajectory
from bridge.model.vehicle import Vehicle, load_vehicle
from planner.optimizer import OptimizerParams
from sim.synthetic_paths import edt_field, search_like


def recheck(traj: Trajectory, vehicle: Vehicle, tol: float = 2e-3) -> dict[str, float]:
    """Independent knot-level recomputation: worst relative excess of each limit (≤ 0: fine)."""
    px, py = vehicle.positions[:, 0], vehicle.positions[:, 1]
    vx, vy, wz = traj.twist[:, 0:1], traj.twist[:, 1:2], traj.twist[:, 2:3]
    cx, cy = vx - wz * py, vy + wz * px  # body-frame contact velocity, written out here on purpose
    spd = np.hypot(cx, cy)
    lo, hi = vehicle.steer_limits[:, 0], vehicle.steer_limits[:, 1]
    out: dict[str, float] = {}
    # wheel direction within the limits, either rolling direction (the flip)
    ang = np.arctan2(cy, cx)
    mid = 0.5 * (lo + hi)
    rel = np.mod(ang - mid + math.pi / 2, math.pi) - math.pi / 2
    limited = np.array([not w.unlimited for w in vehicle.wheels])
    excess = np.where((spd > 1e-3) & limited, np.abs(rel) - 0.5 * (hi - lo), -np.inf)
    out["angle"] = float(np.max(excess)) if excess.size else -1.0
    # commanded angles are inside the limits and change no faster than the rate limit
    out["steer_inside"] = float(np.max(np.where(limited, np.maximum(lo - traj.steer, traj.steer - hi), -1.0)))
    dsteer = np.abs(np.mod(np.diff(traj.steer, axis=0) + math.pi, 2 * math.pi) - math.pi)
    out["rate"] = float(np.max(dsteer / traj.dt[:, None]) / vehicle.max_steer_rate - 1.0)
    out["speed"] = float(np.max(spd) / vehicle.max_wheel_speed - 1.0)
    out["speed_field"] = float(np.max(np.abs(np.abs(traj.speed) - spd)))
    # mean contact acceleration per interval (world frame) bounds the peak from below
    yaw = traj.pose[:, 2:3]
    c, s = np.cos(yaw), np.sin(yaw)
    wxw, wyw = c * cx - s * cy, s * cx + c * cy
    acc = np.hypot(np.diff(wxw, axis=0), np.diff(wyw, axis=0)) / traj.dt[:, None]
    out["accel"] = float(np.max(acc) / vehicle.max_wheel_accel - 1.0)
    out["yaw_rate"] = float(np.max(np.abs(traj.twist[:, 2])) / vehicle.max_yaw_rate - 1.0)
    return {k: v - (tol if k not in ("speed_field",) else 1e-6) for k, v in out.items()}


def assert_feasible(traj: Trajectory, vehicle: Vehicle, report) -> None:
    assert report.ok, report.summary()
    bad = {k: v for k, v in recheck(traj, vehicle).items() if v > 0.0}
    assert not bad, bad


# --------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def carrier() -> Vehicle:
    return load_vehicle("baggage_carrier")


@pytest.fixture(scope="module")
def opt():
    from planner import optimizer

    return optimizer


SHAPES = {
    "straight": [(2.0, 0.0, 0.0, 6.0)],
    "crab": [(1.2, 1.2, 0.0, 5.0)],
    "arc": [(1.8, 0.0, 0.35, 6.0)],
    "turn_in_place": [(0.0, 0.0, 0.6, 3.0)],
    "phases": [(2.0, 0.0, 0.0, 3.0), (0.0, 0.0, 0.0, 1.0), (0.4, 1.3, 0.0, 3.0), (0.0, 0.0, 0.0, 1.0),
               (-1.5, 0.0, 0.2, 3.0)],
}


@pytest.fixture(scope="module")
def solved(carrier, opt):
    """Each shape optimized once for the baggage carrier (C-AWS)."""
    out = {}
    for name, segs in SHAPES.items():
        ref = search_like(carrier, segs)
        out[name] = (ref, opt.optimize_detailed(ref, carrier, method="c-aws"))
    return out


# --------------------------------------------------------------------------- tests


@pytest.mark.parametrize("shape", list(SHAPES))
def test_constraints_hold_densely_and_at_knots(solved, carrier, shape):
    _ref, res = solved[shape]
    traj = res.trajectory
    assert_feasible(traj, carrier, res.report)
    assert traj.method == "c-aws"
    assert traj.wheel_names == carrier.wheel_names
    assert np.all(np.diff(traj.t) > 0.0)
    assert traj.timing.optimize_s >= traj.timing.headless_s > 0.0


@pytest.mark.parametrize("shape", list(SHAPES))
def test_exact_start_and_goal(solved, shape):
    ref, res = solved[shape]
    traj = res.trajectory
    np.testing.assert_allclose(traj.pose[0], ref.pose[0], atol=1e-9)
    np.testing.assert_allclose(traj.twist[0], 0.0, atol=1e-12)
    assert np.hypot(*(traj.pose[-1, :2] - ref.pose[-1, :2])) < 1e-6
    assert abs(math.remainder(traj.pose[-1, 2] - ref.pose[-1, 2], 2 * math.pi)) < 1e-6
    np.testing.assert_allclose(traj.twist[-1], 0.0, atol=1e-12)


def test_phase_keyframes_are_at_rest_and_resteer_takes_time(solved, carrier):
    _ref, res = solved["phases"]
    traj = res.trajectory
    key = np.flatnonzero(traj.phase[:-1] != traj.phase[1:])
    assert key.size == 2
    for k in key:  # both ends of every boundary interval: zero twist, zero wheel speed
        for j in (k, k + 1):
            np.testing.assert_allclose(traj.twist[j], 0.0, atol=1e-12)
            np.testing.assert_allclose(traj.speed[j], 0.0, atol=1e-12)
        # whatever re-steering is left at the stop fits in the dwell (the optimizer may also steer
        # while still rolling: C-AWS blends the phases where the limits allow it)
        turn = np.abs(np.mod(traj.steer[k + 1] - traj.steer[k] + math.pi, 2 * math.pi) - math.pi)
        assert np.all(turn <= carrier.max_steer_rate * traj.dt[k] * (1 + 1e-3) + 1e-6)
        # ... after the settle time: the wheels start turning only once the drives have stopped
        settle = OptimizerParams().model.dwell_settle_s
        if np.max(turn) > 1e-3:
            assert traj.dt[k] >= settle + np.max(turn) / carrier.max_steer_rate - 1e-6
    assert res.report["keyframe_rest"].ok
    assert res.report["steer_rate"].ok


def test_start_while_moving(carrier, opt):
    ref = search_like(carrier, [(1.5, 0.0, 0.0, 4.0), (1.5, 0.0, 0.3, 3.0)])
    start = opt.StartState(0.0, 0.0, 0.0, vx=1.5)
    res = opt.optimize_detailed(ref, carrier, method="c-aws", start_state=start)
    traj = res.trajectory
    assert_feasible(traj, carrier, res.report)
    np.testing.assert_allclose(traj.twist[0], [1.5, 0.0, 0.0], atol=1e-12)


def test_start_exactly_at_the_wheel_speed_limit_with_yaw(carrier, opt):
    """The authors' failure: start speed pinned at v_max plus a tiny ω → 'local infeasibility'."""
    wz = 0.01
    # largest contact speed of (vx, 0, wz) is at the outer wheels: |(vx + wz·0.55, wz·1.26)|
    vx = math.sqrt(carrier.max_wheel_speed**2 - (wz * 1.26) ** 2) - wz * 0.55
    start = opt.StartState(0.0, 0.0, 0.0, vx=vx, wz=wz)
    ws = wheel_states(carrier, vx, 0.0, wz)
    assert abs(np.max(np.abs(ws.speed)) - carrier.max_wheel_speed) < 1e-12
    ref = search_like(carrier, [(2.5, 0.0, 0.0, 4.0)])
    res = opt.optimize_detailed(ref, carrier, method="c-aws", start_state=start)
    assert_feasible(res.trajectory, carrier, res.report)


def test_start_in_world_frame_and_body_frame_agree(carrier, opt):
    ref = search_like(carrier, [(1.0, 1.0, 0.0, 4.0)], start=(1.0, 2.0, 0.7))
    body = opt.StartState(1.0, 2.0, 0.7, vx=0.5, vy=0.5)
    c, s = math.cos(0.7), math.sin(0.7)
    world = opt.StartState(1.0, 2.0, 0.7, vx=c * 0.5 - s * 0.5, vy=s * 0.5 + c * 0.5, frame="world")
    a = opt.optimize(ref, carrier, method="c-aws", start_state=body)
    b = opt.optimize(ref, carrier, method="c-aws", start_state=world)
    np.testing.assert_allclose(a.twist[0], [0.5, 0.5, 0.0], atol=1e-12)
    np.testing.assert_allclose(a.pose, b.pose, atol=1e-6)


def test_start_from_rest_is_finite(solved):
    """The authors got NaN at iteration 0 from exactly zero speed (D = v_x/|v_x|, sqrt at 0)."""
    for _ref, res in solved.values():
        traj = res.trajectory
        assert np.all(np.isfinite(traj.pose)) and np.all(np.isfinite(traj.twist))
        assert res.status in ("0", "Solve_Succeeded", "Solved_To_Acceptable_Level") or res.report.ok


def test_infeasible_start_is_rejected(carrier, opt):
    ref = search_like(carrier, [(2.0, 0.0, 0.0, 4.0)])
    with pytest.raises(PlannerError, match="start state"):
        opt.optimize(ref, carrier, method="c-aws", start_state=opt.StartState(0.0, 0.0, 0.0, vx=3.0))
    with pytest.raises(PlannerError, match="steering limits"):
        opt.optimize(ref, carrier, method="c-aws", start_state=opt.StartState(0.0, 0.0, 0.0, vx=0.1, vy=1.0))


def test_omni_violates_75_deg_where_caws_respects_it(carrier, opt):
    """A diagonal crab at 80° to the heading: OMNI follows it (wheels at 80°), C-AWS may not."""
    from planner.verify import verify

    ang = math.radians(80.0)
    omni = load_vehicle("omni")
    ref = search_like(omni, [(1.5 * math.cos(ang), 1.5 * math.sin(ang), 0.0, 4.0)])
    t_omni = opt.optimize(ref, omni, method="omni")
    assert t_omni.method == "omni"
    rep = verify(t_omni, carrier)  # judged with the real ±75° wheels
    assert not rep["steer_angle"].ok
    assert rep["steer_angle"].value > math.radians(3.0)
    assert recheck(t_omni, carrier)["angle"] > math.radians(3.0)
    res = opt.optimize_detailed(ref, carrier, method="c-aws")
    assert_feasible(res.trajectory, carrier, res.report)
    np.testing.assert_allclose(res.trajectory.pose[-1], ref.pose[-1], atol=1e-6)


def test_bicycle_converges_from_a_75_deg_guess(carrier, opt):
    """The paper's robustness experiment: guess searched with ±75° on all wheels (rear wheels steer
    too), optimized with the bicycle layout (rear ±0.001°, control centre on the rear axle)."""
    bicycle = load_vehicle("bicycle")
    guess_vehicle = bicycle.with_steer_limits(math.radians(-75), math.radians(75), name="bicycle_75")
    ref = search_like(guess_vehicle, [(1.5, 0.0, 0.0, 2.0), (1.5, 0.4, 0.3, 5.0), (1.5, 0.0, 0.0, 2.0)])
    res = opt.optimize_detailed(ref, bicycle, method="c-aws")
    traj = res.trajectory
    assert_feasible(traj, bicycle, res.report)
    rear = [i for i, w in enumerate(bicycle.wheels) if w.name in ("RL", "RR")]
    assert np.all(np.abs(traj.steer[:, rear]) <= math.radians(0.001) + 1e-12)
    # the rear contact points really roll straight (ICM on the rear axle line) at every knot
    lateral = traj.twist[:, 1]  # rear axle = control centre: lateral velocity there
    moving = np.abs(traj.twist[:, 0]) > 1e-3
    assert np.all(np.abs(lateral[moving]) <= math.tan(math.radians(0.001)) * np.abs(traj.twist[moving, 0]) + 1e-6)
    assert res.report["steer_angle"].ok
    np.testing.assert_allclose(traj.pose[-1, :2], ref.pose[-1, :2], atol=1e-6)


def test_s_aws_has_no_lateral_velocity(opt):
    saws = load_vehicle("s_aws")
    ref = search_like(saws, [(1.5, 0.0, 0.0, 2.0), (1.5, 0.0, 0.3, 4.0)])
    res = opt.optimize_detailed(ref, saws, method="s-aws")
    assert res.trajectory.method == "s-aws"
    assert_feasible(res.trajectory, saws, res.report)
    traj = res.trajectory
    assert np.max(np.abs(traj.twist[:, 1])) < 1e-6
    # front and rear steer symmetrically (FL/RL and FR/RR mirror each other) while rolling; at rest
    # knots the commanded angle is the heading of the acceleration, symmetric up to the slip cone
    front, rear = traj.steer[:, :2], traj.steer[:, 2:]
    moving = np.any(traj.speed != 0.0, axis=1)
    np.testing.assert_allclose(front[moving], -rear[moving], atol=1e-5)
    np.testing.assert_allclose(front[~moving], -rear[~moving], atol=2e-2)


def test_collision_free_next_to_obstacles(carrier, opt):
    """A straight drive between two boxes 0.5 m from the footprint, and an arc past a corner."""
    field = edt_field([(4.0, 6.0, 1.6, 4.0), (10.0, 12.0, -4.0, -1.6)])
    ref = search_like(carrier, [(2.0, 0.0, 0.0, 8.0)])
    res = opt.optimize_detailed(ref, carrier, method="c-aws", distance_field=field)
    assert_feasible(res.trajectory, carrier, res.report)
    assert res.report["clearance"].value >= 0.0
    # a 90° turn between a box inside the bend (0.71 m from the search's swept footprint: the
    # smoothed path would like to cut the corner) and one outside it (0.35 m away)
    ref2 = search_like(carrier, [(2.0, 0.0, 0.0, 3.0), (1.5, 0.0, 0.45, 3.5), (2.0, 0.0, 0.0, 2.0)])
    field2 = edt_field([(6.0, 7.5, 4.5, 8.0), (8.0, 11.0, -3.5, -1.4)])
    res2 = opt.optimize_detailed(ref2, carrier, method="c-aws", distance_field=field2)
    assert_feasible(res2.trajectory, carrier, res2.report)
    assert res2.report["clearance"].value >= 0.0


def test_diagonal_sweep_past_a_corner_is_refined_not_refused(carrier, opt):
    """A crab past an obstacle corner 0.24 m from the swept footprint: the bounding box of a
    long diagonal step reaches into the obstacle, so the corridor splits that step (refusing the
    path, as before the refinement, is shown by switching the refinement off)."""
    from dataclasses import replace

    from planner.corridor import CorridorError

    field = edt_field([(3.0, 4.0, -1.25, -0.25)])
    ref = search_like(carrier, [(1.2, 1.2, 0.0, 4.0)], step=1.0)
    with pytest.raises(CorridorError):
        opt.optimize(ref, carrier, method="c-aws", distance_field=field,
                     params=replace(opt.OptimizerParams(), corridor_refine=0))
    res = opt.optimize_detailed(ref, carrier, method="c-aws", distance_field=field)
    assert_feasible(res.trajectory, carrier, res.report)
    assert res.report["clearance"].value >= 0.0
    assert res.trajectory.n_knots > ref.n_knots  # the step was split


@pytest.mark.parametrize("segments", [
    [(1.0, 0.0, 0.0, 0.5)],  # start at rest, one step, goal at rest
    [(2.0, 0.0, 0.0, 1.0), (0.0, 0.0, 0.0, 1.0), (0.6, -0.7, 0.2, 0.5)],  # a last short move after a stop
])
def test_a_single_step_between_two_stops_still_moves(carrier, opt, segments):
    """With one constant acceleration per interval, a lone interval from rest to rest cannot move:
    such a step is split in two (it was made a dwell, i.e. infeasible, before)."""
    ref = search_like(carrier, segments)
    res = opt.optimize_detailed(ref, carrier, method="c-aws")
    assert_feasible(res.trajectory, carrier, res.report)
    assert np.allclose(res.trajectory.pose[-1], ref.pose[-1], atol=1e-6)
    assert np.allclose(res.trajectory.twist[-1], 0.0, atol=1e-9)


def test_reference_in_collision_is_rejected(carrier, opt):
    field = edt_field([(3.0, 5.0, -0.5, 0.5)])
    ref = search_like(carrier, [(2.0, 0.0, 0.0, 6.0)])
    with pytest.raises(PlannerError, match="collision"):
        opt.optimize(ref, carrier, method="c-aws", distance_field=field)


def test_nlp_is_built_once_per_shape_and_reused(carrier, opt):
    ref = search_like(carrier, [(2.0, 0.0, 0.3, 5.0)])
    first = opt.optimize_detailed(ref, carrier, method="c-aws")
    again = opt.optimize_detailed(ref, carrier, method="c-aws")
    assert again.build_s == 0.0
    np.testing.assert_allclose(first.trajectory.pose, again.trajectory.pose, atol=1e-9)
    assert again.trajectory.timing.headless_s <= again.total_s


def test_fatrop_and_ipopt_agree(carrier, opt):
    from dataclasses import replace

    ref = search_like(carrier, [(1.8, 0.5, 0.2, 5.0)])
    base = opt.OptimizerParams()
    a = opt.optimize_detailed(
        ref, carrier, method="c-aws", params=replace(base, solver=replace(base.solver, solver="fatrop"))
    )
    b = opt.optimize_detailed(
        ref, carrier, method="c-aws", params=replace(base, solver=replace(base.solver, solver="ipopt"))
    )
    assert a.report.ok and b.report.ok
    assert abs(a.trajectory.duration - b.trajectory.duration) < 0.02 * b.trajectory.duration
    np.testing.assert_allclose(a.trajectory.pose, b.trajectory.pose, atol=0.05)


def test_solver_failure_raises(carrier, opt):
    from dataclasses import replace

    base = opt.OptimizerParams(retries=0, fallback_solver=None)
    prm = replace(base, solver=replace(base.solver, max_iter=2))
    ref = search_like(carrier, [(2.0, 0.0, 0.3, 5.0)])
    with pytest.raises(SolverError, match="attempt 1"):
        opt.optimize(ref, carrier, method="c-aws", params=prm)


def test_output_is_the_trajectory_contract(solved):
    _ref, res = solved["phases"]
    doc = res.trajectory.to_json()
    assert doc["schema"] == "caws.trajectory/1" and doc["ok"] is True
    assert doc["method"] == "c-aws"
    back = Trajectory.from_json(doc)
    np.testing.assert_allclose(back.pose, res.trajectory.pose, atol=1e-12)
    np.testing.assert_allclose(back.direction, res.trajectory.direction)


def test_direction_flip_on_a_moving_knot_becomes_a_stop(carrier, opt):
    """Straight drive straight into a turn in place with no keyframe in between: the ±75° wheels
    must reverse (rotating about a wheel would need another wheel at 90°), so the optimizer stops
    there and re-steers."""
    ref = search_like(carrier, [(2.0, 0.0, 0.0, 3.0), (0.0, 0.0, 0.5, 2.0)])
    assert len(set(ref.phase)) == 1
    res = opt.optimize_detailed(ref, carrier, method="c-aws")
    assert_feasible(res.trajectory, carrier, res.report)
    rest = np.flatnonzero(np.all(res.trajectory.twist == 0.0, axis=1))
    assert rest.size >= 3  # start, the stop before turning (a dwell: two knots), the goal


def test_bucket_padding_stays_out_of_the_output(carrier, opt):
    ref = search_like(carrier, [(2.0, 0.0, 0.2, 4.0)])
    res = opt.optimize_detailed(ref, carrier, method="c-aws")
    assert res.built_horizon >= res.grid_horizon
    assert res.trajectory.n_knots == res.grid_horizon + 1
    exact = opt.optimize_detailed(ref, carrier, method="c-aws", params=opt.OptimizerParams(buckets=None))
    assert exact.built_horizon == exact.grid_horizon == res.grid_horizon
    np.testing.assert_allclose(exact.trajectory.pose[-1], res.trajectory.pose[-1], atol=1e-9)
    assert abs(exact.trajectory.duration - res.trajectory.duration) < 0.05 * exact.trajectory.duration


def test_warmup_prebuilds_the_nlps(carrier, opt):
    from planner import ocp

    spent = opt.warmup(carrier, horizons=[30], obstacles=[False], dwell=[False])
    assert spent >= 0.0
    h = ocp.bucket_horizon(30, opt.OptimizerParams().buckets)
    _, built = ocp.get_ocp(carrier, h, opt.OptimizerParams().model, opt.OptimizerParams().solver)
    assert not built


def test_omni_plans_as_a_mass_point_without_steering_rate(carrier, opt):
    """The paper's OMNI ignores the steering constraints: with its method settings the NLP has
    no steering-rate rows, so after a stop it sets off sideways at once, while the same path
    with the rate rows waits for the wheels to turn 90°."""
    from planner.methods import optimizer_params
    from planner.verify import verify

    omni = load_vehicle("omni")
    ref = search_like(omni, [(1.5, 0.0, 0.0, 2.0), (0.0, 0.0, 0.0, 0.2), (0.0, 1.5, 0.0, 2.0)])
    res = opt.optimize_detailed(ref, omni, method="omni", params=optimizer_params("omni"))
    assert "steer_rate" not in res.report.checks
    constrained = opt.optimize_detailed(ref, omni, method="omni")
    assert constrained.report["steer_rate"].ok
    assert not verify(res.trajectory, omni)["steer_rate"].ok  # judged with the rate limit after all
    # with the rate rows the plan either waits at the stop for the 90° re-steer (1.5 s at 60°/s,
    # plus the settle time) or rounds the corner turning the wheels while it rolls: slower both ways
    assert res.trajectory.duration < constrained.trajectory.duration - 0.5


def test_a_solution_that_cannot_be_read_back_is_a_failed_attempt(carrier, opt, monkeypatch) -> None:
    """A failed solve whose intervals are not all positive gives no trajectory: every attempt then
    fails with its reason and the plan ends in SolverError, never in a ValueError from inside."""
    import planner.optimizer as optimizer_module

    real = optimizer_module._solve_once

    def negative_intervals(run, attempt, plan, model, vehicle, prm):  # type: ignore[no-untyped-def]
        _, _, sol_x = real(run, attempt, plan, model, vehicle, prm)
        bad = np.array(sol_x, dtype=float)
        bad[run.ocp.layout.iu[: plan[2].H, 3]] = -0.1
        return "Garbage", False, bad

    monkeypatch.setattr(optimizer_module, "_solve_once", negative_intervals)
    ref = search_like(carrier, [(2.0, 0.0, 0.0, 4.0)])
    with pytest.raises(SolverError, match="no trajectory can be read back"):
        opt.optimize(ref, carrier)
