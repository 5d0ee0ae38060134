"""The planner's request core: plan one request into a ``caws.trajectory/1`` document, never raising.

Each planner worker process (:mod:`planner.workers`) holds one :class:`PlannerCore`; the service
(:mod:`planner.service`) owns the workers and never plans itself. Keeping the core in its own module
is what lets the worker side import it without importing the service that imports the workers.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from bridge.errors import ConfigError, StackError
from bridge.model.maps import OccupancyMap
from bridge.model.methods import DEFAULT_METHOD
from bridge.model.vehicle import Vehicle
from planner.search import SearchParams

log = logging.getLogger(__name__)


@dataclass
class PlannerCore:
    """Request in, ``caws.trajectory/1`` document out. Pure apart from the cache of vehicle presets."""

    grid: OccupancyMap
    vehicle: Vehicle
    method: str = DEFAULT_METHOD  #: the method of a request that names none
    params: SearchParams = field(default_factory=SearchParams)
    vehicles: dict[str, Vehicle] = field(default_factory=dict)  #: presets loaded on request (bounded by the presets)
    errors: int = 0  #: plans answered with an error document

    def __post_init__(self) -> None:
        from planner.methods import prepare

        self.vehicles.setdefault(self.vehicle.name, self.vehicle)
        # tables, distance field and the search's lazily imported modules before "ready"
        prepare(self.grid, self.vehicle, self.params, repeated=True)

    def plan_document(self, start: Sequence[float], goal: Sequence[float], method: str | None = None,
                      vehicle: str | None = None, should_cancel: Callable[[], bool] | None = None,
                      params: SearchParams | None = None) -> dict[str, Any]:
        """Plan and return the trajectory document, or the error document (never raises).

        :param vehicle: a preset name (a request must not name files); None: the core's vehicle.
        :param params: search parameters for this plan (e.g. a time budget cut to the deadline);
            None: the core's.
        """
        from bridge.model.trajectory import error_document
        from bridge.model.vehicle import load_vehicle, preset_names
        from planner.errors import error_code
        from planner.methods import plan

        try:
            veh = self.vehicle
            if vehicle is not None and vehicle != self.vehicle.name:
                if vehicle not in preset_names():  # presets only: a request must not name files
                    raise ConfigError(f"unknown vehicle preset {vehicle!r}; presets: {', '.join(preset_names())}")
                veh = self.vehicles.setdefault(vehicle, load_vehicle(vehicle))
            traj = plan(self.grid, start, goal, veh, method or self.method, params or self.params,
                        should_cancel=should_cancel)
            return traj.to_json()
        except StackError as exc:
            self.errors += 1
            code = "bad_request" if isinstance(exc, ConfigError) else error_code(exc)
            log.info("plan failed (%s): %s", code, exc)
            return error_document(code, str(exc))
        except Exception as exc:  # a bug must not take the service down
            self.errors += 1
            log.exception("internal error while planning")
            return error_document("internal_error", f"{type(exc).__name__}: {exc}")
