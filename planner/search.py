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

Output (a :class:`bridge.model.trajectory.Trajectory`), knot by knot — see
    :func:`planner.assembly.assemble` for the details:
    knot k holds the pose, the twist driven from knot k to k+1 (so ``pose[k+1] = pose[k] ∘
    exp(twist[k]·dt[k])`` exactly), the wheels' steering angles and signed speeds for it, their
    D_w flags and the phase M. A phase change is emitted as **two knots at the same pose**: the
    arrival knot (last of phase m: twist 0, speeds 0, arriving angles) and the departure knot
    (first of phase m+1: the new angles and twist); the zero-twist interval between them is the
    braking + re-steering time. Both are zero-speed keyframes for the optimizer's G_M. The first
    knot is the start pose exactly, the last the goal pose exactly with twist 0.

Pieces (each its own module, tested on its own; Nav2 Smac's split): :mod:`planner.lattice` (which
closed-set cell a pose is in), :mod:`planner.expansion` (edge timing, :class:`EdgeModel`),
:mod:`planner.clearance` (penalty and floor), :mod:`planner.goal_connect` (analytic shots),
:mod:`planner.open_list` (node storage, open list, per-cell pruning) and :mod:`planner.assembly`
(edges → knots). This module holds the parameters, the per-map context and the loop that joins them.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from bridge.errors import ConfigError
from bridge.model.maps import OccupancyMap
from bridge.model.se2 import compose_terms, relative, wrap_angle
from bridge.model.trajectory import Timing, Trajectory
from bridge.model.vehicle import Vehicle
from planner import search_kernel
from planner.assembly import assemble, at_rest
from planner.clearance import ClearancePolicy
from planner.collision import BodyOffsets, FootprintChecker
from planner.errors import (
    GoalOccupied,
    InvalidPose,
    NoPathFound,
    OutsideMap,
    PlannerCancelled,
    PlannerTimedOut,
    SearchFailed,
    StartOccupied,
    format_pose,
)
from planner.expansion import Edge, EdgeBatch, EdgeModel, MemoStepper, WheelState, successor_poses
from planner.goal_connect import GoalConnector, Heuristic, ShotRules
from planner.heuristics import ObstacleHeuristic, PaperHeuristic, make_heuristic, prepare_obstacle_heuristic
from planner.lattice import Lattice
from planner.open_list import Nodes, OpenList, one_per_cell
from planner.primitives import PrimitiveTable, build_table, min_turn_radius

__all__ = ["HEURISTICS", "EdgeBatch", "EdgeModel", "SearchParams", "SearchResult", "WheelState", "check_pose",
           "prepare", "search", "validate_endpoints"]

log = logging.getLogger(__name__)

HEURISTICS = ("obstacle", "paper")


