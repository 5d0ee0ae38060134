"""The cost-aware search: a soft clearance penalty and a hard clearance floor (away from the start and
goal), checked with independent shapely distances on maps with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest
from shapely import Polygon, box, distance
from shapely.affinity import rotate, translate
from shapely.ops import unary_union

from bridge.errors import ConfigError
from bridge.model.maps import OccupancyMap, load_parking_lot
from bridge.model.se2 import compose, se2_exp
from bridge.model.trajectory import Trajectory
from planner.collision import FootprintChecker
from planner.heuristics import ObstacleHeuristic
from planner.search import SearchParams, search
from tests.helpers.search_grids import CARRIER, RES, arc_pose, block, check, grid_array

PLAIN = SearchParams(clearance_weight=0.0, clearance_min=0.0)  #: the search without clearance terms


def _blocked(grid: OccupancyMap):
    res = grid.resolution
    rows, cols = np.nonzero(grid.occupied)
    cells = [box(c * res, r * res, (c + 1) * res, (r + 1) * res) for r, c in zip(rows, cols, strict=True)]
    outside = box(-1e3, -1e3, grid.width + 1e3, grid.height + 1e3).difference(box(0, 0, grid.width, grid.height))
    return unary_union([*cells, outside])


def clearances(traj: Trajectory, grid: OccupancyMap, step: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Sample poses (S, 3) along the path (≤ 5 cm of point travel apart) and the exact distance (m)
    from the footprint at each to the blocked cells or the outside."""
    fp = Polygon(CARRIER.footprint)
    far = max(math.hypot(*p) for p in CARRIER.footprint)
    dt = np.diff(traj.t)
    poses = [traj.pose[-1]]
    for k in range(traj.n_knots - 1):
        vx, vy, wz = traj.twist[k] * dt[k]
        n = max(1, math.ceil((abs(wz) * far + math.hypot(vx, vy)) / step))
        poses += [arc_pose(traj.pose[k], traj.twist[k], dt[k] * s) for s in np.linspace(0.0, 1.0, n, endpoint=False)]
    p = np.array(poses)
    polys = [translate(rotate(fp, th, origin=(0, 0), use_radians=True), x, y) for x, y, th in p]
    return p, distance(np.array(polys, dtype=object), _blocked(grid))


def outside_zones(poses: np.ndarray, start: tuple, goal: tuple, zone: float) -> np.ndarray:
    return ((np.hypot(poses[:, 0] - start[0], poses[:, 1] - start[1]) > zone)
            & (np.hypot(poses[:, 0] - goal[0], poses[:, 1] - goal[1]) > zone))


@pytest.fixture(scope="module")
def corridor() -> OccupancyMap:
    """40 m × 5 m of free lane between two walls."""
    occ = grid_array(40, 6)
    block(occ, 0, 0, 40, 0.5)
    block(occ, 0, 5.5, 40, 6)
    return OccupancyMap.from_array(occ, RES)


BAY = 2.5  #: m, bay width: 0.15 m either side of the 2.2 m wide carrier


@pytest.fixture(scope="module")
def bays() -> OccupancyMap:
    """A lane (y 0.5..8) below a row of parked blocks with two 2.5 m × 4 m perpendicular bays."""
    occ = grid_array(30, 14)
    block(occ, 0, 0, 30, 0.5)
    for x0, x1 in ((0, 6), (6 + BAY, 20), (20 + BAY, 30)):
        block(occ, x0, 8, x1, 14)
    for x0 in (6, 20):
        block(occ, x0, 12, x0 + BAY, 14)
    return OccupancyMap.from_array(occ, RES)


@pytest.fixture(scope="module")
def gates() -> OccupancyMap:
    """A wall across a 30 m × 20 m hall with a narrow gate on the straight line (2.7 m: 0.25 m either
    side of the carrier) and a wide one (6 m) 6 m to the side."""
    occ = grid_array(30, 20)
    for y0, y1 in ((0, 6.65), (9.35, 12), (18, 20)):
        block(occ, 14.5, y0, 15.5, y1)
    return OccupancyMap.from_array(occ, RES)


def test_corridor_path_keeps_the_desired_clearance(corridor: OccupancyMap) -> None:
    # Start and goal 0.3 m from the lower wall: the fastest path hugs it, the lane's middle has 1.4 m.
    start, goal = (3.0, 1.9, 0.0), (37.0, 1.9, 0.0)
    params = SearchParams()
    hugging = search(corridor, CARRIER, start, goal, PLAIN).trajectory
    kept = search(corridor, CARRIER, start, goal, params).trajectory
    for traj in (hugging, kept):
        check(corridor, CARRIER, traj, start, goal)
    p, clr = clearances(hugging, corridor)
    assert clr[outside_zones(p, start, goal, params.clearance_zone)].min() < 0.35
    p, clr = clearances(kept, corridor)
    mid = outside_zones(p, start, goal, params.clearance_zone)
    assert clr[mid].min() >= 0.8 * params.clearance_desired
    assert np.median(clr[mid]) >= params.clearance_desired
    assert clr.min() >= 0.29  # the endpoints' own 0.3 m
    assert kept.duration < 1.1 * hugging.duration  # moving away from the wall costs little time


@pytest.mark.parametrize(("route", "start", "goal"), [
    ("out of a bay", (6 + BAY / 2, 10.0, -math.pi / 2), (15.0, 4.0, 0.0)),
    ("into a bay", (15.0, 4.0, 0.0), (20 + BAY / 2, 10.0, math.pi / 2)),
    ("bay to bay", (6 + BAY / 2, 10.0, -math.pi / 2), (20 + BAY / 2, 10.0, math.pi / 2)),
])
def test_tight_slots_stay_plannable(bays: OccupancyMap, route: str, start: tuple, goal: tuple) -> None:
    # The bays leave 0.15 m, less than the floor: it is waived near the start and the goal only.
    params = SearchParams()
    assert params.clearance_min > 0.15
    traj = search(bays, CARRIER, start, goal, params).trajectory
    check(bays, CARRIER, traj, start, goal)
    p, clr = clearances(traj, bays)
    assert clr.min() < params.clearance_min  # it did have to be in the bay
    assert clr[outside_zones(p, start, goal, params.clearance_zone)].min() >= params.clearance_min - 0.02


