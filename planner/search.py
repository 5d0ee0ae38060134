"""The paper's time-cost, second-order Hybrid-A* for (constrained) all-wheel-steering robots.

What a node is
    A continuous pose (x, y, θ) plus the state the manoeuvre into it left behind: the body twist,
    every wheel's steering angle, signed speed and direction flag D_w, and the manoeuvre phase M.
    Nodes are pruned per lattice cell (x, y, heading bin); the continuous state is kept (Hybrid-A*).

What an edge costs — time, in seconds (the paper's "Path Initialization", with real units)
    A primitive is an integrated twist ζ (planner.primitives). It is driven at the constant twist
    ζ/dt for the shortest dt that respects (1) the wheel-speed and yaw-rate limits, (2) the
    steering rate — every wheel must reach its new angle within dt, and angle differences are
    *wrapped* only for servos that can turn all the way round — and (3) the wheel and yaw
    acceleration limits for the jump from the previous rates to the new ones
    (:func:`planner.primitives.min_duration`). Δg = dt (+ the clearance penalty, below), so
    velocities are real velocities and the trajectory's time stamps are the time cost. The paper
    combines the wheel terms as ``sqrt(k_v·t_v² + k_δ·t_δ²)``; here each actuator must fit its own
    limit within dt (they act simultaneously), which keeps the time cost equal to the emitted knot
    spacing.

    When a limited wheel must reverse its direction flag D_w (the 180° flip: the ICM jumps across
    a region no wheel setting reaches), or an unlimited one is cheaper to flip than to swing round,
    the body stops: a **phase change**. Its cost is the time to brake every wheel and the yaw
    (``|v|/a``), plus the time to re-steer at rest, plus the move from rest.

Clearance — cost-aware, still in seconds (Nav2 Smac's costmap-aware search in the time framework)
    A collision-free path may pass a parked car by centimetres; a follower tracking it within
    0.1–0.2 m then clips it. Two terms keep the footprint's clearance c (its estimated distance to
    the nearest obstacle, :meth:`planner.collision.FootprintChecker.clearance`):

    * a soft **penalty**: an edge whose footprint points travel at most L metres costs
      ``w · L / v_max · mean φ(c)`` seconds on top of its time, φ(c) = (1 − c/c_des)₊², i.e.
      driving at zero clearance costs ``1 + w`` times as much as in the open at full speed, at
      half the desired clearance ``1 + w/4`` (``clearance_weight`` w, ``clearance_desired`` c_des).
      Search edges take the mean over their two end poses (computed for every successor at once,
      which also drops those below the floor and lets the cell pruning prefer successors not
      likely to collide); goal connections over their sweep samples. Per metre rather than per
      second, so slow manoeuvres are not charged twice and the heuristic can predict it;
    * a hard **floor** ``clearance_min`` at every sweep sample, checked with the lazy swept test,
      except within ``clearance_zone`` metres of the start and the goal positions (their slots
      may be tighter: those poses stay plannable).

    The obstacle heuristic adds the penalty its Dijkstra expects (planner.heuristics); the
    trajectory's time stamps stay pure time. ``clearance_weight = clearance_min = 0`` is the
    plain time-cost search.

Heuristics (planner.heuristics): the paper's ``max(d/v_max, |Δθ|/θ̇_max)`` or the obstacle-aware
    version (Dijkstra over the map, cached per goal, cost-aware with a clearance penalty),
    weighted by ``k_h``.

Collision (planner.collision): the footprint swept along every manoeuvre, checked lazily when a
    node is popped (most generated nodes are never popped), or immediately when the parent's
    clearance alone proves every successor free (and above the floor).

Goal: reached only through an analytic connection (single ICM arc, rotate-translate-rotate,
    Dubins CSC forward/backward) that is feasible for every wheel, collision-free, above the
    clearance floor, and ends **exactly** on the goal pose, at rest. Of the candidates tried, the
    one with the least time + penalty is taken, if its time is within ``shot_cost_ratio`` × the
    heuristic's time (+ ``shot_cost_slack``) and its penalty within ``shot_cost_ratio`` × the
    penalty the heuristic expects (+ ``shot_penalty_slack``): otherwise a fast connection along a
    wall would end the search before it has moved away from the wall.

Budgets: ``max_iterations`` expansions, ``max_time_s`` wall time and a ``should_cancel`` callable,
    checked every ``check_every`` expansions; each raises its own error, never a partial path.

Output (a :class:`bridge.model.trajectory.Trajectory`), knot by knot — see :func:`assemble` for the details:
    knot k holds the pose, the twist driven from knot k to k+1 (so ``pose[k+1] = pose[k] ∘
    exp(twist[k]·dt[k])`` exactly), the wheels' steering angles and signed speeds for it, their
    D_w flags and the phase M. A phase change is emitted as **two knots at the same pose**: the
    arrival knot (last of phase m: twist 0, speeds 0, arriving angles) and the departure knot
    (first of phase m+1: the new angles and twist); the zero-twist interval between them is the
    braking + re-steering time. Both are zero-speed keyframes for the optimizer's G_M. The first
    knot is the start pose exactly, the last the goal pose exactly with twist 0.
"""

from __future__ import annotations

import heapq
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from bridge.errors import ConfigError
from bridge.model.maps import OccupancyMap
from bridge.model.se2 import compose, relative, se2_exp, wrap_angle
from bridge.model.trajectory import Timing, Trajectory
from bridge.model.vehicle import Vehicle
from planner.collision import FootprintChecker
from planner.errors import (
    GoalOccupied,
    InvalidPose,
    NoPathFound,
    OutsideMap,
    PlannerCancelled,
    PlannerTimedOut,
    StartOccupied,
    format_pose,
)
from planner.heuristics import ObstacleHeuristic, make_heuristic
from planner.primitives import (
    Connection,
    ManoeuvreSet,
    PrimitiveTable,
    build_table,
    connections,
    ends_at,
    estimate_time,
    min_duration,
    min_duration_t,
    min_turn_radius,
)

log = logging.getLogger(__name__)

HEURISTICS = ("obstacle", "paper")


