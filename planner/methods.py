"""The planning methods of the paper's comparison, as vehicle variants, and the one ``plan`` entry point.

=========  =====================================================================================
method     vehicle used by the search (and, later, the optimizer)
=========  =====================================================================================
c-aws      the vehicle as described (its own steering limits: the paper's C-AWS)
omni       the same vehicle without steering limits (``with_steer_limits(−π, π)``: the paper's OMNI)
s-aws      the same vehicle with symmetric steering (front and rear mirrored, vy = 0 at the centre:
           the paper's S-AWS, a bicycle with half the wheelbase)
search     the raw search path with the vehicle's own limits (the paper's "W/O Smooth")
=========  =====================================================================================

A bicycle layout is a vehicle, not a method: ``--vehicle bicycle``.

:func:`plan` is the single place where search and optimizer are chained: every method but
``search`` runs the CasADi optimizer (:mod:`planner.optimizer`) on the search path, with the map's
distance field for obstacle avoidance; ``search`` returns the raw search path.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from bridge.errors import ConfigError
from bridge.model.maps import OccupancyMap
from bridge.model.trajectory import Timing, Trajectory
from bridge.model.vehicle import Vehicle
from planner.search import SearchParams, SearchResult, search

if TYPE_CHECKING:
    from planner.optimizer import OptimizerParams

METHODS = ("c-aws", "omni", "s-aws", "search")
DEFAULT_METHOD = "c-aws"


def vehicle_for_method(vehicle: Vehicle, method: str) -> Vehicle:
    """The vehicle variant a method plans for.

    :raises ConfigError: unknown method, or S-AWS for a vehicle that cannot steer symmetrically.
    """
    if method in ("c-aws", "search"):
        return vehicle
    if method == "omni":
        return vehicle.with_steer_limits(-math.pi, math.pi, name=f"{vehicle.name}+omni")
    if method == "s-aws":
        if vehicle.symmetric:
            return vehicle
        if vehicle.n_wheels != 4:
            raise ConfigError(f"s-aws needs a 4-wheel vehicle (FL, FR, RL, RR), {vehicle.name} has {vehicle.n_wheels}")
        return dataclasses.replace(vehicle, steering_mode="symmetric", name=f"{vehicle.name}+s-aws")
    raise ConfigError(f"unknown method {method!r}; use one of {', '.join(METHODS)}")


def optimizer_params(method: str) -> OptimizerParams:
    """The optimizer settings of a method.

    OMNI is the paper's mass-point baseline ("the steering constraint is ignored"; in the
    authors' code ``wheel_constrain=False``): its variant has no steering-angle limits, and here
    the steering-rate rows (and the re-steer time at stops) are off too, in the NLP and in the
    verifier. Its trajectories then ask for steering the VCU will rate-limit — the effect the
    comparison is about. (With the rate rows on, 14 of 100 car-park OMNI trajectories failed
    verification: an unlimited wheel's velocity swinging past zero between samples.)
    """
    from planner.optimizer import OptimizerParams
    from planner.verify import VerifyParams

    if method == "omni":
        return OptimizerParams(disable=("rate", "rate_i", "dwell"), verify=VerifyParams(skip=("steer_rate",)))
    return OptimizerParams()


@dataclass(frozen=True)
class PlanResult:
    """A planned trajectory plus the search statistics behind it."""

    trajectory: Trajectory
    search: SearchResult
    method: str
    vehicle: Vehicle  #: the variant actually planned for


def plan_detailed(
    grid: OccupancyMap,
    start: Any,
    goal: Any,
    vehicle: Vehicle,
    method: str = DEFAULT_METHOD,
    params: SearchParams | None = None,
    *,
    should_cancel: Callable[[], bool] | None = None,
    start_state: Any = None,
    optimize: bool = True,
) -> PlanResult:
    """:func:`plan` with the search statistics (expansions, timings, connection kind)."""
    variant = vehicle_for_method(vehicle, method)
    t0 = time.perf_counter()
    found = search(grid, variant, start, goal, params, should_cancel=should_cancel, method=method)
    search_s = time.perf_counter() - t0
    trajectory = found.trajectory
    optimize_s = headless_s = 0.0
    if method != "search" and optimize:
        # The paper's second stage: smooth the search path into a time-optimal trajectory that
        # keeps every constraint (and, beyond the paper, the footprint clear of obstacles). The
        # optimizer verifies its result independently and raises SolverError rather than
        # return a trajectory that fails the check.
        from planner.optimizer import optimize as run_optimizer

        field = grid.distance_field()
        trajectory = run_optimizer(
            trajectory, variant, start_state=start_state,
            distance_field=lambda pts: field.clearance(pts[:, 0], pts[:, 1]), method=method,
            params=optimizer_params(method), should_cancel=should_cancel,
        )
        optimize_s, headless_s = trajectory.timing.optimize_s, trajectory.timing.headless_s
    timing = Timing(search_s=search_s, optimize_s=optimize_s, headless_s=headless_s)
    trajectory = Trajectory(
        t=trajectory.t, pose=trajectory.pose, twist=trajectory.twist, steer=trajectory.steer,
        speed=trajectory.speed, direction=trajectory.direction, phase=trajectory.phase,
        wheel_names=trajectory.wheel_names, method=method, vehicle=vehicle.name, timing=timing,
    )
    return PlanResult(trajectory, found, method, variant)


def plan(
    grid: OccupancyMap,
    start: Any,
    goal: Any,
    vehicle: Vehicle,
    method: str = DEFAULT_METHOD,
    params: SearchParams | None = None,
    *,
    should_cancel: Callable[[], bool] | None = None,
    start_state: Any = None,
    optimize: bool = True,
) -> Trajectory:
    """Plan a trajectory from ``start`` to ``goal`` (x m, y m, yaw rad) for ``vehicle`` by ``method``.

    A pure function of its arguments (memoised derived data lives on ``grid``).

    :raises ConfigError: unknown method.
    :raises planner.errors.PoseError, planner.errors.OutsideMap: unusable start or goal.
    :param start_state: the measured start state for the optimizer (x, y, yaw, vx, vy, wz with a
        body-frame twist; the robot may be moving). None: at rest at ``start``.
    :param optimize: False: return the search path of the method's vehicle variant (the search
        alone, e.g. for tests and search benchmarks).
    :param should_cancel: polled by the search and before every optimizer attempt.
    :raises planner.errors.SearchFailed: no trajectory (NoPathFound, PlannerTimedOut, PlannerCancelled).
    :raises bridge.errors.SolverError: the optimizer found no trajectory that passes verification.
    """
    return plan_detailed(
        grid, start, goal, vehicle, method, params, should_cancel=should_cancel, start_state=start_state,
        optimize=optimize,
    ).trajectory
