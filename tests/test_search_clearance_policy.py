"""The clearance policy's rules with hand-computed values (planner.clearance); the search-level
behaviour (paths keeping their distance) is in test_search_clearance.py."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bridge.model.maps import OccupancyMap
from planner.clearance import ClearancePolicy
from planner.collision import FootprintChecker
from tests.helpers.search_grids import CARRIER, RES, block, grid_array


def _policy(desired: float = 1.0, weight: float = 4.0, minimum: float = 0.2, zone: float = 4.0) -> ClearancePolicy:
    return ClearancePolicy(desired, weight, minimum, zone, start_xy=(0.0, 0.0), goal_xy=(20.0, 0.0), max_speed=2.0)


class _FixedClearance:
    """A checker stub whose footprint clearance is a given function of the pose."""

    def __init__(self, fn) -> None:
        self.fn = fn

    def clearance(self, poses: np.ndarray, cap: float = math.inf) -> np.ndarray:
        return np.minimum(np.array([self.fn(p) for p in np.atleast_2d(poses)]), cap)


def test_cap_and_rate() -> None:
    assert _policy().cap == 1.0
    assert _policy(weight=0.0).cap == 0.2  # no penalty: only the floor needs estimates
    assert _policy(weight=0.0, minimum=0.0).cap == 0.0  # the plain time-cost search
    assert _policy().penalty_per_m == 2.0  # w / v_max


@pytest.mark.parametrize(("c", "phi"), [(-0.3, 1.0), (0.0, 1.0), (0.25, 0.5625), (0.5, 0.25), (1.0, 0.0), (3.0, 0.0)])
def test_shortfall(c: float, phi: float) -> None:
    assert float(_policy().shortfall(c)) == pytest.approx(phi, abs=1e-15)


def test_floor_is_lifted_near_the_start_and_the_goal() -> None:
    pol = _policy()
    poses = np.array([[3.9, 0.0, 0.0], [0.0, 4.1, 0.0], [10.0, 0.0, 1.0], [17.0, 0.0, 0.0], [16.0, 0.1, 0.0]])
    np.testing.assert_array_equal(pol.floor_at(poses), [-np.inf, 0.2, 0.2, -np.inf, 0.2])
    assert pol.floor is not None and _policy(minimum=0.0).floor is None


def test_successors_penalty_is_the_trapezoid_rule() -> None:
    # Parent at 0.5 m (φ = 0.25), children at 0.0 / 0.5 / 2.0 m; 1 m of travel each, 2 s/m at zero
    # clearance: extra cost 0.5 · 2 · 1 · (0.25 + φ_child).
    pol = _policy(minimum=0.0)
    clr = {10.0: 0.0, 11.0: 0.5, 12.0: 2.0}
    checker = _FixedClearance(lambda p: clr[float(p[0])])
    x = np.array([10.0, 11.0, 12.0])
    g, c, keep = pol.successors(checker, x, np.full(3, 5.0), np.zeros(3), np.full(3, 3.0), np.ones(3), 0.5,
                                best_g=np.full(4, np.inf), keys=np.array([0, 1, 2]))
    np.testing.assert_allclose(g, [3.0 + 1.25, 3.0 + 0.5, 3.0 + 0.25])
    np.testing.assert_array_equal(c, [0.0, 0.5, 1.0])  # capped at c_des
    assert keep.tolist() == [True, True, True]
    # A successor the penalty makes no cheaper than its cell's best is dropped.
    _, _, keep = pol.successors(checker, x, np.full(3, 5.0), np.zeros(3), np.full(3, 3.0), np.ones(3), 0.5,
                                best_g=np.array([4.0, 9.0, 9.0]), keys=np.array([0, 1, 2]))
    assert keep.tolist() == [False, True, True]


def test_successors_floor_drops_close_ones_outside_the_zones() -> None:
    pol = _policy(weight=0.0)
    checker = _FixedClearance(lambda p: 0.1)
    x = np.array([2.0, 10.0, 19.0])  # start zone, open road, goal zone
    g, _, keep = pol.successors(checker, x, np.zeros(3), np.zeros(3), np.ones(3), np.ones(3), 0.1,
                                best_g=np.full(3, np.inf), keys=np.arange(3))
    assert keep.tolist() == [True, False, True]
    np.testing.assert_array_equal(g, [1.0, 1.0, 1.0])  # no penalty without a weight


@pytest.fixture(scope="module")
def wall() -> tuple[OccupancyMap, FootprintChecker]:
    occ = grid_array(30, 10)
    block(occ, 0, 0, 30, 0.5)  # a wall along y ∈ [0, 0.5]
    grid = OccupancyMap.from_array(occ, RES)
    return grid, FootprintChecker.build(grid.distance_field(0.1), CARRIER.footprint, 0.4)


def _half_width() -> float:
    return max(abs(y) for _, y in CARRIER.footprint)


def test_path_penalty_along_a_wall(wall) -> None:
    _, checker = wall
    pol = ClearancePolicy(1.0, 4.0, 0.2, 0.0, (-50.0, -50.0), (-50.0, -50.0), CARRIER.max_wheel_speed)
    seg = (np.array([10.0, 0.0, 0.0]),)
    # 0.5 m from the wall: φ = 0.25 on the whole 10 m, penalty 4/v_max · 10 · 0.25 (estimates to ~field spacing).
    y_half = 0.5 + _half_width() + 0.5
    pen = pol.path_penalty(checker, np.array([5.0, y_half, 0.0]), seg, 0.3)
    assert pen == pytest.approx(4.0 / CARRIER.max_wheel_speed * 10.0 * 0.25, rel=0.25)
    # 3 m away: no penalty; 0.1 m away: below the 0.2 m floor, rejected.
    assert pol.path_penalty(checker, np.array([5.0, 0.5 + _half_width() + 3.0, 0.0]), seg, 0.3) == 0.0
    assert pol.path_penalty(checker, np.array([5.0, 0.5 + _half_width() + 0.1, 0.0]), seg, 0.3) is None


def test_edge_ok_with_and_without_floor(wall) -> None:
    _, checker = wall
    zeta = np.array([1.0, 0.0, 0.0])
    end = lambda p: p + zeta  # noqa: E731 - a translation along x from heading 0
    samples = checker.sweep_samples(zeta, 0.3)
    # 0.6 m from the wall (free, also with the checker's conservative margins), 2.5 m, and overlapping.
    close = np.array([5.0, 0.5 + _half_width() + 0.6, 0.0])
    far = np.array([5.0, 0.5 + _half_width() + 2.5, 0.0])
    inside = np.array([5.0, _half_width() - 0.2, 0.0])
    floored = _policy(desired=1.5, minimum=1.0, weight=0.0)
    plain = _policy(minimum=0.0, weight=0.0)
    assert plain.edge_ok(checker, close, end(close), zeta, 0.3, samples, verified=False)
    assert not floored.edge_ok(checker, close, end(close), zeta, 0.3, samples, verified=False)
    assert floored.edge_ok(checker, far, end(far), zeta, 0.3, samples, verified=False)
    assert not plain.edge_ok(checker, inside, end(inside), zeta, 0.3, samples, verified=False)
