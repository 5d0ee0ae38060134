"""Trajectory optimizer: a search path in, a verified, time-parametrised trajectory out.

``optimize(reference, vehicle, ...)`` reads the search path (piecewise-constant twists, direction
flags D_w, phases M), builds or reuses the NLP of :mod:`planner.ocp`, warm-starts it from the path,
solves it, checks the result with the independent :mod:`planner.verify` and returns a
:class:`~bridge.model.trajectory.Trajectory`. It never returns a trajectory that fails verification: it
re-solves (larger margins, exact horizon, then the fallback solver) and otherwise raises
:class:`~bridge.errors.SolverError` with every attempt's reason.

How the search path is read
---------------------------

- Knot k's twist drives interval k; the last knot is the goal at rest; a zero twist marks a dwell
  (both ends at rest). A phase change between knots k and k+1 makes both keyframes at rest (paper
  G_M), i.e. that interval is a dwell too. The start is at rest iff the measured start state is.
- A *limited* wheel can only reverse its rolling direction at rest (rotating about one wheel of the
  baggage carrier would need another wheel at 90°): where D_w of a limited wheel flips between two
  moving intervals, a dwell is inserted (the search should have put a phase boundary there).
  For a moving start, D_w of the first interval comes from the start state itself.
- The knot grid is the path's, with steps longer than ``max_step`` or turning more than
  ``max_turn_step`` split: between knots the paper's model (constant world-frame acceleration)
  deviates from a rolling motion by about ``|v|·Δθ²/8``.
- A move from rest to rest gets two intervals at least: with one constant acceleration per
  interval, a single interval at rest at both ends cannot move at all.
- Obstacles: one certified-free box per interval (:mod:`planner.corridor`) holds the footprint at
  the interval's start, middle and end. Where no certified box holds a reference sweep (a long
  diagonal or turning step past a parked car), or the box shrunk by the NLP's margin does not,
  that reference interval is halved and the grid rebuilt (up to ``corridor_refine`` times):
  before this, 9 of the 100 car-park pairs failed here (6 refused seeds, 3 boxes too tight for
  the shrunk sweep) although their paths were clear.
- Each problem is solved on its exact horizon (one NLP per horizon, built once and cached).
  Optionally (:attr:`OptimizerParams.buckets`) horizons are bucketed by padding with dwells at the
  goal, which are dropped from the output — fewer NLPs, but measured much slower to solve.

Warm start: poses from the path; velocities from its twists, retimed by a forward/backward pass so
that starting and stopping respect half the wheel acceleration limit (the search jumps from cruise
to rest in one step); controls by finite differences; dt from that profile.

Output knots hold the optimized pose, the body twist, per-wheel steer/speed from
:func:`bridge.model.kinematics.wheel_states` chained knot to knot (at knots at rest the commanded angle is
the heading of the adjacent motion, so a follower pre-steers), D_w and the phase.
``Trajectory.timing``: ``search_s`` copied from the reference, ``optimize_s`` the whole call
(build + solve + verify), ``headless_s`` the solver calls alone.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from bridge.errors import PlannerError, SolverError
from bridge.model.kinematics import wheel_states, wheel_velocity
from bridge.model.trajectory import Timing, Trajectory
from bridge.model.vehicle import Vehicle
from planner import ocp as _ocp
from planner.ocp import NX, P_BOX, P_FIXED, P_KE, P_KS, P_LAM, P_REF, P_RESUME, P_Z, ModelOptions, SolverOptions
from planner.verify import VerifyParams, VerifyReport, verify

log = logging.getLogger(__name__)

DistanceField = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class OptimizerParams:
    """Every tunable of the optimizer (frozen; part of the NLP cache key where structural)."""

    model: ModelOptions = field(default_factory=ModelOptions)
    solver: SolverOptions = field(default_factory=SolverOptions)
    verify: VerifyParams = field(default_factory=VerifyParams)
    dt_min: float = 0.02  #: s, lower bound of every interval (paper's G_t)
    dt_max: float = 1.0  #: s, upper bound of a moving interval
    #: Relative margin on the wheel-speed, wheel-acceleration, steering-rate and yaw limits of the
    #: NLP (the samples are exact; between them the motion may bulge by second-order terms).
    margin: float = 0.01
    #: rad, shrinks each steering range (at most ``steer_margin_frac``·range/2): the angle bulges
    #: between the NLP's samples by up to ~0.3°. 2e-3 → 6e-3: S-AWS car-park failures of that kind 5 of
    #: 6 fixed, C-AWS unchanged (20/20, p50 132 → 130 ms)
    steer_margin: float = 6e-3
    steer_margin_frac: float = 0.05
    corridor_margin: float = 0.05  #: m, box shrink for the vertex bulge between samples
    corridor_sample: float = 0.2  #: m, spacing of the distance-field samples certifying a box free
    corridor_step: float = 0.25  #: m, growth step of each box side
    #: m, how far each box side may grow beyond the reference (2.0 → 1.0: −20 ms per car-park
    #: plan; the task term keeps the optimum near the reference anyway)
    corridor_max_grow: float = 1.0
    #: times the reference intervals whose box cannot be certified free are halved (and retried)
    corridor_refine: int = 3
    obstacle_margin: float = 0.0  #: m, extra clearance every box (hence the footprint) keeps
    retries: int = 2  #: re-solves with margins × ``margin_growth`` after a failed verification
    margin_growth: float = 3.0
    #: solver tried once more (from the search guess, margins × ``margin_growth``) when every
    #: attempt of ``solver.solver`` failed; None: no fallback
    fallback_solver: str | None = "ipopt"
    #: s, reference intervals longer than this are split into equal sub-intervals (more knots where
    #: the search took long steps, so between-knot deviations stay small)
    max_step: float = 0.6
    #: rad, reference intervals turning more than this are split too: between knots the paper's
    #: world-frame double integrator deviates from a rolling (nonholonomic) motion by ~|v|·Δθ²/8
    max_turn_step: float = 0.25
    #: NLP horizons: None (default) solves each problem on its exact horizon (an NLP is built per
    #: horizon, 25 ms at H = 40 to 240 ms at H = 150, then cached); a tuple of buckets pads a
    #: problem of H intervals with dwells at the goal up to the smallest bucket ≥ H, so fewer NLPs
    #: are built — but measured on 20 car-park pairs, padded NLPs take fatrop far longer: total
    #: p50 221 → 132 ms per plan with exact horizons (with corridor_max_grow 1.0).
    buckets: tuple[int, ...] | None = None
    zero_twist: float = 1e-9  #: a reference twist with every |component| below this is a dwell
    #: constraint groups to switch off (the verifier still checks everything unless told to skip
    #: the matching check: ``verify.skip``, as the OMNI method does for the steering rate)
    disable: tuple[str, ...] = ()


@dataclass(frozen=True)
class StartState:
    """The measured state the trajectory must start from (hard constraint).

    ``frame="body"``: (vx, vy) are body-frame m/s (as odometry reports them); ``frame="world"``:
    they are world-frame ẋ, ẏ. ``wz`` is rad/s either way.
    """

    x: float
    y: float
    yaw: float
    vx: float = 0.0
    vy: float = 0.0
    wz: float = 0.0
    frame: str = "body"

    def world_velocity(self) -> tuple[float, float, float]:
        if self.frame == "world":
            return self.vx, self.vy, self.wz
        if self.frame != "body":
            raise ValueError(f"StartState.frame must be 'body' or 'world', got {self.frame!r}")
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return c * self.vx - s * self.vy, s * self.vx + c * self.vy, self.wz

    def body_velocity(self) -> tuple[float, float, float]:
        vxw, vyw, wz = self.world_velocity()
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return c * vxw + s * vyw, -s * vxw + c * vyw, wz


@dataclass
class OptimizeResult:
    """Everything one :func:`optimize_detailed` call produced (for benchmarks and diagnostics)."""

    trajectory: Trajectory
    report: VerifyReport
    build_s: float  #: s, NLP construction (0 when the cached NLP was reused)
    solve_s: float  #: s, sum of the solver calls ("headless")
    total_s: float  #: s, whole call
    iterations: int
    attempts: int
    status: str
    horizon: int  #: intervals of the reference path
    built_horizon: int  #: intervals of the NLP (the bucket)
    grid_horizon: int  #: intervals of the knot grid (long steps split; the output has this + 1 knots)


def method_of(vehicle: Vehicle) -> str:
    """The paper's method label for a vehicle: "s-aws", "omni" (no limits) or "c-aws"."""
    if vehicle.symmetric:
        return "s-aws"
    if all(w.unlimited for w in vehicle.wheels):
        return "omni"
    return "c-aws"


