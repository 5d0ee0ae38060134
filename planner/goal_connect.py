"""The search's goal connector: analytic shots from a popped node that end exactly on the goal.

Hybrid-A* reaches the goal only through an analytic connection (planner.primitives.connections:
single ICM arc, rotate-translate-rotate, Dubins CSC forward/backward) that every wheel can drive,
that is collision-free and above the clearance floor, and that ends **exactly** on the goal pose, at
rest. Two rules live here:

* **when** to try (:meth:`GoalConnector.due`): within ``shot_max_distance``, every
  ``ceil(distance / shot_interval)`` expansions (more often the closer the node), and with the
  obstacle heuristic only when the way is (nearly) open — its distance barely exceeds the straight
  one — since otherwise every connection would collide;
* **which** to take (:meth:`GoalConnector.connect`): the candidates with the cheapest time estimate
  first, the one with least time + clearance penalty, if its time is within ``shot_cost_ratio`` ×
  the heuristic's time (+ ``shot_cost_slack``) and its penalty within ``shot_cost_ratio`` × the
  penalty the heuristic expects (+ ``shot_penalty_slack``): otherwise a fast connection along a wall
  would end the search before it has moved away from the wall.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from bridge.model.se2 import wrap_scalar
from bridge.model.vehicle import Vehicle
from planner.clearance import ClearancePolicy
from planner.collision import FootprintChecker
from planner.expansion import Edge, EdgeModel, WheelState, time_segments
from planner.primitives import connections, ends_at, estimate_time

log = logging.getLogger(__name__)


class Heuristic(Protocol):
    """What the connector needs of a heuristic (planner.heuristics)."""

    def __call__(self, poses: np.ndarray) -> np.ndarray: ...

    def distance(self, x: np.ndarray, y: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class ShotRules:
    """The connection tunables (planner.search.SearchParams, section 5, plus what they need)."""

    max_distance: float  #: m, no attempts from farther away
    interval: float  #: m, attempts every ceil(distance / interval) expansions
    cost_ratio: float
    cost_slack: float  #: s
    penalty_slack: float  #: s
    candidates: int  #: connections collision-checked per attempt, cheapest estimate first
    sight_slack: float  #: m, obstacle distance ≤ 1.05 · straight distance + this counts as open
    sweep_step: float  #: m
    max_arc: float  #: m, connection segments are split into edges no longer than a primitive
    yaw_max: float  #: rad


@dataclass
class GoalConnector:
    """Goal shots of one search (its goal, heuristic, checker and clearance policy fixed)."""

    vehicle: Vehicle
    goal: np.ndarray
    heuristic: Heuristic
    obstacle_aware: bool  #: the heuristic's distance is the obstacle-aware one (the sight test applies)
    checker: FootprintChecker
    model: EdgeModel
    policy: ClearancePolicy
    rho: float  #: m, Dubins radius
    rules: ShotRules
    attempts: int = 0  #: connection attempts so far
    _last: int = field(default=-(10**9), repr=False)

    def due(self, expansions: int, pose: np.ndarray) -> bool:
        """True when a shot from ``pose`` (popped as expansion number ``expansions``) should be tried;
        then it counts as an attempt."""
        px, py = float(pose[0]), float(pose[1])
        dist = math.hypot(float(self.goal[0]) - px, float(self.goal[1]) - py)
        if dist > self.rules.max_distance or expansions - self._last < math.ceil(dist / self.rules.interval):
            return False
        # The obstacle-aware distance barely exceeds the straight one only when the way to the
        # goal is (nearly) open: otherwise every connection would collide.
        if self.obstacle_aware and float(self.heuristic.distance(np.array([px]), np.array([py]))[0]) > (
                1.05 * dist + self.rules.sight_slack):
            return False
        self._last = expansions
        self.attempts += 1
        return True

    def connect(self, pose: np.ndarray, state: WheelState, phase: int) -> tuple[list[Edge], str] | None:
        """The best acceptable connection from ``pose`` (wheel ``state``, manoeuvre ``phase``):
        (its timed edges, its kind), or None (keep searching)."""
        pose = pose.copy()
        cands = connections(self.vehicle, pose, self.goal, self.rho)
        if not cands:
            return None
        rules, vehicle = self.rules, self.vehicle
        # Time and clearance penalty are bounded separately: a connection may take ``ratio`` times
        # the heuristic's time and its penalty ``ratio`` times the one the heuristic expects, each
        # plus a slack (else a fast shot along a wall would beat moving away from it first).
        h_i = float(self.heuristic(pose[None])[0])
        h_time = max(float(self.heuristic.distance(pose[:1], pose[1:2])[0]) / vehicle.max_wheel_speed,
                     abs(wrap_scalar(float(self.goal[2]) - float(pose[2]))) * (1.0 / vehicle.max_yaw_rate))
        bound = rules.cost_ratio * h_time + rules.cost_slack
        bound_pen = rules.cost_ratio * max(0.0, h_i - h_time) + rules.penalty_slack
        ranked = sorted(((estimate_time(vehicle, c), k, c) for k, c in enumerate(cands)), key=lambda t: t[:2])
        best: tuple[float, list[Edge], str] | None = None
        for est, _, conn in ranked[: rules.candidates]:
            if est > bound or (best is not None and est >= best[0]):
                break  # the rest are no better: a poor connection (keep searching), or the best one
            if not ends_at(pose, conn.segments, self.goal):  # pragma: no cover - a geometry bug, not input
                log.warning("connection %s does not end on the goal; skipped", conn.kind)
                continue
            pen = self.policy.path_penalty(self.checker, pose, conn.segments, rules.sweep_step, bound_pen)
            if pen is None or pen > bound_pen:
                continue
            timed = time_segments(self.model, vehicle, state, phase, conn.segments, rules.max_arc, rules.yaw_max)
            if timed is None or timed[0] > bound:
                continue
            if best is None or timed[0] + pen < best[0]:
                best = (timed[0] + pen, timed[1], conn.kind)
        return None if best is None else (best[1], best[2])
