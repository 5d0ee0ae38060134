"""The 10 Hz trajectory follower (``python -m planner.follower``, ``caws follower``).

Core (:class:`FollowerCore`, pure, no clock reads): every period it takes the latest pose and
returns the body twist to apply over the next period. It tracks the trajectory **by time** — the
reference at ``now − t_start`` — with the C-AWS MPC of :mod:`planner.mpc`, warm-started. If a solve
misses its deadline or fails it uses the shifted previous plan; if that happens too often in a row,
if the robot leaves the tolerance tube around the reference, or if the pose stream stops, it
commands zero (the VCU ramps the wheels down at their acceleration limit) and reports *failed*
with the reason. There is no replanning inside: that is the planner's job, on request. At the goal
it commands zero and reports *arrived*. The MPC follows a trajectory with the steering-rate rows
unless the trajectory's method skips the rate check (its registry record; OMNI): see
:meth:`FollowerCore.mpc_for`. A pose is used as of when it was measured, moved on to the step's
time with its own twist (:func:`predict_pose`; a no-op in lockstep, where both share a tick).

Shell (:func:`main`): zenoh subscriptions to ``planner/trajectory`` and ``state/pose``, a fixed
10 Hz loop, publications of ``cmd/body_twist`` and ``follower/status``, liveliness ``follower``.
A pose is dated by its ``stamp`` (on this clock), a status is stamped with its step's time (so
``stamp − progress·duration`` is the trajectory's time 0): benchmarks/realtime_vs_lockstep.py
measured what either costs otherwise.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from bridge.errors import ConfigError
from bridge.model.kinematics import direction_twist, wheel_states
from bridge.model.methods import NAMES, follower_kind, get_method
from bridge.model.se2 import wrap_angle
from bridge.model.trajectory import Trajectory
from bridge.model.vehicle import Vehicle, load_vehicle
from planner.mpc import Mpc, MpcParams, world_to_body

if TYPE_CHECKING:
    import zenoh

    from bridge.net.topics import Keys

log = logging.getLogger("planner.follower")
HELP = "run the 10 Hz MPC trajectory follower (zenoh node)"


@dataclass(frozen=True)
class FollowerParams:
    """Tunables of the follower (SI units)."""

    period_s: float = 0.1  #: control period (10 Hz)
    tube_m: float = 1.5  #: position error beyond which the robot is stopped (failed)
    tube_rad: float = 0.7  #: heading error beyond which the robot is stopped (failed)
    max_failures: int = 3  #: consecutive failed/late solves before stopping
    goal_tol_m: float = 0.05  #: arrival: position error to the goal
    goal_tol_rad: float = 0.03  #: arrival: heading error to the goal
    rest_speed: float = 0.05  #: arrival: |v| (m/s) + |ω| (rad/s) below this counts as at rest
    settle_timeout_s: float = 15.0  #: after the trajectory's end, time allowed to arrive
    pose_timeout_s: float = 0.35  #: pose older than this: the stream is lost, stop
    #: s, the commanded twist is the plan's at one period plus this ahead: it compensates the
    #: actuation delay (VCU cycle, servo and drive lags) the kinematic MPC model does not see
    command_lead_s: float = 0.1
    #: s, the most a pose is moved forward to the step's time (:func:`predict_pose`): its age on
    #: one host is the sim's output phase plus transport (0–22 ms measured); an age beyond this is
    #: taken as clock offset between hosts and not extrapolated further
    max_pose_age_s: float = 0.05
    #: True (the node): a solve slower than ``mpc.max_wall_s`` counts as a missed deadline. False
    #: (lockstep runs): only solver failures count, so a run is deterministic whatever the load.
    wall_clock_deadline: bool = True
    mpc: MpcParams = field(default_factory=MpcParams)


@dataclass(frozen=True)
class PoseSample:
    """A measured pose and body twist, with the time it was measured (follower clock).

    The node takes that time from the message's stamp (the sim's or localizer's wall clock at
    publication), not from when zenoh delivered it, so the core can move the pose on to its own
    step time (:func:`predict_pose`).
    """

    x: float
    y: float
    yaw: float
    vx: float  #: body frame, m/s
    vy: float
    wz: float  #: rad/s
    t: float  #: receive time, s


@dataclass(frozen=True)
class FollowerOutput:
    """What one step decided."""

    twist: tuple[float, float, float] | None  #: body twist to publish; None: publish nothing
    state: str  #: idle | tracking | arrived | failed | stopped
    progress: float  #: 0..1, elapsed trajectory time / duration
    tracking_error_m: float | None
    heading_error_rad: float | None
    reason: str = ""
    solve_s: float | None = None
    late: bool = False  #: the solve failed or missed its deadline; the shifted plan was used
    #: ``twist`` is an align command: the VCU turns the wheels to its angles at zero wheel speed
    align: bool = False


class FollowerCore:
    """Deterministic follower: ``start(trajectory, now)``, then ``step(now, pose)`` every period."""

    def __init__(self, vehicle: Vehicle, params: FollowerParams | None = None) -> None:
        self.vehicle = vehicle
        self.params = params or FollowerParams()
        if abs(self.params.mpc.dt - self.params.period_s) > 1e-9:
            raise ConfigError("follower: the MPC interval must equal the control period")
        mpc = self.params.mpc
        if mpc.steer_lead_s is not None:
            # the last command was the plan one period plus the lead ahead: that knot is now
            # ``command_lead_s`` ahead, and the wheels may turn from its angles on
            mpc = replace(mpc, steer_lead_s=self.params.command_lead_s)
        #: MPCs by "with steering-rate rows", built on first use (:meth:`mpc_for`)
        self._mpc_params = {True: mpc, False: replace(mpc, steer_lead_s=None)}
        self._mpcs: dict[bool, Mpc] = {True: Mpc(vehicle, mpc)}
        #: the MPC of the trajectory being followed (the rate-bounded one before any)
        self.mpc = self._mpcs[True]
        self.trajectory: Trajectory | None = None
        self.t_start = 0.0
        self.state = "idle"
        self.reason = ""
        self._failures = 0
        self._steps_since_ok = 0
        self._world_vel = np.zeros((0, 2))
        self._rest_spans: list[tuple[float, float, tuple[float, float, float]]] = []
        self._start_align: tuple[float, float, float] | None = None
        #: the align twist of the rest the robot last stood in (repeated if the first solve is late)
        self._last_align: tuple[float, float, float] | None = None
        self._started_at = 0.0  #: follower clock when the current trajectory arrived
        #: rad, where the follower believes the wheels point: the angles its last moving command
        #: asked for (the VCU holds them at rest); the middle of each range before any command
        self.wheel_angles = np.mean(vehicle.steer_limits, axis=1)
        self.solve_times: list[float] = []
        self.late_steps = 0

    def mpc_for(self, method: str) -> Mpc:
        """The MPC that follows trajectories of ``method`` (built once, then kept).

        Why two: a method whose plans skip the steering-rate check (its registry record's
        ``optimizer.verify_skip`` has ``"steer_rate"``: OMNI) hands over references whose wheel
        directions swing faster than any wheel turns. Bounding the rolling lines against the
        commanded ones then fights the reference every period (the soft rows and the tracking
        cost pull apart: OMNI's solve p99 was 142 ms in lockstep on five car-park pairs), while the
        VCU rate-limits the wheels anyway, which is the effect the comparison measures. Every other
        method (and a trajectory labelled with no known method) keeps the rows.
        """
        key = _bounds_steer_rate(method)
        mpc = self._mpcs.get(key)
        if mpc is None:
            mpc = self._mpcs[key] = Mpc(self.vehicle, self._mpc_params[key])
        return mpc

    # ------------------------------------------------------------------ reference

    def start(self, trajectory: Trajectory, now: float) -> None:
        """Follow ``trajectory`` with its time 0 at ``now`` (later by the time the wheels need to
        turn to the plan's first angles, if it starts from rest).

        Why: a plan starts and resumes from rest with its wheels already at the angles of the
        coming motion (the optimizer budgets the re-steering time at a stop), but a follower
        commands body twists only, and at zero twist the VCU holds its angles. So while the plan
        is at rest before a move the follower sends an *align* command: the direction the plan
        leaves the rest with (:meth:`_departure`) with ``align`` set, and the VCU turns the wheels
        at its rate limit with the wheel speeds at zero. (A slow creep along the move's direction
        did the same before the VCU had the align command, but scrubbed the tyres while the wheels
        turned: 71 % of C-AWS's car-park slide ratio.)
        """
        self.trajectory = trajectory
        self.mpc = self.mpc_for(trajectory.method)
        yaw = trajectory.pose[:, 2]
        c, s = np.cos(yaw), np.sin(yaw)
        vb = trajectory.twist
        self._world_vel = np.column_stack([c * vb[:, 0] - s * vb[:, 1], s * vb[:, 0] + c * vb[:, 1]])
        self._rest_spans = [
            (t0, t1, self._align_twist(self._departure(j))) for t0, t1, j in _rest_spans(trajectory)
        ]
        moving = np.flatnonzero(_moving_knots(trajectory))
        self._start_align = self._align_twist(self._departure(int(moving[0]))) if moving.size else None
        self._last_align = None
        align = 0.0
        turn = 0.0
        if self._start_align is not None:
            # the angles the first move needs (what the align command turns the wheels to; a
            # trajectory's knot 0 at rest may carry held angles instead)
            target = wheel_states(self.vehicle, *self._start_align, prev_steer=self.wheel_angles).steer
            turn = float(np.max(np.abs(wrap_angle(target - self.wheel_angles))))
        if turn > 1e-3:
            first = self._rest_spans[0] if self._rest_spans else None
            already = first[1] - first[0] if first is not None and first[0] <= trajectory.t[0] else 0.0
            align = max(0.0, 1.1 * turn / self.vehicle.max_steer_rate + self.params.period_s - already)
            if align > 0.0:
                log.info("turning the wheels by up to %.0f° for %.2f s before the trajectory starts",
                         math.degrees(turn), align)
        self.t_start = now + align
        self._started_at = now
        self.state = "tracking"
        self.reason = ""
        self._failures = 0
        self.mpc.reset()

    def _departure(self, j: int) -> np.ndarray:
        """The body twist direction the plan leaves a rest with, when knot ``j`` is its first
        moving knot (any magnitude).

        An optimized trajectory accelerates at a constant *world*-frame rate over the interval
        that leaves the rest, so it departs along that acceleration seen from the rest pose:
        knot j's world velocity turned into the body frame at knot j−1. Knot j's own body twist
        differs by the body's turn over the interval (≈ 0.17 rad on the car park's s9-e1 start: the
        wheels aligned about 5° off and re-steered while the drives pushed). A raw search path's body
        twist is constant over the interval: its knot j twist is the departure.
        """
        traj = self.trajectory
        assert traj is not None
        if j == 0 or follower_kind(traj.method) == "piecewise":
            return np.asarray(traj.twist[j], dtype=float)
        th = float(traj.pose[j - 1, 2])
        c, s = math.cos(th), math.sin(th)
        wx, wy = self._world_vel[j]
        return np.array([c * wx + s * wy, -s * wx + c * wy, float(traj.twist[j, 2])])

    def reference(self, tau: float) -> np.ndarray:
        """(6, N+1) world-frame reference states at trajectory times τ + k·dt (held at the end)."""
        traj = self.trajectory
        assert traj is not None
        n, dt = self.params.mpc.horizon, self.params.mpc.dt
        times = tau + dt * np.arange(n + 1)
        tc = np.clip(times, traj.t[0], traj.t[-1])
        ref = np.empty((6, n + 1))
        ref[0] = np.interp(tc, traj.t, traj.pose[:, 0])
        ref[1] = np.interp(tc, traj.t, traj.pose[:, 1])
        ref[2] = np.interp(tc, traj.t, traj.pose[:, 2])
        ref[3] = np.interp(tc, traj.t, self._world_vel[:, 0])
        ref[4] = np.interp(tc, traj.t, self._world_vel[:, 1])
        ref[5] = np.interp(tc, traj.t, traj.twist[:, 2])
        after = times >= traj.t[-1]
        ref[3:, after] = 0.0
        return ref

    # ------------------------------------------------------------------ step

    def _out(self, twist: tuple[float, float, float] | None, progress: float,
             err: float | None, yerr: float | None, **kw: object) -> FollowerOutput:
        return FollowerOutput(twist, self.state, progress, err, yerr, self.reason, **kw)  # type: ignore[arg-type]

    def _stop(self, reason: str, progress: float, err: float | None, yerr: float | None) -> FollowerOutput:
        self.state = "failed"
        self.reason = reason
        log.warning("stopping the robot: %s", reason)
        return self._out((0.0, 0.0, 0.0), progress, err, yerr)

    def step(self, now: float, pose: PoseSample | None) -> FollowerOutput:
        """One control period at time ``now`` with the latest pose (None: none received yet)."""
        p = self.params
        traj = self.trajectory
        if traj is None or self.state == "idle":
            return self._out(None, 0.0, None, None)
        tau = now - self.t_start
        progress = float(min(max(tau / traj.duration, 0.0), 1.0)) if traj.duration > 0 else 1.0
        if self.state in ("failed", "arrived", "stopped"):
            return self._out((0.0, 0.0, 0.0), progress, None, None)
        if pose is None:
            # A trajectory may arrive a moment before the first pose does: wait for one as long
            # as a pose may be late, publishing nothing meanwhile (the VCU holds, then times out).
            if now - self._started_at <= p.pose_timeout_s:
                return self._out(None, progress, None, None)
            return self._stop("no pose received", progress, None, None)
        if now - pose.t > p.pose_timeout_s:
            return self._stop("pose stream lost", progress, None, None)
        # Where the robot is *now*: in real time the newest pose is 0–20 ms old when a step runs
        # (the sim's 50 Hz output phase; 10.7 ms on the demo's run, measured by
        # benchmarks/realtime_vs_lockstep.py), i.e. 1–2 cm behind at 1.3 m/s, and the MPC would
        # push the robot ahead of the reference by as much. Lockstep poses share the step's tick
        # (age 0: unchanged).
        pose = predict_pose(pose, now, p.max_pose_age_s)
        ref0 = self.reference(tau)[:, 0]
        err = math.hypot(pose.x - ref0[0], pose.y - ref0[1])
        yaw = float(ref0[2] + wrap_angle(pose.yaw - ref0[2]))  # measured yaw, unwrapped near the ref
        yerr = abs(yaw - ref0[2])
        if err > p.tube_m or yerr > p.tube_rad:
            return self._stop(
                f"left the tolerance tube ({err:.2f} m, {yerr:.2f} rad from the reference)", progress, err, yerr
            )
        goal = traj.pose[-1]
        gerr = math.hypot(pose.x - goal[0], pose.y - goal[1])
        gyaw = abs(float(wrap_angle(pose.yaw - goal[2])))
        still = math.hypot(pose.vx, pose.vy) + abs(pose.wz) < p.rest_speed
        if tau >= traj.duration and gerr <= p.goal_tol_m and gyaw <= p.goal_tol_rad and still:
            self.state = "arrived"
            return self._out((0.0, 0.0, 0.0), 1.0, err, yerr)
        if tau > traj.duration + p.settle_timeout_s:
            return self._stop(
                f"not at the goal {p.settle_timeout_s:.0f} s after the trajectory's end "
                f"({gerr:.3f} m, {gyaw:.3f} rad off)", progress, err, yerr,
            )
        if tau >= traj.duration and gerr <= p.goal_tol_m and gyaw <= p.goal_tol_rad:
            # At the goal and only still rolling to a stop: command zero (the VCU holds the wheel
            # angles) rather than tiny corrections, whose directions swing the rolling wheels
            # (measured: most of the slide ratio of an S-AWS run that ends turning, s9-e1).
            self.mpc.reset()
            return self._out(self._commanded((0.0, 0.0, 0.0)), progress, err, yerr)
        align = self._presteer(tau)
        self._last_align = align if align is not None else self._last_align
        if align is not None:
            self.mpc.reset()  # the plan holds still here; the next solve starts afresh
            return self._out(self._commanded(align), progress, err, yerr, align=True)
        c, s = math.cos(yaw), math.sin(yaw)
        s0 = np.array([pose.x, pose.y, yaw, c * pose.vx - s * pose.vy, s * pose.vx + c * pose.vy, pose.wz])
        sol = self.mpc.solve(s0, self.reference(tau), self.wheel_angles)
        self.solve_times.append(sol.solve_s)
        late = (not sol.ok) or (p.wall_clock_deadline and sol.solve_s > p.mpc.max_wall_s)
        if late:
            self._failures += 1
            self.late_steps += 1
            self._steps_since_ok += 1
            if self._failures >= p.max_failures:
                return self._stop(f"MPC failed {self._failures} times in a row ({sol.status})", progress, err, yerr)
            shifted = self.mpc.shifted_previous(self._steps_since_ok)
            if shifted is None:
                if still:
                    # a first solve from scratch (a start, the end of a rest) that missed its
                    # deadline: the robot stands, so holding it one more period is safe (and the
                    # wheels keep turning to the move's angles); the next period tries again,
                    # max_failures in a row stop it
                    log.warning("MPC %s with no previous plan: holding the robot this period", sol.status)
                    if self._last_align is not None:
                        return self._out(self._commanded(self._last_align), progress, err, yerr,
                                         solve_s=sol.solve_s, late=True, align=True)
                    return self._out(self._commanded((0.0, 0.0, 0.0)), progress, err, yerr,
                                     solve_s=sol.solve_s, late=True)
                return self._stop(f"MPC failed with no previous plan ({sol.status})", progress, err, yerr)
            sol = shifted
        else:
            self._failures = 0
            self._steps_since_ok = 0
        twist = self._commanded(world_to_body(self._command_state(sol.states)))
        return self._out(twist, progress, err, yerr, solve_s=sol.solve_s, late=late)

    def _presteer(self, tau: float) -> tuple[float, float, float] | None:
        """The align twist while the plan rests before a move (τ may be < 0: before the start)."""
        if tau < 0.0:  # before the start: turning the wheels to the plan's first angles
            return self._start_align
        for t0, t1, align in self._rest_spans:
            if t0 <= tau < t1 - self.params.command_lead_s:
                return align
        return None

    def _align_twist(self, move: np.ndarray) -> tuple[float, float, float]:
        """The align command for ``move``: its direction, fastest wheel at 1 m/s (as the VCU reads it)."""
        return direction_twist(self.vehicle, float(move[0]), float(move[1]), float(move[2]))

    def _commanded(self, twist: tuple[float, float, float]) -> tuple[float, float, float]:
        """Record where this command points the wheels (held by the VCU at rest)."""
        ws = wheel_states(self.vehicle, *twist, prev_steer=self.wheel_angles)
        self.wheel_angles = np.asarray(ws.steer, dtype=float)
        return twist

    def _command_state(self, states: np.ndarray) -> np.ndarray:
        """The planned state one period plus the command lead ahead (linear interpolation)."""
        p = self.params
        pos = (p.period_s + p.command_lead_s) / p.mpc.dt
        i = min(int(pos), states.shape[0] - 2)
        f = min(pos - i, 1.0)
        return np.asarray((1.0 - f) * states[i] + f * states[i + 1], dtype=float)


def predict_pose(pose: PoseSample, now: float, max_age_s: float = math.inf) -> PoseSample:
    """``pose`` moved on to ``now`` with its own body twist, held over its age (at most
    ``max_age_s``; the heading of the motion is the midpoint yaw). A pose from the future (clock
    offset) is used as it is."""
    age = min(now - pose.t, max_age_s)
    if not age > 0.0:
        return pose
    th = pose.yaw + 0.5 * pose.wz * age
    c, s = math.cos(th), math.sin(th)
    return replace(pose, x=pose.x + (c * pose.vx - s * pose.vy) * age, y=pose.y + (s * pose.vx + c * pose.vy) * age,
                   yaw=pose.yaw + pose.wz * age, t=pose.t + age)


def _bounds_steer_rate(method: str) -> bool:
    """Whether trajectories of ``method`` are followed with the MPC's steering-rate rows: not
    when the method's plans skip the verifier's rate check (see :meth:`FollowerCore.mpc_for`)."""
    try:
        record = get_method(method)
    except ConfigError:  # a trajectory from elsewhere: the vehicle's limits hold
        return True
    return record.optimizer is None or "steer_rate" not in record.optimizer.verify_skip


def _moving_knots(traj: Trajectory, still: float = 1e-9) -> np.ndarray:
    """(K,) bool: the knots whose twist is not zero."""
    return np.asarray(np.any(np.abs(np.asarray(traj.twist, dtype=float)) > still, axis=1), dtype=bool)


def _rest_spans(traj: Trajectory) -> list[tuple[float, float, int]]:
    """(t_begin, t_end, j) of every stretch at rest followed by a move, j its first moving knot.

    Knots k..j-1 at rest and knot j moving. An optimized trajectory's twist is the state
    velocity, so the robot leaves at t_{j-1}; a piecewise trajectory's (a raw search path's: the
    method's registry record says which) twist is piecewise constant (knot k's twist drives the
    interval after it), so it leaves at t_j.
    """
    piecewise = follower_kind(traj.method) == "piecewise"
    moving = _moving_knots(traj)
    out = []
    k, n = 0, traj.n_knots
    while k < n:
        if moving[k]:
            k += 1
            continue
        j = k
        while j < n and not moving[j]:
            j += 1
        if j < n:
            end = traj.t[j] if piecewise else traj.t[j - 1]
            out.append((float(traj.t[k]), float(end), j))
        k = j
    return out


# ---------------------------------------------------------------------- shell


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from bridge.shell.node import add_common_arguments

    add_common_arguments(parser, can=False)
    parser.add_argument("--rate", type=float, default=10.0, help="control rate in Hz (default 10)")


class _Inputs:
    """The latest pose and the newest unconsumed trajectory, filled by zenoh's callback threads."""

    def __init__(self, keys: Keys, vehicle: Vehicle, clock: Callable[[], float],
                 wall_clock: Callable[[], float]) -> None:
        from bridge.model.messages import Inbox

        self._vehicle = vehicle
        self._clock = clock
        self._wall_clock = wall_clock
        self._lock = threading.Lock()
        self._pose_in = Inbox("caws.pose/1", keys.pose)
        self._traj_in = Inbox("caws.trajectory/1", keys.trajectory)
        self._pose: PoseSample | None = None
        self._traj: Trajectory | None = None

    def on_pose(self, sample: zenoh.Sample) -> None:
        msg = self._pose_in.decode_sample(sample)
        if msg is not None:
            # measured when it was stamped: its stamp on our clock (never after receipt)
            now = self._clock()
            t = now - max(0.0, self._wall_clock() - float(msg["stamp"]))
            ps = PoseSample(msg["x"], msg["y"], msg["yaw"], msg["vx"], msg["vy"], msg["wz"], t)
            with self._lock:
                self._pose = ps

    def on_traj(self, sample: zenoh.Sample) -> None:
        msg = self._traj_in.decode_sample(sample)
        if msg is None:
            return
        if not msg["ok"]:
            log.info("planner reported no trajectory: %s", msg["error"]["message"])
            return
        try:
            traj = Trajectory.from_json(msg)
        except (ValueError, KeyError) as exc:
            log.warning("unusable trajectory: %s", exc)
            return
        if len(traj.wheel_names) != self._vehicle.n_wheels:
            log.warning("trajectory has %d wheels, the vehicle %d: ignored", len(traj.wheel_names),
                        self._vehicle.n_wheels)
            return
        with self._lock:
            self._traj = traj

    def take(self) -> tuple[Trajectory | None, PoseSample | None]:
        """(the trajectory received since the last call or None, the latest pose or None)."""
        with self._lock:
            traj, self._traj = self._traj, None
            return traj, self._pose


class _Outputs:
    """Publishes one step's twist and status (after arriving or failing: zero for 1 s, then quiet)."""

    def __init__(self, pub_twist: zenoh.Publisher, pub_status: zenoh.Publisher, period: float) -> None:
        from bridge.model.messages import Outbox

        self._pub_twist = pub_twist
        self._pub_status = pub_status
        self._twist_out = Outbox("caws.body_twist/1")
        #: the status is stamped with its step's time (wall clock), not the time after the solve:
        #: its ``progress`` is the trajectory time at that instant, and a recorder that puts a
        #: run on the trajectory's clock (``stamp − progress·duration``) was otherwise late by
        #: the solve (14 ms on the demo's first step, ~1 mm of tracking error per ms at 1 m/s)
        self._step_stamp = 0.0
        self._status_out = Outbox("caws.follower_status/1", clock=lambda: self._step_stamp)
        self._period = period
        self._zero_left = 0

    def publish(self, out: FollowerOutput, has_trajectory: bool, step_stamp: float) -> None:
        """Publish one step's twist and status; ``step_stamp``: the step's time on the wall clock."""
        self._step_stamp = step_stamp
        if out.twist is not None:
            # after arriving/failing, keep sending zero for 1 s, then go quiet (the VCU holds)
            if out.state == "tracking":
                self._zero_left = int(1.0 / self._period)
            if out.state == "tracking" or self._zero_left > 0:
                vx, vy, wz = out.twist
                extra = {"align": True} if out.align else {}
                self._pub_twist.put(self._twist_out.make(vx=vx, vy=vy, wz=wz, **extra))
                if out.state != "tracking":
                    self._zero_left -= 1
        if out.state != "idle" or has_trajectory:
            self._pub_status.put(self._status_out.make(
                state=out.state, progress=out.progress, tracking_error_m=out.tracking_error_m,
                heading_error_rad=out.heading_error_rad, reason=out.reason,
                solve_ms=None if out.solve_s is None else 1000.0 * out.solve_s,
            ))


def run(args: argparse.Namespace) -> int:
    import time

    from bridge.net.session import open_session
    from bridge.shell.node import apply_common, declare_alive, run_periodic, setup_node_logging, stop_event

    setup_node_logging("follower", args.verbose)
    keys = apply_common(args)
    if not 1.0 <= args.rate <= 100.0:
        raise ConfigError(f"--rate {args.rate}: must be within 1..100 Hz")
    period = 1.0 / args.rate
    vehicle = load_vehicle(args.vehicle)
    core = FollowerCore(vehicle, FollowerParams(period_s=period, mpc=MpcParams(dt=period)))
    inputs = _Inputs(keys, vehicle, time.monotonic, time.time)
    stop = stop_event()
    with open_session() as session:
        subs = [session.declare_subscriber(keys.pose, inputs.on_pose),
                session.declare_subscriber(keys.trajectory, inputs.on_traj)]
        outputs = _Outputs(session.declare_publisher(keys.body_twist),
                           session.declare_publisher(keys.follower_status), period)
        # every method's MPC now, not when its first trajectory arrives (a CasADi build each, ~0.3 s;
        # the first on a machine also compiles its functions, 5–9 s)
        for method in NAMES:
            core.mpc_for(method)
        token = declare_alive(session, keys, "follower")

        def step(now: float) -> None:
            new_traj, pose = inputs.take()
            if new_traj is not None:
                log.info("following a %.1f s trajectory (%d knots)", new_traj.duration, new_traj.n_knots)
                core.start(new_traj, now)
            prev_state = core.state
            out = core.step(now, pose)
            if out.state != prev_state:
                log.info("state %s%s", out.state, f": {out.reason}" if out.reason else "")
            outputs.publish(out, core.trajectory is not None, time.time() - (time.monotonic() - now))

        run_periodic(period, step, stop)
        token.undeclare()
        for s in subs:
            s.undeclare()  # type: ignore[no-untyped-call]  # zenoh's stub leaves undeclare untyped
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m planner.follower``."""
    from bridge.shell.node import node_main

    return node_main("planner.follower", HELP, add_arguments, run, argv)


if __name__ == "__main__":
    sys.exit(main())