def warmup(
    vehicle: Vehicle,
    params: OptimizerParams | None = None,
    *,
    horizons: Sequence[int] = (),
    obstacles: Sequence[bool] = (False, True),
    dwell: Sequence[bool] = (False, True),
) -> float:
    """Compile the stage functions (on disk after the first process: ~1–5 s each) and build the
    NLPs of ``horizons`` (bucketed) for every model variant, e.g. at planner start-up, so no
    request pays for them. Returns the seconds spent."""
    prm = params or OptimizerParams()
    t0 = time.perf_counter()
    for obs in obstacles:
        for dw in dwell:
            model = replace(prm.model, obstacles=obs, dwell=dw)
            _ocp.get_stage_functions(vehicle, model, prm.solver)
            for h in sorted({_ocp.bucket_horizon(int(h), prm.buckets) for h in horizons}):
                _ocp.get_ocp(vehicle, h, model, prm.solver)
    return time.perf_counter() - t0


def optimize(
    reference: Trajectory,
    vehicle: Vehicle,
    *,
    start_state: StartState | Sequence[float] | None = None,
    goal: Sequence[float] | None = None,
    distance_field: DistanceField | None = None,
    params: OptimizerParams | None = None,
    method: str | None = None,
    should_cancel: Callable[[], bool] | None = None,
) -> Trajectory:
    """Optimize a search path into a verified trajectory. See :func:`optimize_detailed`."""
    return optimize_detailed(
        reference, vehicle, start_state=start_state, goal=goal, distance_field=distance_field,
        params=params, method=method, should_cancel=should_cancel,
    ).trajectory


