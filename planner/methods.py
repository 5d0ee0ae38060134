"""The one ``plan`` entry point, and how a method's registry record becomes search and optimizer settings.

The methods themselves are data: :mod:`bridge.model.methods` holds one record per method (vehicle
variant, search overrides, optimizer options or none, follower kind, label). This module looks a
record up by name and applies it; it never branches on a method's name, so a method with the
existing kinds of options is one registry entry. A bicycle layout is a vehicle, not a method:
``--vehicle bicycle``.

:func:`plan` is the single place where search and optimizer are chained: a method with optimizer
options runs the CasADi optimizer (:mod:`planner.optimizer`) on the search path, with the map's
distance field for obstacle avoidance; a method without (``search``) returns the raw search path.

This module is also the ``planner`` core of the ``caws.cores`` entry points (sim finds
:func:`plan`, :func:`plan_detailed` and :func:`is_bad_input` here without importing planner).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from bridge.errors import ConfigError
from bridge.model.maps import OccupancyMap
from bridge.model.methods import DEFAULT_METHOD, NAMES, Method, get_method
from bridge.model.trajectory import Timing, Trajectory
from bridge.model.vehicle import Vehicle
from planner import search_kernel
from planner.cache import set_disk_saves
from planner.errors import is_bad_input
from planner.heuristics import load_compiled_dijkstra
from planner.search import SearchParams, SearchResult, search
from planner.search import prepare as prepare_search

if TYPE_CHECKING:
    from planner.optimizer import OptimizerParams

__all__ = [
    "DEFAULT_METHOD", "METHODS", "SEARCH_SETTINGS", "PlanResult", "is_bad_input", "named_search_params",
    "optimizer_params", "plan", "plan_detailed", "prepare", "search_params", "vehicle_for_method",
]

#: Method names, in registry order (:data:`bridge.model.methods.NAMES`).
METHODS = NAMES

#: A pose (x m, y m, yaw rad) or a measured start state (x, y, yaw, vx, vy, wz, body-frame twist).
PoseLike = Sequence[float]

#: Named search settings a caller outside planner can ask for (it cannot build a ``SearchParams``):
#: the project's defaults, or the authors' (:meth:`planner.search.SearchParams.authors`).
SEARCH_SETTINGS = ("default", "authors")
#: s, the wall-clock limits a work-counted plan runs with: never reached on any machine, so the
#: expansion and iteration counts alone end a search or a solve.
_UNBOUNDED_WALL_S = 1e9


def vehicle_for_method(vehicle: Vehicle, method: str) -> Vehicle:
    """The vehicle variant a method plans for.

    :raises ConfigError: unknown method, or S-AWS for a vehicle that cannot steer symmetrically.
    """
    return get_method(method).variant(vehicle)


def search_params(method: str, params: SearchParams | None = None) -> SearchParams | None:
    """The search settings of a method: ``params`` (None: the search's defaults) with the record's
    overrides applied; ``params`` itself when the record has none.

    :raises ConfigError: unknown method, or an override naming no ``SearchParams`` field.
    """
    overrides = get_method(method).search
    if not overrides:
        return params
    known = {f.name for f in dataclasses.fields(SearchParams)}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise ConfigError(f"method {method!r}: no search parameter(s) {', '.join(unknown)}")
    return dataclasses.replace(params or SearchParams(), **overrides)  # type: ignore[arg-type]


def optimizer_params(method: str, *, work_budget: bool = False) -> OptimizerParams:
    """The optimizer settings of a method (the defaults with its record's options applied).

    :param work_budget: no wall-clock limit on a solver call (its iteration limit alone ends it).
    :raises ConfigError: unknown method, or a method that has no optimizer stage.
    """
    from planner.optimizer import OptimizerParams
    from planner.verify import VerifyParams

    options = get_method(method).optimizer
    if options is None:
        raise ConfigError(f"method {method!r} has no optimizer stage")
    base = OptimizerParams()
    if work_budget:
        base = dataclasses.replace(base, solver=dataclasses.replace(base.solver, max_wall_time=_UNBOUNDED_WALL_S))
    if not options.disable and not options.verify_skip:
        return base
    return dataclasses.replace(base, disable=options.disable,
                               verify=dataclasses.replace(VerifyParams(), skip=options.verify_skip))


def named_search_params(settings: str = "default", *, work_budget: bool = False) -> SearchParams | None:
    """The search parameters called ``settings`` (:data:`SEARCH_SETTINGS`); None: the defaults as they are.

    :param work_budget: count work, not time: no wall-clock limit, the expansion limit alone ends a
        search, so a benchmark gets the same outcome on a slow machine as on a fast one.
    :raises ConfigError: an unknown name (the message lists the known ones).
    """
    if settings not in SEARCH_SETTINGS:
        raise ConfigError(f"unknown search settings {settings!r}; use one of {', '.join(SEARCH_SETTINGS)}")
    base = SearchParams.authors() if settings == "authors" else None
    if not work_budget:
        return base
    return (base or SearchParams()).replace(max_time_s=_UNBOUNDED_WALL_S)


def prepare(grid: OccupancyMap, vehicle: Vehicle, params: SearchParams | None = None, *,
            repeated: bool = False) -> None:
    """Everything a search needs before its clock starts: the per-map data memoised on ``grid``
    (distance field, primitive tables, footprint samples), which is ``timing.setup_s``.

    :param repeated: the process will plan again and again (the planner service's workers, the
        bench): also import scipy's compiled Dijkstra for the obstacle heuristic
        (:func:`planner.heuristics.load_compiled_dijkstra`: ~170 ms once, then ~5 ms per new goal
        instead of the NumPy solver's ~27 ms; the distances are the same bit for bit), and stop
        saving the NLPs it builds to the on-disk cache (:func:`planner.cache.set_disk_saves`: a
        save costs 46–100 ms per new horizon on the plan's critical path). A one-shot ``caws plan``
        does neither.

    Idempotent and cheap once done.
    """
    settings = params or SearchParams()
    if repeated:
        set_disk_saves(False)
        if settings.heuristic == "obstacle":
            load_compiled_dijkstra()
    prepare_search(grid, vehicle, settings)


def _optimize(record: Method, grid: OccupancyMap, path: Trajectory, variant: Vehicle,
              start_state: PoseLike | None, should_cancel: Callable[[], bool] | None,
              work_budget: bool = False) -> Trajectory:
    """The paper's second stage: smooth the search path into a time-optimal trajectory that keeps
    every constraint (and, beyond the paper, the footprint clear of obstacles). The optimizer
    verifies its result independently and raises SolverError rather than return a trajectory that
    fails the check."""
    from planner.optimizer import optimize as run_optimizer

    field = grid.distance_field()
    return run_optimizer(
        path, variant, start_state=start_state,
        distance_field=search_kernel.field_clearance(field) or field, method=record.name,
        params=optimizer_params(record.name, work_budget=work_budget), should_cancel=should_cancel,
    )


@dataclass(frozen=True)
class PlanResult:
    """A planned trajectory plus the search statistics behind it."""

    trajectory: Trajectory
    search: SearchResult
    method: str
    vehicle: Vehicle  #: the variant actually planned for

    @property
    def search_knots(self) -> int:
        """Knots of the search path. The authors' optimizer has one node per search node, so this is
        the N of the paper's "per 20 steps" times (this optimizer resamples: its N is the output's)."""
        return self.search.trajectory.n_knots


def plan_detailed(
    grid: OccupancyMap,
    start: PoseLike,
    goal: PoseLike,
    vehicle: Vehicle,
    method: str = DEFAULT_METHOD,
    params: SearchParams | None = None,
    *,
    should_cancel: Callable[[], bool] | None = None,
    start_state: PoseLike | None = None,
    optimize: bool = True,
    settings: str = "default",
    work_budget: bool = False,
) -> PlanResult:
    """:func:`plan` with the search statistics (expansions, timings, connection kind)."""
    record = get_method(method)
    variant = record.variant(vehicle)
    if params is None:
        params = named_search_params(settings, work_budget=work_budget)
    elif work_budget:
        params = params.replace(max_time_s=_UNBOUNDED_WALL_S)
    chosen = search_params(method, params)
    t_setup = time.perf_counter()
    prepare(grid, variant, chosen)
    t0 = time.perf_counter()
    found = search(grid, variant, start, goal, chosen, should_cancel=should_cancel, method=method)
    search_s = time.perf_counter() - t0
    trajectory = found.trajectory
    optimize_s = headless_s = 0.0
    if record.optimizer is not None and optimize:
        trajectory = _optimize(record, grid, trajectory, variant, start_state, should_cancel, work_budget)
        optimize_s, headless_s = trajectory.timing.optimize_s, trajectory.timing.headless_s
    timing = Timing(search_s=search_s, optimize_s=optimize_s, headless_s=headless_s, setup_s=t0 - t_setup)
    trajectory = dataclasses.replace(trajectory, method=method, vehicle=vehicle.name, timing=timing)
    return PlanResult(trajectory, found, method, variant)


def plan(
    grid: OccupancyMap,
    start: PoseLike,
    goal: PoseLike,
    vehicle: Vehicle,
    method: str = DEFAULT_METHOD,
    params: SearchParams | None = None,
    *,
    should_cancel: Callable[[], bool] | None = None,
    start_state: PoseLike | None = None,
    optimize: bool = True,
    settings: str = "default",
    work_budget: bool = False,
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
    :param settings: named search settings when ``params`` is None (:data:`SEARCH_SETTINGS`:
        ``"default"`` or the authors' ``"authors"``).
    :param work_budget: count work, not wall time: the search ends on its expansion limit and the
        solvers on their iteration limits only, so the outcome is the same on a slower machine
        (what a benchmark needs; a live planner keeps its deadlines).
    :raises planner.errors.SearchFailed: no trajectory (NoPathFound, PlannerTimedOut, PlannerCancelled).
    :raises bridge.errors.SolverError: the optimizer found no trajectory that passes verification.
    """
    return plan_detailed(
        grid, start, goal, vehicle, method, params, should_cancel=should_cancel, start_state=start_state,
        optimize=optimize, settings=settings, work_budget=work_budget,
    ).trajectory
