"""Trajectory optimizer: a search path in, a verified, time-parametrised trajectory out.

``optimize(reference, vehicle, ...)`` reads the search path into a :class:`~planner.problem.Problem`
(the knot grid, flags and warm start: :mod:`planner.problem`), grows its safe corridor where there
are obstacles (:mod:`planner.corridor`), builds or reuses the NLP of :mod:`planner.ocp`, solves it
(inputs and outputs: :mod:`planner.nlp_io`), checks the result with the independent
:mod:`planner.verify` and returns a :class:`~bridge.model.trajectory.Trajectory`. It never returns a
trajectory that fails verification: it re-solves (larger margins, exact horizon, then the fallback
solver) and otherwise raises :class:`~bridge.errors.SolverError` with every attempt's reason.

- Obstacles: one certified-free box per interval holds the footprint at the interval's start,
  middle and end. Where no certified box holds a reference sweep (a long diagonal or turning step
  past a parked car), or the box shrunk by the NLP's margin does not, that reference interval is
  halved and the grid rebuilt (up to ``corridor_refine`` times): such paths are clear, only their
  boxes were too coarse.
- Each problem is solved on its exact horizon (one NLP per horizon, built once and cached), or
  bucketed (:attr:`~planner.problem.OptimizerParams.buckets`).

Output knots hold the optimized pose, the body twist, per-wheel steer/speed from
:func:`bridge.model.kinematics.wheel_states` chained knot to knot (at knots at rest the commanded angle is
the heading of the adjacent motion, so a follower pre-steers), D_w and the phase.
``Trajectory.timing``: ``search_s`` copied from the reference, ``optimize_s`` the whole call
(build + solve + verify), ``headless_s`` the solver calls alone.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from bridge.errors import PlannerError, SolverError
from bridge.model.kinematics import wheel_states, wheel_velocity
from bridge.model.maps import ClearanceField
from bridge.model.methods import DEFAULT_METHOD
from bridge.model.trajectory import Timing, Trajectory
from bridge.model.vehicle import Vehicle
from planner import ocp as _ocp
from planner.corridor import Corridor, CorridorError, build_corridor
from planner.nlp_io import extract, solver_args
from planner.ocp import SolverOptions
from planner.problem import OptimizerParams, Problem, StartState
from planner.verify import VerifyReport, verify

__all__ = [
    "OptimizeResult", "OptimizerParams", "StartState", "optimize", "optimize_detailed", "warmup",
]

log = logging.getLogger(__name__)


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
    distance_field: ClearanceField | None = None,
    params: OptimizerParams | None = None,
    method: str = DEFAULT_METHOD,
    should_cancel: Callable[[], bool] | None = None,
) -> Trajectory:
    """Optimize a search path into a verified trajectory. See :func:`optimize_detailed` (whose
    ``method`` is required; here it defaults to the registry's default method for callers that
    plan with it)."""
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
    distance_field: ClearanceField | None = None,
    params: OptimizerParams | None = None,
    method: str,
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
    :param distance_field: a :class:`~bridge.model.maps.ClearanceField` ((M, 2) world points to
        (M,) metres of clearance, a lower bound, ≤ 0 inside obstacles). None: no obstacle constraints.
    :param params: tunables.
    :param method: the method label written to the trajectory (:mod:`bridge.model.methods`); the
        caller knows it (a vehicle alone does not say which method planned for it).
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
    # 1. the problem on its knot grid, and its corridor (refining the grid where boxes are tight)
    prob = Problem.prepare(reference, vehicle, start, goal_pose, prm)
    boxes = None
    if distance_field is not None:
        prob, boxes = _corridor_with_refinement(prob, reference, vehicle, start, goal_pose, distance_field, prm)
    model = replace(prm.model, obstacles=distance_field is not None, dwell=bool(prob.resume.any()))
    ocp, built = _ocp.get_ocp(vehicle, prob.H, model, prm.solver)
    run = _Run(t_call, build_s=ocp.build_s if built else 0.0)
    # 2. the attempts: solve, read back, verify; the first that passes is the result
    plan = _attempt_plan(prob, boxes, reference, vehicle, start, goal_pose, prm)
    for attempt, (sopts, scale, pb, bx) in enumerate(plan):
        if should_cancel is not None and should_cancel():
            from planner.errors import PlannerCancelled

            raise PlannerCancelled(
                f"optimization cancelled before attempt {attempt + 1}", start=(start.x, start.y, start.yaw),
                goal=goal_pose, expansions=0, elapsed_s=time.perf_counter() - t_call,
            )
        status, ok_solver, sol_x = _solve_once(run, attempt, (sopts, scale, pb, bx), model, vehicle, prm)
        try:
            traj = extract(pb, sol_x, run.ocp, vehicle, method)
        except ValueError as exc:
            # A failed solve can leave intervals that are not all positive: no trajectory can be
            # read back, so this attempt failed (it used to escape as a ValueError and end the plan:
            # 28 of 400 authors'-settings bench trials at c177d5d).
            run.failures.append(f"attempt {attempt + 1} ({sopts.solver}, H={pb.H}, margins ×{scale:g}): solver "
                                f"{status or 'failed'}; no trajectory can be read back ({exc})")
            log.info("optimizer %s", run.failures[-1])
            run.guess = None
            run.last = (id(pb), sopts)
            continue
        report = verify(
            traj, vehicle, start=start, goal=tuple(goal_pose), distance_field=distance_field, params=prm.verify
        )
        if ok_solver and report.ok:
            total = time.perf_counter() - t_call
            traj = replace(traj, timing=Timing(reference.timing.search_s, total, run.solve_s))
            log.debug(
                "optimized H=%d (NLP %d) in %.3f s (build %.3f, solve %.3f, %d it, attempt %d)",
                reference.n_knots - 1, pb.H, total, run.build_s, run.solve_s, run.iters, attempt + 1,
            )
            return OptimizeResult(
                traj, report, run.build_s, run.solve_s, total, run.iters, attempt + 1, status,
                reference.n_knots - 1, pb.H, pb.H_out,
            )
        reason = f"attempt {attempt + 1} ({sopts.solver}, H={pb.H}, margins ×{scale:g}): solver {status or 'failed'}"
        if not report.ok:
            reason += f"; verification failed: {report.summary()}"
        run.failures.append(reason)
        log.info("optimizer %s", reason)
        run.guess = sol_x if ok_solver else None
        run.last = (id(pb), sopts)
    raise SolverError("trajectory optimization failed: " + " | ".join(run.failures))


@dataclass
class _Run:
    """What one :func:`optimize_detailed` call accumulates over its attempts."""

    t_call: float
    build_s: float = 0.0
    solve_s: float = 0.0
    iters: int = 0
    failures: list[str] = field(default_factory=list)
    guess: np.ndarray | None = None  #: the last converged attempt's solution (a warm start)
    last: tuple[Any, ...] = ()  #: (problem id, solver options) of the last attempt
    ocp: Any = None  #: the NLP of the current attempt


_Attempt = tuple[SolverOptions, float, Problem, Corridor | None]


def _solve_once(
    run: _Run, attempt: int, plan: _Attempt, model: _ocp.ModelOptions, vehicle: Vehicle, prm: OptimizerParams
) -> tuple[str, bool, np.ndarray]:
    """One solver call of ``plan`` (warm-started from the previous attempt's solution when that
    was the same problem and solver); returns (status, converged, solution vector)."""
    sopts, scale, pb, bx = plan
    ocp, built_now = _ocp.get_ocp(vehicle, pb.H, model, sopts)
    if attempt > 0 and built_now:
        run.build_s += ocp.build_s
    run.ocp = ocp
    warm = run.guess if run.last == (id(pb), sopts) else None
    args = solver_args(pb, ocp, vehicle, prm, scale, bx, warm)
    sol, stats, wall = ocp.solve(**args)
    run.solve_s += wall
    run.iters += int(stats.get("iter_count", 0))
    status, ok_solver = _status(stats)
    return status, ok_solver, sol["x"]


def _attempt_plan(
    prob: Problem, boxes: Corridor | None, reference: Trajectory, vehicle: Vehicle, start: StartState,
    goal: np.ndarray, prm: OptimizerParams,
) -> list[_Attempt]:
    """(solver options, margin scale, problem, corridor) of every attempt. Attempt 1 on the
    bucketed NLP; retries (margins × growth, warm-started from a converged previous attempt) and
    the fallback solver on the exact horizon: fatrop occasionally stalls on a padded NLP whose
    exact-horizon twin it solves."""
    exact, exact_boxes = prob, boxes
    if prob.H_out != prob.H:
        exact = Problem.prepare(reference, vehicle, start, goal, replace(prm, buckets=None))
        exact_boxes = boxes.head(exact.H) if boxes is not None else None
    plan: list[_Attempt] = [(prm.solver, 1.0, prob, boxes)]
    plan += [(prm.solver, prm.margin_growth**i, exact, exact_boxes) for i in range(1, prm.retries + 1)]
    if prm.fallback_solver and prm.fallback_solver != prm.solver.solver:
        plan.append((replace(prm.solver, solver=prm.fallback_solver), prm.margin_growth, exact, exact_boxes))
    return plan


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
        return StartState(vals[0], vals[1], vals[2])
    if len(vals) == 6:
        return StartState(vals[0], vals[1], vals[2], vals[3], vals[4], vals[5], frame="body")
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


def _corridor_with_refinement(
    prob: Problem,
    reference: Trajectory,
    vehicle: Vehicle,
    start: StartState,
    goal: np.ndarray,
    distance_field: ClearanceField,
    prm: OptimizerParams,
) -> tuple[Problem, Corridor]:
    """The safe corridor, splitting the reference intervals whose sweep no box can hold.

    A box must contain the footprint at the start, middle and end of its interval; on a long
    diagonal (crab) or turning sweep past an obstacle that bounding box reaches into it although
    the sweep itself is clear (measured: 9 of the 100 car-park pairs). Halving those intervals
    (up to ``corridor_refine`` times) shrinks their boxes; the rest of the grid is unchanged.
    """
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
        prob = Problem.prepare(reference, vehicle, start, goal, prm, refine)
    raise AssertionError("unreachable")  # pragma: no cover
