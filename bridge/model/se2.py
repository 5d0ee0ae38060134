"""SE(2) geometry of a planar rigid body: one home for angle wrapping, the exponential and log maps.

Poses are ``(x, y, yaw)``; a *relative pose* is expressed in the body frame of its start; an
*integrated twist* ``ζ = (vx·τ, vy·τ, wz·τ)`` is a body twist driven for τ seconds. The exponential
map turns ζ into the relative pose at the end of that constant-twist arc, the log map is its
inverse (the unique single-ICM manoeuvre between two poses). Every package (planner, sim, tools)
uses these, so none keeps a private copy whose thresholds could drift.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np


def wrap_angle(a: Any) -> Any:
    """Wrap angles to [−π, π) for any finite input (also far below −π, unlike ``fmod(a+π, 2π)−π``)."""
    return np.mod(np.asarray(a, dtype=float) + math.pi, 2.0 * math.pi) - math.pi


def se2_exp(zeta: np.ndarray) -> np.ndarray:
    """Integrated body twist (..., 3) → relative pose (dx, dy, dθ) (..., 3) in the start body frame."""
    z = np.asarray(zeta, dtype=float)
    zx, zy, th = z[..., 0], z[..., 1], z[..., 2]
    small = np.abs(th) < 1e-9
    safe = np.where(small, 1.0, th)
    s = np.where(small, 1.0 - th * th / 6.0, np.sin(safe) / safe)  # sin θ / θ
    c = np.where(small, th / 2.0, (1.0 - np.cos(safe)) / safe)  # (1 − cos θ) / θ
    out = np.empty(z.shape)
    out[..., 0] = s * zx - c * zy
    out[..., 1] = c * zx + s * zy
    out[..., 2] = th
    return out


def se2_log(rel: np.ndarray) -> np.ndarray:
    """Relative pose (..., 3) → the integrated twist whose arc ends there, yaw change wrapped to [−π, π).

    This is the unique single-ICM manoeuvre between two poses (rotation about the point that maps one
    onto the other), the natural one-segment goal connection of an all-wheel-steering body.
    """
    r = np.asarray(rel, dtype=float)
    dx, dy = r[..., 0], r[..., 1]
    th = wrap_angle(r[..., 2])
    small = np.abs(th) < 1e-9
    safe = np.where(small, 1.0, th)
    # Inverse of the 2x2 matrix [[s, -c], [c, s]] of se2_exp: (1/(s²+c²)) [[s, c], [-c, s]].
    s = np.where(small, 1.0 - th * th / 6.0, np.sin(safe) / safe)
    c = np.where(small, th / 2.0, (1.0 - np.cos(safe)) / safe)
    det = s * s + c * c
    out = np.empty(r.shape)
    out[..., 0] = (s * dx + c * dy) / det
    out[..., 1] = (-c * dx + s * dy) / det
    out[..., 2] = th
    return out


def compose(pose: np.ndarray, rel: np.ndarray) -> np.ndarray:
    """World pose (..., 3) ∘ relative pose (..., 3) → world pose; the yaw stays continuous (no wrap)."""
    p = np.asarray(pose, dtype=float)
    q = np.asarray(rel, dtype=float)
    c, s = np.cos(p[..., 2]), np.sin(p[..., 2])
    out = np.empty(np.broadcast_shapes(p.shape, q.shape))
    out[..., 0] = p[..., 0] + c * q[..., 0] - s * q[..., 1]
    out[..., 1] = p[..., 1] + s * q[..., 0] + c * q[..., 1]
    out[..., 2] = p[..., 2] + q[..., 2]
    return out


def relative(pose_from: np.ndarray, pose_to: np.ndarray) -> np.ndarray:
    """Pose of ``pose_to`` in the body frame of ``pose_from``, yaw difference wrapped to [−π, π)."""
    a = np.asarray(pose_from, dtype=float)
    b = np.asarray(pose_to, dtype=float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = c * dx + s * dy
    out[..., 1] = -s * dx + c * dy
    out[..., 2] = wrap_angle(b[..., 2] - a[..., 2])
    return out