@dataclass(frozen=True)
class SearchParams:
    """Every tunable of the search (SI units).

    Defaults: the authors' spherical ICM sampling (8 ε × 8 ψ × 8 yaw changes in ±π/4) but with a
    1.0 m arc cap instead of their 0.707 m (half the expansions for the same paths), a 0.5 m × 10°
    lattice instead of their 1 m × 22.5°, the obstacle-aware heuristic with k_h = 2, and clearance
    terms the paper does not have (c_des = 1 m, w = 4, a 0.2 m floor: in closed loop 1 of the 100
    car-park paths clips a car instead of 38, for 4 % more path time), all measured on the car-park
    benchmark (benchmarks/search_bench.py). :meth:`authors` gives their settings.
    """

    # 1. Primitive table: the paper's spherical ICM grid (authors' numbers, authors-code.md §2).
    n_eps: int = 8  #: ε samples − 1 (ε_i for i = 0..n_eps)
    n_psi: int = 8  #: ψ samples − 1 (ψ_j for j = 0..n_psi)
    yaw_max: float = math.pi / 4  #: rad, largest yaw change per primitive
    n_yaw: int = 8  #: yaw-change samples in [−yaw_max, yaw_max]
    max_arc: float = 1.0  #: m, cap on the control centre's arc per primitive (authors: √2/2)
    dedup_tol: float = 0.1  #: m / rad, primitives closer than this on (dx, dy, dθ) are merged

    # 2. State lattice.
    xy_resolution: float = 0.5  #: m, cell size of the closed set
    n_headings: int = 36  #: heading bins of the closed set

    # 3. Heuristic.
    heuristic: str = "obstacle"  #: "obstacle" (Dijkstra over the map) or "paper"
    heuristic_weight: float = 2.0  #: k_h (> 1: greedier, faster, not optimal; authors 1.3)
    heuristic_resolution: float = 0.5  #: m, cell size of the Dijkstra grid

    # 4. Collision checking.
    field_spacing: float = 0.1  #: m, distance-field lattice spacing (≤ map resolution)
    footprint_spacing: float = 0.4  #: m, footprint sample tile size
    sweep_step: float = 0.3  #: m, largest travel of any footprint point between sweep samples

    # 5. Goal connection.
    shot_max_distance: float = 25.0  #: m, no connection attempts from farther away
    shot_interval: float = 2.0  #: m, attempts every ceil(distance / shot_interval) expansions
    shot_cost_ratio: float = 2.0  #: accept a connection costing ≤ ratio · h(node) + slack
    shot_cost_slack: float = 3.0  #: s
    shot_penalty_slack: float = 1.0  #: s, a connection's clearance penalty may exceed ratio · the expected one by this
    shot_candidates: int = 6  #: connections collision-checked per attempt, cheapest estimate first
    dubins_radius_factor: float = 1.25  #: Dubins radius = factor × the smallest feasible radius

    # 6. Budgets.
    max_iterations: int = 100_000  #: expansions
    max_time_s: float = 10.0  #: s of wall time
    check_every: int = 64  #: expansions between time / cancellation checks

    # 7. Clearance (cost-aware search; see the module docstring, "Clearance").
    clearance_desired: float = 1.0  #: m, c_des: footprint clearance below which driving is penalised
    #: w, s of extra cost per s of full-speed driving at zero clearance: an edge whose footprint
    #: points travel ≤ L m costs ``wait + dt + w·L/v_max·mean((1 − c/c_des)₊²)``; 0: no penalty.
    #: With c_des = 1 m and w = 4 driving at 0.5 m clearance costs twice the time, at 0.25 m 3.25×.
    clearance_weight: float = 4.0
    clearance_min: float = 0.2  #: m, hard floor on the clearance outside the start and goal zones (0: off)
    clearance_zone: float = 4.0  #: m, around the start and goal positions only the collision test applies
    clearance_heuristic: bool = True  #: the obstacle heuristic counts the penalty too (cost-aware)

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, float) and not math.isfinite(value):
                raise ConfigError(f"SearchParams.{f.name} must be finite, got {value!r}")
        positive = ("yaw_max", "max_arc", "xy_resolution", "heuristic_resolution", "field_spacing",
                    "footprint_spacing", "sweep_step", "shot_interval", "max_time_s", "heuristic_weight",
                    "dubins_radius_factor", "clearance_desired")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ConfigError(f"SearchParams.{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("clearance_weight", "clearance_min", "clearance_zone", "shot_penalty_slack"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"SearchParams.{name} must be ≥ 0, got {getattr(self, name)!r}")
        for name in ("n_eps", "n_psi", "n_yaw", "n_headings", "max_iterations", "check_every", "shot_candidates"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"SearchParams.{name} must be ≥ 1, got {getattr(self, name)!r}")
        if self.heuristic not in HEURISTICS:
            raise ConfigError(f"SearchParams.heuristic must be one of {HEURISTICS}, got {self.heuristic!r}")

    @classmethod
    def authors(cls, **changes: Any) -> SearchParams:
        """The authors' search settings where they have one (authors-code.md §2): 0.707 m arcs, 1 m
        cells, 16 headings, k_h = 1.3, 15 000 iterations, the paper's heuristic, no clearance terms."""
        base = {"max_arc": math.sqrt(2.0) / 2.0, "xy_resolution": 1.0, "n_headings": 16,
                "heuristic_weight": 1.3, "max_iterations": 15_000, "heuristic": "paper",
                "clearance_weight": 0.0, "clearance_min": 0.0}
        base.update(changes)
        return cls(**base)

    def replace(self, **changes: Any) -> SearchParams:
        """A copy with some fields changed."""
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        values.update(changes)
        return SearchParams(**values)


@dataclass(frozen=True)
class SearchResult:
    """A trajectory and what it cost to find it."""

    trajectory: Trajectory
    expansions: int  #: nodes expanded (popped, verified, closed)
    generated: int  #: nodes pushed
    search_time_s: float  #: wall time of the whole call, heuristic included
    heuristic_time_s: float  #: part spent building the heuristic (0 when cached)
    connection: str  #: kind of the final goal connection
    shot_attempts: int  #: goal-connection attempts

    @property
    def duration(self) -> float:
        """s, the trajectory's duration (= the search's cost)."""
        return self.trajectory.duration


# --------------------------------------------------------------------------- edge dynamics


@dataclass(frozen=True)
class WheelState:
    """What a node carries besides its pose (vehicle wheel order)."""

    steer: np.ndarray  #: (N,) rad, NaN = unknown (the start, when not given)
    dflag: np.ndarray  #: (N,) int, D_w ∈ {−1, +1}; 0 = not defined yet
    rate: np.ndarray  #: (N+1,) signed wheel speeds (m/s) and the yaw rate (rad/s)
    moving: bool  #: False only at the start (at rest)


@dataclass(frozen=True)
class EdgeBatch:
    """The timing and outcome of P candidate edges from one state."""

    feasible: np.ndarray  #: (P,) bool
    cost: np.ndarray  #: (P,) s = wait + dt
    dt: np.ndarray  #: (P,) s, duration of the move
    wait: np.ndarray  #: (P,) s, at-rest time before the move (braking + re-steering)
    stop: np.ndarray  #: (P,) bool, the edge starts with a phase change
    steer: np.ndarray  #: (P, N)
    dflag: np.ndarray  #: (P, N) int8
    rate: np.ndarray  #: (P, N+1)


class EdgeModel:
    """Edge timing of one vehicle: Δg from the state before an edge and the edge's manoeuvre."""

    def __init__(self, vehicle: Vehicle) -> None:
        n = vehicle.n_wheels
        self.n = n
        self.accel = np.concatenate([np.full(n, vehicle.max_wheel_accel), [vehicle.max_yaw_accel]])
        self.accel_t = self.accel[:, None]
        self.steer_rate = vehicle.max_steer_rate
        lim = vehicle.steer_limits
        self.continuous = (lim[:, 1] - lim[:, 0]) >= 2.0 * math.pi - 1e-9

    def _dsteer(self, ang: np.ndarray, steer: np.ndarray, still: np.ndarray) -> np.ndarray:
        d = ang - steer
        if self.continuous.any():
            d = np.where(self.continuous, wrap_angle(d), d)
        return np.where(still | ~np.isfinite(d), 0.0, np.abs(d))

    def step(self, state: WheelState, moves: ManoeuvreSet, *, end_at_rest: bool = False) -> EdgeBatch:
        """Time P candidate manoeuvres from ``state``.

        Option A rolls on: every wheel keeps its D_w flag, steers while moving (dt ≥ steering
        time) and changes speed within dt. Option B stops first (phase change): brake every
        actuator (``max |rate|/accel``), re-steer at rest to the representation needing the least
        steering, and go from rest. For all-limited vehicles the representation is forced, so B is
        only used where A would break a flag; with wheels that have both representations B is also
        taken wherever it is faster (flipping can beat swinging a wheel round).
        """
        if moves.forced:
            return self._step_forced(state, moves, end_at_rest)
        return self._step_free(state, moves, end_at_rest)

    def _step_forced(self, state: WheelState, mv: ManoeuvreSet, end_at_rest: bool) -> EdgeBatch:
        # Hot path of the search (all-limited vehicles): wheels × manoeuvres layout, no fancy indexing.
        p_count = mv.size
        rolls = mv.rolls_t
        known = np.isfinite(state.steer)
        steer0 = np.where(known, state.steer, 0.0)[:, None]
        dsteer = np.abs(mv.angle_t - steer0)
        if not known.all():
            dsteer *= known[:, None]
        t_re = (dsteer * rolls).max(axis=0) / self.steer_rate
        feasible = mv.reps.feasible
        dt = mv.dt_rest_stop.copy() if end_at_rest else mv.dt_rest.copy()
        if state.moving:
            flag = state.dflag[:, None]
            same = ((mv.dflag_t == flag) | ~rolls | (flag == 0)).all(axis=0)
            rows = np.flatnonzero(same)
            if rows.size == p_count:
                dt = min_duration_t(mv.disp_t, state.rate[:, None], self.accel_t, np.maximum(mv.t_min, t_re),
                                    end_at_rest=end_at_rest)
            elif rows.size:
                dt[rows] = min_duration_t(mv.disp_t[:, rows], state.rate[:, None], self.accel_t,
                                          np.maximum(mv.t_min[rows], t_re[rows]), end_at_rest=end_at_rest)
            t_stop = float(np.max(np.abs(state.rate) / self.accel))
            wait = np.where(same, 0.0, t_stop + t_re)
            stop = ~same
        else:
            wait = t_re
            stop = np.zeros(p_count, dtype=bool)
        steer = np.where(rolls, mv.angle_t, state.steer[:, None]).T
        dflag = np.where(rolls, mv.dflag_t, state.dflag[:, None]).T
        rate = (mv.disp_t / dt).T
        cost = np.where(feasible, wait + dt, np.inf)
        return EdgeBatch(feasible, cost, dt, wait, stop, steer, dflag, rate)

    def _step_free(self, state: WheelState, mv: ManoeuvreSet, end_at_rest: bool) -> EdgeBatch:
        reps = mv.reps
        arc = reps.arc
        p_count = arc.shape[0]
        still = mv.still
        ok0, ok1 = reps.ok[..., 0], reps.ok[..., 1]
        d0 = self._dsteer(reps.angle[..., 0], state.steer, still)
        d1 = self._dsteer(reps.angle[..., 1], state.steer, still)
        dth = mv.zeta[:, 2:3]
        near = ok1 & (~ok0 | (d1 < d0))  # the representation needing the least steering

        def timed(rep1: np.ndarray, lower: np.ndarray, rate0: np.ndarray) -> tuple[np.ndarray, ...]:
            disp = np.concatenate([arc * np.where(rep1, -1.0, 1.0), dth], axis=1)
            dts = min_duration(disp, rate0, self.accel, lower, end_at_rest=end_at_rest)
            ang = np.where(rep1, reps.angle[..., 1], reps.angle[..., 0])
            steer = np.where(still, state.steer, ang)
            dflag = np.where(still, state.dflag, np.where(rep1, -1, 1)).astype(np.int8)
            return dts, steer, dflag, disp / dts[:, None]

        feasible = reps.feasible
        t_re_b = np.max(np.where(near, d1, d0), axis=1) / self.steer_rate
        dt_b, steer_b, dflag_b, rate_b = timed(near, mv.t_min, np.zeros(self.n + 1))
        if not state.moving:
            cost = np.where(feasible, t_re_b + dt_b, np.inf)
            return EdgeBatch(feasible, cost, dt_b, t_re_b, np.zeros(p_count, bool), steer_b, dflag_b, rate_b)
        wait_b = float(np.max(np.abs(state.rate) / self.accel)) + t_re_b
        keep1 = np.broadcast_to((state.dflag == -1)[None, :], arc.shape)
        keep1 = np.where((state.dflag == 0)[None, :], near, keep1)
        ok_a = feasible & np.all(still | np.where(keep1, ok1, ok0), axis=1)
        t_re_a = np.max(np.where(keep1, d1, d0), axis=1) / self.steer_rate
        dt_a, steer_a, dflag_a, rate_a = timed(keep1, np.maximum(mv.t_min, t_re_a), state.rate)
        cost_a = np.where(ok_a, dt_a, np.inf)
        cost_b = np.where(feasible, wait_b + dt_b, np.inf)
        use_b = cost_b < cost_a
        pick = use_b[:, None]
        return EdgeBatch(
            feasible=feasible & (ok_a | use_b),
            cost=np.where(use_b, cost_b, cost_a),
            dt=np.where(use_b, dt_b, dt_a),
            wait=np.where(use_b, wait_b, 0.0),
            stop=use_b,
            steer=np.where(pick, steer_b, steer_a),
            dflag=np.where(pick, dflag_b, dflag_a).astype(np.int8),
            rate=np.where(pick, rate_b, rate_a),
        )


# --------------------------------------------------------------------------- per-problem context


@dataclass(frozen=True, eq=False)
class _Context:
    table: PrimitiveTable
    checker: FootprintChecker
    model: EdgeModel
    sweep_radius: np.ndarray  #: (P,) m
    sweep_rel: np.ndarray  #: (P, S, 3) relative sample poses (padded by repeating the end)
    sweep_count: np.ndarray  #: (P,)
    sweep_margin: np.ndarray  #: (P,) m
    travel: np.ndarray  #: (P,) m, the longest path of any footprint point (the clearance penalty's length)
    rho: float  #: m, Dubins radius


def _context(grid: OccupancyMap, vehicle: Vehicle, params: SearchParams) -> _Context:
    """Primitive table, checker and sweep samples: built once per (map, vehicle, parameters)."""
    key = ("search-context", vehicle, params.n_eps, params.n_psi, params.yaw_max, params.n_yaw,
           params.max_arc, params.dedup_tol, params.field_spacing, params.footprint_spacing,
           params.sweep_step, params.dubins_radius_factor)
    cache = grid.cache()
    if key in cache:
        return cache[key]  # type: ignore[no-any-return]
    table = build_table(vehicle, n_eps=params.n_eps, n_psi=params.n_psi, yaw_max=params.yaw_max,
                        n_yaw=params.n_yaw, max_arc=params.max_arc, dedup_tol=params.dedup_tol)
    checker = FootprintChecker.build(grid.distance_field(params.field_spacing), vehicle.footprint,
                                     params.footprint_spacing)
    samples = [checker.sweep_samples(z, params.sweep_step) for z in table.zeta]
    s_max = max(len(s[0]) for s in samples)
    rel = np.empty((table.size, s_max, 3))
    for i, (r, _) in enumerate(samples):
        rel[i, : len(r)] = r
        rel[i, len(r):] = r[-1]
    ctx = _Context(
        table=table,
        checker=checker,
        model=EdgeModel(vehicle),
        sweep_radius=checker.sweep_radius(table.zeta),
        sweep_rel=rel,
        sweep_count=np.array([len(s[0]) for s in samples]),
        sweep_margin=np.array([s[1] for s in samples]),
        travel=checker.travel(table.zeta),
        rho=min_turn_radius(vehicle) * params.dubins_radius_factor,
    )
    cache[key] = ctx
    return ctx


def prepare(grid: OccupancyMap, vehicle: Vehicle, params: SearchParams | None = None) -> None:
    """Build (and memoise on ``grid``) what every search on this map with this vehicle needs:
    primitive table, distance field, footprint samples. A service calls it before declaring ready."""
    _context(grid, vehicle, params or SearchParams())


def primitive_table(vehicle: Vehicle, params: SearchParams | None = None) -> PrimitiveTable:
    """The primitive table the search uses for ``vehicle`` (for plots, tests and tools)."""
    p = params or SearchParams()
    return build_table(vehicle, n_eps=p.n_eps, n_psi=p.n_psi, yaw_max=p.yaw_max, n_yaw=p.n_yaw,
                       max_arc=p.max_arc, dedup_tol=p.dedup_tol)


# --------------------------------------------------------------------------- validation


def check_pose(pose: Any, role: str) -> np.ndarray:
    """A finite (x, y, yaw) as a float array.

    :raises InvalidPose: not three finite numbers.
    """
    try:
        arr = np.asarray(pose, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise InvalidPose(f"{role} pose must be three numbers x, y, yaw, got {pose!r}",
                          role=role, pose=None) from None
    if arr.shape != (3,):
        raise InvalidPose(f"{role} pose must be three numbers x, y, yaw, got {arr.size}", role=role, pose=None)
    if not np.all(np.isfinite(arr)):
        raise InvalidPose(f"{role} pose {format_pose(arr)} is not finite", role=role, pose=arr)
    return arr


def validate_endpoints(grid: OccupancyMap, checker: FootprintChecker, start: np.ndarray, goal: np.ndarray) -> None:
    """:raises OutsideMap: a control centre outside the map; :raises StartOccupied, GoalOccupied:
    the footprint overlaps an occupied/unknown cell or the outside (within the checker's margin)."""
    for role, pose in (("start", start), ("goal", goal)):
        if not bool(grid.contains(pose[0], pose[1])):
            raise OutsideMap(f"{role} pose {format_pose(pose)} is outside the map "
                             f"({grid.width:.1f} m × {grid.height:.1f} m from {grid.origin[:2]})",
                             role=role, pose=pose)
    if not checker.pose_free(start):
        raise StartOccupied(f"start pose {format_pose(start)} is in collision: the footprint overlaps an "
                            "occupied or unknown cell (or the map border)", role="start", pose=start)
    if not checker.pose_free(goal):
        raise GoalOccupied(f"goal pose {format_pose(goal)} is in collision: the footprint overlaps an "
                           "occupied or unknown cell (or the map border)", role="goal", pose=goal)


# --------------------------------------------------------------------------- path assembly


@dataclass(frozen=True)
class _Edge:
    zeta: np.ndarray
    dt: float
    wait: float
    steer: np.ndarray
    dflag: np.ndarray
    rate: np.ndarray
    phase: int


def assemble(vehicle: Vehicle, start: np.ndarray, goal: np.ndarray, edges: list[_Edge],
             start_steer: np.ndarray | None, timing: Timing, method: str = "search") -> Trajectory:
    """Knots from edges (see the module docstring for the exact semantics).

    For every edge with a wait (braking and/or re-steering at rest) a zero-twist knot is emitted at
    the edge's start pose first (for the very first edge that knot is the start itself). Wheel
    angles not defined by the motion (a wheel that never rolled) take the next defined value, D_w
    flags likewise (+1 if never defined).
    """
    n = vehicle.n_wheels
    t_l, pose_l, tw_l, st_l, sp_l, d_l, ph_l = [], [], [], [], [], [], []
    pose = np.asarray(start, dtype=float).copy()
    t = 0.0
    prev_steer = np.full(n, np.nan) if start_steer is None else np.asarray(start_steer, dtype=float)
    prev_d = np.zeros(n, dtype=np.int8)
    prev_phase = 0

    def emit(twist: np.ndarray, steer: np.ndarray, speed: np.ndarray, dflag: np.ndarray, phase: int) -> None:
        t_l.append(t)
        pose_l.append(pose.copy())
        tw_l.append(twist)
        st_l.append(steer.copy())
        sp_l.append(speed)
        d_l.append(dflag.copy())
        ph_l.append(phase)

    zero3, zero_n = np.zeros(3), np.zeros(n)
    for e in edges:
        if e.wait > 0.0:
            emit(zero3, prev_steer, zero_n, prev_d, prev_phase)
            t += e.wait
        emit(e.zeta / e.dt, e.steer, e.rate[:n], e.dflag, e.phase)
        t += e.dt
        pose = compose(pose, se2_exp(e.zeta))
        prev_steer, prev_d, prev_phase = e.steer, e.dflag, e.phase
    err = relative(pose, goal)
    if math.hypot(err[0], err[1]) > 1e-6 or abs(err[2]) > 1e-6:  # pragma: no cover - a bug, not input
        raise RuntimeError(f"assembled path ends {err} away from the goal")
    two_pi = 2.0 * math.pi
    pose = np.array([goal[0], goal[1], goal[2] + two_pi * round((pose[2] - goal[2]) / two_pi)])
    emit(zero3, prev_steer, zero_n, prev_d, prev_phase)

    steer = np.array(st_l)
    dflag = np.array(d_l, dtype=float)
    lim = vehicle.steer_limits
    for w in range(n):
        col, dcol = steer[:, w], dflag[:, w]
        nxt, nxt_d = np.nan, 0.0
        for k in range(len(col) - 1, -1, -1):
            if np.isfinite(col[k]):
                nxt = col[k]
            else:
                col[k] = nxt
            if dcol[k] != 0.0:
                nxt_d = dcol[k]
            else:
                dcol[k] = nxt_d
        col[~np.isfinite(col)] = float(np.clip(0.0, lim[w, 0], lim[w, 1]))
        dcol[dcol == 0.0] = 1.0
    return Trajectory(
        t=np.array(t_l), pose=np.array(pose_l), twist=np.array(tw_l), steer=steer,
        speed=np.array(sp_l), direction=dflag, phase=np.array(ph_l), wheel_names=vehicle.wheel_names,
        method=method, vehicle=vehicle.name, timing=timing,
    )


# --------------------------------------------------------------------------- goal connection


def _pieces(zeta: np.ndarray, max_arc: float, yaw_max: float) -> list[np.ndarray]:
    """Split a connection segment into edges no longer than a primitive (knot spacing)."""
    n = max(1, math.ceil(max(math.hypot(zeta[0], zeta[1]) / max_arc, abs(zeta[2]) / yaw_max) - 1e-9))
    return [zeta / n] * n


def time_connection(model: EdgeModel, vehicle: Vehicle, state: WheelState, phase: int,
                    segments: tuple[np.ndarray, ...] | list[np.ndarray],
                    params: SearchParams) -> tuple[float, list[_Edge]] | None:
    """Time a goal connection edge by edge from ``state``; the last edge ends at rest.

    :returns: (total time in s, edges), or None if a segment is not feasible for the wheels.
    """
    pieces = [p for z in segments for p in _pieces(np.asarray(z, dtype=float), params.max_arc, params.yaw_max)]
    moves = ManoeuvreSet.build(vehicle, np.array(pieces))
    if not bool(np.all(moves.reps.feasible)):
        return None
    edges: list[_Edge] = []
    total = 0.0
    last = len(pieces) - 1
    for k, z in enumerate(pieces):
        eb = model.step(state, moves.take(np.array([k])), end_at_rest=(k == last))
        if not bool(eb.feasible[0]):
            return None
        if bool(eb.stop[0]):
            phase += 1
        edges.append(_Edge(z, float(eb.dt[0]), float(eb.wait[0]), eb.steer[0].copy(), eb.dflag[0].copy(),
                           eb.rate[0].copy(), phase))
        total += float(eb.cost[0])
        state = WheelState(eb.steer[0], eb.dflag[0], eb.rate[0], True)
    return total, edges


class _Nodes:
    """Struct-of-arrays node store, grown by doubling (the search appends whole batches)."""

    def __init__(self, n_wheels: int, cap: int = 4096) -> None:
        n = n_wheels
        self.n = n
        self.count = 0
        self.pose = np.empty((cap, 3))
        self.steer = np.empty((cap, n))
        self.dflag = np.empty((cap, n), np.int8)
        self.rate = np.empty((cap, n + 1))
        self.g = np.empty(cap)
        self.dt = np.empty(cap)
        self.wait = np.empty(cap)
        self.parent = np.empty(cap, np.int64)
        self.prim = np.empty(cap, np.int64)
        self.phase = np.empty(cap, np.int64)
        self.key = np.empty(cap, np.int64)
        self.verified = np.empty(cap, bool)  #: the sweep into the node is proven free
        self.floored = np.empty(cap, bool)  #: ... and proven to keep the clearance floor
        self.clear = np.empty(cap)  #: m, clearance estimate of the node's pose (capped)

    _FIELDS = ("pose", "steer", "dflag", "rate", "g", "dt", "wait", "parent", "prim", "phase", "key", "verified",
               "floored", "clear")

    def reserve(self, extra: int) -> None:
        cap = self.g.shape[0]
        if self.count + extra <= cap:
            return
        new_cap = max(2 * cap, self.count + extra)
        for name in self._FIELDS:
            arr = getattr(self, name)
            bigger = np.empty((new_cap, *arr.shape[1:]), arr.dtype)
            bigger[: self.count] = arr[: self.count]
            setattr(self, name, bigger)


# --------------------------------------------------------------------------- the search


def search(
    grid: OccupancyMap,
    vehicle: Vehicle,
    start: Any,
    goal: Any,
    params: SearchParams | None = None,
    *,
    start_steer: np.ndarray | None = None,
    should_cancel: Callable[[], bool] | None = None,
    method: str = "search",
) -> SearchResult:
    """Plan a trajectory from ``start`` to ``goal`` (x m, y m, yaw rad), starting and ending at rest.

    A pure, deterministic function of its arguments (derived data — primitive table, distance field,
    heuristic graph — is memoised on ``grid``).

    :param start_steer: (N,) rad, the wheels' angles at the start; None: unknown, no initial steering
        time is charged (the wheels are assumed to be set at rest for the first manoeuvre).
    :param should_cancel: polled every ``params.check_every`` expansions.
    :raises InvalidPose, OutsideMap, StartOccupied, GoalOccupied: bad endpoints.
    :raises NoPathFound: no trajectory exists in the search space.
    :raises PlannerTimedOut: ``max_iterations`` or ``max_time_s`` exhausted.
    :raises PlannerCancelled: ``should_cancel()`` returned True.
    """
    t0 = time.perf_counter()
    params = params or SearchParams()
    # 1. Endpoints.
    start = check_pose(start, "start")
    goal = check_pose(goal, "goal")
    ctx = _context(grid, vehicle, params)
    checker, table, model = ctx.checker, ctx.table, ctx.model
    validate_endpoints(grid, checker, start, goal)
    n = vehicle.n_wheels
    steer0 = np.full(n, np.nan) if start_steer is None else np.asarray(start_steer, dtype=float).reshape(n)
    expansions = 0

    def fail(cls: type, msg: str, **kw: Any) -> Exception:
        return cls(msg, start=start, goal=goal, expansions=expansions, elapsed_s=time.perf_counter() - t0, **kw)

    rel_sg = relative(start, goal)
    if math.hypot(rel_sg[0], rel_sg[1]) < 1e-9 and abs(rel_sg[2]) < 1e-9:
        steer = np.zeros((2, n)) if start_steer is None else np.array([steer0, steer0])
        traj = Trajectory(
            t=np.array([0.0, 1e-3]), pose=np.array([start, start]), twist=np.zeros((2, 3)), steer=steer,
            speed=np.zeros((2, n)), direction=np.ones((2, n)), phase=np.zeros(2, dtype=int),
            wheel_names=vehicle.wheel_names, method=method, vehicle=vehicle.name,
            timing=Timing(search_s=time.perf_counter() - t0),
        )
        return SearchResult(traj, 0, 0, time.perf_counter() - t0, 0.0, "none", 0)

    # 2. Heuristic (cached per goal for the obstacle-aware one), tabulated on the lattice's cells.
    heur = make_heuristic(params.heuristic, grid, vehicle, goal, resolution=params.heuristic_resolution,
                          field_spacing=params.field_spacing, clearance_desired=params.clearance_desired,
                          clearance_weight=params.clearance_weight if params.clearance_heuristic else 0.0)
    k_h = params.heuristic_weight
    h_start = float(heur(start[None])[0])
    if not math.isfinite(h_start):
        raise fail(NoPathFound, f"no path: the goal {format_pose(goal)} is not reachable from the start "
                   f"{format_pose(start)} even for the footprint's inscribed disc")
    xy, nth = params.xy_resolution, params.n_headings
    nx = max(1, math.ceil(grid.width / xy - 1e-9))
    ny = max(1, math.ceil(grid.height / xy - 1e-9))
    h2d = _lattice_distance(grid, heur, params, nx, ny) / vehicle.max_wheel_speed  # (ny*nx,) s
    inv_yaw_rate = 1.0 / vehicle.max_yaw_rate
    gx, gy, gth = (float(v) for v in goal)

    # 3. Lattice: cell key = (iy·nx + ix)·n_headings + heading bin.
    ox, oy, oyaw = grid.origin
    co, so = math.cos(oyaw), math.sin(oyaw)
    inv_xy = 1.0 / xy
    inv_bin = nth / (2.0 * math.pi)
    closed = np.zeros(nx * ny * nth, dtype=bool)
    best_g = np.full(nx * ny * nth, np.inf)
    ex, ey, eth = (np.ascontiguousarray(table.end[:, k]) for k in range(3))

    def cell_of(x: float, y: float) -> tuple[int, bool]:
        u = co * (x - ox) + so * (y - oy)
        v = -so * (x - ox) + co * (y - oy)
        ix, iy = math.floor(u * inv_xy), math.floor(v * inv_xy)
        return iy * nx + ix, (0 <= ix < nx and 0 <= iy < ny)

    nodes = _Nodes(n)
    c0, _ = cell_of(start[0], start[1])
    key0 = c0 * nth + math.floor(start[2] * inv_bin) % nth
    nodes.pose[0] = start
    nodes.steer[0] = steer0
    nodes.dflag[0] = 0
    nodes.rate[0] = 0.0
    nodes.g[0] = nodes.dt[0] = nodes.wait[0] = 0.0
    nodes.parent[0] = nodes.prim[0] = -1
    nodes.phase[0] = 0
    nodes.key[0] = key0
    nodes.verified[0] = nodes.floored[0] = True
    nodes.count = 1
    best_g[key0] = 0.0
    # Open list of "sibling batches": the successors of one expansion, sorted by f. Only the best
    # not-yet-popped member of each batch sits in the heap, so an expansion costs one push, not P.
    batch_f: list[list[float]] = [[k_h * h_start]]
    batch_id: list[list[int]] = [[0]]
    heap: list[tuple[float, int, int, int]] = [(k_h * h_start, 0, 0, 0)]  # (f, seq, batch, position)
    seq = 1
    generated = 1
    shot_attempts = 0
    last_shot = -(10**9)
    field = checker.field
    is_obstacle = isinstance(heur, ObstacleHeuristic)
    cx_b, cy_b = float(checker.centre[0]), float(checker.centre[1])
    # Clearance terms (module docstring, "Clearance").
    c_des, w_clr, c_min = params.clearance_desired, params.clearance_weight, params.clearance_min
    use_penalty = w_clr > 0.0
    cap = max(c_des if use_penalty else 0.0, c_min)  # clearance at which neither term acts any more
    zone2 = params.clearance_zone ** 2
    sx0, sy0 = float(start[0]), float(start[1])

    def exempt(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """True where the clearance floor does not apply (the start and goal zones)."""
        return ((x - sx0) ** 2 + (y - sy0) ** 2 <= zone2) | ((x - gx) ** 2 + (y - gy) ** 2 <= zone2)

    def floor(poses: np.ndarray) -> np.ndarray:
        return np.where(exempt(poses[:, 0], poses[:, 1]), -np.inf, c_min)

    floor_fn = floor if c_min > 0.0 else None
    nodes.clear[0] = float(checker.clearance(start[None], cap)[0]) if cap > 0.0 else 0.0

    def shortfall(clr: np.ndarray | float) -> np.ndarray:
        short = np.clip(1.0 - np.asarray(clr) * (1.0 / c_des), 0.0, 1.0)
        return short * short  # type: ignore[no-any-return]

    pen_per_m = w_clr / vehicle.max_wheel_speed  # s per metre of footprint travel at zero clearance

    def swept_ok(i: int) -> bool:
        """The edge into node i is free and keeps the clearance floor (the lazy check at its pop)."""
        p = int(nodes.prim[i])
        m = int(ctx.sweep_count[p])
        parent = nodes.pose[int(nodes.parent[i])]
        samples = (ctx.sweep_rel[p, :m], float(ctx.sweep_margin[p]))
        if floor_fn is None:  # the plain swept test (the end pose first: most blocked ones fail there)
            return bool(nodes.verified[i] or (checker.all_free(nodes.pose[i]) and checker.sweep_free(
                parent, table.zeta[p], params.sweep_step, samples=samples)))
        return checker.sweep_clearance(parent, table.zeta[p], params.sweep_step, samples=samples, cap=c_min,
                                       floor=floor_fn, verified=bool(nodes.verified[i])) is not None

    def connection_penalty(pose: np.ndarray, conn: Connection) -> float | None:
        """Clearance penalty (s) of a goal connection, segment by segment over its sweep samples;
        None: not free, or below the floor."""
        total = 0.0
        for z in conn.segments:
            clr = checker.sweep_clearance(pose, z, params.sweep_step, cap=cap, floor=floor_fn)
            if clr is None:
                return None
            if use_penalty:
                total += pen_per_m * float(checker.travel(z)[0]) * float(np.mean(shortfall(clr)))
            pose = compose(pose, se2_exp(z))
        return total

    def state_of(i: int) -> WheelState:
        return WheelState(nodes.steer[i], nodes.dflag[i], nodes.rate[i], i != 0)

    def chain(i: int) -> list[_Edge]:
        out = []
        while nodes.parent[i] >= 0:
            out.append(_Edge(table.zeta[nodes.prim[i]], float(nodes.dt[i]), float(nodes.wait[i]),
                             nodes.steer[i].copy(), nodes.dflag[i].copy(), nodes.rate[i].copy(),
                             int(nodes.phase[i])))
            i = int(nodes.parent[i])
        return out[::-1]

    def try_connect(i: int) -> tuple[list[_Edge], str] | None:
        pose = nodes.pose[i].copy()
        cands = connections(vehicle, pose, goal, ctx.rho)
        if not cands:
            return None
        # Time and clearance penalty are bounded separately: a connection may take ``ratio`` times
        # the heuristic's time and its penalty ``ratio`` times the one the heuristic expects, each
        # plus a slack (else a fast shot along a wall would beat moving away from it first).
        h_i = float(heur(pose[None])[0])
        h_time = max(float(heur.distance(pose[:1], pose[1:2])[0]) / vehicle.max_wheel_speed,
                     abs(math.remainder(gth - float(pose[2]), 2.0 * math.pi)) * inv_yaw_rate)
        bound = params.shot_cost_ratio * h_time + params.shot_cost_slack
        bound_pen = params.shot_cost_ratio * max(0.0, h_i - h_time) + params.shot_penalty_slack
        ranked = sorted(((estimate_time(vehicle, c), k, c) for k, c in enumerate(cands)), key=lambda t: t[:2])
        best: tuple[float, list[_Edge], str] | None = None
        for est, _, conn in ranked[: params.shot_candidates]:
            if est > bound or (best is not None and est >= best[0]):
                break  # the rest are no better: a poor connection (keep searching), or the best one
            if not ends_at(pose, conn.segments, goal):  # pragma: no cover - a geometry bug, not input
                log.warning("connection %s does not end on the goal; skipped", conn.kind)
                continue
            pen = connection_penalty(pose, conn)
            if pen is None or pen > bound_pen:
                continue
            timed = time_connection(model, vehicle, state_of(i), int(nodes.phase[i]), conn.segments, params)
            if timed is None or timed[0] > bound:
                continue
            if best is None or timed[0] + pen < best[0]:
                best = (timed[0] + pen, timed[1], conn.kind)
        return None if best is None else (best[1], best[2])

    # 4. The A* loop.
    while heap:
        if expansions % params.check_every == 0:
            elapsed = time.perf_counter() - t0
            if elapsed > params.max_time_s:
                raise fail(PlannerTimedOut, f"no trajectory within the time budget of {params.max_time_s:g} s "
                           f"({expansions} expansions)", budget="time")
            if should_cancel is not None and should_cancel():
                raise fail(PlannerCancelled, f"planning cancelled after {expansions} expansions")
        _, _, b, pos = heapq.heappop(heap)
        bf = batch_f[b]
        if pos + 1 < len(bf):
            heapq.heappush(heap, (bf[pos + 1], seq, b, pos + 1))
            seq += 1
        i = batch_id[b][pos]
        k = int(nodes.key[i])
        if closed[k]:
            continue
        if not nodes.floored[i] and not swept_ok(i):
            # Lazy swept check (and clearance floor) of the edge into the node.
            if best_g[k] == nodes.g[i]:
                best_g[k] = np.inf
            continue
        closed[k] = True
        expansions += 1
        if expansions > params.max_iterations:
            raise fail(PlannerTimedOut, f"no trajectory within {params.max_iterations} expansions",
                       budget="iterations")
        px, py, pth = (float(v) for v in nodes.pose[i])

        # 4a. Goal connection, more often the closer the node.
        dist = math.hypot(gx - px, gy - py)
        if dist <= params.shot_max_distance and expansions - last_shot >= math.ceil(dist / params.shot_interval):
            sight = True
            if is_obstacle:
                # The obstacle-aware distance barely exceeds the straight one only when the way
                # to the goal is (nearly) open: otherwise every connection would collide.
                sight = float(heur.distance(np.array([px]), np.array([py]))[0]) <= (
                    1.05 * dist + 2.0 * params.heuristic_resolution)
            if sight:
                last_shot = expansions
                shot_attempts += 1
                found = try_connect(i)
                if found is not None:
                    shot_edges, kind = found
                    edges = chain(i) + shot_edges
                    elapsed = time.perf_counter() - t0
                    traj = assemble(vehicle, start, goal, edges, start_steer, Timing(search_s=elapsed), method)
                    log.debug("search: %d expansions, %d generated, %.1f ms, %s connection, %.2f s path",
                              expansions, generated, elapsed * 1e3, kind, traj.duration)
                    return SearchResult(traj, expansions, generated, elapsed, heur.build_time_s, kind,
                                        shot_attempts)

        # 4b. Successors: every primitive, timed from this node's wheel state.
        c, s_ = math.cos(pth), math.sin(pth)
        sx = px + c * ex - s_ * ey
        sy = py + s_ * ex + c * ey
        sth = pth + eth
        if oyaw == 0.0:
            fx = (sx - ox) * inv_xy
            fy = (sy - oy) * inv_xy
        else:
            fx = (co * (sx - ox) + so * (sy - oy)) * inv_xy
            fy = (-so * (sx - ox) + co * (sy - oy)) * inv_xy
        inside = (fx >= 0.0) & (fx < nx) & (fy >= 0.0) & (fy < ny)
        cell = np.where(inside, fy.astype(np.int64) * nx + fx.astype(np.int64), 0)
        keys = cell * nth + np.floor(sth * inv_bin).astype(np.int64) % nth
        eb = model.step(state_of(i), table.moves)
        g_new = nodes.g[i] + eb.cost
        ok = inside & (g_new < best_g[keys]) & ~closed[keys]
        sel = np.flatnonzero(ok)
        if sel.size == 0:
            continue
        g_sel = g_new[sel]
        if cap > 0.0:
            # Clearance of the successors' poses: the floor drops some at once (it holds at the
            # sweep samples, the end included), the penalty is the trapezoid rule over the edge.
            c_sel = checker.clearance(np.column_stack([sx[sel], sy[sel], sth[sel]]), cap)
            keep = None
            if c_min > 0.0:
                keep = c_sel >= c_min
                if not keep.all():
                    keep |= exempt(sx[sel], sy[sel])
            if use_penalty:
                g_sel = g_sel + (0.5 * pen_per_m) * ctx.travel[sel] * (shortfall(nodes.clear[i]) + shortfall(c_sel))
                better = g_sel < best_g[keys[sel]]
                keep = better if keep is None else keep & better
            if keep is not None and not keep.all():
                sel, g_sel, c_sel = sel[keep], g_sel[keep], c_sel[keep]
                if sel.size == 0:
                    continue
        else:
            c_sel = np.zeros(sel.size)

        ks = keys[sel]
        dyaw = np.abs((gth - sth[sel] + math.pi) % (2.0 * math.pi) - math.pi) * inv_yaw_rate
        f = g_sel + k_h * np.maximum(h2d[cell[sel]], dyaw)
        fin = np.isfinite(f)
        if not fin.all():
            sel, ks, g_sel, f, c_sel = sel[fin], ks[fin], g_sel[fin], f[fin], c_sel[fin]
            if sel.size == 0:
                continue
        # One successor per cell from this batch (the cheapest; with clearance estimates the cheapest
        # of those not likely to collide: a blocked one would take the cell from a free sibling and
        # only be found out when popped), then sort the batch by f.
        if ks.size > 1:
            order = np.lexsort((g_sel, c_sel <= 0.0, ks)) if cap > 0.0 else np.lexsort((g_sel, ks))
            dup = np.zeros(order.size, bool)
            dup[1:] = ks[order[1:]] == ks[order[:-1]]
            if dup.any():
                keep = order[~dup]
                sel, ks, g_sel, f, c_sel = sel[keep], ks[keep], g_sel[keep], f[keep], c_sel[keep]
        best_g[ks] = g_sel
        order = np.argsort(f, kind="stable")
        sel, ks, g_sel, f, c_sel = sel[order], ks[order], g_sel[order], f[order], c_sel[order]
        m = sel.size
        nodes.reserve(m)
        a0 = nodes.count
        sl = slice(a0, a0 + m)
        nodes.pose[sl, 0] = sx[sel]
        nodes.pose[sl, 1] = sy[sel]
        nodes.pose[sl, 2] = sth[sel]
        nodes.steer[sl] = eb.steer[sel]
        nodes.dflag[sl] = eb.dflag[sel]
        nodes.rate[sl] = eb.rate[sel]
        nodes.g[sl] = g_sel
        nodes.dt[sl] = eb.dt[sel]
        nodes.wait[sl] = eb.wait[sel]
        nodes.parent[sl] = i
        nodes.prim[sl] = sel
        nodes.phase[sl] = nodes.phase[i] + eb.stop[sel]
        nodes.key[sl] = ks
        # Eager proof of freedom: the parent's clearance covers the whole sweep of these successors.
        clear_i = float(field.clearance(px + c * cx_b - s_ * cy_b, py + s_ * cx_b + c * cy_b))
        nodes.verified[sl] = clear_i >= ctx.sweep_radius[sel]
        nodes.floored[sl] = clear_i >= ctx.sweep_radius[sel] + c_min  # ... with the floor to spare
        nodes.clear[sl] = c_sel
        nodes.count = a0 + m
        generated += m
        fl = f.tolist()
        batch_f.append(fl)
        batch_id.append(list(range(a0, a0 + m)))
        heapq.heappush(heap, (fl[0], seq, len(batch_f) - 1, 0))
        seq += 1

    raise fail(NoPathFound, f"no path from {format_pose(start)} to {format_pose(goal)}: the search space "
               f"was exhausted after {expansions} expansions")


def _lattice_distance(grid: OccupancyMap, heur: Any, params: SearchParams, nx: int, ny: int) -> np.ndarray:
    """(ny·nx,) m: the heuristic's distance term at the centre of every lattice cell (cached per goal
    for the obstacle-aware heuristic, whose Dijkstra field it resamples)."""
    key = ("lattice-h", params.heuristic, params.xy_resolution, params.heuristic_resolution,
           params.field_spacing, tuple(np.round(heur.goal, 9)), nx, ny,
           (params.clearance_desired, params.clearance_weight, params.clearance_heuristic))
    cache = grid.cache()
    if key in cache:
        return cache[key]  # type: ignore[no-any-return]
    u = (np.arange(nx) + 0.5) * params.xy_resolution
    v = (np.arange(ny) + 0.5) * params.xy_resolution
    uu, vv = np.meshgrid(u, v)
    x, y = grid.map_to_world(uu.ravel(), vv.ravel())
    d = heur.cost_distance(x, y)
    d.setflags(write=False)
    if isinstance(heur, ObstacleHeuristic):
        cache[key] = d
    return d
