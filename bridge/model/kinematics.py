"""Rigid-body kinematics of an all-wheel-steering vehicle (the paper's eqs. 1–7).

Body frame: x forward, y left, yaw counter-clockwise. A wheel at body position (x_w, y_w) of a body
moving with twist (vx, vy, wz) has the contact velocity ``v_w = (vx − wz·y_w, vy + wz·x_w)``, and
under the acceleration (ax, ay, α) the contact acceleration (eq. 7, with the centripetal term)
``a_w = (ax − α·y_w − wz²·x_w, ay + α·x_w − wz²·y_w)``.
Its steering angle δ (0 = rolling along +x, CCW +) and signed speed s satisfy
``v_w = s·(cos δ, sin δ)``: the pair (δ, s) and (δ ± π, −s) are the same motion (the 180° flip).

Limits are tested with the sign of cross products (the paper's G_δlim): with ``u(δ)=(cos δ, sin δ)``
and ``v ⊗ u(δ) = |v|·sin(δ − φ)``, the product ``(v ⊗ u(δ_min))·(v ⊗ u(δ_max)) ≤ 0`` holds exactly
when the rolling *line* of v lies inside the limit sector (either direction, so the flip is built
in). That polynomial is smooth at zero speed and has no angle wrapping near ±π.

The building blocks :func:`wheel_velocity`, :func:`contact_acceleration` and :func:`limit_product`
use only ``+ − ×`` on their array arguments, so the planner's optimizer and MPC evaluate the very
same formulas on CasADi symbols. :func:`angle_from_mid` is the one place a contact velocity becomes
a steering direction (relative to the middle of a wheel's range); :func:`wheel_states` and the
verifier both use it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, TypeVar

import numpy as np

from bridge.model.se2 import wrap_angle
from bridge.model.vehicle import Vehicle, _ik_matrix

T = TypeVar("T")

#: Below this contact speed (m/s) a wheel keeps its previous heading: the direction of a
#: vanishing velocity is noise, and snapping the wheel around would scrub the tyre (WPILib).
#: 1 mm/s is the DBC's wheel-speed resolution, so such a speed is sent as 0 anyway.
ZERO_SPEED = 1e-3
#: Tolerance (rad) of the steering-limit test: angles this close to a limit count as inside.
LIMIT_TOL = 1e-9
#: rad, how far past a limit a wheel of range ≥ π stays saturated at that limit (speed scaled by
#: cos(excess)) before it takes the 180° flip. Without it a ±90° wheel crabbing at 89.6° whose
#: wanted direction crosses 90° by a fraction of a degree (a follower correction) is told to swing
#: to −89.6°: all wheels turn 180° together at the rate limit while the robot stands, ~3 s, and
#: it leaves the follower's tube (9 of the 17 ±90° car-park failures at 62e734d). 10°: a scrub of
#: at most sin 10° = 17 % of the wheel's speed for as long as the excess lasts, against a stall.
FLIP_HYSTERESIS = math.radians(10.0)


def wheel_velocity(vx: T, vy: T, wz: T, x: Any, y: Any) -> tuple[T, T]:
    """Body-frame contact velocity of a wheel at (x, y) for the body twist (vx, vy, wz).

    Works elementwise on floats, numpy arrays (broadcasting) and CasADi symbols.
    """
    return vx - wz * y, vy + wz * x


def contact_acceleration(ax: T, ay: T, alpha: T, wz: T, x: Any, y: Any) -> tuple[T, T]:
    """Contact acceleration of a point at (x, y) of a rigid body (paper eq. 7 with ``−wz²·(x, y)``).

    ``(ax, ay)`` is the body's linear acceleration, ``alpha`` its yaw acceleration and ``wz`` its
    yaw rate, all in the frame (x, y) is given in: the body frame with body-frame components, or
    the world frame with the wheel offset rotated into it. Floats, numpy arrays or CasADi symbols.
    """
    w: Any = wz  # floats, arrays or CasADi symbols: the arithmetic is the same
    w2 = w * w
    return ax - alpha * y - w2 * x, ay + alpha * x - w2 * y


def angle_from_mid(vwx: Any, vwy: Any, mid: Any) -> np.ndarray:
    """Direction (rad, in (−π, π]) of the contact velocity (vwx, vwy) relative to the angle ``mid``
    (the middle of a wheel's steering range): measured from the range middle there is no wrap near
    ±π, and folding by π (the 180° flip) gives the steering angle ``mid + folded``. numpy only."""
    cm, sm = np.cos(mid), np.sin(mid)
    out: np.ndarray = np.arctan2(cm * vwy - sm * vwx, cm * vwx + sm * vwy)
    return out


def limit_product(vwx: T, vwy: T, steer_min: Any, steer_max: Any) -> T:
    """The paper's G_δlim: ``(v ⊗ u(δ_min))·(v ⊗ u(δ_max))`` — ≤ 0 iff v's line is within limits.

    Valid for limit ranges narrower than π (wider ranges reach every direction with the flip;
    see :attr:`bridge.model.vehicle.Wheel.unlimited`). ``steer_min``/``steer_max`` are plain numbers,
    so the expression is a quadratic form in (vwx, vwy): numpy or CasADi alike.
    """
    if isinstance(steer_min, (int, float)) and isinstance(steer_max, (int, float)):
        # Plain floats keep CasADi expressions free of numpy object arrays.
        s_lo, c_lo_, s_hi, c_hi_ = (
            math.sin(steer_min), math.cos(steer_min), math.sin(steer_max), math.cos(steer_max)
        )
    else:
        s_lo, c_lo_, s_hi, c_hi_ = np.sin(steer_min), np.cos(steer_min), np.sin(steer_max), np.cos(steer_max)
    vx: Any = vwx  # floats, arrays or CasADi symbols: the arithmetic is the same
    vy: Any = vwy
    c_lo = vx * s_lo - vy * c_lo_
    c_hi = vx * s_hi - vy * c_hi_
    out: T = c_lo * c_hi
    return out


@dataclass(frozen=True, slots=True)
class WheelStates:
    """Per-wheel commands for one body twist (arrays of length N, vehicle wheel order)."""

    steer: np.ndarray  #: rad, inside the wheel's limits
    speed: np.ndarray  #: m/s, signed contact speed along ``u(steer)``
    feasible: np.ndarray  #: bool, False where no steering angle within limits realises the motion
    angle_error: np.ndarray  #: rad ≥ 0, angle between the wanted rolling line and ``steer``
    flipped: np.ndarray  #: bool, True where the 180° flip was used (speed sign reversed)

    @property
    def direction(self) -> np.ndarray:
        """The paper's wheel direction flags D_w (±1): +1 rolling forward along ``u(steer)``."""
        return np.where(self.flipped, -1.0, 1.0)


def wheel_states(
    vehicle: Vehicle,
    vx: float,
    vy: float,
    wz: float,
    prev_steer: np.ndarray | None = None,
    *,
    zero_speed: float = ZERO_SPEED,
    guard: bool = True,
    flip_hysteresis: float = FLIP_HYSTERESIS,
) -> WheelStates:
    """Body twist → per-wheel (steer, signed speed), with the 180° flip and the limit test.

    :param vehicle: the vehicle (wheel positions and steering limits).
    :param vx: m/s, body frame, forward +.
    :param vy: m/s, body frame, left +.
    :param wz: rad/s, CCW +.
    :param prev_steer: rad, the wheels' current angles. Used to hold the heading of a wheel whose
        speed is below ``zero_speed`` and, where both the direct and the flipped angle are
        reachable (ranges ≥ π), to pick the one nearer the current angle. None: no history
        (hold at 0 or the middle of the range).
    :param guard: for a wheel whose direction is unreachable, command the nearest limit angle and
        scale its speed by ``cos(angle_error)`` (the projection of the wanted velocity on the
        reachable direction). Without it the speed is left unscaled.
    :param flip_hysteresis: rad, with ``prev_steer``, a wheel of range ≥ π whose direction is up
        to this far past a limit may stay at that limit (not feasible, ``angle_error`` the
        excess) when that is nearer its current angle than the flipped angle
        (:data:`FLIP_HYSTERESIS`). 0: flip as soon as the direct angle leaves the range.
    """
    lim = vehicle.steer_limits
    lo, hi = lim[:, 0], lim[:, 1]
    mid = 0.5 * (lo + hi)
    half = 0.5 * (hi - lo)
    unlimited = half >= 0.5 * math.pi - 1e-12
    vwx, vwy = wheel_velocity(float(vx), float(vy), float(wz), vehicle.positions[:, 0], vehicle.positions[:, 1])
    s = np.hypot(vwx, vwy)
    cm, sm = np.cos(mid), np.sin(mid)
    # Direction of v relative to the middle of the range, in (−π, π]: robust, no wrap near ±π.
    rel_a = angle_from_mid(vwx, vwy, mid)
    rel_b = np.where(rel_a > 0.0, rel_a - math.pi, rel_a + math.pi)  # the flipped candidate
    # Limited wheels (range < π): the candidate pointing into the half plane of `mid` is the only
    # one that can be inside; whether it is, is decided by the cross-product test (G_δlim).
    use_b = (cm * vwx + sm * vwy) < 0.0
    product = limit_product(vwx, vwy, lo, hi)
    feasible = np.where(unlimited, True, product <= (LIMIT_TOL * s) ** 2 + 0.0)
    if prev_steer is not None:
        prev = np.asarray(prev_steer, dtype=float)
        # Unlimited wheels: both candidates may be reachable (one at least, up to the hysteresis
        # past a limit); take the one whose limited angle is nearer the current angle.
        reach = half + LIMIT_TOL + max(float(flip_hysteresis), 0.0)
        ok_a = np.abs(rel_a) <= reach
        ok_b = np.abs(rel_b) <= reach
        dist_a = np.abs(wrap_angle(mid + np.clip(rel_a, -half, half) - prev))
        dist_b = np.abs(wrap_angle(mid + np.clip(rel_b, -half, half) - prev))
        pick_b = np.where(ok_a & ok_b, dist_b < dist_a, ok_b & ~ok_a)
        use_b = np.where(unlimited, pick_b, use_b)
    rel = np.where(use_b, rel_b, rel_a)
    # An unlimited wheel held at a limit inside the hysteresis is not where its direction points.
    feasible = np.where(unlimited, np.abs(rel) <= half + LIMIT_TOL, feasible)
    err = np.where(feasible, 0.0, np.abs(rel) - half)
    err = np.maximum(err, 0.0)
    steer = mid + np.clip(rel, -half, half)
    speed = np.where(use_b, -s, s)
    if guard:
        speed = speed * np.cos(np.minimum(err, 0.5 * math.pi))
    flipped = use_b.copy()
    still = s < zero_speed
    if np.any(still):
        held = np.asarray(prev_steer, dtype=float) if prev_steer is not None else np.clip(0.0, lo, hi)
        steer = np.where(still, np.clip(held, lo, hi), steer)
        speed = np.where(still, 0.0, speed)
        feasible = np.where(still, True, feasible)
        err = np.where(still, 0.0, err)
        flipped = np.where(still, False, flipped)
    return WheelStates(
        steer=steer.astype(float),
        speed=speed.astype(float),
        feasible=np.asarray(feasible, dtype=bool),
        angle_error=err.astype(float),
        flipped=np.asarray(flipped, dtype=bool),
    )


def twist_feasible(vehicle: Vehicle, vx: float, vy: float, wz: float) -> bool:
    """True when every wheel can realise the twist within its limits (and S-AWS has no vy)."""
    if vehicle.symmetric and abs(vy) > 1e-9:
        return False
    return bool(np.all(wheel_states(vehicle, vx, vy, wz, guard=False).feasible))


def direction_twist(vehicle: Vehicle, vx: float, vy: float, wz: float) -> tuple[float, float, float]:
    """The twist scaled so its fastest wheel rolls at 1 m/s (zero stays zero).

    Why: an *align* command (``caws.body_twist/1`` with ``align: true``) asks for the wheel angles
    of a motion, not the motion. Its direction is all that counts, so the VCU and the follower
    normalise it the same way before :func:`wheel_states`, which holds the heading of a wheel
    below :data:`ZERO_SPEED` — relative to the fastest wheel, not to how small the twist was.
    """
    wx, wy = wheel_velocity(vx, vy, wz, vehicle.positions[:, 0], vehicle.positions[:, 1])
    fastest = float(np.max(np.hypot(wx, wy)))
    if fastest <= 0.0 or not math.isfinite(fastest):
        return 0.0, 0.0, 0.0
    return vx / fastest, vy / fastest, wz / fastest


@lru_cache(maxsize=32)
def _pinv(vehicle: Vehicle) -> np.ndarray:
    return np.linalg.pinv(_ik_matrix(vehicle.positions))


@dataclass(frozen=True, slots=True)
class BodyEstimate:
    """Least-squares body twist from measured wheel states, and what it could not explain."""

    vx: float  #: m/s
    vy: float  #: m/s
    wz: float  #: rad/s
    residual: np.ndarray  #: (N, 2) m/s, rigid-body contact velocity − wheel rolling velocity
    lateral_slip: np.ndarray  #: (N,) m/s, residual across each wheel (signed, left of its heading +)

    @property
    def max_lateral_slip(self) -> float:
        """m/s, the largest |lateral slip speed| over all wheels."""
        return float(np.max(np.abs(self.lateral_slip)))


def body_twist(vehicle: Vehicle, steer: np.ndarray, speed: np.ndarray) -> BodyEstimate:
    """Wheel states → least-squares body twist; the residual is the slip.

    :param steer: rad, per-wheel steering angles.
    :param speed: m/s, per-wheel signed contact speeds.
    """
    steer = np.asarray(steer, dtype=float)
    speed = np.asarray(speed, dtype=float)
    c, s = np.cos(steer), np.sin(steer)
    v = np.empty(2 * vehicle.n_wheels)
    v[0::2] = speed * c
    v[1::2] = speed * s
    twist = _pinv(vehicle) @ v
    fitted = _ik_matrix(vehicle.positions) @ twist
    residual = (fitted - v).reshape(-1, 2)
    lateral = -s * residual[:, 0] + c * residual[:, 1]
    return BodyEstimate(float(twist[0]), float(twist[1]), float(twist[2]), residual, lateral)
