"""The footprint against the occupancy map: which blocked cells a pose overlaps (the sim's collision report).

Used by the plant after every step and by the benchmark to sample collision-free poses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from bridge.model.maps import OccupancyMap

__all__ = ["CollisionResult", "footprint_collision"]


@dataclass(frozen=True, slots=True)
class CollisionResult:
    """Footprint against the map at one pose."""

    cells: int  #: occupied (or unknown) cells the footprint overlaps
    off_map: bool  #: part of the footprint lies outside the map

    @property
    def collision(self) -> bool:
        """Any overlap with a blocked cell, or leaving the map (its outside counts as occupied)."""
        return self.cells > 0 or self.off_map


def footprint_collision(
    grid: OccupancyMap, footprint: np.ndarray, x: float, y: float, yaw: float
) -> CollisionResult:
    """Which occupied cells the footprint polygon, placed at the pose, overlaps (interiors, not edges).

    Exact polygon–square overlap (shapely) on the cells of the footprint's bounding box; the numpy
    pre-check makes the common case (no blocked cell nearby) cost one slice. Cells that merely touch
    the footprint along an edge or at a corner do not count: a box exactly between two cars is free.
    The outside of the map counts as occupied, as in :class:`bridge.model.maps.DistanceField`.

    :param grid: the occupancy map (``occupied[row, col]``, row 0 = lowest y).
    :param footprint: (K, 2) m, body-frame polygon vertices.
    """
    import shapely

    c, s = math.cos(yaw), math.sin(yaw)
    wx = x + c * footprint[:, 0] - s * footprint[:, 1]
    wy = y + s * footprint[:, 0] + c * footprint[:, 1]
    u, v = grid.world_to_map(wx, wy)
    res = grid.resolution
    cu, cv = np.asarray(u) / res, np.asarray(v) / res  # cell units
    off_map = bool(cu.min() < 0.0 or cv.min() < 0.0 or cu.max() > grid.cols or cv.max() > grid.rows)
    j0, j1 = max(0, math.floor(cu.min())), min(grid.cols, math.ceil(cu.max()))
    i0, i1 = max(0, math.floor(cv.min())), min(grid.rows, math.ceil(cv.max()))
    if j0 >= j1 or i0 >= i1:
        return CollisionResult(0, off_map)
    window = grid.occupied[i0:i1, j0:j1]
    if not window.any():
        return CollisionResult(0, off_map)
    rows, cols = np.nonzero(window)
    rows = rows + i0
    cols = cols + j0
    eps = 1e-9  # shrink the cells so that edge contact is not an overlap
    boxes = shapely.box(cols + eps, rows + eps, cols + 1 - eps, rows + 1 - eps)
    poly = shapely.Polygon(np.column_stack([cu, cv]))
    shapely.prepare(poly)
    return CollisionResult(int(np.count_nonzero(shapely.intersects(poly, boxes))), off_map)

