"""Synthetic reference trajectories with a known shape, shared by the follower and closed-loop tests.

:func:`crab_arc_trajectory` is a plan the follower and the lockstep loop must be able to track
(smooth speed profile, a crab direction, a slow yaw), built without the planner so a test of the
tracking does not depend on the search or the optimizer.
"""

from __future__ import annotations

import math

import numpy as np

from bridge.model.kinematics import wheel_states
from bridge.model.trajectory import Trajectory
from bridge.model.vehicle import Vehicle, load_vehicle


def crab_arc_trajectory(duration: float = 5.0, heading: float = 0.5, dt: float = 0.05,
                        vehicle: Vehicle | None = None) -> Trajectory:
    """Trapezoidal speed profile (1 m/s², 1 m/s) along a crab direction with a slow yaw.

    :param vehicle: whose wheel states the knots carry (default: the baggage carrier).
    """
    v = vehicle or load_vehicle("baggage_carrier")
    ts = np.arange(0.0, duration + 1e-9, dt)
    speed = np.clip(np.minimum(ts, duration - ts), 0.0, 1.0)
    twist = np.column_stack([speed * math.cos(heading), speed * math.sin(heading), 0.1 * speed])
    pose = np.zeros((len(ts), 3))
    for i in range(1, len(ts)):
        x, y, th = pose[i - 1]
        a, b, w = twist[i - 1]
        pose[i] = (x + (math.cos(th) * a - math.sin(th) * b) * dt, y + (math.sin(th) * a + math.cos(th) * b) * dt,
                   th + w * dt)
    ws = [wheel_states(v, *tw) for tw in twist]
    return Trajectory(
        ts, pose, twist, np.array([w.steer for w in ws]), np.array([w.speed for w in ws]),
        np.array([w.direction for w in ws]), np.zeros(len(ts), dtype=int), v.wheel_names,
    )
