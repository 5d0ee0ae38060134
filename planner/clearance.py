"""The search's clearance policy: a soft penalty per metre driven close to obstacles, a hard floor.

What and why (see :mod:`planner.search`'s docstring, "Clearance"): a collision-free path may pass a
parked car by centimetres and a follower then clips it. The policy turns the footprint's estimated
clearance c (:meth:`planner.collision.FootprintChecker.clearance`) into

* a **penalty** in seconds, ``w · L / v_max · mean φ(c)``, φ(c) = (1 − c/c_des)₊², for an edge whose
  footprint points travel at most L metres (per metre, so slow manoeuvres are not charged twice);
* a **floor**: every sweep sample keeps ``clearance_min``, except within ``clearance_zone`` of the
  start and the goal positions (their slots may be tighter: those poses stay plannable).

One object with these rules, used by the expansion (successor penalty and pruning), the lazy edge
check at a node's pop, and the goal connector, so the three cannot disagree. Pure: it only calls
the checker it is given.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from bridge.model.se2 import compose, se2_exp
from planner.collision import FloorZones, FootprintChecker


@dataclass(frozen=True)
class ClearancePolicy:
    """The clearance terms of one search (start and goal fixed)."""

    desired: float  #: m, c_des (> 0)
    weight: float  #: w, s per s of full-speed driving at zero clearance (0: no penalty)
    minimum: float  #: m, the floor (0: none)
    zone: float  #: m, radius of the floor-exempt zones around the start and goal positions
    start_xy: tuple[float, float]
    goal_xy: tuple[float, float]
    max_speed: float  #: m/s, v_max of the penalty's time scale

    @property
    def use_penalty(self) -> bool:
        return self.weight > 0.0

    @property
    def cap(self) -> float:
        """m, the clearance at which neither term acts any more (estimates are capped there; 0: off)."""
        return max(self.desired if self.use_penalty else 0.0, self.minimum)

    @property
    def penalty_per_m(self) -> float:
        """s per metre of footprint travel at zero clearance."""
        return self.weight / self.max_speed

    @cached_property
    def zones(self) -> FloorZones:
        """The floor with its exempt zones (the checker's ``floor`` argument)."""
        return FloorZones(self.minimum, self.zone, self.start_xy, self.goal_xy)

    def exempt(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """True where the floor does not apply (within ``zone`` of the start or the goal position)."""
        return self.zones.exempt(x, y)

    def floor_at(self, poses: np.ndarray) -> np.ndarray:
        """(S,) m, the smallest clearance allowed at each pose (S, 3): −inf in the exempt zones."""
        return self.zones(poses)

    @property
    def floor(self) -> FloorZones | None:
        """The checker's ``floor`` argument (:attr:`zones`), None without a floor."""
        return self.zones if self.minimum > 0.0 else None

    def shortfall(self, clr: np.ndarray | float) -> np.ndarray:
        """φ(c) = (1 − c/c_des)₊², elementwise."""
        # (ufunc min/max: np.clip's Python wrapper costs more than the work on a successor batch)
        short = np.minimum(np.maximum(1.0 - np.asarray(clr) * (1.0 / self.desired), 0.0), 1.0)
        return short * short

    def pose_clearance(self, checker: FootprintChecker, pose: np.ndarray) -> float:
        """m, the capped clearance estimate of one pose (0 when the policy is off)."""
        return float(checker.clearance(pose[None], self.cap)[0]) if self.cap > 0.0 else 0.0

    def successors(self, checker: FootprintChecker, x: np.ndarray, y: np.ndarray, th: np.ndarray,
                   g: np.ndarray, travel: np.ndarray, parent_clear: float, best_g: np.ndarray,
                   keys: np.ndarray, clr: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Clearance terms of a successor batch: (g with the penalty, clearance estimates, keep mask
        or None for all).

        The floor drops successors at once (it holds at the sweep samples, the end included); the
        penalty is the trapezoid rule over the edge between the parent's and the successor's
        clearance, and a successor it makes no cheaper than its cell's ``best_g[keys]`` is dropped.
        Only called with ``cap > 0``. ``clr``: the successors' capped clearance estimates when the
        caller has them already (the search computes them from per-primitive offsets,
        :meth:`planner.collision.FootprintChecker.clearance_offsets`).
        """
        if clr is None:
            clr = checker.clearance(np.column_stack([x, y, th]), self.cap)
        keep = None
        if self.minimum > 0.0:
            keep = clr >= self.minimum
            if not keep.all():
                keep |= self.exempt(x, y)
        if self.use_penalty:
            g = g + (0.5 * self.penalty_per_m) * travel * (self.shortfall(parent_clear) + self.shortfall(clr))
            better = g < best_g[keys]
            keep = better if keep is None else keep & better
        return g, clr, keep

    def edge_ok(self, checker: FootprintChecker, parent: np.ndarray, end: np.ndarray, zeta: np.ndarray,
                sweep_step: float, samples: tuple[np.ndarray, float], verified: bool) -> bool:
        """The edge from ``parent`` to ``end`` is free and keeps the floor (the lazy check at a pop).

        Without a floor: the plain swept test, the end pose first (most blocked edges fail there).
        """
        floor = self.floor
        if floor is None:
            return bool(verified or (checker.all_free(end) and checker.sweep_free(
                parent, zeta, sweep_step, samples=samples)))
        return checker.sweep_clearance(parent, zeta, sweep_step, samples=samples, cap=self.minimum,
                                       floor=floor, verified=verified) is not None

    def path_penalty(self, checker: FootprintChecker, pose: np.ndarray, segments: tuple[np.ndarray, ...],
                     sweep_step: float, limit: float = math.inf) -> float | None:
        """s, the penalty of a sequence of segments driven from ``pose``, segment by segment over its
        sweep samples; None: not free, or below the floor.

        :param limit: s, a caller that rejects any penalty above this: once the sum of the segments so far
            exceeds it (the terms are ≥ 0), that sum is returned without checking the rest, which
            may also be blocked (the goal connector tries ~5 candidates per attempt, most rejected).
        """
        total = 0.0
        floor = self.floor
        for z in segments:
            clr = checker.sweep_clearance(pose, z, sweep_step, cap=self.cap, floor=floor)
            if clr is None:
                return None
            if self.use_penalty:
                total += self.penalty_per_m * float(checker.travel(z)[0]) * float(np.mean(self.shortfall(clr)))
                if total > limit:
                    return total
            pose = compose(pose, se2_exp(z))
        return total