def optimize_detailed(
    reference: Trajectory,
    vehicle: Vehicle,
    *,
    start_state: StartState | Sequence[float] | None = None,
    goal: Sequence[float] | None = None,
    distance_field: DistanceField | None = None,
    params: OptimizerParams | None = None,
    method: str | None = None,
    should_cancel: Callable[[], bool] | None = None,
) -> OptimizeResult:
    """Optimize ``reference`` for ``vehicle`` and verify the result.

    :param reference: the search path (knot 0 = start, last knot = goal at rest, piecewise-constant
        twists, direction flags and phases; see :mod:`bridge.model.trajectory`).
    :param vehicle: the vehicle to plan for (it need not be the one the path was searched with).
    :param start_state: the measured state (hard): a :class:`StartState`, or a sequence
        ``(x, y, yaw[, vx, vy, wz])`` with a *body-frame* twist. None: at rest at the reference's
        first pose.
    :param goal: ``(x, y, yaw)`` to stop at (hard, at rest). None: the reference's last pose.
    :param distance_field: callable mapping (M, 2) world points to (M,) metres of clearance (a lower
        bound, ≤ 0 inside obstacles). None: no obstacle constraints.
    :param params: tunables.
    :param method: label written to the trajectory; None derives it from the vehicle.
    :param should_cancel: polled before every solver attempt (a solver call itself runs to its
        own limits): True raises :class:`~planner.errors.PlannerCancelled`, so a service whose
        deadline passed gets its worker back after at most one more solve.
    :raises PlannerCancelled: ``should_cancel`` returned True.
    :raises PlannerError: on inconsistent input (e.g. a start state violating the vehicle limits).
    :raises SolverError: when no attempt converged to a trajectory that passes verification.
    """
    t_call = time.perf_counter()
    prm = params or OptimizerParams()
    start = _as_start(start_state, reference)
    goal_pose = np.asarray(goal if goal is not None else reference.pose[-1], dtype=float)
    _check_start(vehicle, start, prm)
    prob = _Problem.prepare(reference, vehicle, start, goal_pose, prm)
    boxes = None
    if distance_field is not None:
        prob, boxes = _corridor_with_refinement(prob, reference, vehicle, start, goal_pose, distance_field, prm)
    model = replace(prm.model, obstacles=distance_field is not None, dwell=bool(prob.resume.any()))
    ocp, built = _ocp.get_ocp(vehicle, prob.H, model, prm.solver)
    build_s = ocp.build_s if built else 0.0
    status = ""
    solve_s = 0.0
    iters = 0
    failures: list[str] = []
    # Attempt 1 on the bucketed NLP; retries (margins × growth, warm-started from a converged
    # previous attempt) and the fallback solver on the exact horizon: fatrop occasionally stalls
    # on a padded NLP whose exact-horizon twin it solves.
    exact = prob
    exact_boxes = boxes
    if prob.H_out != prob.H:
        exact = _Problem.prepare(reference, vehicle, start, goal_pose, replace(prm, buckets=None))
        exact_boxes = boxes.head(exact.H) if boxes is not None else None
    plan: list[tuple[SolverOptions, float, _Problem, Any]] = [(prm.solver, 1.0, prob, boxes)]
    plan += [(prm.solver, prm.margin_growth**i, exact, exact_boxes) for i in range(1, prm.retries + 1)]
    if prm.fallback_solver and prm.fallback_solver != prm.solver.solver:
        plan.append((replace(prm.solver, solver=prm.fallback_solver), prm.margin_growth, exact, exact_boxes))
    guess: np.ndarray | None = None
    last: tuple[Any, ...] = ()
    for attempt, (sopts, scale, pb, bx) in enumerate(plan):
        if should_cancel is not None and should_cancel():
            from planner.errors import PlannerCancelled

            raise PlannerCancelled(
                f"optimization cancelled before attempt {attempt + 1}", start=(start.x, start.y, start.yaw),
                goal=goal_pose, expansions=0, elapsed_s=time.perf_counter() - t_call,
            )
        ocp, built_now = _ocp.get_ocp(vehicle, pb.H, model, sopts)
        if attempt > 0 and built_now:
            build_s += ocp.build_s
        warm = guess if last == (id(pb), sopts) else None
        args = pb.solver_args(ocp, vehicle, prm, scale, bx, warm)
        sol, stats, wall = ocp.solve(**args)
        solve_s += wall
        iters += int(stats.get("iter_count", 0))
        status, ok_solver = _status(stats)
        traj = pb.extract(sol["x"], ocp, vehicle, method or method_of(vehicle))
        report = verify(
            traj, vehicle, start=start, goal=goal_pose, distance_field=distance_field, params=prm.verify
        )
        if ok_solver and report.ok:
            total = time.perf_counter() - t_call
            traj = replace(traj, timing=Timing(reference.timing.search_s, total, solve_s))
            log.debug(
                "optimized H=%d (NLP %d) in %.3f s (build %.3f, solve %.3f, %d it, attempt %d)",
                reference.n_knots - 1, pb.H, total, build_s, solve_s, iters, attempt + 1,
            )
            return OptimizeResult(
                traj, report, build_s, solve_s, total, iters, attempt + 1, status, reference.n_knots - 1, pb.H,
                pb.H_out,
            )
        reason = (
            f"attempt {attempt + 1} ({sopts.solver}, H={pb.H}, margins ×{scale:g}): solver {status or 'failed'}"
        )
        if not report.ok:
            reason += f"; verification failed: {report.summary()}"
        failures.append(reason)
        log.info("optimizer %s", reason)
        guess = sol["x"] if ok_solver else None
        last = (id(pb), sopts)
    raise SolverError("trajectory optimization failed: " + " | ".join(failures))


#: fatrop's return flags (fatrop/ip_algorithm/ip_algorithm.hpp)
_FATROP_FLAGS = (
    "Success", "MaxIterExceeded", "StopAtTinyStep", "StopAtAcceptablePoint", "LocalInfeasibility",
    "FeasiblePointFound", "DivergingIterates", "ErrorInStepComputation", "InvalidOption", "InternalError",
    "Unknown",
)


def _status(stats: dict[str, Any]) -> tuple[str, bool]:
    """(status name, converged) of a solver call. fatrop's "tiny step" and "acceptable point"
    stops count as converged: they end at the optimum within tolerance (observed), and every
    result must pass the independent verifier anyway."""
    if "fatrop" in stats:
        flag = int(stats["fatrop"].get("return_flag", 10))
        name = _FATROP_FLAGS[flag] if 0 <= flag < len(_FATROP_FLAGS) else f"flag {flag}"
        return name, flag in (0, 2, 3)
    name = str(stats.get("return_status", ""))
    return name, bool(stats.get("success", False)) or name == "Solved_To_Acceptable_Level"


