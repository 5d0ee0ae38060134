"""Follower core: tracks by time, recovers, degrades gracefully, stops safely."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import pytest

from bridge.model.kinematics import wheel_states, wheel_velocity
from bridge.model.trajectory import Trajectory
from bridge.model.vehicle import load_vehicle
from planner.follower import FollowerCore, FollowerParams, PoseSample
from planner.mpc import MpcParams, MpcSolution
from sim.synthetic_paths import search_like
from tests.helpers.trajectories import crab_arc_trajectory

V = load_vehicle("baggage_carrier")
#: The follower's parameters in these tests: IPOPT's wall-time limit far beyond any solve, so a real
#: solve is bounded by its iteration limit alone and never ends "late" or "Maximum_WallTime_Exceeded"
#: because the machine is loaded (a default-params test once failed that way on 2 busy cores). Late
#: and failed solves are injected with :func:`patch_solve` instead.
P = FollowerParams(mpc=MpcParams(max_wall_s=60.0))


def run_ideal(core: FollowerCore, traj: Trajectory, start: tuple[float, float, float], steps: int = 200,
              pose_until: float = math.inf) -> tuple[list, np.ndarray]:
    """Close the loop with an ideal plant that realises each commanded twist exactly."""
    core.start(traj, 0.0)
    st = np.array(start, dtype=float)
    cmd = (0.0, 0.0, 0.0)
    outs = []
    now = 0.0
    last_pose = None
    for _ in range(steps):
        if now <= pose_until:
            last_pose = PoseSample(st[0], st[1], st[2], *cmd, now)
        out = core.step(now, last_pose)
        outs.append(out)
        if out.twist is None:
            break
        cmd = (0.0, 0.0, 0.0) if out.align else out.twist  # an align command turns wheels only
        for _ in range(10):
            c, s = math.cos(st[2]), math.sin(st[2])
            st += np.array([c * cmd[0] - s * cmd[1], s * cmd[0] + c * cmd[1], cmd[2]]) * 0.01
        now += 0.1
        if out.state != "tracking":
            break
    return outs, st


def test_tracks_by_time_and_arrives() -> None:
    traj = crab_arc_trajectory()
    core = FollowerCore(V, P)
    outs, st = run_ideal(core, traj, (0.0, 0.0, 0.0))
    assert outs[-1].state == "arrived"
    errs = [o.tracking_error_m for o in outs if o.tracking_error_m is not None]
    assert max(errs) < 0.1
    goal = traj.pose[-1]
    assert math.hypot(st[0] - goal[0], st[1] - goal[1]) <= core.params.goal_tol_m
    assert abs(st[2] - goal[2]) <= core.params.goal_tol_rad
    assert outs[-1].twist == (0.0, 0.0, 0.0)
    # every command respects the wheel limits (MPC plans within 98 % of them)
    for o in outs:
        vx, vy, wz = o.twist
        vwx, vwy = wheel_velocity(vx, vy, wz, V.positions[:, 0], V.positions[:, 1])
        assert np.all(np.hypot(vwx, vwy) <= V.max_wheel_speed + 1e-6)
        assert wheel_states(V, vx, vy, wz).feasible.all()


def test_recovers_from_a_perturbed_start() -> None:
    traj = crab_arc_trajectory()
    core = FollowerCore(V, P)
    outs, _ = run_ideal(core, traj, (0.3, -0.25, 0.1))
    assert outs[-1].state == "arrived"
    errs = [o.tracking_error_m for o in outs if o.tracking_error_m is not None]
    assert errs[0] > 0.35 and errs[-1] < 0.05


def patch_solve(monkeypatch: pytest.MonkeyPatch, core: FollowerCore,
                per_call: Callable[[int, Callable[[], MpcSolution]], MpcSolution]) -> None:
    """Replace the core's MPC solve: ``per_call(n, solve)`` gets the call number (from 1) and a
    thunk running the real solve with that call's arguments."""
    real = core.mpc.solve
    calls = {"n": 0}

    def fake(s0: np.ndarray, ref: np.ndarray, wheels: np.ndarray | None = None) -> MpcSolution:
        calls["n"] += 1
        return per_call(calls["n"], lambda: real(s0, ref, wheels))

    monkeypatch.setattr(core.mpc, "solve", fake)


def test_missed_deadline_uses_the_shifted_plan(monkeypatch: pytest.MonkeyPatch) -> None:
    traj = crab_arc_trajectory()
    core = FollowerCore(V, P)

    def slow_every_third(n: int, solve: Callable[[], MpcSolution]) -> MpcSolution:
        sol = solve()
        if n % 3 == 0:  # a solve that took longer than its deadline
            return replace(sol, solve_s=core.params.mpc.max_wall_s * 2)
        return sol

    patch_solve(monkeypatch, core, slow_every_third)
    outs, _ = run_ideal(core, traj, (0.0, 0.0, 0.0))
    assert outs[-1].state == "arrived"
    late = [o for o in outs if o.late]
    assert len(late) >= 10
    assert all(o.twist is not None and o.state == "tracking" for o in late)


