"""Search-like reference paths for optimizer and follower tests (a stand-in for the Hybrid-A* output
that needs no map): chained constant body twists with the wheel states the kinematics give them."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from bridge.model.kinematics import wheel_states
from bridge.model.trajectory import Trajectory
from bridge.model.vehicle import Vehicle


def search_like(
    vehicle: Vehicle,
    segments: Sequence[tuple[float, float, float, float]],
    *,
    start: tuple[float, float, float] = (0.0, 0.0, 0.0),
    step: float = 0.7,
    max_turn: float = 0.35,
) -> Trajectory:
    """A search-like path: chained constant body twists, split into steps of ≤ ``step`` m contact
    travel and ≤ ``max_turn`` rad, with wheel states from :func:`bridge.model.kinematics.wheel_states`.

    ``segments`` are ``(vx, vy, wz, duration)``; a zero twist is a dwell at a phase boundary (its
    knot keeps the old phase, the next knot starts the new one) — like the search's zero-twist
    keyframes. Knot k carries the twist driven from k to k+1; the last knot is at rest.
    """
    poses = [np.array(start, dtype=float)]
    twists: list[tuple[float, float, float]] = []
    dts: list[float] = []
    phases: list[int] = []
    phase = 0
    px, py = vehicle.positions[:, 0], vehicle.positions[:, 1]
    for vx, vy, wz, dur in segments:
        if vx == 0.0 and vy == 0.0 and wz == 0.0:
            twists.append((0.0, 0.0, 0.0))
            dts.append(dur)
            phases.append(phase)
            poses.append(poses[-1].copy())
            phase += 1
            continue
        contact = float(np.max(np.hypot(vx - wz * py, vy + wz * px)))
        n = max(1, math.ceil(max(contact * dur / step, abs(wz) * dur / max_turn)))
        h = dur / n
        for _ in range(n):
            x, y, th = poses[-1]
            if abs(wz) < 1e-12:
                dx, dy = vx * h, vy * h
            else:
                a, b = math.sin(wz * h) / wz, (1.0 - math.cos(wz * h)) / wz
                dx, dy = a * vx - b * vy, b * vx + a * vy
            c, s = math.cos(th), math.sin(th)
            poses.append(np.array([x + c * dx - s * dy, y + s * dx + c * dy, th + wz * h]))
            twists.append((vx, vy, wz))
            dts.append(h)
            phases.append(phase)
    twists.append((0.0, 0.0, 0.0))
    phases.append(phase)
    k = len(poses)
    steer = np.zeros((k, vehicle.n_wheels))
    speed = np.zeros((k, vehicle.n_wheels))
    direction = np.ones((k, vehicle.n_wheels))
    prev = None
    for i, tw in enumerate(twists):
        ws = wheel_states(vehicle, *tw, prev_steer=prev)
        steer[i], speed[i], direction[i] = ws.steer, ws.speed, ws.direction
        prev = ws.steer
    return Trajectory(
        t=np.concatenate([[0.0], np.cumsum(dts)]), pose=np.array(poses), twist=np.array(twists),
        steer=steer, speed=speed, direction=direction, phase=np.array(phases),
        wheel_names=vehicle.wheel_names, method="search", vehicle=vehicle.name,
    )