# --------------------------------------------------------------------------- input handling


def _as_start(start_state: StartState | Sequence[float] | None, reference: Trajectory) -> StartState:
    if start_state is None:
        x, y, yaw = (float(v) for v in reference.pose[0])
        return StartState(x, y, yaw)
    if isinstance(start_state, StartState):
        return start_state
    vals = [float(v) for v in start_state]
    if len(vals) == 3:
        return StartState(*vals)
    if len(vals) == 6:
        return StartState(*vals, frame="body")
    raise PlannerError(f"start_state must be (x, y, yaw) or (x, y, yaw, vx, vy, wz), got {len(vals)} values")


def _check_start(vehicle: Vehicle, start: StartState, prm: OptimizerParams) -> None:
    """A moving start must itself be feasible: the NLP cannot repair the measured present."""
    vx, vy, wz = start.body_velocity()
    tol = prm.verify
    vwx, vwy = wheel_velocity(vx, vy, wz, vehicle.positions[:, 0], vehicle.positions[:, 1])
    speed = np.hypot(vwx, vwy)
    problems = []
    if np.any(speed > vehicle.max_wheel_speed * (1.0 + tol.rel_tol) + tol.abs_speed_tol):
        problems.append(f"wheel speed {speed.max():.4f} m/s > {vehicle.max_wheel_speed} m/s")
    if abs(wz) > vehicle.max_yaw_rate * (1.0 + tol.rel_tol):
        problems.append(f"yaw rate {wz:.4f} rad/s > {vehicle.max_yaw_rate:.4f} rad/s")
    ws = wheel_states(vehicle, vx, vy, wz, guard=False)
    if np.any(ws.angle_error > tol.steer_tol):
        problems.append(f"wheel direction outside the steering limits by {ws.angle_error.max():.4g} rad")
    if vehicle.symmetric and abs(vy) > tol.abs_speed_tol:
        problems.append(f"lateral velocity {vy:.4f} m/s on a symmetric-steering vehicle")
    if problems:
        raise PlannerError("start state violates the vehicle limits: " + "; ".join(problems))


