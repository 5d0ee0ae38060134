"""Search-test helpers: hand-built occupancy grids and checks of a returned path that re-derive
everything from the emitted knots with their own formulas (no planner code): wheel contact
velocities from the twist and the wheel positions, steering angles against the limits given the
D_w flags, pose integration along constant-twist arcs, and a swept collision test with shapely
polygons against the occupied cells' boxes at 5 cm of point travel.

Shared by tests/test_search*.py (tests import helpers, never each other).
"""

from __future__ import annotations

import math

import numpy as np
from shapely import Polygon, box, intersects, prepare
from shapely.affinity import rotate, translate
from shapely.ops import unary_union

from bridge.model.maps import OccupancyMap
from bridge.model.trajectory import Trajectory
from bridge.model.vehicle import Vehicle, load_vehicle

RES = 0.25
CARRIER = load_vehicle("baggage_carrier")


# --------------------------------------------------------------------------- independent checks


def arc_pose(pose: np.ndarray, twist: np.ndarray, dt: float) -> np.ndarray:
    """Pose after driving the body twist for dt (closed form, written independently)."""
    x, y, th = pose
    vx, vy, wz = twist * dt
    if abs(wz) < 1e-12:
        dx, dy = vx, vy
    else:
        dx = (math.sin(wz) * vx - (1 - math.cos(wz)) * vy) / wz
        dy = ((1 - math.cos(wz)) * vx + math.sin(wz) * vy) / wz
    c, s = math.cos(th), math.sin(th)
    return np.array([x + c * dx - s * dy, y + s * dx + c * dy, th + wz])


def assert_realisable(traj: Trajectory, vehicle: Vehicle, start: tuple, goal: tuple) -> None:
    """Every step is drivable: wheel angles inside the limits given the flags, speeds within limits,
    poses consistent with twist·dt, phases are zero-speed keyframes, exact start and goal."""
    np.testing.assert_array_equal(traj.pose[0], np.asarray(start, dtype=float))
    assert traj.pose[-1, 0] == goal[0] and traj.pose[-1, 1] == goal[1]
    assert math.isclose(math.remainder(traj.pose[-1, 2] - goal[2], 2 * math.pi), 0.0, abs_tol=1e-12)
    np.testing.assert_array_equal(traj.twist[-1], 0.0)
    np.testing.assert_array_equal(traj.speed[-1], 0.0)
    assert np.all(np.diff(traj.t) > 0)
    lo, hi = vehicle.steer_limits[:, 0], vehicle.steer_limits[:, 1]
    pos = vehicle.positions
    dt = np.diff(traj.t)
    for k in range(traj.n_knots - 1):
        vx, vy, wz = traj.twist[k]
        # Wheel contact velocity from the rigid-body model, and the commanded wheel state.
        vwx = vx - wz * pos[:, 1]
        vwy = vy + wz * pos[:, 0]
        cmd_x = traj.speed[k] * np.cos(traj.steer[k])
        cmd_y = traj.speed[k] * np.sin(traj.steer[k])
        np.testing.assert_allclose(cmd_x, vwx, atol=1e-7, err_msg=f"knot {k}")
        np.testing.assert_allclose(cmd_y, vwy, atol=1e-7, err_msg=f"knot {k}")
        assert np.all(traj.steer[k] >= lo - 1e-9) and np.all(traj.steer[k] <= hi + 1e-9), f"knot {k}"
        assert np.all(np.abs(traj.speed[k]) <= vehicle.max_wheel_speed + 1e-9), f"knot {k}"
        assert abs(wz) <= vehicle.max_yaw_rate + 1e-9
        moving = np.abs(traj.speed[k]) > 1e-9
        # D_w: the sign of the signed speed along the steering angle.
        assert np.all(np.sign(traj.speed[k][moving]) == traj.direction[k][moving]), f"knot {k}"
        if vehicle.symmetric:
            assert abs(vy) < 1e-9
        # Constant twist over the step: the next pose follows exactly.
        np.testing.assert_allclose(arc_pose(traj.pose[k], traj.twist[k], dt[k]), traj.pose[k + 1], atol=1e-6)
    # Phases: a change of M happens between two knots at the same pose, the first at rest.
    for k in np.flatnonzero(np.diff(traj.phase) != 0):
        assert traj.phase[k + 1] == traj.phase[k] + 1
        np.testing.assert_array_equal(traj.twist[k], 0.0)
        np.testing.assert_allclose(traj.pose[k + 1], traj.pose[k], atol=1e-12)
    # Within a phase no moving wheel flips its direction (that would need a stop).
    for m in np.unique(traj.phase):
        idx = np.flatnonzero((traj.phase == m) & np.any(traj.twist != 0, axis=1))
        for w in range(vehicle.n_wheels):
            d = traj.direction[idx, w][np.abs(traj.speed[idx, w]) > 1e-9]
            assert d.size == 0 or np.all(d == d[0]), f"phase {m} wheel {w} flips"
    # Acceleration and steering rate: the change into each moving step fits within that step.
    for k in range(1, traj.n_knots - 1):
        if not np.any(traj.twist[k]) or not np.any(traj.twist[k - 1]) or traj.phase[k] != traj.phase[k - 1]:
            continue
        dv = np.abs(traj.speed[k] - traj.speed[k - 1])
        assert np.all(dv <= vehicle.max_wheel_accel * dt[k] * (1 + 1e-6) + 1e-9), f"knot {k}"
        rolling = (np.abs(traj.speed[k]) > 1e-9) & (np.abs(traj.speed[k - 1]) > 1e-9)
        dd = traj.steer[k] - traj.steer[k - 1]
        # A servo that turns all the way round (range ≥ 2π) takes the short way across ±π.
        continuous = (hi - lo) >= 2 * math.pi - 1e-9
        dd = np.abs(np.where(continuous, np.remainder(dd + math.pi, 2 * math.pi) - math.pi, dd))[rolling]
        assert np.all(dd <= vehicle.max_steer_rate * dt[k] * (1 + 1e-6) + 1e-9), f"knot {k}"


