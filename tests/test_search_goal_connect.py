"""The goal connector (when to shoot, which shot to take) and the expansion helpers it shares with
the search (planner.goal_connect, planner.expansion), on hand-built grids."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bridge.model.maps import OccupancyMap
from bridge.model.se2 import compose, relative, se2_exp
from planner.clearance import ClearancePolicy
from planner.collision import FootprintChecker
from planner.expansion import EdgeModel, WheelState, split_segment, successor_poses, time_segments
from planner.goal_connect import GoalConnector, ShotRules
from planner.heuristics import PaperHeuristic
from planner.primitives import min_turn_radius
from tests.helpers.search_grids import CARRIER, RES, block, grid_array

RULES = ShotRules(max_distance=25.0, interval=2.0, cost_ratio=2.0, cost_slack=3.0, penalty_slack=1.0, candidates=6,
                  sight_slack=1.0, sweep_step=0.3, max_arc=1.0, yaw_max=math.pi / 4)
AT_REST = WheelState(np.full(CARRIER.n_wheels, np.nan), np.zeros(CARRIER.n_wheels, np.int8),
                     np.zeros(CARRIER.n_wheels + 1), moving=False)


class _Distance:
    """A heuristic stub: a fixed obstacle-aware distance, 0 s of cost."""

    def __init__(self, d: float) -> None:
        self.d = d

    def __call__(self, poses: np.ndarray) -> np.ndarray:
        return np.zeros(len(poses))

    def distance(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return np.full(np.shape(x), self.d)


def _connector(heur, obstacle_aware: bool, grid: OccupancyMap | None = None, goal=(10.0, 0.0, 0.0),
               rules: ShotRules = RULES) -> GoalConnector:
    checker = None if grid is None else FootprintChecker.build(grid.distance_field(0.1), CARRIER.footprint, 0.4)
    policy = ClearancePolicy(1.0, 0.0, 0.0, 4.0, (0.0, 0.0), (goal[0], goal[1]), CARRIER.max_wheel_speed)
    return GoalConnector(CARRIER, np.array(goal, dtype=float), heur, obstacle_aware, checker, EdgeModel(CARRIER),
                         policy, min_turn_radius(CARRIER) * 1.25, rules)


def test_due_every_distance_over_interval_expansions() -> None:
    gc = _connector(_Distance(10.0), obstacle_aware=False)
    pose = np.array([0.0, 0.0, 0.0])  # 10 m away: every ceil(10 / 2) = 5 expansions
    assert [e for e in range(1, 13) if gc.due(e, pose)] == [1, 6, 11]
    assert gc.attempts == 3
    assert not gc.due(100, np.array([-16.0, 0.0, 0.0]))  # 26 m > 25 m: never


def test_due_needs_an_open_way_with_the_obstacle_heuristic() -> None:
    pose = np.array([0.0, 0.0, 0.0])
    assert not _connector(_Distance(20.0), obstacle_aware=True).due(1, pose)  # > 1.05 · 10 + 1
    assert _connector(_Distance(11.4), obstacle_aware=True).due(1, pose)
    assert _connector(_Distance(20.0), obstacle_aware=False).due(1, pose)  # the paper heuristic: no test


@pytest.fixture(scope="module")
def open_map() -> OccupancyMap:
    return OccupancyMap.from_array(grid_array(30, 20), RES)


def _paper(goal) -> PaperHeuristic:
    return PaperHeuristic(np.asarray(goal, dtype=float), CARRIER.max_wheel_speed, CARRIER.max_yaw_rate)


def test_connect_ends_exactly_on_the_goal_at_rest(open_map: OccupancyMap) -> None:
    goal = (14.0, 11.0, 0.5)
    pose = np.array([8.0, 9.0, 0.2])
    gc = _connector(_paper(goal), False, open_map, goal)
    found = gc.connect(pose, AT_REST, 0)
    assert found is not None
    edges, kind = found
    assert kind in ("arc", "rtr", "dubins")
    p = pose
    for e in edges:
        p = compose(p, se2_exp(e.zeta))
        assert math.hypot(e.zeta[0], e.zeta[1]) <= 1.0 + 1e-9 and abs(e.zeta[2]) <= math.pi / 4 + 1e-9
    err = relative(p, np.array(goal))
    assert math.hypot(err[0], err[1]) < 1e-6 and abs(err[2]) < 1e-6
    # The last edge ends at rest: its wheels decelerate to 0 within it.
    last = edges[-1]
    assert np.all(np.abs(last.rate[:-1]) <= CARRIER.max_wheel_accel * last.dt * (1 + 1e-9))
    # No connection is faster than driving the straight distance at top speed.
    total = sum(e.dt + e.wait for e in edges)
    assert total >= math.hypot(6.0, 2.0) / CARRIER.max_wheel_speed


def test_connect_refuses_a_shot_beyond_the_bound(open_map: OccupancyMap) -> None:
    goal = (14.0, 11.0, 0.5)
    strict = ShotRules(25.0, 2.0, cost_ratio=0.5, cost_slack=0.0, penalty_slack=1.0, candidates=6, sight_slack=1.0,
                       sweep_step=0.3, max_arc=1.0, yaw_max=math.pi / 4)
    gc = _connector(_paper(goal), False, open_map, goal, strict)
    assert gc.connect(np.array([8.0, 9.0, 0.2]), AT_REST, 0) is None


def test_connect_refuses_a_blocked_shot() -> None:
    occ = grid_array(30, 20)
    block(occ, 10.5, 0, 11.5, 20)  # a wall across the map between pose and goal
    grid = OccupancyMap.from_array(occ, RES)
    goal = (16.0, 10.0, 0.0)
    assert _connector(_paper(goal), False, grid, goal).connect(np.array([5.0, 10.0, 0.0]), AT_REST, 0) is None


def test_successor_poses_closed_form() -> None:
    ends = (np.array([1.0, 0.0, 2.0]), np.array([0.0, 1.0, 0.5]), np.array([0.0, 0.3, -math.pi]))
    x, y, th = successor_poses(np.array([1.0, 2.0, math.pi / 2]), ends)
    np.testing.assert_allclose(x, [1.0, 0.0, 0.5], atol=1e-15)
    np.testing.assert_allclose(y, [3.0, 2.0, 4.0], atol=1e-15)
    np.testing.assert_allclose(th, [math.pi / 2, math.pi / 2 + 0.3, -math.pi / 2], atol=1e-15)


def test_split_segment() -> None:
    parts = split_segment(np.array([2.5, 0.0, 0.0]), 1.0, math.pi / 4)
    assert len(parts) == 3
    np.testing.assert_allclose(parts[0], [2.5 / 3, 0.0, 0.0])
    assert len(split_segment(np.array([0.0, 0.0, math.pi]), 1.0, math.pi / 4)) == 4  # yaw-limited
    assert len(split_segment(np.array([1.0, 0.0, 0.0]), 1.0, math.pi / 4)) == 1  # exactly one primitive long


def test_time_segments_from_rest_to_rest() -> None:
    timed = time_segments(EdgeModel(CARRIER), CARRIER, AT_REST, 0, [np.array([3.0, 0.0, 0.0])], 1.0, math.pi / 4)
    assert timed is not None
    total, edges = timed
    assert len(edges) == 3 and all(e.phase == 0 for e in edges)
    assert total == pytest.approx(sum(e.dt + e.wait for e in edges))
    v = [float(e.rate[0]) for e in edges]
    assert v[0] <= CARRIER.max_wheel_accel * edges[0].dt * (1 + 1e-9)  # from rest
    assert v[-1] <= CARRIER.max_wheel_accel * edges[-1].dt * (1 + 1e-9)  # to rest
    assert max(v) <= CARRIER.max_wheel_speed + 1e-9
    # A crab straight sideways needs 90° and the carrier's wheels stop at ±75°: no timing.
    assert CARRIER.steer_limits[:, 1].max() < math.pi / 2
    assert time_segments(EdgeModel(CARRIER), CARRIER, AT_REST, 0, [np.array([0.0, 3.0, 0.0])], 1.0,
                         math.pi / 4) is None
