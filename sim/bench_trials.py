"""The benchmark's trials: the paper's 100 car-park pairs and seeded random pairs on any map."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from bridge.errors import ConfigError

if TYPE_CHECKING:
    from bridge.model.maps import OccupancyMap
    from bridge.model.vehicle import Vehicle

__all__ = ["Trial", "carpark_trials", "random_trials"]

@dataclass(frozen=True)
class Trial:
    """One start/goal pair."""

    name: str
    start: tuple[float, float, float]
    goal: tuple[float, float, float]


def carpark_trials() -> list[Trial]:
    from bridge.model.maps import parking_lot_pairs

    return [
        Trial(f"s{i}-e{j}", tuple(map(float, s)), tuple(map(float, e)))  # type: ignore[arg-type]
        for i, j, s, e in parking_lot_pairs()
    ]


def random_trials(grid: OccupancyMap, vehicle: Vehicle, n: int, seed: int, min_dist: float = 8.0) -> list[Trial]:
    """``n`` seeded random pairs whose footprints are collision-free, at least ``min_dist`` apart."""
    from sim.collision import footprint_collision

    rng = np.random.default_rng(seed)
    ox, oy, _ = grid.origin
    w, h = grid.cols * grid.resolution, grid.rows * grid.resolution
    poses: list[tuple[float, float, float]] = []
    attempts = 0
    while len(poses) < 2 * n:
        attempts += 1
        if attempts > 200_000:
            raise ConfigError(f"could not sample {n} collision-free pairs on this map")
        p = (float(ox + rng.uniform(0, w)), float(oy + rng.uniform(0, h)), float(rng.uniform(-math.pi, math.pi)))
        if footprint_collision(grid, np.asarray(vehicle.footprint), *p).collision:
            continue
        if len(poses) % 2 == 1 and math.hypot(p[0] - poses[-1][0], p[1] - poses[-1][1]) < min_dist:
            continue
        poses.append(p)
    return [Trial(f"r{k}", poses[2 * k], poses[2 * k + 1]) for k in range(n)]