def _rot(yaw: np.ndarray, vx: np.ndarray, vy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    c, s = np.cos(yaw), np.sin(yaw)
    return c * vx - s * vy, s * vx + c * vy


def _se2_twist(p0: np.ndarray, p1: np.ndarray, dt: float) -> np.ndarray:
    """Constant body twist that moves pose p0 to p1 in time dt (the SE(2) logarithm)."""
    dth = float(p1[2] - p0[2])
    c, s = math.cos(p0[2]), math.sin(p0[2])
    dx, dy = p1[0] - p0[0], p1[1] - p0[1]
    bx, by = c * dx + s * dy, -s * dx + c * dy
    if abs(dth) < 1e-9:
        a, b = 1.0, 0.0
    else:
        a, b = math.sin(dth) / dth, (1.0 - math.cos(dth)) / dth
    det = a * a + b * b
    vx = (a * bx + b * by) / det
    vy = (-b * bx + a * by) / det
    return np.array([vx / dt, vy / dt, dth / dt])


def _corridor_with_refinement(
    prob: _Problem,
    reference: Trajectory,
    vehicle: Vehicle,
    start: StartState,
    goal: np.ndarray,
    distance_field: DistanceField,
    prm: OptimizerParams,
) -> tuple[_Problem, Any]:
    """The safe corridor, splitting the reference intervals whose sweep no box can hold.

    A box must contain the footprint at the start, middle and end of its interval; on a long
    diagonal (crab) or turning sweep past an obstacle that bounding box reaches into it although
    the sweep itself is clear (measured: 9 of the 100 car-park pairs). Halving those intervals
    (up to ``corridor_refine`` times) shrinks their boxes; the rest of the grid is unchanged.
    """
    from planner.corridor import CorridorError, build_corridor

    refine: dict[int, int] = {}
    for round_ in range(prm.corridor_refine + 1):
        last = round_ == prm.corridor_refine
        try:
            boxes = build_corridor(prob, vehicle, distance_field, prm)
        except CorridorError as exc:
            if last:
                raise
            split, why = exc.intervals, str(exc)
        else:
            if last or boxes.tight.size == 0:
                return prob, boxes
            split, why = boxes.tight, "reference sweep wider than its shrunk box"
        for k in {int(prob.source_knot[i]) for i in split}:
            refine[k] = refine.get(k, 1) * 2
        log.info("corridor: splitting reference interval(s) %s (%s)", sorted(refine), why)
        prob = _Problem.prepare(reference, vehicle, start, goal, prm, refine)
    raise AssertionError("unreachable")  # pragma: no cover


def _arc_pose(p0: np.ndarray, twist: np.ndarray, tau: float) -> np.ndarray:
    """Pose after driving the constant body twist for tau seconds from p0."""
    vx, vy, wz = twist * tau
    if abs(wz) < 1e-12:
        dx, dy = vx, vy
    else:
        a, b = math.sin(wz) / wz, (1.0 - math.cos(wz)) / wz
        dx, dy = a * vx - b * vy, b * vx + a * vy
    c, s = math.cos(p0[2]), math.sin(p0[2])
    return np.array([p0[0] + c * dx - s * dy, p0[1] + s * dx + c * dy, p0[2] + wz])


def _retime(
    vehicle: Vehicle,
    pose: np.ndarray,
    twist: np.ndarray,
    dt: np.ndarray,
    rest: np.ndarray,
    dwell: np.ndarray,
    start_x: np.ndarray,
    prm: OptimizerParams,
) -> tuple[np.ndarray, np.ndarray]:
    """Knot velocities (world) and interval times of an acceleration-limited speed profile.

    The path metric is the largest wheel contact displacement of each interval, so a turn in
    place is timed like a drive. Returns ``(vel (H+1, 3), dt (H,))``.
    """
    H = dt.size
    px, py = vehicle.positions[:, 0], vehicle.positions[:, 1]
    cw = np.array([np.max(np.hypot(*wheel_velocity(t[0], t[1], t[2], px, py))) for t in twist])  # m/s
    dist = cw * dt  # m per interval (contact metric)
    a = 0.5 * vehicle.max_wheel_accel
    cap = np.zeros(H + 1)  # speed cap at each knot (contact metric): the slower adjacent interval
    cap[:H] = cw
    cap[1:] = np.where(cap[1:] > 0.0, np.minimum(cap[1:], cw), cw)
    cap[rest] = 0.0
    v0 = float(np.max(np.hypot(*wheel_velocity(*_body_twist(start_x), px, py))))
    cap[0] = v0
    sig = cap.copy()
    for k in range(H):  # forward: speeding up
        sig[k + 1] = min(sig[k + 1], math.sqrt(sig[k] ** 2 + 2.0 * a * dist[k]))
    for k in range(H - 1, -1, -1):  # backward: stopping
        sig[k] = min(sig[k], math.sqrt(sig[k + 1] ** 2 + 2.0 * a * dist[k]))
    sig[0] = v0
    avg = 0.5 * (sig[:-1] + sig[1:])
    dtg = np.where((avg > 1e-6) & (dist > 0.0), dist / np.maximum(avg, 1e-6), dt)
    dtg = np.clip(dtg, prm.dt_min, prm.dt_max)
    # knot velocity: the adjacent intervals' twists (averaged), scaled to the profile speed
    both = np.zeros((H + 1, 3))
    both[:H] += twist
    both[1:] += twist
    cnt = np.zeros(H + 1)
    cnt[:H] += 1
    cnt[1:] += 1
    tw = both / cnt[:, None]
    sw = np.array([np.max(np.hypot(*wheel_velocity(t[0], t[1], t[2], px, py))) for t in tw])
    f = np.where(sw > 1e-9, sig / np.maximum(sw, 1e-9), 0.0)
    tw = tw * f[:, None]
    vel = np.zeros((H + 1, 3))
    vel[:, 0], vel[:, 1] = _rot(pose[:, 2], tw[:, 0], tw[:, 1])
    vel[:, 2] = tw[:, 2]
    vel[rest] = 0.0
    vel[0] = start_x[3:]
    return vel, dtg


def _body_twist(x: np.ndarray) -> tuple[float, float, float]:
    c, s = math.cos(x[2]), math.sin(x[2])
    return c * x[3] + s * x[4], -s * x[3] + c * x[4], float(x[5])


@dataclass
class _Problem:
    """The data of one optimization problem on the (possibly resampled) knot grid."""

    H: int  #: intervals of the NLP (the knot grid, padded with dwells at the goal to the bucket)
    H_out: int  #: intervals of the knot grid proper (the output has H_out + 1 knots)
    ref_pose: np.ndarray  #: (H+1, 3) reference poses, yaw continuous and aligned with the start
    ref_twist: np.ndarray  #: (H, 3) body twist of each reference interval (from the poses)
    ref_dt: np.ndarray  #: (H,)
    rest: np.ndarray  #: bool (H+1,) knots where the body is at rest
    dwell: np.ndarray  #: bool (H,) intervals with both ends at rest
    direction: np.ndarray  #: (H+1, N) ±1, D_w of the interval starting at each knot
    d_in: np.ndarray  #: (H, N) ±1, D of the last moving interval before the dwell ending at knot k
    resume: np.ndarray  #: bool (H,) intervals that start moving after a dwell (coupling active)
    start_x: np.ndarray  #: (6,) world state
    goal: np.ndarray  #: (3,) goal pose, yaw aligned with the reference
    phase: np.ndarray  #: (H+1,)
    start_moving: bool
    source_knot: np.ndarray  #: (H+1,) reference knot each grid knot lies in (floor)
    guess_w: np.ndarray  #: (H+1, 6) warm-start states
    guess_u: np.ndarray  #: (H, 3) warm-start controls
    guess_dt: np.ndarray  #: (H,)

    @classmethod
    def prepare(
        cls,
        ref: Trajectory,
        vehicle: Vehicle,
        start: StartState,
        goal: np.ndarray,
        prm: OptimizerParams,
        refine: dict[int, int] | None = None,
    ) -> _Problem:
        """Flags, warm start and the knot grid (the path's knots, long steps split).

        ``refine`` maps an interval of the (dwell-inserted) reference to a factor its piece count
        is multiplied by: where no certified-free corridor box contains a long sweep, shorter
        pieces get smaller boxes (see :func:`_corridor_with_refinement`).

        Rules for the search's flags: knot k's twist drives interval k; a zero twist marks a
        dwell (both ends at rest); a phase change between knots k and k+1 makes both keyframes
        at rest (paper G_M), so that interval becomes a dwell too; the goal is at rest, and the
        start is at rest iff the start state is.
        """
        Hr = ref.n_knots - 1
        pose = np.array(ref.pose, dtype=float)
        yaw = np.unwrap(pose[:, 2])
        yaw += 2.0 * math.pi * round((start.yaw - yaw[0]) / (2.0 * math.pi))
        pose[:, 2] = yaw
        g = np.array(goal, dtype=float)
        g[2] += 2.0 * math.pi * round((yaw[-1] - g[2]) / (2.0 * math.pi))
        pose[0] = (start.x, start.y, start.yaw)
        pose[-1] = g
        vxw, vyw, wz = start.world_velocity()
        start_x = np.array([start.x, start.y, start.yaw, vxw, vyw, wz])
        start_moving = bool(np.any(np.abs(start_x[3:]) > 0.0))
        tw = np.array(ref.twist, dtype=float)
        phase_r = np.asarray(ref.phase, dtype=int)
        zero = np.all(np.abs(tw[:Hr]) <= prm.zero_twist, axis=1)
        dwell_r = zero | (phase_r[:-1] != phase_r[1:])
        if start_moving and dwell_r[0]:
            log.warning("reference starts with a keyframe but the start state is moving; ignoring it")
            dwell_r[0] = False
        if np.any(dwell_r & ~zero):
            log.info("phase change on moving reference interval(s) %s: a dwell", np.flatnonzero(dwell_r & ~zero))
        dt_r = np.maximum(np.diff(np.asarray(ref.t, dtype=float)), 1e-9)
        dir_r = np.where(np.asarray(ref.direction, dtype=float) < 0.0, -1.0, 1.0)
        limited = np.array([not w.unlimited for w in vehicle.wheels])
        if start_moving:  # the measured start decides the rolling direction of the first interval
            ws = wheel_states(vehicle, *start.body_velocity(), guard=False)
            dir_r[0] = np.where(limited & (ws.speed != 0.0), ws.direction, dir_r[0])
        # ---- a limited wheel reverses its rolling direction only at rest: where D_w flips between
        # two moving intervals (the search should have put a phase boundary there), insert a dwell
        steer_r = np.asarray(ref.steer, dtype=float)
        flips = [
            k for k in range(1, Hr)
            if not dwell_r[k - 1] and not dwell_r[k] and np.any(limited & (dir_r[k - 1] != dir_r[k]))
        ]
        if flips:
            log.info("direction flags flip on moving knot(s) %s: inserting rest dwells there", flips)
            ins = np.array(flips)
            resteer = np.max(np.abs(steer_r[ins] - steer_r[ins - 1]), axis=1) / vehicle.max_steer_rate
            pose = np.insert(pose, ins, pose[ins], axis=0)
            dt_r = np.insert(dt_r, ins, np.maximum(resteer, prm.dt_min))
            dwell_r = np.insert(dwell_r, ins, True)
            zero = np.insert(zero, ins, True)
            phase_r = np.insert(phase_r, ins, phase_r[ins])
            dir_r = np.insert(dir_r, ins, dir_r[ins], axis=0)
            Hr += len(flips)
        # ---- knot grid: the path's knots, moving intervals longer than max_step split evenly
        turn = np.abs(np.diff(pose[:, 2]))
        need = np.maximum(np.ceil(dt_r / prm.max_step - 1e-9), np.ceil(turn / prm.max_turn_step - 1e-9))
        # A move from rest to rest needs two intervals at least: with one constant acceleration
        # per interval, zero velocity at both ends of a single interval means no motion at all.
        from_rest = np.concatenate([[not start_moving], dwell_r[:-1]])
        to_rest = np.concatenate([dwell_r[1:], [True]])
        need = np.where(from_rest & to_rest, np.maximum(need, 2), need)
        counts = np.where(dwell_r, 1, np.maximum(1, need)).astype(int)
        for k, factor in (refine or {}).items():
            if 0 <= k < Hr and not dwell_r[k]:
                counts[k] *= int(factor)
        H_out = int(counts.sum())
        # ... padded up to the horizon bucket with dwells at the goal (not by splitting steps
        # further: that made the NLPs measurably harder — iteration outliers of 100-600)
        H = _ocp.bucket_horizon(H_out, prm.buckets)
        gp = np.zeros((H + 1, 3))
        gtw = np.zeros((H, 3))
        gdt = np.zeros(H)
        gdw = np.zeros(H, dtype=bool)
        gph = np.zeros(H + 1, dtype=int)
        gdir = np.ones((H + 1, vehicle.n_wheels))
        src = np.zeros(H + 1, dtype=int)
        j = 0
        for k in range(Hr):
            twist = np.zeros(3) if dwell_r[k] else _se2_twist(pose[k], pose[k + 1], dt_r[k])
            h = dt_r[k] / counts[k]
            for q in range(counts[k]):
                gp[j] = pose[k] if q == 0 else _arc_pose(pose[k], twist, q * h)
                gtw[j], gdt[j], gdw[j] = twist, h, dwell_r[k]
                gph[j], gdir[j], src[j] = phase_r[k], dir_r[k], k
                j += 1
        gp[H_out:] = pose[Hr]
        gdw[H_out:] = True
        gdt[H_out:] = prm.dt_min
        gph[H_out:], gdir[H_out:], src[H_out:] = phase_r[Hr], dir_r[Hr], Hr
        rest = np.zeros(H + 1, dtype=bool)
        rest[:-1] |= gdw
        rest[1:] |= gdw
        rest[H] = True
        rest[0] = not start_moving
        dwell = rest[:-1] & rest[1:]
        n = vehicle.n_wheels
        d_in = np.ones((H, n))
        resume = np.zeros(H, dtype=bool)
        last_moving = None
        for k in range(H):
            if not dwell[k]:
                # moving again after a stop (a dwell, or a single knot at rest): the heading it stopped
                # with and the one it starts with are coupled by the time spent at rest
                if k > 0 and rest[k] and last_moving is not None:
                    resume[k] = True
                    d_in[k] = gdir[last_moving]
                last_moving = k
        # ---- warm start: poses from the path; its twists, retimed by a forward/backward pass
        # so that speeding up and stopping respect (half) the wheel acceleration limit — the
        # search's piecewise-constant twists jump from cruise to rest in one step otherwise.
        wv, dtg = _retime(vehicle, gp, gtw, gdt, rest, dwell, start_x, prm)
        w0 = np.column_stack([gp, wv])
        u0 = (wv[1:] - wv[:-1]) / dtg[:, None]
        u0[dwell] = 0.0
        return cls(
            H=H, H_out=H_out, ref_pose=gp, ref_twist=gtw, ref_dt=gdt, rest=rest, dwell=dwell, direction=gdir, d_in=d_in,
            resume=resume, start_x=start_x, goal=g, phase=gph, start_moving=start_moving, source_knot=src,
            guess_w=w0, guess_u=u0, guess_dt=dtg,
        )

    # ------------------------------------------------------------------ NLP inputs

    def solver_args(
        self,
        ocp: _ocp.Ocp,
        vehicle: Vehicle,
        prm: OptimizerParams,
        scale: float,
        boxes: Any,
        guess: np.ndarray | None,
    ) -> dict[str, np.ndarray]:
        """x0, bounds and parameters for one solve (``scale`` multiplies every margin)."""
        lay = ocp.layout
        H, n = self.H, vehicle.n_wheels
        if lay.horizon != H:
            raise ValueError(f"NLP built for {lay.horizon} intervals, problem has {H}")
        margin = min(prm.margin * scale, 0.2)
        lbx = np.full(lay.nx, -np.inf)
        ubx = np.full(lay.nx, np.inf)
        x0 = np.zeros(lay.nx)
        yaw_rate = vehicle.max_yaw_rate * (1.0 - margin)
        yaw_acc = vehicle.max_yaw_accel * (1.0 - margin)
        ix, iu = lay.ix, lay.iu
        # --- states: yaw-rate bounds, rest knots, start, goal
        lbx[ix[:, 5]], ubx[ix[:, 5]] = -yaw_rate, yaw_rate
        x0[ix[:, :NX].ravel()] = self.guess_w.ravel()
        rest = np.flatnonzero(self.rest)
        lbx[ix[rest][:, 3:6].ravel()] = 0.0
        ubx[ix[rest][:, 3:6].ravel()] = 0.0
        lbx[ix[0, :NX]] = ubx[ix[0, :NX]] = self.start_x
        x0[ix[0, :NX]] = self.start_x
        lbx[ix[0, NX:]] = ubx[ix[0, NX:]] = 0.0
        lbx[ix[H, :3]] = ubx[ix[H, :3]] = self.goal
        # --- controls: yaw acceleration, dwell (no motion), dt bounds
        lbx[iu[:, 2]], ubx[iu[:, 2]] = -yaw_acc, yaw_acc
        omega = vehicle.max_steer_rate * (1.0 - margin)
        dwell_max = math.pi / omega + prm.model.dwell_settle_s  # a half turn after the settle time
        lbx[iu[:, 3]], ubx[iu[:, 3]] = prm.dt_min, prm.dt_max
        dw = np.flatnonzero(self.dwell)
        # A dwell's control is *not* fixed by bounds: the rest velocities at both ends already
        # force u = 0 through the dynamics, and fixing it twice leaves all-fixed dynamics rows
        # (a singular KKT system; fatrop stalls on it).
        ubx[iu[dw, 3]] = dwell_max
        x0[iu[:, :3].ravel()] = self.guess_u.ravel()
        x0[iu[:, 3]] = np.where(self.dwell, np.clip(self.ref_dt, prm.dt_min, dwell_max), self.guess_dt)
        mem = np.zeros(4)
        for k in range(H):  # memory guess by running its recursion
            z = 1.0 if self.dwell[k] else 0.0
            mem = np.concatenate([z * mem[:3] + (1 - z) * x0[iu[k, :3]], [z * (mem[3] + x0[iu[k, 3]])]])
            x0[ix[k + 1, NX:]] = mem
        if guess is not None:
            x0 = guess.copy()
        x0 = np.clip(x0, lbx, ubx)
        # --- parameters
        p = np.zeros(lay.np_)
        ps = np.zeros((H, lay.ip_stage.shape[1]))
        kap = ocp.model.keyframe_kappa
        ps[:, P_REF] = self.ref_pose[:H]
        ps[:, P_KS] = np.where(self.rest[:H], kap, 0.0)
        ps[:, P_KE] = np.where(self.rest[1:], kap, 0.0)
        ps[:, P_Z] = self.dwell.astype(float)
        ps[:, P_LAM] = np.where(self.rest[1:], 0.9, 0.75)
        ps[:, P_RESUME] = self.resume.astype(float)
        ps[:, P_FIXED : P_FIXED + n] = self.direction[:H]
        ps[:, P_FIXED + n : P_FIXED + 2 * n] = self.d_in
        # D_k·D_{k+1} for the second rate pair; an end at rest keeps the interval's own flag (the
        # stop heading belongs to the motion that stops)
        dd = self.direction[:H] * self.direction[1:]
        dd[self.rest[1:]] = 1.0
        ps[:, P_FIXED + 2 * n :] = dd
        ps[:, P_BOX] = (1.0, 0.0)
        if boxes is not None:
            ps[:, P_BOX.start] = np.cos(boxes.phi)
            ps[:, P_BOX.start + 1] = np.sin(boxes.phi)
        p[lay.ip_stage.ravel()] = ps.ravel()
        pg = np.zeros(lay.ip_global.size)
        lim = vehicle.steer_limits
        for i in range(n):
            half = 0.5 * (lim[i, 1] - lim[i, 0])
            pg[i] = min(prm.steer_margin * scale, prm.steer_margin_frac * scale * half, 0.5 * half)
        pg[n] = omega
        p[lay.ip_global] = pg
        # --- constraint bounds
        lbg = np.full(lay.ng, -np.inf)
        ubg = np.full(lay.ng, np.inf)
        ig = lay.ig
        lbg[ig["dyn"].ravel()] = 0.0
        ubg[ig["dyn"].ravel()] = 0.0
        ubg[ig["speed"].ravel()] = (vehicle.max_wheel_speed * (1.0 - margin)) ** 2
        ubg[ig["accel"].ravel()] = (vehicle.max_wheel_accel * (1.0 - margin)) ** 2
        lbg[ig["rate"].ravel()] = 0.0
        lbg[ig["rate_i"].ravel()] = 0.0
        if "limit" in ig:
            ubg[ig["limit"].ravel()] = 0.0
        if "fixed" in ig:
            lbg[ig["fixed"].ravel()] = 0.0
            ubg[ig["fixed"].ravel()] = 0.0
        if "half" in ig:
            lbg[ig["half"].ravel()] = 0.0
        if "slip" in ig:
            lbg[ig["slip"].ravel()] = 0.0
        if "dwell" in ig:
            lbg[ig["dwell"].ravel()] = 0.0
        if "lateral" in ig:
            lbg[ig["lateral"].ravel()] = 0.0
            ubg[ig["lateral"].ravel()] = 0.0
        if self.start_moving:
            # Rows on the measured start alone are constants (validated up front): free them, so
            # a start exactly at a limit does not meet a margin it cannot satisfy.
            ubg[ig["speed"][0, 0::2]] = np.inf
            if "limit" in ig:
                ubg[ig["limit"][0, 0::3]] = np.inf
            for group in ("fixed", "lateral"):
                if group in ig:
                    lbg[ig[group][0]], ubg[ig[group][0]] = -np.inf, np.inf
        for group in ("rate", "rate_i", "limit", "fixed", "half", "lateral", "slip"):
            if group in ig and dw.size:  # a dwell stage's wheel rows are identically zero
                lbg[ig[group][dw].ravel()] = -np.inf
                ubg[ig[group][dw].ravel()] = np.inf
        for group in prm.disable:
            if group in ig:
                lbg[ig[group].ravel()] = -np.inf
                ubg[ig[group].ravel()] = np.inf
        if "corridor" in ig and boxes is not None:
            cm = prm.corridor_margin * scale
            co = ig["corridor"]  # (H, 3 samples × V vertices × 2 axes)
            nv = co.shape[1] // 6
            lo = np.stack([boxes.u_lo, boxes.v_lo], axis=1) + cm  # (H, 2)
            hi = np.stack([boxes.u_hi, boxes.v_hi], axis=1) - cm
            lbg[co.ravel()] = np.tile(lo, (1, 3 * nv)).ravel()
            ubg[co.ravel()] = np.tile(hi, (1, 3 * nv)).ravel()
        return {"x0": x0, "lbx": lbx, "ubx": ubx, "lbg": lbg, "ubg": ubg, "p": p}

    # ------------------------------------------------------------------ result

    def extract(self, w: np.ndarray, ocp: _ocp.Ocp, vehicle: Vehicle, method: str) -> Trajectory:
        """Knots 0..H_out of the solution (the bucket padding dropped) as a Trajectory: body
        twists and wheel states chained knot to knot (flips consistent)."""
        lay = ocp.layout
        H = self.H_out
        xs = w[lay.ix[: H + 1, :NX]]
        us = w[lay.iu[:H, :3]]
        dts = w[lay.iu[:H, 3]]
        xs[0] = self.start_x
        xs[H, :3] = self.goal  # the padding dwells hold it there (to the solver's tolerance)
        xs[H, 3:] = 0.0
        xs[self.rest[: H + 1], 3:] = 0.0
        t = np.concatenate([[0.0], np.cumsum(np.maximum(dts, 0.0))])
        c, s = np.cos(xs[:, 2]), np.sin(xs[:, 2])
        vx = c * xs[:, 3] + s * xs[:, 4]
        vy = -s * xs[:, 3] + c * xs[:, 4]
        twist = np.column_stack([vx, vy, xs[:, 5]])
        n = vehicle.n_wheels
        steer = np.zeros((H + 1, n))
        speed = np.zeros((H + 1, n))
        direc = np.ones((H + 1, n))
        prev = None
        for k in range(H + 1):
            if self.rest[k]:
                # At rest the wheel heading is that of its acceleration: towards the next motion
                # (or, at the end of a motion, the way it came), so the follower pre-steers.
                if k < H and not self.dwell[k]:
                    a = us[k]
                    sign = 1.0
                elif k > 0 and not self.dwell[k - 1]:
                    a = us[k - 1]
                    sign = -1.0
                else:
                    a = np.zeros(3)
                    sign = 1.0
                axb = c[k] * a[0] + s[k] * a[1]
                ayb = -s[k] * a[0] + c[k] * a[1]
                ws = wheel_states(vehicle, sign * axb, sign * ayb, sign * a[2], prev_steer=prev)
                steer[k] = ws.steer
                direc[k] = ws.direction
                speed[k] = 0.0
            else:
                ws = wheel_states(vehicle, vx[k], vy[k], xs[k, 5], prev_steer=prev)
                steer[k], speed[k], direc[k] = ws.steer, ws.speed, ws.direction
            prev = steer[k]
        return Trajectory(
            t=t, pose=xs[:, :3].copy(), twist=twist, steer=steer, speed=speed, direction=direc,
            phase=self.phase[: H + 1].copy(), wheel_names=vehicle.wheel_names, method=method, vehicle=vehicle.name,
        )