def test_a_late_first_solve_at_rest_holds_the_robot_then_goes(monkeypatch: pytest.MonkeyPatch) -> None:
    """No previous plan to shift (a fresh start) and the solve missed its deadline: the robot is
    at rest, so the follower holds it — repeating the start's align command, so the wheels keep
    turning to the first move's angles — and tries again next period."""
    traj = crab_arc_trajectory()
    core = FollowerCore(V, P)

    def first_two_late(n: int, solve: Callable[[], MpcSolution]) -> MpcSolution:
        if n <= 2:  # out of time: nothing stored to shift
            return MpcSolution(np.zeros((11, 6)), np.zeros((10, 3)), False, "Maximum_WallTime_Exceeded", 0.09, 0.0)
        return solve()

    patch_solve(monkeypatch, core, first_two_late)
    outs, _ = run_ideal(core, traj, (0.0, 0.0, 0.0))
    late = [i for i, o in enumerate(outs) if o.late]
    assert len(late) == 2 and late[1] == late[0] + 1
    aligned = [o for o in outs[: late[0]] if o.align]
    assert aligned, "the trajectory starts with an align command"
    for i in late:  # held: the same align command again, no driving twist
        assert outs[i].align and outs[i].twist == aligned[-1].twist and outs[i].state == "tracking"
    after = outs[late[1] + 1]
    assert not after.align and not after.late and after.solve_s is not None
    assert outs[-1].state == "arrived"


def test_repeated_failures_stop_the_robot(monkeypatch: pytest.MonkeyPatch) -> None:
    traj = crab_arc_trajectory()
    core = FollowerCore(V, P)

    def failing_after_ten(n: int, solve: Callable[[], MpcSolution]) -> MpcSolution:
        sol = solve()
        return sol if n <= 10 else replace(sol, ok=False, status="Infeasible_Problem_Detected")

    patch_solve(monkeypatch, core, failing_after_ten)
    outs, _ = run_ideal(core, traj, (0.0, 0.0, 0.0))
    assert outs[-1].state == "failed" and "3 times" in outs[-1].reason
    assert outs[-1].twist == (0.0, 0.0, 0.0)
    assert sum(o.late for o in outs) == 2  # two shifted plans; the third failure stops


def test_pose_stream_stops_means_stop() -> None:
    traj = crab_arc_trajectory()
    core = FollowerCore(V, P)
    outs, _ = run_ideal(core, traj, (0.0, 0.0, 0.0), pose_until=1.5)
    assert outs[-1].state == "failed" and "pose" in outs[-1].reason
    assert outs[-1].twist == (0.0, 0.0, 0.0)
    # it stopped within the pose timeout of the last pose
    assert len(outs) * 0.1 <= 1.5 + core.params.pose_timeout_s + 0.2