@dataclass(frozen=True)
class SearchParams:
    """Every tunable of the search (SI units).

    Defaults: the authors' spherical ICM sampling (8 ε × 8 ψ × 8 yaw changes in ±π/4) but with a
    1.0 m arc cap instead of their 0.707 m (fewer expansions for the same paths), a 0.5 m × 10°
    lattice instead of their 1 m × 22.5°, the obstacle-aware heuristic with k_h = 2, and clearance
    terms the paper does not have (c_des = 1 m, w = 4, a 0.2 m floor: far fewer closed-loop
    collisions for slightly longer paths), chosen on the car-park benchmark
    (benchmarks/search_bench.py prints the figures). :meth:`authors` gives their settings.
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
        base: dict[str, Any] = {"max_arc": math.sqrt(2.0) / 2.0, "xy_resolution": 1.0, "n_headings": 16,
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


# --------------------------------------------------------------------------- per-map context


@dataclass(frozen=True, eq=False)
class _Context:
    """What every search on one map with one vehicle and table settings shares (memoised on the map)."""

    table: PrimitiveTable
    checker: FootprintChecker
    model: EdgeModel
    stepper: MemoStepper  #: the model's steps of the whole table, memoised by wheel state
    sweep_radius: np.ndarray  #: (P,) m
    sweep_rel: np.ndarray  #: (P, S, 3) relative sample poses (padded by repeating the end)
    sweep_count: np.ndarray  #: (P,)
    sweep_margin: np.ndarray  #: (P,) m
    offsets: BodyOffsets  #: the checker's points in the frame of each primitive's start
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
    if table.size == 0:
        raise ConfigError(
            f"vehicle {vehicle.name}: no manoeuvre of the search's ICM grid ({params.n_eps} × {params.n_psi}) is "
            "feasible within its steering limits; widen the limits or refine SearchParams.n_eps / n_psi"
        )
    checker = FootprintChecker.build(grid.distance_field(params.field_spacing), vehicle.footprint,
                                     params.footprint_spacing)
    samples = [checker.sweep_samples(z, params.sweep_step) for z in table.zeta]
    s_max = max(len(s[0]) for s in samples)
    rel = np.empty((table.size, s_max, 3))
    for i, (r, _) in enumerate(samples):
        rel[i, : len(r)] = r
        rel[i, len(r):] = r[-1]
    model = EdgeModel(vehicle)
    ctx = _Context(
        table=table,
        checker=checker,
        model=model,
        stepper=MemoStepper(model, table.moves),
        sweep_radius=checker.sweep_radius(table.zeta),
        sweep_rel=rel,
        sweep_count=np.array([len(s[0]) for s in samples]),
        sweep_margin=np.array([s[1] for s in samples]),
        offsets=checker.body_offsets(table.end),
        travel=checker.travel(table.zeta),
        rho=min_turn_radius(vehicle) * params.dubins_radius_factor,
    )
    cache[key] = ctx
    return ctx


def prepare(grid: OccupancyMap, vehicle: Vehicle, params: SearchParams | None = None) -> None:
    """Build (and memoise on ``grid``) what every search on this map with this vehicle needs:
    primitive table, distance field, footprint samples, the compiled footprint tests (the library is
    loaded, compiled first on a machine that has none yet) and the obstacle heuristic's grid graph.
    A service calls it before declaring ready; ``timing.setup_s`` is this, ``search_s`` the rest."""
    params = params or SearchParams()
    ctx = _context(grid, vehicle, params)
    search_kernel.kernel_for(ctx.checker)
    if params.heuristic == "obstacle":
        prepare_obstacle_heuristic(grid, vehicle, resolution=params.heuristic_resolution,
                                   field_spacing=params.field_spacing, clearance_desired=params.clearance_desired,
                                   clearance_weight=params.clearance_weight if params.clearance_heuristic else 0.0)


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


# --------------------------------------------------------------------------- one search call


class _Run:
    """The mutable state of one search call and its two steps: the lazy check of a popped node and
    the expansion of a closed one (method-sized pieces of the loop in :func:`search`)."""

    def __init__(self, ctx: _Context, params: SearchParams, vehicle: Vehicle, lattice: Lattice,
                 h2d: np.ndarray, goal: np.ndarray, policy: ClearancePolicy) -> None:
        self.params, self.vehicle, self.lattice, self.policy = params, vehicle, lattice, policy
        self.table, self.checker, self.model = ctx.table, ctx.checker, ctx.model
        self.ctx = ctx
        self.h2d = h2d  #: (cells,) s, the heuristic's distance term per lattice cell
        self.k_h = params.heuristic_weight
        self.inv_yaw_rate = 1.0 / vehicle.max_yaw_rate
        self.goal_yaw = float(goal[2])
        end = self.table.end
        self.ends = (np.ascontiguousarray(end[:, 0]), np.ascontiguousarray(end[:, 1]), np.ascontiguousarray(end[:, 2]))
        self.centre = (float(self.checker.centre[0]), float(self.checker.centre[1]))
        self.nodes = Nodes(vehicle.n_wheels)
        self.open = OpenList()
        self.closed = np.zeros(lattice.size, dtype=bool)
        self.best_g = np.full(lattice.size, np.inf)
        self.expansions = 0
        self.generated = 0
        #: the compiled expansion (planner/search_kernel.c, bit-identical to :meth:`_expand_numpy`), or
        #: None where the checker has no compiled tests (no compiler, CAWS_NATIVE=0, a rotated map frame)
        self.expander: search_kernel.Expander | None = None
        kernel = search_kernel.kernel_for(self.checker)
        if kernel is not None:
            self.expander = search_kernel.Expander(
                kernel, lattice=lattice, ends=self.ends, travel=ctx.travel, sweep_radius=ctx.sweep_radius,
                offsets=ctx.offsets, nodes=self.nodes, best_g=self.best_g, closed=self.closed, h2d=h2d,
                goal_yaw=self.goal_yaw, inv_yaw_rate=self.inv_yaw_rate, k_h=self.k_h, policy=policy)

    def add_start(self, start: np.ndarray, steer: np.ndarray, f: float) -> None:
        key = self.lattice.key_of(start)
        self.nodes.add_start(start, steer, key, self.policy.pose_clearance(self.checker, start))
        self.best_g[key] = 0.0
        self.open.push_batch([f], 0)
        self.generated = 1

    def state_of(self, i: int) -> WheelState:
        n = self.nodes
        return WheelState(n.steer[i], n.dflag[i], n.rate[i], i != 0)

    def edges_to(self, i: int) -> list[Edge]:
        """The timed edges from the start to node ``i``."""
        n, zeta = self.nodes, self.table.zeta
        return [Edge(zeta[n.prim[j]], float(n.dt[j]), float(n.wait[j]), n.steer[j].copy(), n.dflag[j].copy(),
                     n.rate[j].copy(), int(n.phase[j])) for j in n.lineage(i)]

    def edge_ok(self, i: int) -> bool:
        """The edge into node ``i`` is free and keeps the clearance floor (the lazy check at its pop);
        when not, the node's cell is reopened for a sibling that claimed it too late."""
        n, ctx = self.nodes, self.ctx
        if n.floored[i]:
            return True
        p = int(n.prim[i])
        samples = (ctx.sweep_rel[p, : int(ctx.sweep_count[p])], float(ctx.sweep_margin[p]))
        if self.policy.edge_ok(self.checker, n.pose[int(n.parent[i])], n.pose[i], self.table.zeta[p],
                               self.params.sweep_step, samples, bool(n.verified[i])):
            return True
        k = int(n.key[i])
        if self.best_g[k] == n.g[i]:
            self.best_g[k] = np.inf
        return False

    def expand(self, i: int) -> None:
        """Push node ``i``'s successors: every primitive, timed from its wheel state, one per cell."""
        ex = self.expander
        if ex is None:
            self._expand_numpy(i)
            return
        n = self.nodes
        eb = self.ctx.stepper.step(self.state_of(i))
        n.reserve(ex.n_prim)
        m = ex.expand(i, eb)
        if m == 0:
            return
        n.count += m
        self.generated += m
        self.open.push_batch(ex.f[:m].tolist(), n.count - m)

    def _expand_numpy(self, i: int) -> None:
        """:meth:`expand` in NumPy: the reference of the compiled one, and what runs without it."""
        n, policy, best_g = self.nodes, self.policy, self.best_g
        # 1. Where every primitive ends, and in which cell.
        sx, sy, sth = successor_poses(n.pose[i], self.ends)
        keys, cell, inside = self.lattice.keys(sx, sy, sth)
        # 2. What it costs from this node's wheel state; keep those that improve an open cell.
        eb = self.ctx.stepper.step(self.state_of(i))
        g_new = n.g[i] + eb.cost
        sel = np.flatnonzero(inside & (g_new < best_g[keys]) & ~self.closed[keys])
        if sel.size == 0:
            return
        g_sel = g_new[sel]
        # 3. Clearance: the floor and the penalty (module docstring, "Clearance").
        clearance_aware = policy.cap > 0.0
        if clearance_aware:
            clr = self.checker.clearance_offsets(n.pose[i], self.ctx.offsets, sel, policy.cap)
            g_sel, c_sel, keep = policy.successors(self.checker, sx[sel], sy[sel], sth[sel], g_sel,
                                                   self.ctx.travel[sel], float(n.clear[i]), best_g, keys[sel],
                                                   clr)
            if keep is not None and not keep.all():
                sel, g_sel, c_sel = sel[keep], g_sel[keep], c_sel[keep]
                if sel.size == 0:
                    return
        else:
            c_sel = np.zeros(sel.size)
        # 4. f = g + k_h · max(distance term, yaw term); unreachable cells (h = inf) dropped.
        ks = keys[sel]
        dyaw = np.abs(wrap_angle(self.goal_yaw - sth[sel])) * self.inv_yaw_rate
        f = g_sel + self.k_h * np.maximum(self.h2d[cell[sel]], dyaw)
        fin = np.isfinite(f)
        if not fin.all():
            sel, ks, g_sel, f, c_sel = sel[fin], ks[fin], g_sel[fin], f[fin], c_sel[fin]
            if sel.size == 0:
                return
        # 5. One successor per cell from this batch, then the batch sorted by f.
        keep_idx = one_per_cell(ks, g_sel, (c_sel <= 0.0) if clearance_aware else None)
        if keep_idx is not None:
            sel, ks, g_sel, f, c_sel = sel[keep_idx], ks[keep_idx], g_sel[keep_idx], f[keep_idx], c_sel[keep_idx]
        best_g[ks] = g_sel
        order = np.argsort(f, kind="stable")
        sel, ks, g_sel, f, c_sel = sel[order], ks[order], g_sel[order], f[order], c_sel[order]
        self._store(i, sel, ks, g_sel, c_sel, eb, sx[sel], sy[sel], sth[sel])
        self.open.push_batch(f.tolist(), self.nodes.count - sel.size)

    def _store(self, i: int, sel: np.ndarray, ks: np.ndarray, g_sel: np.ndarray, c_sel: np.ndarray,
               eb: EdgeBatch, x: np.ndarray, y: np.ndarray, th: np.ndarray) -> None:
        """Append the successors of node ``i`` by primitives ``sel`` (poses ``x, y, th``) to the node store."""
        n, ctx = self.nodes, self.ctx
        m = sel.size
        n.reserve(m)
        a0 = n.count
        sl = slice(a0, a0 + m)
        n.pose[sl, 0] = x
        n.pose[sl, 1] = y
        n.pose[sl, 2] = th
        n.steer[sl] = eb.steer[sel]
        n.dflag[sl] = eb.dflag[sel]
        n.rate[sl] = eb.rate[sel]
        n.g[sl] = g_sel
        n.dt[sl] = eb.dt[sel]
        n.wait[sl] = eb.wait[sel]
        n.parent[sl] = i
        n.prim[sl] = sel
        n.phase[sl] = n.phase[i] + eb.stop[sel]
        n.key[sl] = ks
        # Eager proof of freedom: the parent's clearance covers the whole sweep of these successors
        # (and, for ``floored``, with the clearance floor to spare).
        px, py, pth = (float(v) for v in n.pose[i])
        cx, cy = compose_terms(px, py, math.cos(pth), math.sin(pth), self.centre[0], self.centre[1])
        clear_i = float(self.checker.field.clearance(cx, cy))
        n.verified[sl] = clear_i >= ctx.sweep_radius[sel]
        n.floored[sl] = clear_i >= ctx.sweep_radius[sel] + self.policy.minimum
        n.clear[sl] = c_sel
        n.count = a0 + m
        self.generated += m


