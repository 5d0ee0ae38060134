"""Typed planner errors: each carries the offending pose, and a stable ``code`` for error documents.

``bad_input`` tells shells how to react: True for problems of the request (exit code 2 in
``caws plan``, an argument error in ``caws demo``), False for "no trajectory within the budget"
(exit 3). Shells read it through :func:`is_bad_input`, the one place that also counts map and
configuration errors as the request's (sim reaches it through the ``planner`` core, which
re-exports it).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from bridge.errors import MapError, PlannerError


def format_pose(pose: Any) -> str:
    """``(x, y, yaw)`` for messages; the raw repr if it is not three numbers."""
    try:
        x, y, yaw = (float(v) for v in pose)
    except (TypeError, ValueError):
        return repr(pose)
    return f"({x:.3f}, {y:.3f}, {yaw:.4f})"


class PoseError(PlannerError):
    """A start or goal pose the planner cannot use.

    :param role: ``"start"`` or ``"goal"``.
    :param pose: the pose as given (x m, y m, yaw rad).
    """

    code = "invalid_pose"
    bad_input = True

    def __init__(self, message: str, *, role: str, pose: Any) -> None:
        super().__init__(message)
        self.role = role
        self.pose = tuple(np.asarray(pose, dtype=float).ravel().tolist()) if pose is not None else None


class InvalidPose(PoseError):
    """The pose is malformed or not finite."""

    code = "invalid_pose"


class OutsideMap(MapError):
    """The pose's control centre lies outside the map."""

    code = "outside_map"
    bad_input = True

    def __init__(self, message: str, *, role: str, pose: Any) -> None:
        super().__init__(message)
        self.role = role
        self.pose = tuple(float(v) for v in pose)


class StartOccupied(PoseError):
    """The footprint at the start pose overlaps an occupied or unknown cell (or leaves the map)."""

    code = "start_occupied"


class GoalOccupied(PoseError):
    """The footprint at the goal pose overlaps an occupied or unknown cell (or leaves the map)."""

    code = "goal_occupied"


class SearchFailed(PlannerError):
    """The search ended without a trajectory. Never accompanied by a partial path.

    :param start: start pose; :param goal: goal pose; :param expansions: nodes expanded;
    :param elapsed_s: wall time spent.
    """

    code = "search_failed"
    bad_input = False

    def __init__(self, message: str, *, start: Any, goal: Any, expansions: int, elapsed_s: float) -> None:
        super().__init__(message)
        self.start = tuple(float(v) for v in start)
        self.goal = tuple(float(v) for v in goal)
        self.pose = self.goal
        self.expansions = int(expansions)
        self.elapsed_s = float(elapsed_s)


class NoPathFound(SearchFailed):
    """The reachable state space was exhausted (or the goal is provably unreachable)."""

    code = "no_path"


class PlannerTimedOut(SearchFailed):
    """The iteration or wall-time budget ran out before a trajectory was found.

    :param budget: ``"iterations"`` or ``"time"``.
    """

    code = "timeout"

    def __init__(self, message: str, *, budget: str, **kwargs: Any) -> None:
        super().__init__(message, **kwargs)
        self.budget = budget


class PlannerCancelled(SearchFailed):
    """The caller's ``should_cancel`` callable returned True."""

    code = "cancelled"


def error_code(exc: BaseException) -> str:
    """The error-document code of any exception the planner may raise."""
    code = getattr(exc, "code", None)
    if isinstance(code, str):
        return code
    if isinstance(exc, MapError):
        return "bad_map"
    from bridge.errors import SolverError

    if isinstance(exc, SolverError):
        return "optimization_failed"
    return "internal_error"


def is_bad_input(exc: BaseException) -> bool:
    """True when the exception blames the request (map, vehicle, poses), not the search budget."""
    from bridge.errors import ConfigError

    flag = getattr(exc, "bad_input", None)
    if isinstance(flag, bool):
        return flag
    return isinstance(exc, (MapError, ConfigError))