def test_clearance_floor_takes_the_wide_gate(gates: OccupancyMap) -> None:
    start, goal = (5.0, 8.0, 0.0), (25.0, 8.0, 0.0)
    narrow = search(gates, CARRIER, start, goal, PLAIN).trajectory
    wide = search(gates, CARRIER, start, goal, SearchParams(clearance_min=0.3)).trajectory
    for traj in (narrow, wide):
        check(gates, CARRIER, traj, start, goal)
    gate = np.abs(narrow.pose[:, 0] - 15.0) < 0.6
    assert np.all(np.abs(narrow.pose[gate, 1] - 8.0) < 0.3)  # straight through the narrow gate
    p, clr = clearances(wide, gates)
    assert clr.min() >= 0.3 - 0.02  # (the 0.3 m floor; start and goal have more than 4 m)
    assert np.any((np.abs(p[:, 0] - 15.0) < 0.5) & (p[:, 1] > 12.0))  # through the wide gate


def test_car_park_path_keeps_the_floor() -> None:
    lot = load_parking_lot()
    params = SearchParams()
    start, goal = tuple(lot.starts[0]), tuple(lot.ends[0])  # its plain path clips a car in closed loop
    traj = search(lot.map, CARRIER, start, goal, params).trajectory
    check(lot.map, CARRIER, traj, start, goal)
    _, clr = clearances(traj, lot.map)
    assert clr.min() >= params.clearance_min - 0.02


def test_clearance_estimates_match_exact_distances() -> None:
    lot = load_parking_lot()
    field = lot.map.distance_field(0.1)
    checker = FootprintChecker.build(field, CARRIER.footprint, 0.4)
    blocked = _blocked(lot.map)
    fp = Polygon(CARRIER.footprint)
    rng = np.random.default_rng(7)
    poses = np.column_stack([rng.uniform(0, 80, 600), rng.uniform(0, 50, 600), rng.uniform(-4, 4, 600)])
    poses = poses[checker.poses_free(poses)]
    exact = distance(np.array([translate(rotate(fp, th, origin=(0, 0), use_radians=True), x, y)
                               for x, y, th in poses], dtype=object), blocked)
    est = checker.clearance(poses)
    half_gap = 0.5 * float(np.max(np.hypot(*np.diff(np.vstack([checker.outline, checker.outline[:1]]), axis=0).T)))
    assert np.all(est <= np.hypot(exact, half_gap) + 0.01)  # outline sampling: the gap between points
    # The field's lower bound: the nearest lattice value (at most h/√2 below the point's distance)
    # less the offset to that lattice point (≤ h/√2).
    assert np.all(est >= exact - field.spacing * math.sqrt(2) - 1e-9)
    capped = checker.clearance(poses, cap=0.5)
    np.testing.assert_allclose(capped, np.minimum(est, 0.5), atol=1e-12)
    # The combined swept test decides exactly as the plain one.
    for k in range(60):
        zeta = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-0.8, 0.8)])
        start = poses[k]
        free = checker.sweep_free(start, zeta, 0.3)
        clr = checker.sweep_clearance(start, zeta, 0.3, cap=0.5)
        assert (clr is not None) == free
        if clr is not None:
            rel, _ = checker.sweep_samples(zeta, 0.3)
            np.testing.assert_allclose(clr, checker.clearance(compose(start[None], rel), cap=0.5), atol=1e-12)
    # A floor rejects a free sweep that comes too close.
    start = np.array([23.0, 8.65, 0.0])
    spin = np.array([0.0, 0.0, math.pi / 2])
    assert checker.sweep_free(start, spin, 0.3)
    assert checker.sweep_clearance(start, spin, 0.3, cap=0.5, floor=lambda p: np.full(len(p), 0.3)) is None
    assert compose(start, se2_exp(spin)).shape == (3,)


def test_cost_aware_heuristic(corridor: OccupancyMap) -> None:
    goal = np.array([37.0, 3.0, 0.0])
    plain = ObstacleHeuristic.build(corridor, CARRIER, goal, resolution=0.5, field_spacing=0.1)
    aware = ObstacleHeuristic.build(corridor, CARRIER, goal, resolution=0.5, field_spacing=0.1,
                                    clearance_desired=0.75, clearance_weight=4.0)
    x, y = np.array([5.0, 5.0]), np.array([3.0, 1.7])  # the lane's middle, 0.1 m from the wall
    np.testing.assert_array_equal(aware.distance(x, y), plain.distance(x, y))
    assert aware.cost_distance(x, y)[0] == pytest.approx(plain.distance(x, y)[0], abs=0.3)
    assert aware.cost_distance(x, y)[1] > plain.distance(x, y)[1] + 0.3
    assert np.all(aware(np.column_stack([x, y, [0.0, 0.0]])) >= plain(np.column_stack([x, y, [0.0, 0.0]])))


@pytest.mark.parametrize("change", [{"clearance_weight": -1.0}, {"clearance_min": -0.1},
                                    {"clearance_desired": 0.0}, {"clearance_zone": -1.0},
                                    {"shot_penalty_slack": -1.0}])
def test_clearance_params_are_validated(change: dict) -> None:
    with pytest.raises(ConfigError):
        SearchParams(**change)
