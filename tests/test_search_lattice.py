"""The search lattice: cells and keys against hand-computed values (planner.lattice)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bridge.model.maps import OccupancyMap
from planner.lattice import Lattice


def _lattice(width: float = 10.0, height: float = 5.0, origin: tuple[float, float, float] = (0.0, 0.0, 0.0),
             res: float = 0.5, n_headings: int = 36) -> tuple[OccupancyMap, Lattice]:
    grid = OccupancyMap.from_array(np.zeros((round(height / 0.25), round(width / 0.25)), bool), 0.25, origin)
    return grid, Lattice.for_map(grid, res, n_headings)


def test_size_covers_the_map() -> None:
    _, lat = _lattice()
    assert (lat.nx, lat.ny, lat.n_cells, lat.size) == (20, 10, 200, 7200)
    # A map that is not a whole number of cells gets one more (partial) cell per axis.
    _, lat = _lattice(width=10.25, height=5.0)
    assert (lat.nx, lat.ny) == (21, 10)


@pytest.mark.parametrize(("x", "y", "cell"), [
    (0.0, 0.0, 0), (0.49, 0.49, 0), (0.5, 0.0, 1), (1.26, 0.74, 1 * 20 + 2), (9.99, 4.99, 9 * 20 + 19),
])
def test_cells_inside(x: float, y: float, cell: int) -> None:
    _, lat = _lattice()
    c, inside = lat.cells(np.array([x]), np.array([y]))
    assert bool(inside[0]) and int(c[0]) == cell


@pytest.mark.parametrize(("x", "y"), [(-0.01, 1.0), (10.0, 1.0), (3.0, -1e-9), (3.0, 5.0)])
def test_cells_outside_are_flagged(x: float, y: float) -> None:
    _, lat = _lattice()
    c, inside = lat.cells(np.array([x]), np.array([y]))
    assert not bool(inside[0]) and int(c[0]) == 0


@pytest.mark.parametrize(("theta", "bin_"), [
    (0.0, 0), (math.pi / 2, 9), (-0.01, 35), (2 * math.pi + 0.1, 0), (-math.pi, 18), (math.radians(25), 2),
])
def test_heading_bins(theta: float, bin_: int) -> None:
    _, lat = _lattice()
    assert int(lat.heading_bins(np.array([theta]))[0]) == bin_


def test_key_combines_cell_and_heading() -> None:
    _, lat = _lattice()
    key, cell, inside = lat.keys(np.array([1.26]), np.array([0.74]), np.array([math.pi / 2]))
    assert int(key[0]) == 22 * 36 + 9 and int(cell[0]) == 22 and bool(inside[0])
    assert lat.key_of(np.array([1.26, 0.74, math.pi / 2])) == 22 * 36 + 9


def test_rotated_origin() -> None:
    # A map whose frame is turned by 90° and moved to (5, 1): world (4, 2) is map (1, 1).
    _, lat = _lattice(origin=(5.0, 1.0, math.pi / 2))
    c, inside = lat.cells(np.array([4.0 - 1e-9]), np.array([2.0 + 1e-9]))
    assert bool(inside[0]) and int(c[0]) == 2 * 20 + 2
    assert lat.key_of(np.array([4.0 - 1e-9, 2.0 + 1e-9, 0.0])) == (2 * 20 + 2) * 36


def test_key_of_agrees_with_the_batch_keys() -> None:
    _, lat = _lattice(origin=(0.3, -0.2, 0.0))
    rng = np.random.default_rng(4)
    poses = np.column_stack([rng.uniform(0.3, 10.2, 500), rng.uniform(-0.2, 4.7, 500), rng.uniform(-10, 10, 500)])
    keys, _, inside = lat.keys(poses[:, 0], poses[:, 1], poses[:, 2])
    assert inside.all()
    assert [lat.key_of(p) for p in poses] == keys.tolist()


def test_key_of_clamps_a_rounding_error_outside() -> None:
    _, lat = _lattice()
    assert lat.key_of(np.array([10.0, 5.0, 0.0])) == (9 * 20 + 19) * 36


def test_centres() -> None:
    grid, lat = _lattice(origin=(1.0, 2.0, 0.0))
    x, y = lat.centres(grid)
    assert x.shape == y.shape == (200,)
    assert (x[0], y[0]) == (1.25, 2.25)
    assert (x[21], y[21]) == (1.75, 2.75)  # cell (ix 1, iy 1)
    c, inside = lat.cells(x, y)
    assert inside.all() and c.tolist() == list(range(200))