def _failure(cls: type[SearchFailed], msg: str, start: np.ndarray, goal: np.ndarray, expansions: int,
             t0: float, **kw: Any) -> SearchFailed:
    return cls(msg, start=start, goal=goal, expansions=expansions, elapsed_s=time.perf_counter() - t0, **kw)


def _check_budget(params: SearchParams, expansions: int, t0: float, should_cancel: Callable[[], bool] | None,
                  start: np.ndarray, goal: np.ndarray) -> None:
    """:raises PlannerTimedOut, PlannerCancelled: the time budget is spent, or the caller cancelled."""
    if time.perf_counter() - t0 > params.max_time_s:
        raise _failure(PlannerTimedOut, f"no trajectory within the time budget of {params.max_time_s:g} s "
                       f"({expansions} expansions)", start, goal, expansions, t0, budget="time")
    if should_cancel is not None and should_cancel():
        raise _failure(PlannerCancelled, f"planning cancelled after {expansions} expansions", start, goal,
                       expansions, t0)


def _connector(ctx: _Context, params: SearchParams, vehicle: Vehicle, goal: np.ndarray, heur: Heuristic,
               policy: ClearancePolicy) -> GoalConnector:
    rules = ShotRules(params.shot_max_distance, params.shot_interval, params.shot_cost_ratio, params.shot_cost_slack,
                      params.shot_penalty_slack, params.shot_candidates, 2.0 * params.heuristic_resolution,
                      params.sweep_step, params.max_arc, params.yaw_max)
    return GoalConnector(vehicle, goal, heur, isinstance(heur, ObstacleHeuristic), ctx.checker, ctx.model, policy,
                         ctx.rho, rules)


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
    validate_endpoints(grid, ctx.checker, start, goal)
    n = vehicle.n_wheels
    steer0 = np.full(n, np.nan) if start_steer is None else np.asarray(start_steer, dtype=float).reshape(n)
    rel_sg = relative(start, goal)
    if math.hypot(rel_sg[0], rel_sg[1]) < 1e-9 and abs(rel_sg[2]) < 1e-9:
        traj = at_rest(vehicle, start, None if start_steer is None else steer0, method,
                       Timing(search_s=time.perf_counter() - t0))
        return SearchResult(traj, 0, 0, time.perf_counter() - t0, 0.0, "none", 0)

    # 2. Heuristic (cached per goal for the obstacle-aware one), tabulated on the lattice's cells.
    heur = make_heuristic(params.heuristic, grid, vehicle, goal, resolution=params.heuristic_resolution,
                          field_spacing=params.field_spacing, clearance_desired=params.clearance_desired,
                          clearance_weight=params.clearance_weight if params.clearance_heuristic else 0.0)
    h_start = float(heur(start[None])[0])
    if not math.isfinite(h_start):
        raise _failure(NoPathFound, f"no path: the goal {format_pose(goal)} is not reachable from the start "
                       f"{format_pose(start)} even for the footprint's inscribed disc", start, goal, 0, t0)
    lattice = Lattice.for_map(grid, params.xy_resolution, params.n_headings)
    h2d = _lattice_distance(grid, heur, params, lattice) / vehicle.max_wheel_speed  # (cells,) s

    # 3. The pieces: clearance policy, goal connector, node store and open list with the start.
    policy = ClearancePolicy(params.clearance_desired, params.clearance_weight, params.clearance_min,
                             params.clearance_zone, (float(start[0]), float(start[1])),
                             (float(goal[0]), float(goal[1])), vehicle.max_wheel_speed)
    connector = _connector(ctx, params, vehicle, goal, heur, policy)
    run = _Run(ctx, params, vehicle, lattice, h2d, goal, policy)
    run.add_start(start, steer0, params.heuristic_weight * h_start)
    nodes = run.nodes

    # 4. The A* loop: pop, check lazily, close, try the goal, expand.
    while run.open:
        if run.expansions % params.check_every == 0:
            _check_budget(params, run.expansions, t0, should_cancel, start, goal)
        i = run.open.pop()
        k = int(nodes.key[i])
        if run.closed[k] or not run.edge_ok(i):
            continue
        run.closed[k] = True
        run.expansions += 1
        if run.expansions > params.max_iterations:
            raise _failure(PlannerTimedOut, f"no trajectory within {params.max_iterations} expansions", start,
                           goal, run.expansions, t0, budget="iterations")
        # 4a. Goal connection, more often the closer the node.
        if connector.due(run.expansions, nodes.pose[i]):
            found = connector.connect(nodes.pose[i], run.state_of(i), int(nodes.phase[i]))
            if found is not None:
                shot_edges, kind = found
                elapsed = time.perf_counter() - t0
                traj = assemble(vehicle, start, goal, run.edges_to(i) + shot_edges, start_steer,
                                Timing(search_s=elapsed), method)
                log.debug("search: %d expansions, %d generated, %.1f ms, %s connection, %.2f s path",
                          run.expansions, run.generated, elapsed * 1e3, kind, traj.duration)
                return SearchResult(traj, run.expansions, run.generated, elapsed, heur.build_time_s, kind,
                                    connector.attempts)
        # 4b. Successors.
        run.expand(i)

    raise _failure(NoPathFound, f"no path from {format_pose(start)} to {format_pose(goal)}: the search space "
                   f"was exhausted after {run.expansions} expansions", start, goal, run.expansions, t0)


def _lattice_distance(grid: OccupancyMap, heur: ObstacleHeuristic | PaperHeuristic, params: SearchParams,
                      lattice: Lattice) -> np.ndarray:
    """(cells,) m: the heuristic's distance term at the centre of every lattice cell (cached per goal
    for the obstacle-aware heuristic, whose Dijkstra field it resamples)."""
    key = ("lattice-h", params.heuristic, params.xy_resolution, params.heuristic_resolution,
           params.field_spacing, tuple(np.round(heur.goal, 9)), lattice.nx, lattice.ny,
           (params.clearance_desired, params.clearance_weight, params.clearance_heuristic))
    cache = grid.cache()
    if key in cache:
        return cache[key]  # type: ignore[no-any-return]
    x, y = lattice.centres(grid)
    d = heur.cost_distance(x, y)
    d.setflags(write=False)
    if isinstance(heur, ObstacleHeuristic):
        cache[key] = d
    return d
