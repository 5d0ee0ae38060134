"""Single-source shortest paths on an 8-connected grid in NumPy alone (no scipy import).

Why: the obstacle heuristic's Dijkstra (:mod:`planner.heuristics`) is ``scipy.sparse.csgraph``'s,
and importing that package costs a fresh process ~170 ms on a quiet machine here (it pulls in
``scipy.sparse`` with scipy's array-API layer, and ``scipy.sparse.linalg`` through
``csgraph._laplacian``): a third of a cold ``caws plan --method search``. This solver needs only
NumPy, which every process has already imported.

Method: label-correcting relaxation over whole arrays (Bellman–Ford in Gauss–Seidel order: the
8 neighbour directions update the distance array in place, one after the other, until a pass
changes nothing). With positive edge weights and IEEE rounding (``a ≤ b ⇒ fl(a + w) ≤ fl(b + w)``,
``fl(d + w) > d``) the fixpoint ``d(v) = min_u fl(d(u) + w(u, v))`` is unique, so the result is the
same, bit for bit, as any correct Dijkstra on the same graph (the tests compare it with scipy's).
Cost: one pass per grid step of the longest shortest path (on the car park at 0.5 m: see
:func:`planner.heuristics._GridGraph.distances_from`), against scipy's ~3 ms plus its import: a
gain for a cold process only, so the heuristic prefers scipy once it is imported
(:func:`planner.heuristics.compiled_dijkstra_loaded`).

Graph convention (that of :func:`planner.heuristics._grid_graph`): an edge joins two 8-neighbours
when both are traversable; its weight is ``length · (1 + ½(φ(a) + φ(b)))`` with ``length`` the
centre distance and ``φ`` an optional per-cell penalty (0: pure length).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from planner import search_kernel

#: The 8 directions as (row step, column step); each undirected edge appears once in each sign.
DIRECTIONS = ((0, 1), (1, 0), (1, 1), (1, -1), (0, -1), (-1, 0), (-1, -1), (-1, 1))


@dataclass(frozen=True, eq=False)
class GridWeights:
    """Per direction, the weight of the edge from each cell to its neighbour (inf: no edge)."""

    rows: int
    cols: int
    weights: tuple[np.ndarray, ...]  #: (8,) arrays (rows, cols), in :data:`DIRECTIONS` order

    @classmethod
    def build(cls, traversable: np.ndarray, resolution: float, penalty: np.ndarray | None = None) -> GridWeights:
        """Edge weights of the 8-connected grid of ``traversable`` (rows, cols) cells.

        :param penalty: per-cell φ (rows, cols) or None; the weight is computed as
            ``length * (1.0 + 0.5 * (φ[a] + φ[b]))``, the expression of the CSR graph it mirrors.
        """
        trav = np.asarray(traversable, dtype=bool)
        rows, cols = trav.shape
        phi = None if penalty is None else np.asarray(penalty, dtype=float).reshape(rows, cols)
        out = []
        for dr, dc in DIRECTIONS:
            w = np.full((rows, cols), np.inf)
            r0, r1 = max(0, -dr), rows - max(0, dr)
            c0, c1 = max(0, -dc), cols - max(0, dc)
            here = (slice(r0, r1), slice(c0, c1))
            there = (slice(r0 + dr, r1 + dr), slice(c0 + dc, c1 + dc))
            both = trav[here] & trav[there]
            length = resolution * math.hypot(dr, dc)
            if phi is None:
                edge = np.full(both.shape, length)
            else:
                # (φ[a] + φ[b]) in the CSR graph's (source, destination) order; addition commutes exactly
                edge = length * (1.0 + 0.5 * (phi[here] + phi[there]))
            w[here] = np.where(both, edge, np.inf)
            out.append(w)
        return cls(rows, cols, tuple(out))

    @cached_property
    def stacked(self) -> np.ndarray:
        """(8, rows, cols) the weights in one contiguous array (what the C Dijkstra reads)."""
        out = np.ascontiguousarray(np.stack(self.weights))
        out.setflags(write=False)
        return out


def compiled_distances(weights: GridWeights, source: tuple[int, int]) -> np.ndarray | None:
    """:func:`shortest_distances` by the C Dijkstra of :mod:`planner.search_kernel` (~1 ms on the car
    park; the same bits: both compute the unique float fixpoint); None when it is unavailable."""
    return search_kernel.grid_dijkstra(weights.stacked, source)


def shortest_distances(weights: GridWeights, source: tuple[int, int], max_passes: int | None = None) -> np.ndarray:
    """(rows, cols) shortest-path distances from ``source`` (row, col); inf where unreachable.

    Each pass relaxes only the window of cells that can still change: the bounding box of the
    cells the previous pass changed, grown by one cell (their neighbours). A cell outside it has no
    changed neighbour, so its value is already that pass's; the fixpoint is the same, and while the
    wave is small (the first passes) so is the work: ~25 → 12–15 ms on the car park at 0.5 m.

    :param max_passes: safety bound on relaxation passes (default rows · cols, which a positive-
        weight graph never needs: every pass settles at least one more grid step of every path).
    :raises ValueError: ``source`` outside the grid.
    """
    rows, cols = weights.rows, weights.cols
    r, c = source
    if not (0 <= r < rows and 0 <= c < cols):
        raise ValueError(f"source {source} outside the {rows} × {cols} grid")
    padded = np.full((rows + 2, cols + 2), np.inf)
    dist = padded[1:-1, 1:-1]
    dist[r, c] = 0.0
    r0, r1, c0, c1 = r, r + 1, c, c + 1  # the cells the last pass changed: (r0..r1) × (c0..c1)
    for _ in range(max_passes or rows * cols):
        a0, a1, b0, b1 = max(r0 - 1, 0), min(r1 + 1, rows), max(c0 - 1, 0), min(c1 + 1, cols)
        win = dist[a0:a1, b0:b1]
        before = win.copy()
        tmp = np.empty_like(win)
        for (dr, dc), w in zip(DIRECTIONS, weights.weights, strict=True):
            np.add(padded[1 + dr + a0: 1 + dr + a1, 1 + dc + b0: 1 + dc + b1], w[a0:a1, b0:b1], out=tmp)
            np.minimum(win, tmp, out=win)
        changed = before != win
        rr = np.flatnonzero(changed.any(axis=1))
        if rr.size == 0:
            break
        cc = np.flatnonzero(changed.any(axis=0))
        r0, r1, c0, c1 = a0 + int(rr[0]), a0 + int(rr[-1]) + 1, b0 + int(cc[0]), b0 + int(cc[-1]) + 1
    return dist.copy()
