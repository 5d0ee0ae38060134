"""Search scenarios with known answers, every returned path checked independently of the planner
(:func:`tests.helpers.search_grids.check`: its own formulas for the wheels, the arcs and a shapely
swept collision test, no planner code)."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest

from bridge.model.maps import OccupancyMap, load_parking_lot
from bridge.model.vehicle import load_vehicle
from planner import methods
from planner.errors import (
    GoalOccupied,
    InvalidPose,
    NoPathFound,
    OutsideMap,
    PlannerCancelled,
    PlannerTimedOut,
    StartOccupied,
)
from planner.methods import vehicle_for_method
from planner.search import SearchParams, search
from tests.helpers.search_grids import CARRIER, RES, block, check, grid_array

# These tests are about the search: every method's raw search path (the optimizer has its own).
plan = functools.partial(methods.plan, optimize=False)
plan_detailed = functools.partial(methods.plan_detailed, optimize=False)


@pytest.fixture(scope="module")
def corridor() -> OccupancyMap:
    occ = grid_array(40, 6)
    block(occ, 0, 0, 40, 0.5)
    block(occ, 0, 5.5, 40, 6)
    return OccupancyMap.from_array(occ, RES)


@pytest.fixture(scope="module")
def dead_end() -> OccupancyMap:
    """A closed 8 m × 9 m pen inside a 20 m × 12 m map."""
    occ = grid_array(20, 12)
    for b in ((1, 1, 10, 1.5), (1, 10.5, 10, 11), (1, 1, 1.5, 11), (9.5, 1, 10, 11)):
        block(occ, *b)
    return OccupancyMap.from_array(occ, RES)


@pytest.fixture(scope="module")
def slot() -> OccupancyMap:
    """A lane with a 6 m parallel-parking slot between two parked blocks, against a wall."""
    occ = grid_array(30, 10)
    for b in ((0, 9.5, 30, 10), (5, 6, 11, 10), (17, 6, 23, 10), (0, 0, 30, 0.5)):
        block(occ, *b)
    return OccupancyMap.from_array(occ, RES)


@pytest.fixture(scope="module")
def room() -> OccupancyMap:
    """A 5.2 m square room: just enough for the 4.24 m rotation circle."""
    occ = grid_array(5.2, 5.2)
    for b in ((0, 0, 5.2, 0.25), (0, 4.95, 5.2, 5.2), (0, 0, 0.25, 5.2), (4.95, 0, 5.2, 5.2)):
        block(occ, *b)
    return OccupancyMap.from_array(occ, RES)


@pytest.fixture(scope="module")
def tunnel() -> OccupancyMap:
    """A 4.25 m wide vertical tunnel: the 3.62 m long carrier fits only sideways, and cannot turn."""
    occ = grid_array(20, 20)
    block(occ, 0, 6, 10 - 2.125, 20)
    block(occ, 10 + 2.125, 6, 20, 20)
    return OccupancyMap.from_array(occ, RES)


@pytest.fixture(scope="module")
def open_field() -> OccupancyMap:
    return OccupancyMap.from_array(grid_array(20, 20), RES)


def test_corridor_is_driven_straight(corridor: OccupancyMap) -> None:
    start, goal = (3.0, 3.0, 0.0), (37.0, 3.0, 0.0)
    traj = plan(corridor, start, goal, CARRIER)
    check(corridor, CARRIER, traj, start, goal)
    # 34 m at ≤ 2.5 m/s, starting and ending at rest: at least 13.6 s, and no detours.
    assert 13.6 < traj.duration < 20.0
    assert np.ptp(traj.pose[:, 1]) < 1.5  # the walls allow ±1.4 m; no weaving
    assert np.max(np.abs(traj.twist[:, 0])) == pytest.approx(CARRIER.max_wheel_speed, rel=0.02)


def test_dead_end_is_no_path_in_budget(dead_end: OccupancyMap) -> None:
    start, goal = (5.5, 6.0, 0.0), (15.0, 6.0, 0.0)
    # Obstacle heuristic: the goal's Dijkstra never reaches the pen, proof without a search.
    with pytest.raises(NoPathFound) as info:
        search(dead_end, CARRIER, start, goal)
    assert info.value.expansions == 0 and info.value.pose == goal
    # Paper heuristic: the pen's state space is exhausted, well within the budget.
    params = SearchParams(heuristic="paper", xy_resolution=1.0, n_headings=16, max_time_s=30.0)
    with pytest.raises(NoPathFound) as info:
        search(dead_end, CARRIER, start, goal, params)
    assert 0 < info.value.expansions < params.max_iterations


def test_crab_into_a_slot(slot: OccupancyMap) -> None:
    start, goal = (12.5, 3.0, 0.0), (14.0, 7.6, 0.0)  # 71.6° off the heading: C-AWS can crab it
    traj = plan(slot, start, goal, CARRIER)
    check(slot, CARRIER, traj, start, goal)
    # Sideways into the slot without turning: lateral velocity, heading kept.
    assert np.max(np.abs(traj.twist[:, 1])) > 0.5
    assert np.max(np.abs(traj.pose[:, 2])) < 0.3


def test_s_aws_cannot_crab_into_the_slot_quickly(slot: OccupancyMap) -> None:
    start, goal = (12.5, 3.0, 0.0), (14.0, 7.6, 0.0)  # 71.6° off the heading: C-AWS can crab it
    fast = plan(slot, start, goal, CARRIER).duration
    try:
        traj = plan(slot, start, goal, CARRIER, "s-aws", SearchParams(max_time_s=2.0))
    except (PlannerTimedOut, NoPathFound):
        return
    assert np.all(np.abs(traj.twist[:, 1]) < 1e-9)
    assert traj.duration > 1.5 * fast


def test_turn_in_place(room: OccupancyMap) -> None:
    start, goal = (2.6, 2.6, 0.0), (2.6, 2.6, math.pi / 2)
    traj = plan(room, start, goal, CARRIER)
    check(room, CARRIER, traj, start, goal)
    assert np.max(np.hypot(traj.pose[:, 0] - 2.6, traj.pose[:, 1] - 2.6)) < 1e-9
    assert traj.pose[-1, 2] - traj.pose[0, 2] == pytest.approx(math.pi / 2)
    # π/2 at ≤ π/3 rad/s is at least 1.5 s.
    assert traj.duration >= 1.5


@pytest.mark.parametrize(("yaw0", "yaw1"), [(3.1, -3.1), (-3.1, 3.1), (3.1, -3.1 - 2 * math.pi), (-3.14, 3.14)])
def test_wrap_near_pi_is_a_tiny_turn(open_field: OccupancyMap, yaw0: float, yaw1: float) -> None:
    start, goal = (10.0, 10.0, yaw0), (10.8, 10.3, yaw1)
    traj = plan(open_field, start, goal, CARRIER)
    check(open_field, CARRIER, traj, start, goal)
    turn = math.remainder(yaw1 - yaw0, 2 * math.pi)
    assert traj.pose[-1, 2] - traj.pose[0, 2] == pytest.approx(turn, abs=1e-9)
    assert np.max(np.abs(traj.pose[:, 2] - yaw0)) <= abs(turn) + 0.3
    assert traj.duration < 3.0


def test_omni_crabs_where_c_aws_cannot(tunnel: OccupancyMap) -> None:
    start, goal = (10.0, 3.5, 0.0), (10.0, 15.0, 0.0)
    # The tunnel (4 m on the 0.25 m grid) leaves 0.19 m either side: below the default clearance
    # floor, and priced far above what the (heading-free) heuristic expects. The plain time cost.
    omni = plan(tunnel, start, goal, CARRIER, "omni", SearchParams(clearance_weight=0.0, clearance_min=0.0))
    check(tunnel, vehicle_for_method(CARRIER, "omni"), omni, start, goal)
    moving = np.any(omni.twist != 0, axis=1)
    assert np.all(np.abs(omni.twist[moving, 0]) < 1e-9)  # pure sideways: 90° off the heading
    assert omni.duration < 7.0
    with pytest.raises((PlannerTimedOut, NoPathFound)):
        plan(tunnel, start, goal, CARRIER, "c-aws", SearchParams(max_time_s=1.5))


# --------------------------------------------------------------------------- the paper's car park


@pytest.fixture(scope="module")
def lot():
    return load_parking_lot()


@pytest.mark.parametrize(("method", "vehicle", "pair"), [
    ("c-aws", "baggage_carrier", (0, 1)),
    ("c-aws", "baggage_carrier", (3, 7)),
    ("search", "baggage_carrier", (5, 8)),
    ("omni", "baggage_carrier", (2, 3)),
    ("s-aws", "baggage_carrier", (6, 5)),
    ("c-aws", "bicycle", (7, 9)),
])
def test_car_park_paths_are_realisable_and_collision_free(lot, method: str, vehicle: str, pair: tuple) -> None:
    base = load_vehicle(vehicle)
    start, goal = tuple(lot.starts[pair[0]]), tuple(lot.ends[pair[1]])
    result = plan_detailed(lot.map, start, goal, base, method)
    traj = result.trajectory
    assert traj.method == method and traj.vehicle == base.name
    check(lot.map, result.vehicle, traj, start, goal)
    # Time cost in real units: no faster than the straight-line distance at the speed limit.
    assert traj.duration >= math.hypot(goal[0] - start[0], goal[1] - start[1]) / base.max_wheel_speed


def test_both_heuristics_find_the_same_kind_of_path(lot) -> None:
    start, goal = tuple(lot.starts[1]), tuple(lot.ends[9])
    obstacle = search(lot.map, CARRIER, start, goal)
    paper = search(lot.map, CARRIER, start, goal, SearchParams(heuristic="paper"))
    for r in (obstacle, paper):
        check(lot.map, CARRIER, r.trajectory, start, goal)
    # On the plain time cost (no clearance terms) the obstacle-aware heuristic is the better informed.
    plain = SearchParams(clearance_weight=0.0, clearance_min=0.0)
    obstacle = search(lot.map, CARRIER, start, goal, plain)
    paper = search(lot.map, CARRIER, start, goal, plain.replace(heuristic="paper"))
    assert obstacle.expansions < paper.expansions


def test_search_is_deterministic(lot) -> None:
    start, goal = tuple(lot.starts[4]), tuple(lot.ends[2])
    a = search(lot.map, CARRIER, start, goal).trajectory.to_json()
    b = search(lot.map, CARRIER, start, goal).trajectory.to_json()
    a["timing"] = b["timing"] = None
    assert a == b


def test_known_start_steering_costs_time_at_rest(open_field: OccupancyMap) -> None:
    start, goal = (5.0, 5.0, 0.0), (8.0, 8.0, 0.0)  # a 45° crab
    free = search(open_field, CARRIER, start, goal).trajectory
    set_straight = search(open_field, CARRIER, start, goal, start_steer=np.zeros(4)).trajectory
    # The wheels first turn by 45° at π/3 rad/s while standing: 0.75 s more, at the start pose.
    assert set_straight.duration == pytest.approx(free.duration + 0.75, abs=1e-6)
    np.testing.assert_array_equal(set_straight.twist[0], 0.0)
    np.testing.assert_array_equal(set_straight.pose[1], set_straight.pose[0])


# --------------------------------------------------------------------------- budgets and bad input


def test_budgets_raise_instead_of_returning_a_partial_path(lot) -> None:
    start, goal = tuple(lot.starts[0]), tuple(lot.ends[0])
    with pytest.raises(PlannerTimedOut) as info:
        search(lot.map, CARRIER, start, goal, SearchParams(max_iterations=3))
    assert info.value.budget == "iterations" and info.value.pose == goal
    with pytest.raises(PlannerTimedOut) as info:
        search(lot.map, CARRIER, start, goal, SearchParams(max_time_s=1e-6, check_every=1))
    assert info.value.budget == "time"
    with pytest.raises(PlannerCancelled):
        search(lot.map, CARRIER, start, goal, SearchParams(check_every=1), should_cancel=lambda: True)


def test_bad_endpoints_raise_typed_errors(lot) -> None:
    ok = tuple(lot.starts[0])
    with pytest.raises(OutsideMap) as info:
        search(lot.map, CARRIER, (-5.0, 3.0, 0.0), ok)
    assert info.value.role == "start" and info.value.pose == (-5.0, 3.0, 0.0)
    with pytest.raises(StartOccupied):
        search(lot.map, CARRIER, (24.5, 44.0, 0.0), ok)  # on a parked car
    with pytest.raises(GoalOccupied) as info:
        search(lot.map, CARRIER, ok, (79.5, 25.0, 0.0))  # half outside the map
    assert info.value.role == "goal"
    with pytest.raises(InvalidPose):
        search(lot.map, CARRIER, (float("nan"), 1.0, 0.0), ok)
    with pytest.raises(InvalidPose):
        search(lot.map, CARRIER, (1.0, 2.0), ok)


def test_start_equal_to_goal_is_a_trivial_trajectory(open_field: OccupancyMap) -> None:
    traj = plan(open_field, (5.0, 5.0, 1.0), (5.0, 5.0, 1.0), CARRIER)
    assert traj.n_knots == 2 and np.all(traj.twist == 0.0)
    np.testing.assert_array_equal(traj.pose[-1], (5.0, 5.0, 1.0))


def test_a_vehicle_with_no_feasible_manoeuvre_is_one_clear_error() -> None:
    """Front wheels locked at 10° ± 0.001°, rear wheels at ±0.001°: three different axle lines,
    no translation and no ICM on the grid or on a common axle line, so the search says so — it
    used to end in ``max() arg is an empty sequence``. (Rear wheels alone locked now plan: their
    axle line is sampled, planner.primitives.locked_axle_icms.)"""
    import dataclasses
    import math

    from bridge.errors import ConfigError
    from bridge.model.maps import load_map, parking_lot_map_path
    from bridge.model.vehicle import load_vehicle
    from planner.methods import plan

    carrier = load_vehicle("baggage_carrier")
    lock = math.radians(0.001)
    ten = math.radians(10.0)
    wheels = tuple(dataclasses.replace(w, steer_min=ten - lock, steer_max=ten + lock) if w.x > 0
                   else dataclasses.replace(w, steer_min=-lock, steer_max=lock) for w in carrier.wheels)
    locked = dataclasses.replace(carrier, wheels=wheels, name="rear-locked")
    grid = load_map(parking_lot_map_path())
    with pytest.raises(ConfigError, match="no manoeuvre of the search's ICM grid"):
        plan(grid, (20.0, 10.0, 0.0), (30.0, 10.0, 0.0), locked, "search")