def test_leaving_the_tube_stops() -> None:
    traj = crab_arc_trajectory()
    core = FollowerCore(V, P)
    core.start(traj, 0.0)
    out = core.step(0.0, PoseSample(3.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    assert out.state == "failed" and "tube" in out.reason and out.twist == (0.0, 0.0, 0.0)


def test_waits_briefly_for_the_first_pose_then_stops() -> None:
    """A trajectory that arrives just before the first pose is not a failure (the real-time test
    once failed that way); no pose within the pose timeout is."""
    traj = crab_arc_trajectory()
    p = P
    core = FollowerCore(V, p)
    core.start(traj, 10.0)
    early = core.step(10.0 + 0.5 * p.pose_timeout_s, None)
    assert early.state == "tracking" and early.twist is None
    moving = core.step(10.0 + 0.6 * p.pose_timeout_s, PoseSample(0, 0, 0, 0, 0, 0, 10.0 + 0.6 * p.pose_timeout_s))
    assert moving.state == "tracking" and moving.twist is not None
    late = FollowerCore(V, p)
    late.start(traj, 10.0)
    out = late.step(10.0 + 1.5 * p.pose_timeout_s, None)
    assert out.state == "failed" and out.reason == "no pose received" and out.twist == (0.0, 0.0, 0.0)


def test_idle_without_trajectory() -> None:
    core = FollowerCore(V, P)
    out = core.step(0.0, PoseSample(0, 0, 0, 0, 0, 0, 0.0))
    assert out.state == "idle" and out.twist is None


def test_wheels_are_turned_before_a_move_from_rest() -> None:
    """Before leaving a rest (the start, or a stop inside the plan) the follower sends an align
    command along the coming move, so the VCU turns the wheels without driving them (a zero
    twist makes it hold them)."""
    from planner.optimizer import optimize

    ref = search_like(V, [(1.5, 0.0, 0.0, 2.0), (0.0, 0.0, 0.0, 1.0), (0.0, 0.0, 0.5, 2.0)])
    traj = optimize(ref, V)
    params = P
    core = FollowerCore(V, params)
    core.start(traj, 0.0)
    first_turn = np.max(np.abs(traj.steer[0] - np.mean(V.steer_limits, axis=1))) / V.max_steer_rate
    assert first_turn <= core.t_start < first_turn + 0.5  # knot 0 points nearly straight ahead
    rest = np.flatnonzero(np.all(np.abs(traj.twist) < 1e-9, axis=1))
    inner = [k for k in rest if 0 < k < traj.n_knots - 1 and np.any(np.abs(traj.twist[k + 1]) > 1e-9)]
    assert inner, "the plan has a stop before the turn in place"
    k = inner[-1]
    t_rest = float(traj.t[k]) - 0.05
    pose = traj.pose[k]
    out = core.step(t_rest, PoseSample(pose[0], pose[1], pose[2], 0.0, 0.0, 0.0, t_rest))
    assert out.state == "tracking" and out.solve_s is None and out.align  # no MPC solve: align
    twist = np.array(out.twist)
    wx, wy = wheel_velocity(*twist, V.positions[:, 0], V.positions[:, 1])
    assert np.max(np.hypot(wx, wy)) == pytest.approx(1.0)  # a direction: fastest wheel at 1 m/s
    # the align twist points every wheel where the plan leaves the stop (a turn in place: tangential)
    ws = wheel_states(V, *twist)
    diff = np.abs(np.mod(ws.steer - traj.steer[k] + math.pi / 2, math.pi) - math.pi / 2)
    assert np.max(diff) < math.radians(2.0)
    # a new plan whose first angles differ from where the wheels point starts later, by the
    # time the VCU's rate limit needs to turn them
    turn = search_like(V, [(0.0, 0.0, 0.5, 2.0)])
    core2 = FollowerCore(V, params)
    t2 = optimize(turn, V)
    core2.start(t2, 0.0)
    need = np.max(np.abs(t2.steer[0] - np.mean(V.steer_limits, axis=1))) / V.max_steer_rate
    assert core2.t_start >= need
    first = core2.step(0.0, PoseSample(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    assert first.twist is not None and abs(first.twist[2]) > 0.0 and first.solve_s is None and first.align
    # once moving, the commands drive (no align flag)
    moving = core2.step(core2.t_start + 0.5, PoseSample(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, core2.t_start + 0.5))
    assert moving.solve_s is not None and not moving.align


def test_at_the_goal_while_still_rolling_it_commands_zero_not_corrections() -> None:
    """After the plan's end, inside the goal tolerance but still moving: exactly zero, no MPC
    solve (small corrections would swing the rolling wheels); at rest there: arrived. Outside the
    tolerance the MPC corrects as before."""
    traj = crab_arc_trajectory()
    core = FollowerCore(V, P)
    core.start(traj, 0.0)
    gx, gy, gyaw = traj.pose[-1]
    now = core.t_start + traj.duration + 0.1
    rolling = core.step(now, PoseSample(gx + 0.02, gy, gyaw, 0.2, 0.0, 0.0, now))
    assert rolling.state == "tracking" and rolling.twist == (0.0, 0.0, 0.0) and rolling.solve_s is None
    now += 0.1
    off = core.step(now, PoseSample(gx + 0.2, gy, gyaw, 0.0, 0.0, 0.0, now))  # outside 0.05 m
    assert off.state == "tracking" and off.solve_s is not None and off.twist != (0.0, 0.0, 0.0)
    now += 0.1
    done = core.step(now, PoseSample(gx + 0.02, gy, gyaw, 0.0, 0.0, 0.0, now))
    assert done.state == "arrived"


def test_mpc_turns_the_rolling_lines_no_faster_than_the_steering_rate() -> None:
    """The MPC knows where the wheels point: at rest with the wheels straight and a reference that
    crabs sideways, each wheel's velocity at knot k stays inside the cone of half-angle
    ω·(t_k − lead) about its commanded line (closed-form bound; the rows are soft, so what sticks
    out is measured as lateral speed), while without the rows knot 2 already rolls sideways."""
    from planner.mpc import Mpc

    ref = np.zeros((6, 11))
    ref[1] = 0.5 * 0.1 * np.arange(11)  # y = 0.5 m/s · t
    ref[4] = 0.5
    straight = np.zeros(V.n_wheels)
    for lead in (0.1, None):
        mpc = Mpc(V, MpcParams(steer_lead_s=lead, max_wall_s=5.0))
        sol = mpc.solve(np.zeros(6), ref, straight)
        assert sol.ok
        outside, angle = [], []
        for k in range(1, 11):
            th, vx, vy, om = sol.states[k][2:]
            c, s = math.cos(th), math.sin(th)
            wx, wy = wheel_velocity(c * vx + s * vy, -s * vx + c * vy, om, V.positions[:, 0], V.positions[:, 1])
            bound = max(0.98 * V.max_steer_rate * (0.1 * k - 0.1), 0.01)
            # lateral speed beyond the cone: sqrt(max(cross² − sin²(bound)·|h|², 0)), u = (1, 0)
            excess = np.sqrt(np.maximum(wy**2 - math.sin(bound) ** 2 * (wx**2 + wy**2), 0.0))
            outside.append(float(np.max(excess)))
            angle.append(float(np.max(np.abs(np.arctan2(np.abs(wy), np.abs(wx))))))
        if lead is None:
            assert angle[1] > 0.5 and outside[1] > 0.05  # nothing told the MPC the wheels point ahead
        else:
            # knot 2 on is what this command and the next ones decide: inside (within solver
            # tolerance); knot 1 the soft row trades against position error at 0.1 s from rest
            assert max(outside[1:]) < 1e-3 and outside[0] < 0.03, outside


def test_align_aims_at_the_direction_the_plan_leaves_the_rest_with() -> None:
    """An optimized plan accelerates at a constant world-frame rate out of a rest, so it leaves
    along knot 1's world velocity seen from the rest pose — the heading the optimizer gives the
    rest knot (κ-shifted) — not along knot 1's body twist, which the body's turn over the first
    interval has rotated."""
    from planner.optimizer import optimize

    traj = optimize(search_like(V, [(1.0, 0.6, 0.45, 3.0)]), V)  # crab and turn from rest
    assert np.all(np.abs(traj.twist[0]) < 1e-9) and np.any(np.abs(traj.twist[1]) > 1e-3)
    core = FollowerCore(V, P)
    core.start(traj, 0.0)
    out = core.step(-0.05 + core.t_start, PoseSample(*traj.pose[0], 0.0, 0.0, 0.0, core.t_start - 0.05))
    assert out.align
    aimed = np.asarray(wheel_states(V, *out.twist).steer)
    knot1 = np.asarray(wheel_states(V, *traj.twist[1]).steer)
    leave = np.asarray(traj.steer[0])  # the optimizer's departure heading at the rest knot
    assert np.max(np.abs(aimed - leave)) < math.radians(0.5)
    assert np.max(np.abs(knot1 - leave)) > math.radians(2.0)  # the case tells the two apart


def test_followers_of_one_shape_share_the_built_mpc_but_not_its_warm_start() -> None:
    """Two followers of the same vehicle and parameters share one built NLP (the bench starts one
    per trial); each keeps its own warm start, so running both interleaved gives each the very
    same commands as running it alone."""
    from planner import mpc as mpc_module

    traj = crab_arc_trajectory()
    alone, _ = run_ideal(FollowerCore(V, P), traj, (0.0, 0.0, 0.0), steps=12)
    other_start = (0.05, -0.04, 0.02)
    other_alone, _ = run_ideal(FollowerCore(V, P), traj, other_start, steps=12)
    a, b = FollowerCore(V, P), FollowerCore(V, P)
    assert a.mpc._built is b.mpc._built
    assert FollowerCore(V, replace(P, mpc=replace(P.mpc, w_pos=61.0))).mpc._built is not a.mpc._built
    # interleave: one step of a, one of b, each from its own state
    outs: dict[str, list] = {"a": [], "b": []}
    states = {"a": np.zeros(3), "b": np.array(other_start)}
    cmds = {"a": (0.0, 0.0, 0.0), "b": (0.0, 0.0, 0.0)}
    cores = {"a": a, "b": b}
    for core in cores.values():
        core.start(traj, 0.0)
    now = 0.0
    for _ in range(12):
        for name, core in cores.items():
            st = states[name]
            out = core.step(now, PoseSample(st[0], st[1], st[2], *cmds[name], now))
            outs[name].append(out)
            cmds[name] = (0.0, 0.0, 0.0) if (out.align or out.twist is None) else out.twist
            for _ in range(10):
                c, s = math.cos(st[2]), math.sin(st[2])
                cx, cy, cw = cmds[name]
                st += np.array([c * cx - s * cy, s * cx + c * cy, cw]) * 0.01
        now += 0.1  # accumulated as run_ideal does (0.1·k differs in the last bits)
    assert len(mpc_module._BUILT) >= 2
    for got, want in ((outs["a"], alone), (outs["b"], other_alone)):
        n = min(len(got), len(want))
        assert n >= 10
        assert [o.twist for o in got[:n]] == [o.twist for o in want[:n]]