def assert_collision_free(traj: Trajectory, vehicle: Vehicle, grid: OccupancyMap, step: float = 0.05) -> None:
    """Shapely: the footprint swept along every step (≤ 5 cm of travel of any point between samples)
    never intersects an occupied cell's box or leaves the map."""
    res = grid.resolution
    assert grid.origin == (0.0, 0.0, 0.0)
    rows, cols = np.nonzero(grid.occupied)
    blocked = unary_union([box(c * res, r * res, (c + 1) * res, (r + 1) * res) for r, c in zip(rows, cols, strict=True)]
                          + [box(-1e3, -1e3, grid.width + 1e3, grid.height + 1e3).difference(
                              box(0, 0, grid.width, grid.height))])
    prepare(blocked)
    fp = Polygon(vehicle.footprint)
    far = max(math.hypot(*p) for p in vehicle.footprint)
    dt = np.diff(traj.t)
    polys = []
    for k in range(traj.n_knots - 1):
        vx, vy, wz = traj.twist[k] * dt[k]
        travel = abs(wz) * (far + math.hypot(vx, vy) / max(abs(wz), 1e-9)) if abs(wz) > 1e-9 else math.hypot(vx, vy)
        n = max(1, math.ceil(travel / step))
        for s in np.linspace(0.0, 1.0, n + 1):
            x, y, th = arc_pose(traj.pose[k], traj.twist[k], dt[k] * s)
            polys.append(translate(rotate(fp, th, origin=(0, 0), use_radians=True), x, y))
    hits = intersects(np.array(polys, dtype=object), blocked)
    assert not hits.any(), f"{int(hits.sum())} swept footprints touch an obstacle"


def check(grid: OccupancyMap, vehicle: Vehicle, traj: Trajectory, start: tuple, goal: tuple) -> None:
    assert_realisable(traj, vehicle, start, goal)
    assert_collision_free(traj, vehicle, grid)


# --------------------------------------------------------------------------- hand-built grids


def grid_array(width: float, height: float) -> np.ndarray:
    return np.zeros((round(height / RES), round(width / RES)), dtype=bool)


def block(occ: np.ndarray, x0: float, y0: float, x1: float, y1: float) -> None:
    occ[round(y0 / RES):round(y1 / RES), round(x0 / RES):round(x1 / RES)] = True

