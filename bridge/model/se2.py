"""SE(2) geometry of a planar rigid body: one home for angle wrapping, the exponential and log maps.

Poses are ``(x, y, yaw)``; a *relative pose* is expressed in the body frame of its start; an
*integrated twist* ``ζ = (vx·τ, vy·τ, wz·τ)`` is a body twist driven for τ seconds. The exponential
map turns ζ into the relative pose at the end of that constant-twist arc, the log map is its
inverse (the unique single-ICM manoeuvre between two poses). Every package (planner, sim, tools)
uses these, so none keeps a private copy whose thresholds could drift.

Shared formulas (as in :mod:`bridge.model.kinematics`): :func:`compose_terms` and
:func:`exp_terms` use only ``+ − ×`` on their arguments, so the same formula runs on floats, numpy
arrays (broadcasting) and CasADi symbols. The callers supply cos/sin (``math``, ``numpy`` or
``casadi``) and, for the exponential, the two arc coefficients (:func:`arc_coefficients` for numpy;
a CasADi caller builds them with ``if_else`` or a series). The array functions below are built on
them, and the search's inner loop calls :func:`compose_terms` with ``math.cos``/``math.sin`` of a
scalar heading (the same arithmetic, without numpy's per-call cost).
"""

from __future__ import annotations

import math
from typing import Any, TypeVar

import numpy as np

T = TypeVar("T")

#: Below this yaw change (rad) the arc coefficients use their Taylor expansions.
SMALL_ANGLE = 1e-9
_TWO_PI = 2.0 * math.pi


def wrap_angle(a: Any) -> Any:
    """Wrap angles to [−π, π) for any finite input (also far below −π, unlike ``fmod(a+π, 2π)−π``)."""
    return np.mod(np.asarray(a, dtype=float) + math.pi, _TWO_PI) - math.pi


def wrap_scalar(a: float) -> float:
    """:func:`wrap_angle` for one Python float (the same floored modulo, a float result, no numpy call)."""
    return (a + math.pi) % _TWO_PI - math.pi


def compose_terms(px: Any, py: Any, c: Any, s: Any, qx: T, qy: T) -> tuple[T, T]:
    """Position of the body-frame point (qx, qy) of a body at (px, py) with heading cos/sin (c, s).

    ``+ − ×`` only: floats, numpy arrays and CasADi symbols alike (the position part of a pose
    composition, and the world position of a body point).
    """
    return px + c * qx - s * qy, py + s * qx + c * qy


def exp_terms(zx: T, zy: T, s: Any, c: Any) -> tuple[T, T]:
    """Translation of the SE(2) exponential of (zx, zy, θ) given ``s = sin θ/θ`` and ``c = (1−cos θ)/θ``.

    ``+ − ×`` only (see :func:`compose_terms`); the yaw part of the exponential is θ itself.
    """
    return s * zx - c * zy, c * zx + s * zy


def arc_coefficients(th: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(sin θ/θ, (1 − cos θ)/θ)`` elementwise, with their Taylor expansions below :data:`SMALL_ANGLE`.

    The second is evaluated as ``2·sin²(θ/2)/θ`` (the same function): ``1 − cos θ`` cancels
    catastrophically for small θ (it is exactly 0 in float64 below about 1.5e-8 rad, and loses
    half its digits near 1e-6), the half-angle form keeps full relative precision.
    """
    small = np.abs(th) < SMALL_ANGLE
    safe = np.where(small, 1.0, th)
    s = np.where(small, 1.0 - th * th / 6.0, np.sin(safe) / safe)
    half = np.sin(0.5 * safe)
    c = np.where(small, th / 2.0, 2.0 * half * half / safe)
    return s, c


def se2_exp(zeta: np.ndarray) -> np.ndarray:
    """Integrated body twist (..., 3) → relative pose (dx, dy, dθ) (..., 3) in the start body frame."""
    z = np.asarray(zeta, dtype=float)
    th = z[..., 2]
    s, c = arc_coefficients(th)
    out = np.empty(z.shape)
    out[..., 0], out[..., 1] = exp_terms(z[..., 0], z[..., 1], s, c)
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
    # Inverse of the 2x2 matrix [[s, -c], [c, s]] of se2_exp: (1/(s²+c²)) [[s, c], [-c, s]].
    s, c = arc_coefficients(th)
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
    x, y = compose_terms(p[..., 0], p[..., 1], c, s, q[..., 0], q[..., 1])
    th = p[..., 2] + q[..., 2]
    out = np.empty((*np.shape(th), 3))  # (the terms broadcast already: no np.broadcast_shapes call)
    out[..., 0], out[..., 1], out[..., 2] = x, y, th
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
