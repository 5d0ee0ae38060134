"""Time-to-goal heuristics (seconds) of the search.

* :class:`PaperHeuristic` — the paper's ``max(d_eucl / v_max, |Δθ| / θ̇_max)`` (without the authors'
  extra 1.3 on the distance term, and with Δθ wrapped correctly). Admissible: the control centre
  cannot outrun the fastest wheel, and the heading has to change by at least |wrap(Δθ)|.
* :class:`ObstacleHeuristic` — the same bound with the Euclidean distance replaced by the shortest
  2-D path of the control centre around the obstacles (never below the Euclidean distance; the
  grid distance is scaled by the octile factor 1/1.0824 to stay below the true geodesic): a
  Dijkstra over an 8-connected grid from the goal, on the cells where the centre can be at all
  (clearance ≥ the footprint's inscribed radius about the control centre, relaxed by half a cell
  diagonal so the discretisation cannot cut a real passage). The grid graph depends only on
  (map, resolution, radius) and is cached on the map; the distances are cached per goal cell, so
  replanning to the same goal costs nothing (Nav2 Smac's ``cache_obstacle_heuristic``). Both live in
  the map's bounded LRU memo (:func:`planner.cache.map_memo`: a few grid-sized tables per goal cell,
  evicted least recently used first), so a service meeting ever new goals stays bounded. The
  Dijkstra is scipy's compiled one in processes that plan many times (they load it once,
  :func:`load_compiled_dijkstra`) and :mod:`planner.grid_dijkstra`'s NumPy solver in a one-shot
  process, which thereby skips ~170 ms of imports; both give the same distances bit for bit. A start
  the goal's Dijkstra never reaches is proof that no path exists, which turns dead ends into an
  immediate :class:`~planner.errors.NoPathFound`.

  **Cost-aware** (Nav2 Smac's obstacle heuristic over a costmap, here in the search's time units):
  with a clearance penalty (``clearance_weight`` w > 0, ``clearance_desired`` c_des) each grid
  step of length ℓ costs ``ℓ·(1 + w·(φ(a) + φ(b))/2)``, φ(c) = (1 − c/c_des)₊² of the *footprint*
  clearance estimated at its two cell centres as (centre clearance − inscribed radius): the
  footprint contains that disc, so its clearance is never larger and the per-metre penalty never
  smaller than the search's own ``w·φ`` at full speed. (A passage the footprint fits only
  broadside is under-priced: the search then expands much more there; per-heading footprint
  clearances per cell would fix that at a cost the car park does not repay.)
  The penalty part (weighted length minus the plain one) is added to the plain distance *after*
  its octile scaling, which would otherwise absorb it in straight lanes. The plain distance stays
  available (:meth:`ObstacleHeuristic.distance`: the search's line-of-sight test and
  goal-connection time bound); the heuristic value and :meth:`ObstacleHeuristic.cost_distance`
  include the penalty.

Both are pure functions of their inputs; the weight ``k_h`` is applied by the search.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from bridge.model.maps import OccupancyMap
from bridge.model.se2 import wrap_angle
from bridge.model.vehicle import Vehicle
from planner import search_kernel
from planner.cache import map_memo
from planner.grid_dijkstra import GridWeights, compiled_distances, shortest_distances

_OCTILE_INV = 1.0 / math.sqrt(4.0 - 2.0 * math.sqrt(2.0))


def centre_inscribed_radius(vehicle: Vehicle) -> float:
    """m, radius of the largest disc about the *control centre* inside the footprint (0 if outside).

    Any collision-free pose has at least this clearance at its control centre.
    """
    from shapely.geometry import Point, Polygon

    poly = Polygon(vehicle.footprint)
    origin = Point(0.0, 0.0)
    return float(poly.exterior.distance(origin)) if poly.contains(origin) else 0.0


@dataclass(frozen=True)
class PaperHeuristic:
    """``max(d / v_max, |wrap(θ_g − θ)| / θ̇_max)`` in seconds (the paper's, unweighted)."""

    goal: np.ndarray  #: (3,) goal pose
    v_max: float  #: m/s
    yaw_rate: float  #: rad/s
    build_time_s: float = 0.0

    def distance(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """m, the distance term (Euclidean here)."""
        return np.hypot(np.asarray(x) - self.goal[0], np.asarray(y) - self.goal[1])

    cost_distance = distance  #: no clearance term in the paper's heuristic

    def __call__(self, poses: np.ndarray) -> np.ndarray:
        p = np.atleast_2d(poses)
        t_xy = self.distance(p[:, 0], p[:, 1]) / self.v_max
        t_yaw = np.abs(wrap_angle(self.goal[2] - p[:, 2])) / self.yaw_rate
        return np.maximum(t_xy, t_yaw)


@dataclass(frozen=True, eq=False)
class _GridGraph:
    """The 8-connected grid of cells the control centre can occupy, and its edge weights in the form
    each Dijkstra needs (built on first use: scipy's CSR matrix, or the NumPy solver's arrays)."""

    rows: int
    cols: int
    resolution: float
    traversable: np.ndarray  #: (rows, cols) bool
    phi: np.ndarray | None  #: (rows, cols) per-cell clearance penalty φ; None: no clearance term
    _built: dict[tuple[str, bool], object] = field(default_factory=dict, repr=False)

    @property
    def weighted(self) -> bool:
        return self.phi is not None

    def csr(self, weighted: bool) -> object:
        """scipy.sparse.csr_matrix of the graph (weights in m; with the penalty if ``weighted``)."""
        key = ("csr", weighted)
        if key not in self._built:
            from scipy.sparse import csr_matrix

            rows, cols, trav = self.rows, self.cols, self.traversable
            idx = np.arange(rows * cols).reshape(rows, cols)
            src, dst, w = [], [], []
            for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
                r0, r1 = max(0, -dr), rows - max(0, dr)
                c0, c1 = max(0, -dc), cols - max(0, dc)
                a = trav[r0:r1, c0:c1] & trav[r0 + dr:r1 + dr, c0 + dc:c1 + dc]
                s = idx[r0:r1, c0:c1][a]
                d = idx[r0 + dr:r1 + dr, c0 + dc:c1 + dc][a]
                length = self.resolution * math.hypot(dr, dc)
                src += [s, d]
                dst += [d, s]
                w += [np.full(s.size, length), np.full(s.size, length)]
            n = rows * cols
            src_a, dst_a, w_a = np.concatenate(src), np.concatenate(dst), np.concatenate(w)
            if weighted and self.phi is not None:
                phi = self.phi.ravel()
                w_a = w_a * (1.0 + 0.5 * (phi[src_a] + phi[dst_a]))
            self._built[key] = csr_matrix((w_a, (src_a, dst_a)), shape=(n, n))
        return self._built[key]

    def grid_weights(self, weighted: bool) -> GridWeights:
        """The same graph for :func:`planner.grid_dijkstra.shortest_distances`."""
        key = ("grid", weighted)
        if key not in self._built:
            self._built[key] = GridWeights.build(self.traversable, self.resolution, self.phi if weighted else None)
        out = self._built[key]
        assert isinstance(out, GridWeights)
        return out

    def distances_from(self, source: tuple[int, int], weighted: bool) -> np.ndarray:
        """(rows, cols) m, shortest-path lengths from the cell ``source``; inf: unreachable.

        The C Dijkstra of :mod:`planner.search_kernel` (1–1.6 ms on the car park), else scipy's once
        ``scipy.sparse.csgraph`` is imported (:func:`load_compiled_dijkstra`: ~3 ms), else the NumPy
        solver (16–20 ms), which spares a one-shot process the ~170 ms import of
        ``scipy.sparse.csgraph``. All three give the same bits (tests/test_grid_dijkstra.py).
        """
        r, c = source
        d = compiled_distances(self.grid_weights(weighted), source)
        if d is not None:
            return d
        if compiled_dijkstra_loaded():
            from scipy.sparse.csgraph import dijkstra

            d = dijkstra(self.csr(weighted), directed=False, indices=r * self.cols + c)
            return np.asarray(d).reshape(self.rows, self.cols)
        return shortest_distances(self.grid_weights(weighted), source)


def compiled_dijkstra_loaded() -> bool:
    """True once ``scipy.sparse.csgraph`` is imported: its Dijkstra is then the faster choice."""
    return "scipy.sparse.csgraph" in sys.modules


def load_compiled_dijkstra() -> None:
    """Import ``scipy.sparse.csgraph`` so that every later heuristic uses its Dijkstra: for processes
    that plan many times (the planner service's workers, the benchmarks), where its import (~170 ms)
    is paid once and each new goal then costs ~6 ms (two runs) instead of ~27 ms."""
    import scipy.sparse.csgraph  # noqa: F401


def prepare_obstacle_heuristic(grid: OccupancyMap, vehicle: Vehicle, *, resolution: float, field_spacing: float,
                               clearance_desired: float = 0.0, clearance_weight: float = 0.0) -> None:
    """Build (and memoise on ``grid``) the goal-independent part of :class:`ObstacleHeuristic`: its grid
    graph and the graph's weights in the form the Dijkstra in use reads. A search's clock then
    covers only the per-goal work (the Dijkstra runs); ``planner.search.prepare`` calls this."""
    gg = _grid_graph(grid, resolution, centre_inscribed_radius(vehicle), field_spacing, clearance_desired,
                     clearance_weight)
    for weighted in (False, True) if gg.weighted else (False,):
        if search_kernel.library() is not None:
            _ = gg.grid_weights(weighted).stacked
        elif compiled_dijkstra_loaded():
            gg.csr(weighted)
        else:
            gg.grid_weights(weighted)


def _grid_graph(grid: OccupancyMap, resolution: float, radius: float, field_spacing: float,
                clearance_desired: float = 0.0, clearance_weight: float = 0.0) -> _GridGraph:
    weighted = clearance_weight > 0.0 and clearance_desired > 0.0
    key = ("heuristic-graph", resolution, round(radius, 9), field_spacing,
           (clearance_desired, clearance_weight) if weighted else None)
    cache = map_memo(grid)
    if key in cache:
        return cache[key]
    rows = max(1, math.ceil(grid.height / resolution - 1e-9))
    cols = max(1, math.ceil(grid.width / resolution - 1e-9))
    u = (np.arange(cols) + 0.5) * resolution
    v = (np.arange(rows) + 0.5) * resolution
    uu, vv = np.meshgrid(u, v)
    x, y = grid.map_to_world(uu, vv)
    clear = grid.distance_field(field_spacing).clearance_upper(x, y)
    # Relaxation: a centre position p with clearance ≥ radius lies in some cell whose centre is
    # within resolution/√2 of p, and clearance is 1-Lipschitz.
    trav = clear >= radius - resolution / math.sqrt(2.0)
    phi = None
    if weighted:
        # The footprint contains the inscribed disc about the control centre: its clearance is never
        # larger than the disc's.
        clear_fp = grid.distance_field(field_spacing).clearance(x, y) - radius
        short = np.clip(1.0 - clear_fp / clearance_desired, 0.0, 1.0)
        phi = clearance_weight * short * short
    out = _GridGraph(rows, cols, resolution, trav, phi)
    cache[key] = out
    return out


@dataclass(frozen=True, eq=False)
class ObstacleHeuristic:
    """``max(D(x, y) / v_max, |Δθ| / θ̇_max)`` with D the obstacle-aware 2-D distance to the goal."""

    goal: np.ndarray
    v_max: float
    yaw_rate: float
    grid: OccupancyMap
    resolution: float
    dist: np.ndarray  #: (rows, cols) m from each cell centre to the goal's cell (inf: unreachable)
    build_time_s: float = 0.0
    #: (rows, cols) m, the clearance penalty along the weighted Dijkstra's path from each cell (its
    #: length minus ``dist``, both scaled as :meth:`distance` scales); None: no clearance term
    penalty: np.ndarray | None = None

    @classmethod
    def build(cls, grid: OccupancyMap, vehicle: Vehicle, goal: np.ndarray, *, resolution: float,
              field_spacing: float, clearance_desired: float = 0.0,
              clearance_weight: float = 0.0) -> ObstacleHeuristic:
        """Dijkstra from the goal (cached per map, resolution, vehicle radius, clearance terms and
        goal cell)."""
        t0 = time.perf_counter()
        radius = centre_inscribed_radius(vehicle)
        gg = _grid_graph(grid, resolution, radius, field_spacing, clearance_desired, clearance_weight)
        u, v = grid.world_to_map(goal[0], goal[1])
        gr = int(min(max(math.floor(float(v) / resolution), 0), gg.rows - 1))
        gc = int(min(max(math.floor(float(u) / resolution), 0), gg.cols - 1))
        cache = map_memo(grid)

        def run(weighted: bool, tag: object) -> np.ndarray:
            key = ("heuristic-dist", resolution, round(radius, 9), field_spacing, tag, gr, gc)
            if key not in cache:
                if gg.traversable[gr, gc]:
                    d = gg.distances_from((gr, gc), weighted)
                else:  # cannot happen for a valid goal; keep the heuristic defined anyway
                    d = np.full((gg.rows, gg.cols), np.inf)
                    d[gr, gc] = 0.0
                d.setflags(write=False)
                cache[key] = d
            return cache[key]

        dist = run(False, None)
        penalty = None
        if gg.weighted:
            key = ("heuristic-penalty", resolution, round(radius, 9), field_spacing, clearance_desired,
                   clearance_weight, gr, gc)
            if key not in cache:
                cost = run(True, (clearance_desired, clearance_weight))
                with np.errstate(invalid="ignore"):
                    extra = np.where(np.isfinite(cost), np.maximum(cost - dist, 0.0) * _OCTILE_INV, 0.0)
                extra.setflags(write=False)
                cache[key] = extra
            penalty = cache[key]
        return cls(np.asarray(goal, dtype=float), vehicle.max_wheel_speed, vehicle.max_yaw_rate, grid,
                   resolution, dist, time.perf_counter() - t0, penalty)

    def distance(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """m, obstacle-aware distance to the goal (never below the Euclidean one; inf: unreachable)."""
        return self._distance(x, y, with_penalty=False)

    def cost_distance(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """m, :meth:`distance` plus the clearance penalty expected on the way, in metres at full
        speed (= :meth:`distance` without a clearance term). The penalty is added after the octile
        scaling, which would otherwise absorb it in straight lanes."""
        return self._distance(x, y, with_penalty=self.penalty is not None)

    def _distance(self, x: np.ndarray, y: np.ndarray, *, with_penalty: bool) -> np.ndarray:
        u, v = self.grid.world_to_map(x, y)
        r = np.floor(np.asarray(v) / self.resolution).astype(np.int64)
        c = np.floor(np.asarray(u) / self.resolution).astype(np.int64)
        rows, cols = self.dist.shape
        inside = (r >= 0) & (r < rows) & (c >= 0) & (c < cols)
        d = np.full(np.shape(r), np.inf)
        d[inside] = self.dist[r[inside], c[inside]]
        eu = np.hypot(np.asarray(x) - self.goal[0], np.asarray(y) - self.goal[1])
        if with_penalty:
            extra = np.zeros(np.shape(r))
            extra[inside] = self.penalty[r[inside], c[inside]]  # type: ignore[index]
            return np.maximum(d * _OCTILE_INV, eu) + extra
        # An 8-connected grid measures octile distances, up to √(4 − 2√2) ≈ 1.0824 times the
        # Euclidean one (at 22.5°). Scaled down by that factor the grid distance never exceeds the
        # true geodesic, and in open space it never exceeds the Euclidean distance either: the
        # heuristic is then exactly Euclidean there, without the ridges between grid rows that
        # make a greedy search weave, and obstacle-aware where obstacles lengthen the way.
        return np.maximum(d * _OCTILE_INV, eu)

    def __call__(self, poses: np.ndarray) -> np.ndarray:
        p = np.atleast_2d(poses)
        t_xy = self.cost_distance(p[:, 0], p[:, 1]) / self.v_max
        t_yaw = np.abs(wrap_angle(self.goal[2] - p[:, 2])) / self.yaw_rate
        return np.maximum(t_xy, t_yaw)


Heuristic = PaperHeuristic | ObstacleHeuristic


def make_heuristic(kind: str, grid: OccupancyMap, vehicle: Vehicle, goal: np.ndarray, *,
                   resolution: float, field_spacing: float, clearance_desired: float = 0.0,
                   clearance_weight: float = 0.0) -> Heuristic:
    """``"paper"`` or ``"obstacle"`` (cost-aware with a clearance weight > 0)."""
    if kind == "paper":
        return PaperHeuristic(np.asarray(goal, dtype=float), vehicle.max_wheel_speed, vehicle.max_yaw_rate)
    if kind == "obstacle":
        return ObstacleHeuristic.build(grid, vehicle, goal, resolution=resolution, field_spacing=field_spacing,
                                       clearance_desired=clearance_desired, clearance_weight=clearance_weight)
    raise ValueError(f"unknown heuristic {kind!r}; use 'paper' or 'obstacle'")
