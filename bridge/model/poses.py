"""Poses typed by a user: parsing ``X,Y,YAW``, checking that a robot fits there, and a default start.

Pure functions over a map and a vehicle (no I/O besides reading the map's pose file), shared by the
command-line tools in :mod:`bridge` (``caws launch --start``, ``caws goal``). They live in
:mod:`bridge` because :mod:`bridge` may import neither the planner nor the sim; the planner's own
``caws plan`` (:mod:`planner.plan_cli`) parses its poses with this ``parse_pose`` too.

The footprint check here is exact on the occupancy grid (the footprint polygon against the occupied
cells' squares): a pose it refuses can never be driven from. The planner's own check is conservative
(it inflates the footprint by up to :data:`PLANNER_MARGIN_M`), so a pose closer than that to an
obstacle may still be refused by the planner: :func:`check_pose` reports that as a warning.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bridge.errors import ConfigError, MapError
from bridge.model.maps import OccupancyMap, load_poses
from bridge.model.vehicle import Vehicle

log = logging.getLogger(__name__)

#: m, about how much the planner's footprint check inflates the footprint (planner/collision.py)
PLANNER_MARGIN_M = 0.25

Pose = tuple[float, float, float]


def parse_pose(text: str, role: str = "pose") -> Pose:
    """``"X,Y,YAW"`` (metres, metres, radians) → three finite floats.

    :raises ConfigError: not three comma-separated finite numbers (the message says which form works).
    """
    parts = [p.strip() for p in str(text).split(",")]
    if len(parts) != 3:
        raise ConfigError(f"{role} must be X,Y,YAW (metres, metres, radians), got {text!r}")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise ConfigError(f"{role} must be three numbers X,Y,YAW, got {text!r}") from None
    if not all(math.isfinite(v) for v in values):
        raise ConfigError(f"{role} {text!r} is not finite: give three finite numbers X,Y,YAW")
    return values  # type: ignore[return-value]


def format_pose(pose: Pose) -> str:
    """The ``X,Y,YAW`` text a user can paste back into ``--start=...`` / ``caws goal``."""
    return ",".join(f"{v:.3f}" for v in pose)


@dataclass(frozen=True)
class PoseCheck:
    """Where a footprint at a pose stands on a map."""

    inside: bool  #: the whole footprint lies inside the map rectangle
    hits: int  #: occupied cells the footprint overlaps (area > 0)
    hit_at: tuple[float, float] | None  #: world centre of one overlapped occupied cell
    clearance_m: float  #: m from the footprint to the nearest occupied cell or map edge (0 on a hit), capped

    @property
    def free(self) -> bool:
        return self.inside and self.hits == 0


def footprint_at(grid: OccupancyMap, vehicle: Vehicle, pose: Pose) -> np.ndarray:
    """(V, 2) footprint vertices at ``pose`` in the *map* frame (m from the grid's lower-left corner)."""
    x, y, yaw = pose
    fp = np.asarray(vehicle.footprint, dtype=float)
    c, s = math.cos(yaw), math.sin(yaw)
    wx = x + c * fp[:, 0] - s * fp[:, 1]
    wy = y + s * fp[:, 0] + c * fp[:, 1]
    u, v = grid.world_to_map(wx, wy)
    return np.column_stack([u, v])


def inspect_pose(grid: OccupancyMap, vehicle: Vehicle, pose: Pose, clearance_cap_m: float = 1.0) -> PoseCheck:
    """Exact test of the footprint at ``pose`` against the grid's occupied squares (pure)."""
    import shapely

    poly = shapely.Polygon(footprint_at(grid, vehicle, pose))
    res = grid.resolution
    rect = shapely.box(0.0, 0.0, grid.width, grid.height)
    inside = bool(rect.contains(poly))
    u0, v0, u1, v1 = poly.bounds
    pad = clearance_cap_m
    c0, c1 = max(math.floor((u0 - pad) / res), 0), min(math.floor((u1 + pad) / res), grid.cols - 1)
    r0, r1 = max(math.floor((v0 - pad) / res), 0), min(math.floor((v1 + pad) / res), grid.rows - 1)
    hits, hit_at, clearance = 0, None, clearance_cap_m
    if c0 <= c1 and r0 <= r1:
        rows, cols = np.nonzero(grid.occupied[r0:r1 + 1, c0:c1 + 1])
        rows, cols = rows + r0, cols + c0
        if rows.size:
            cells = shapely.box(cols * res, rows * res, (cols + 1) * res, (rows + 1) * res)
            overlap = shapely.area(shapely.intersection(poly, cells)) > 1e-12
            hits = int(np.count_nonzero(overlap))
            if hits:
                k = int(np.flatnonzero(overlap)[0])
                wx, wy = grid.cell_to_world(rows[k], cols[k])
                hit_at = (float(wx), float(wy))
                clearance = 0.0
            else:
                clearance = min(clearance_cap_m, float(np.min(shapely.distance(poly, cells))))
    if inside:  # the planner takes the outside of the map for an obstacle too
        clearance = min(clearance, float(rect.exterior.distance(poly)))
    return PoseCheck(inside, hits, hit_at, clearance)


def check_pose(grid: OccupancyMap, vehicle: Vehicle, pose: Pose, role: str = "pose") -> PoseCheck:
    """Refuse a pose the robot cannot stand at; warn when the planner may find it too tight.

    :raises ConfigError: the footprint leaves the map or overlaps an occupied cell (one line, with
        the map's extent or the obstacle's position).
    """
    check = inspect_pose(grid, vehicle, pose)
    where = f"{role} ({format_pose(pose)})"
    if not check.inside:
        corners = grid.world_corners()
        lo, hi = corners.min(axis=0), corners.max(axis=0)
        raise ConfigError(
            f"{where}: the {vehicle.name} footprint does not fit inside the map {Path(grid.source).name} "
            f"(x {lo[0]:.1f}…{hi[0]:.1f} m, y {lo[1]:.1f}…{hi[1]:.1f} m); pick a pose inside it"
        )
    if check.hits:
        assert check.hit_at is not None
        raise ConfigError(
            f"{where}: the {vehicle.name} footprint overlaps {check.hits} occupied cell(s) of "
            f"{Path(grid.source).name}, e.g. at ({check.hit_at[0]:.1f}, {check.hit_at[1]:.1f}); pick a free pose"
        )
    if check.clearance_m < PLANNER_MARGIN_M:
        log.warning("%s is %.2f m from an obstacle: the planner's conservative check may refuse it",
                    where, check.clearance_m)
    return check


def poses_file_for(map_path: str | Path) -> Path:
    """The ``poses.csv`` shipped beside a map YAML (the car park's start and end poses)."""
    return Path(map_path).with_name("poses.csv")


def default_start(grid: OccupancyMap, vehicle: Vehicle, map_path: str | Path) -> Pose:
    """A free start pose for ``vehicle`` on this map.

    The first ``start`` pose of the ``poses.csv`` beside the map when there is one and the robot is
    free there (the shipped car park: its start 0), else the free pose with the most clearance
    found on a coarse scan (yaw 0 and π/2, 1 m steps; the first with 2 m clearance ends it) —
    deterministic for a given map.

    :raises ConfigError: no free pose on the map at all.
    """
    pfile = poses_file_for(map_path)
    if pfile.is_file():
        try:
            starts = load_poses(pfile).get("start")
        except MapError as exc:
            log.warning("ignoring %s: %s", pfile, exc)
            starts = None
        if starts is not None and len(starts):
            pose = tuple(float(v) for v in starts[0])
            if inspect_pose(grid, vehicle, pose).free:  # type: ignore[arg-type]
                return pose  # type: ignore[return-value]
            log.warning("first start pose of %s is not free for %s: searching the map", pfile, vehicle.name)
    corners = grid.world_corners()
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    best: tuple[float, Pose] | None = None
    for y in np.arange(math.floor(lo[1]) + 0.5, hi[1], 1.0):
        for x in np.arange(math.floor(lo[0]) + 0.5, hi[0], 1.0):
            for yaw in (0.0, math.pi / 2):
                pose = (float(x), float(y), yaw)
                chk = inspect_pose(grid, vehicle, pose, clearance_cap_m=2.0)
                if chk.free and (best is None or chk.clearance_m > best[0] + 1e-9):
                    best = (chk.clearance_m, pose)
                    if chk.clearance_m >= 2.0:  # the cap: no pose can do better
                        return pose
    if best is None:
        raise ConfigError(f"no free pose for {vehicle.name} on {Path(grid.source).name}: give --start X,Y,YAW")
    return best[1]
