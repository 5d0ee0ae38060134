"""The search's state lattice: which closed-set cell (x, y, heading bin) a continuous pose falls in.

Hybrid-A* keeps continuous poses but prunes them per cell, so the cell arithmetic decides which
paths the search finds. It lives here, once, for the start pose and for every successor batch
alike (the search used to carry a scalar copy for the start and an inline vectorised one), and it
can be tested against hand-computed cells.

Cell key = ``(iy·nx + ix)·n_headings + heading bin``, with ``(ix, iy)`` the cell of the position in
the map frame (the map's origin pose applied first) and the heading bin ``floor(θ·n/2π) mod n``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bridge.model.maps import OccupancyMap


@dataclass(frozen=True)
class Lattice:
    """Cell indexing of one map at one resolution (built per search call: a few float operations)."""

    nx: int  #: cells along the map's x axis
    ny: int  #: cells along the map's y axis
    n_headings: int  #: heading bins
    resolution: float  #: m, cell size
    origin: tuple[float, float, float]  #: the map's origin pose (x, y, yaw) in the world

    @classmethod
    def for_map(cls, grid: OccupancyMap, resolution: float, n_headings: int) -> Lattice:
        """The lattice covering ``grid`` (at least one cell per axis)."""
        nx = max(1, math.ceil(grid.width / resolution - 1e-9))
        ny = max(1, math.ceil(grid.height / resolution - 1e-9))
        ox, oy, oyaw = grid.origin
        return cls(nx, ny, int(n_headings), float(resolution), (float(ox), float(oy), float(oyaw)))

    @property
    def n_cells(self) -> int:
        """Position cells (the length of a per-cell table such as the heuristic's)."""
        return self.nx * self.ny

    @property
    def size(self) -> int:
        """Keys (position cells × heading bins): the length of the closed set."""
        return self.nx * self.ny * self.n_headings

    def _fractional(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The one position formula: world (x, y) → fractional cell coordinates in the map frame."""
        ox, oy, oyaw = self.origin
        inv = 1.0 / self.resolution
        if oyaw == 0.0:
            return (x - ox) * inv, (y - oy) * inv
        co, so = math.cos(oyaw), math.sin(oyaw)
        return (co * (x - ox) + so * (y - oy)) * inv, (-so * (x - ox) + co * (y - oy)) * inv

    def cells(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(position cell ``iy·nx + ix``, inside the lattice) of world positions; the cell is 0 outside."""
        fx, fy = self._fractional(x, y)
        inside = (fx >= 0.0) & (fx < self.nx) & (fy >= 0.0) & (fy < self.ny)
        cell = np.where(inside, fy.astype(np.int64) * self.nx + fx.astype(np.int64), 0)
        return cell, inside

    def heading_bins(self, theta: np.ndarray) -> np.ndarray:
        """Heading bin ``floor(θ·n/2π) mod n`` of any (unwrapped) heading."""
        return np.floor(theta * (self.n_headings / (2.0 * math.pi))).astype(np.int64) % self.n_headings

    def keys(self, x: np.ndarray, y: np.ndarray, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(closed-set key, position cell, inside) of poses given as coordinate arrays."""
        cell, inside = self.cells(x, y)
        return cell * self.n_headings + self.heading_bins(theta), cell, inside

    def key_of(self, pose: np.ndarray) -> int:
        """Closed-set key of one pose, by the same formulas as :meth:`keys`.

        A pose a rounding error outside (the search's endpoints are validated against the map, whose
        edge the last cell may miss by 1e-9 of a cell) takes the nearest border cell.
        """
        fx, fy = self._fractional(np.array([float(pose[0])]), np.array([float(pose[1])]))
        ix = min(max(math.floor(float(fx[0])), 0), self.nx - 1)
        iy = min(max(math.floor(float(fy[0])), 0), self.ny - 1)
        return (iy * self.nx + ix) * self.n_headings + int(self.heading_bins(np.array([float(pose[2])]))[0])

    def centres(self, grid: OccupancyMap) -> tuple[np.ndarray, np.ndarray]:
        """World (x, y) of every position cell's centre, in cell order (for per-cell tables)."""
        u = (np.arange(self.nx) + 0.5) * self.resolution
        v = (np.arange(self.ny) + 0.5) * self.resolution
        uu, vv = np.meshgrid(u, v)
        x, y = grid.map_to_world(uu.ravel(), vv.ravel())
        return np.asarray(x, dtype=float), np.asarray(y, dtype=float)
