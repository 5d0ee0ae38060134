"""Synthetic optimizer inputs shared by the optimizer and verifier tests and the optimizer benchmark.

:func:`search_like` stands in for the Hybrid-A* search (a chain of constant body twists cut into
search-like steps) and :func:`edt_field` for a map's distance field (axis-aligned boxes, an EDT),
so optimizer behaviour can be tested on paths and obstacles whose geometry is known exactly.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from bridge.model.kinematics import wheel_states
from bridge.model.maps import ClearanceField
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


def edt_field(
    boxes: Sequence[tuple[float, float, float, float]],
    *,
    extent: tuple[float, float, float, float] = (-10.0, 40.0, -15.0, 15.0),
    resolution: float = 0.05,
) -> ClearanceField:
    """Distance-field stand-in: axis-aligned obstacle boxes (x0, x1, y0, y1) rasterised on a grid,
    scipy's EDT, bilinear interpolation, made conservative by the cell diagonal."""
    from scipy.ndimage import distance_transform_edt

    x0, x1, y0, y1 = extent
    nx, ny = round((x1 - x0) / resolution), round((y1 - y0) / resolution)
    xc = x0 + (np.arange(nx) + 0.5) * resolution
    yc = y0 + (np.arange(ny) + 0.5) * resolution
    occ = np.zeros((ny, nx), dtype=bool)
    for bx0, bx1, by0, by1 in boxes:
        occ[np.ix_((yc >= by0) & (yc <= by1), (xc >= bx0) & (xc <= bx1))] = True
    dist = distance_transform_edt(~occ) * resolution - distance_transform_edt(occ) * resolution
    diag = resolution * math.sqrt(2.0)

    def field(xy: np.ndarray) -> np.ndarray:
        p = np.asarray(xy, dtype=float).reshape(-1, 2)
        gx = np.clip((p[:, 0] - x0) / resolution - 0.5, 0.0, nx - 1.000001)
        gy = np.clip((p[:, 1] - y0) / resolution - 0.5, 0.0, ny - 1.000001)
        j, i = np.floor(gx).astype(int), np.floor(gy).astype(int)
        fx, fy = gx - j, gy - i
        d = (dist[i, j] * (1 - fx) * (1 - fy) + dist[i, j + 1] * fx * (1 - fy)
             + dist[i + 1, j] * (1 - fx) * fy + dist[i + 1, j + 1] * fx * fy)
        return d - diag

    return field
