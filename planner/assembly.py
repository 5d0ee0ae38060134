"""Path assembly: the search's timed edges turned into a :class:`bridge.model.trajectory.Trajectory`.

Kept apart from the search loop because it is the contract with the optimizer and the follower (see
:mod:`planner.search`'s docstring, "Output"): knot k holds the pose, the twist driven from knot k to
k+1 (``pose[k+1] = pose[k] ∘ exp(twist[k]·dt[k])``), the wheels' angles, signed speeds, D_w flags
and the phase; a phase change is two knots at the same pose; the first knot is the start exactly,
the last the goal exactly, at rest.
"""

from __future__ import annotations

import math

import numpy as np

from bridge.model.se2 import compose, relative, se2_exp
from bridge.model.trajectory import Timing, Trajectory
from bridge.model.vehicle import Vehicle
from planner.expansion import Edge


def assemble(vehicle: Vehicle, start: np.ndarray, goal: np.ndarray, edges: list[Edge],
             start_steer: np.ndarray | None, timing: Timing, method: str = "search") -> Trajectory:
    """Knots from edges (see the module docstring for the exact semantics).

    For every edge with a wait (braking and/or re-steering at rest) a zero-twist knot is emitted at
    the edge's start pose first (for the very first edge that knot is the start itself). Wheel
    angles not defined by the motion (a wheel that never rolled) take the next defined value, D_w
    flags likewise (+1 if never defined).
    """
    n = vehicle.n_wheels
    t_l, pose_l, tw_l, st_l, sp_l, d_l, ph_l = [], [], [], [], [], [], []
    pose = np.asarray(start, dtype=float).copy()
    t = 0.0
    prev_steer = np.full(n, np.nan) if start_steer is None else np.asarray(start_steer, dtype=float)
    prev_d = np.zeros(n, dtype=np.int8)
    prev_phase = 0

    def emit(twist: np.ndarray, steer: np.ndarray, speed: np.ndarray, dflag: np.ndarray, phase: int) -> None:
        t_l.append(t)
        pose_l.append(pose.copy())
        tw_l.append(twist)
        st_l.append(steer.copy())
        sp_l.append(speed)
        d_l.append(dflag.copy())
        ph_l.append(phase)

    zero3, zero_n = np.zeros(3), np.zeros(n)
    for e in edges:
        if e.wait > 0.0:
            emit(zero3, prev_steer, zero_n, prev_d, prev_phase)
            t += e.wait
        emit(e.zeta / e.dt, e.steer, e.rate[:n], e.dflag, e.phase)
        t += e.dt
        pose = compose(pose, se2_exp(e.zeta))
        prev_steer, prev_d, prev_phase = e.steer, e.dflag, e.phase
    err = relative(pose, goal)
    if math.hypot(err[0], err[1]) > 1e-6 or abs(err[2]) > 1e-6:  # pragma: no cover - a bug, not input
        raise RuntimeError(f"assembled path ends {err} away from the goal")
    two_pi = 2.0 * math.pi
    pose = np.array([goal[0], goal[1], goal[2] + two_pi * round((pose[2] - goal[2]) / two_pi)])
    emit(zero3, prev_steer, zero_n, prev_d, prev_phase)

    steer = np.array(st_l)
    dflag = np.array(d_l, dtype=float)
    lim = vehicle.steer_limits
    for w in range(n):
        col, dcol = steer[:, w], dflag[:, w]
        nxt, nxt_d = np.nan, 0.0
        for k in range(len(col) - 1, -1, -1):
            if np.isfinite(col[k]):
                nxt = col[k]
            else:
                col[k] = nxt
            if dcol[k] != 0.0:
                nxt_d = dcol[k]
            else:
                dcol[k] = nxt_d
        col[~np.isfinite(col)] = float(np.clip(0.0, lim[w, 0], lim[w, 1]))
        dcol[dcol == 0.0] = 1.0
    return Trajectory(
        t=np.array(t_l), pose=np.array(pose_l), twist=np.array(tw_l), steer=steer,
        speed=np.array(sp_l), direction=dflag, phase=np.array(ph_l), wheel_names=vehicle.wheel_names,
        method=method, vehicle=vehicle.name, timing=timing,
    )


def at_rest(vehicle: Vehicle, pose: np.ndarray, steer: np.ndarray | None, method: str, timing: Timing) -> Trajectory:
    """The trajectory of a search whose start is its goal: two knots at the pose, 1 ms apart, at rest
    (wheel angles as given, else 0)."""
    n = vehicle.n_wheels
    angles = np.zeros((2, n)) if steer is None else np.array([steer, steer])
    return Trajectory(
        t=np.array([0.0, 1e-3]), pose=np.array([pose, pose]), twist=np.zeros((2, 3)), steer=angles,
        speed=np.zeros((2, n)), direction=np.ones((2, n)), phase=np.zeros(2, dtype=int),
        wheel_names=vehicle.wheel_names, method=method, vehicle=vehicle.name, timing=timing,
    )
