"""The VCU's limiting pipeline, one pure function per stage (each unit-tested on its own).

Order of the stages (:class:`vcu.core.VcuCore` chains them once per cycle)::

    validate_twist → body_limits → wheel_targets → quantise_steer → limit_steer_rate
        → align_speed → desaturate → limit_accel → (encode)

Why everything after :func:`wheel_targets` works on **raw DBC integers** (0.01° and 0.001 m/s): a
frame carries the quantised value, and the next frame's change is measured from that quantised
value. Limiting floats and rounding at the end can push a frame one unit over a limit (60 °/s ×
20 ms = 1.2° rounds up as easily as down). With integers the limits are exact by construction:
``|Δraw| ≤ floor(limit·dt / resolution)``, starting from the raw value of the last frame that was
actually sent.

Steering angles never wrap: a servo with ±180° limits has mechanical stops there, so the stages treat
the angle as a plain number in ``[steer_min, steer_max]`` and pick, among the direct and the flipped
(δ ± π, −speed) solution, the one linearly nearer the current angle.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from bridge.can.codec import WHEEL_CMD, WHEELS, CanCodec
from bridge.errors import ConfigError
from bridge.model.kinematics import wheel_states
from bridge.model.vehicle import Vehicle

__all__ = [
    "EPS_RAW",
    "BodyLimited",
    "CommandBounds",
    "RawLimits",
    "WheelTargets",
    "align_speed",
    "body_limits",
    "desaturate",
    "limit_accel",
    "limit_steer_rate",
    "quantise_speed",
    "quantise_steer",
    "validate_twist",
    "wheel_targets",
]

#: Slack (in raw units) when turning a physical limit into a whole number of raw steps: 60 °/s is
#: 59.99999999999999 after the deg→rad→deg round trip, and 1.2° must still give 120 steps, not 119.
#: 1e-7 of a step (1e-9° or 1e-10 m/s) is far below anything a receiver can tell apart.
EPS_RAW = 1e-7
#: |vy| (m/s) below which a symmetric-steering (S-AWS) vehicle's lateral command counts as zero.
VY_ZERO = 1e-6


# --------------------------------------------------------------------------------------------------
# Limits in raw units
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class RawLimits:
    """The vehicle's limits expressed in the DBC's raw integer units of ``WHEEL_CMD_*``.

    :ivar angle_res_deg: deg per raw unit of ``STEER_ANGLE`` (0.01).
    :ivar speed_res: m/s per raw unit of ``WHEEL_SPEED`` (0.001).
    :ivar angle_lo: per wheel (vehicle order), lowest raw angle inside both the vehicle's and the
        DBC's range.
    :ivar angle_hi: per wheel, highest such raw angle.
    :ivar speed_max: highest raw |speed| inside both the vehicle's and the DBC's range.
    :ivar steer_raw_per_s: steering-rate limit in raw units per second.
    :ivar accel_raw_per_s: wheel-acceleration limit in raw units per second.
    """

    angle_res_deg: float
    speed_res: float
    angle_lo: tuple[int, ...]
    angle_hi: tuple[int, ...]
    speed_max: int
    steer_raw_per_s: float
    accel_raw_per_s: float

    @classmethod
    def from_vehicle(cls, vehicle: Vehicle, codec: CanCodec) -> RawLimits:
        """Derive the raw limits; the vehicle must have wheels FL, FR, RL, RR (the DBC's modules).

        :raises ConfigError: other wheels, or a steering range that holds no representable angle.
        """
        if tuple(sorted(vehicle.wheel_names)) != tuple(sorted(WHEELS)):
            raise ConfigError(
                f"the CAN bus carries exactly the wheel modules {', '.join(WHEELS)}; vehicle "
                f"{vehicle.name!r} has {', '.join(vehicle.wheel_names)}",
                source=vehicle.source or None,
            )
        specs = codec.signal_specs(WHEEL_CMD[WHEELS[0]])
        angle, speed = specs["STEER_ANGLE"], specs["WHEEL_SPEED"]
        for wheel_name in WHEELS[1:]:
            other = codec.signal_specs(WHEEL_CMD[wheel_name])
            if (other["STEER_ANGLE"], other["WHEEL_SPEED"]) != (angle, speed):
                raise ConfigError(
                    f"the DBC scales {WHEEL_CMD[wheel_name]} differently from {WHEEL_CMD[WHEELS[0]]}"
                )
        res_a, res_s = angle.resolution, speed.resolution
        lo_raw: list[int] = []
        hi_raw: list[int] = []
        for w in vehicle.wheels:
            lo = max(math.ceil(math.degrees(w.steer_min) / res_a - EPS_RAW), angle.raw_min)
            hi = min(math.floor(math.degrees(w.steer_max) / res_a + EPS_RAW), angle.raw_max)
            if lo > hi:
                raise ConfigError(
                    f"wheel {w.name}: steering range [{math.degrees(w.steer_min):.4f}°, "
                    f"{math.degrees(w.steer_max):.4f}°] holds no angle the DBC can carry "
                    f"(resolution {res_a}°)",
                    source=vehicle.source or None,
                )
            lo_raw.append(lo)
            hi_raw.append(hi)
        vmax = min(math.floor(vehicle.max_wheel_speed / res_s + EPS_RAW), speed.raw_max, -speed.raw_min)
        return cls(
            angle_res_deg=res_a,
            speed_res=res_s,
            angle_lo=tuple(lo_raw),
            angle_hi=tuple(hi_raw),
            speed_max=vmax,
            steer_raw_per_s=math.degrees(vehicle.max_steer_rate) / res_a,
            accel_raw_per_s=vehicle.max_wheel_accel / res_s,
        )

    def steer_step(self, dt: float) -> int:
        """Largest allowed |Δ raw angle| over ``dt`` seconds (never negative)."""
        return max(0, math.floor(self.steer_raw_per_s * dt + EPS_RAW))

    def speed_step(self, dt: float) -> int:
        """Largest allowed |Δ raw speed| over ``dt`` seconds (never negative)."""
        return max(0, math.floor(self.accel_raw_per_s * dt + EPS_RAW))

    def angle_rad(self, raw: int) -> float:
        """Raw angle → rad."""
        return math.radians(raw * self.angle_res_deg)


# --------------------------------------------------------------------------------------------------
# 1. Validation
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class CommandBounds:
    """What no command to this vehicle can sensibly ask: beyond it, a command is a fault, not a wish.

    Twice every limit of the vehicle file. A follower asking for 3 m/s on a 2.5 m/s robot is
    saturating (the VCU scales it down and flags LIMIT); one asking for 40 m/s is broken, and
    obeying its direction would be obeying garbage.

    :ivar speed: m/s, bound on |(vx, vy)|.
    :ivar yaw_rate: rad/s, bound on |wz|.
    :ivar wheel_speed: m/s, bound on the contact speed the twist asks of any wheel.
    """

    speed: float
    yaw_rate: float
    wheel_speed: float

    @classmethod
    def for_vehicle(cls, vehicle: Vehicle, factor: float = 2.0) -> CommandBounds:
        return cls(
            speed=factor * vehicle.max_wheel_speed,
            yaw_rate=factor * vehicle.max_yaw_rate,
            wheel_speed=factor * vehicle.max_wheel_speed,
        )


def validate_twist(
    vehicle: Vehicle, bounds: CommandBounds, vx: float, vy: float, wz: float, *, align: bool = False
) -> str | None:
    """Why the body twist (m/s, m/s, rad/s) must be rejected, or ``None`` when it is acceptable.

    An *align* twist only has to be finite: it gives the wheels a direction and no speed, so its
    magnitude is irrelevant (a small, slow vehicle's unit direction may exceed twice its limits).
    """
    for name, value in (("vx", vx), ("vy", vy), ("wz", wz)):
        if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
            return f"{name} = {value!r} is not a finite number"
    if align:
        return None
    speed = math.hypot(vx, vy)
    if speed > bounds.speed:
        return f"|v| = {speed:.3f} m/s exceeds {bounds.speed:.3f} m/s (2× the wheel speed limit)"
    if abs(wz) > bounds.yaw_rate:
        return f"|wz| = {abs(wz):.3f} rad/s exceeds {bounds.yaw_rate:.3f} rad/s (2× the yaw-rate limit)"
    worst = max(math.hypot(vx - wz * w.y, vy + wz * w.x) for w in vehicle.wheels)
    if worst > bounds.wheel_speed:
        return f"a wheel would need {worst:.3f} m/s, beyond {bounds.wheel_speed:.3f} m/s (2× its limit)"
    return None


# --------------------------------------------------------------------------------------------------
# 2. Body-level limits
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class BodyLimited:
    """The twist after the body-level limits, and which of them acted."""

    vx: float  #: m/s
    vy: float  #: m/s
    wz: float  #: rad/s
    vy_dropped: bool  #: symmetric steering cannot move sideways at the centre: vy was set to 0
    yaw_limited: bool  #: the whole twist was scaled down to respect the yaw-rate limit


def body_limits(vehicle: Vehicle, vx: float, vy: float, wz: float) -> BodyLimited:
    """S-AWS lateral velocity and the yaw-rate limit.

    The yaw-rate limit scales the *whole* twist by one factor, so the instantaneous centre of
    rotation (the path's curvature) is kept and only the pace changes.
    """
    vy_dropped = vehicle.symmetric and abs(vy) > VY_ZERO
    if vehicle.symmetric:
        vy = 0.0
    k = 1.0
    if abs(wz) > vehicle.max_yaw_rate:
        k = vehicle.max_yaw_rate / abs(wz)
    return BodyLimited(vx * k, vy * k, wz * k, vy_dropped, k < 1.0)


# --------------------------------------------------------------------------------------------------
# 3. Kinematics, 180° flip, steering-limit guard
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class WheelTargets:
    """Per-wheel (vehicle order) wanted steering angle and signed speed for one twist."""

    steer: tuple[float, ...]  #: rad, inside the wheel's limits
    speed: tuple[float, ...]  #: m/s, signed, already scaled by cos(angle error) where unreachable
    infeasible: tuple[bool, ...]  #: the wanted direction was unreachable (the guard acted)


def wheel_targets(vehicle: Vehicle, vx: float, vy: float, wz: float, prev_steer: Sequence[float]) -> WheelTargets:
    """Body twist → per-wheel targets (:func:`bridge.model.kinematics.wheel_states` with the guard on).

    ``wheel_states`` holds the heading of a wheel below its zero speed, uses the 180° flip to get
    inside the limits, and for an unreachable direction commands the nearest limit angle with the
    speed scaled by cos(angle error). On top of it, for wheels whose range allows both the direct
    and the flipped angle (range ≥ 180°), this picks the one *linearly* nearer ``prev_steer``:
    the servo cannot pass its ±180° stop, so "nearer by wrapped angle" may be the long way round.

    :param prev_steer: rad, the angles of the last frames sent.
    """
    prev = np.asarray(prev_steer, dtype=float)
    ws = wheel_states(vehicle, vx, vy, wz, prev, guard=True)
    steer = [float(s) for s in ws.steer]
    speed = [float(v) for v in ws.speed]
    for i, w in enumerate(vehicle.wheels):
        if not w.unlimited or speed[i] == 0.0:
            continue
        alt = steer[i] - math.pi if steer[i] - math.pi >= w.steer_min else steer[i] + math.pi
        if w.steer_min <= alt <= w.steer_max and abs(alt - prev[i]) < abs(steer[i] - prev[i]):
            steer[i], speed[i] = alt, -speed[i]
    infeasible = tuple(bool(not f) for f in ws.feasible)
    return WheelTargets(tuple(steer), tuple(speed), infeasible)


# --------------------------------------------------------------------------------------------------
# 4. Quantisation, steering-rate limit, speed alignment
# --------------------------------------------------------------------------------------------------


def quantise_steer(steer: Sequence[float], limits: RawLimits) -> tuple[int, ...]:
    """rad → raw angles, nearest representable value clamped into each wheel's raw range."""
    res = limits.angle_res_deg
    return tuple(
        min(max(round(math.degrees(s) / res), lo), hi)
        for s, lo, hi in zip(steer, limits.angle_lo, limits.angle_hi, strict=True)
    )


def quantise_speed(speed: Sequence[float], limits: RawLimits) -> tuple[int, ...]:
    """m/s → raw speeds, nearest representable value clamped to ±``speed_max``."""
    vmax = limits.speed_max
    return tuple(min(max(round(v / limits.speed_res), -vmax), vmax) for v in speed)


def limit_steer_rate(
    target: Sequence[int], last: Sequence[int], steps: Sequence[int]
) -> tuple[tuple[int, ...], bool]:
    """Move all raw angles from ``last`` toward ``target`` by one common fraction of the way, the
    wheel with the largest change (relative to its step) at exactly ``steps`` raw units.

    Why common, like :func:`limit_accel`: the follower's twist changes every 100 ms, so each
    wheel's target jumps by a different amount. Limited one by one, the wheels with small jumps
    arrive at once while the others are still turning, and the wheel set passes through
    inconsistent configurations (no common centre of rotation): the tyres scrub. Moving together,
    it passes between two consistent sets of angles. Measured in lockstep on 15 car-park pairs
    (every 7th): slide ratio 8.96e-6 → 5.72e-6 (C-AWS), 8.67e-6 → 3.87e-6 (S-AWS) against
    clamping each wheel on its own. The price: the wheel with the largest turn sets the pace, so a
    command that jumps far (the raw search path, W/O Smooth, jumps at every knot) is realised
    later — on the 100 car-park pairs W/O Smooth collided 6 more times (success 98 → 92 %) while
    its slide ratio fell 2.4e-3 → 7.3e-4; C-AWS stayed at 100 %.

    :returns: the new raw angles and whether any wheel was held back.
    """
    return _move_together(target, last, steps)


def lag_fraction(dt: float, tau: float) -> float:
    """The fraction of the way to a constant target that a first-order lag ``τ`` covers in ``dt``:
    ``1 − exp(−dt/τ)`` (1 for ``τ = 0``, 0 for ``dt = 0``)."""
    if tau <= 0.0:
        return 1.0
    return 1.0 - math.exp(-max(dt, 0.0) / tau)


def match_drive_lag(
    target: Sequence[int], state: Sequence[float], last: Sequence[int], dt: float, tau_steer: float,
    tau_drive: float,
) -> tuple[tuple[int, ...], tuple[float, ...]]:
    """Raw angle targets shaped so that a steering servo of lag ``τ_s`` answers like a drive of lag
    ``τ_d`` (> ``τ_s``): the lead-lag ``(1 + τ_s·s)/(1 + τ_d·s)`` cancels the servo's pole and puts
    the drive's in its place, so the angle and the speed of a new twist reach the wheel together.

    As a sum: ``r·target + (1 − r)·f`` with ``r = τ_s/τ_d`` and ``f`` the target through a
    first-order lag ``τ_d`` (``state``, float raw units, advanced here by ``dt``). A step of the
    target moves the command by ``r`` of the way at once, the rest follows with ``τ_d``.

    Each shaped target is clipped to lie between ``last`` (the angle last sent) and its target:
    the shaping may only slow a turn, never turn a wheel away from where it should go nor move a
    held one. Without it a filter state that ran ahead while the rate limit held the wheels back
    (or a target that is a hold at zero speed) turned rolling wheels the wrong way.

    :returns: the shaped raw targets (for the rate limit) and the new filter state.
    """
    a = lag_fraction(dt, tau_drive)
    r = tau_steer / tau_drive
    f = tuple(fs + a * (tg - fs) for tg, fs in zip(target, state, strict=True))
    shaped = (round(r * tg + (1.0 - r) * fs) for tg, fs in zip(target, f, strict=True))
    return tuple(min(max(y, min(lt, tg)), max(lt, tg)) for y, lt, tg in zip(shaped, last, target, strict=True)), f


def align_speed(
    speed: Sequence[float], target: Sequence[int], actual: Sequence[int], limits: RawLimits
) -> tuple[float, ...]:
    """Reduce each wheel's speed while it is still turning toward its target angle.

    A wheel that points ``e`` away from where it should can only contribute the projection of the
    wanted velocity on its actual heading, ``speed·cos(e)``; beyond 90° that projection would push
    the wrong way, so the wheel stops until it has turned (then it accelerates again).
    """
    out = []
    for v, tgt, act in zip(speed, target, actual, strict=True):
        err = math.radians(abs(tgt - act) * limits.angle_res_deg)
        out.append(0.0 if err >= 0.5 * math.pi else v * math.cos(err))
    return tuple(out)


# --------------------------------------------------------------------------------------------------
# 5. Wheel speed and acceleration
# --------------------------------------------------------------------------------------------------


def desaturate(speed: Sequence[float], limits: RawLimits) -> tuple[tuple[int, ...], bool]:
    """One common factor so no wheel exceeds the speed limit, then quantise.

    One factor for all wheels keeps the ratios between them, i.e. the shape of the twist (the
    instantaneous centre of rotation); clipping wheels separately would turn the robot.

    :returns: raw speeds within ±``speed_max`` and whether the limit acted.
    """
    vmax = limits.speed_max * limits.speed_res
    peak = max((abs(v) for v in speed), default=0.0)
    k = vmax / peak if peak > vmax else 1.0
    return quantise_speed([v * k for v in speed], limits), k < 1.0


def limit_accel(
    target: Sequence[int], last: Sequence[int], steps: Sequence[int]
) -> tuple[tuple[int, ...], bool]:
    """Move all raw speeds from ``last`` toward ``target`` by one common fraction of the way.

    The fraction ``k = min(1, min_i step_i / |Δ_i|)`` makes the wheel with the largest change use
    exactly its allowed step and the others proportionally less, so all wheels arrive together:

    * with the steering angles unchanged, a speed vector between two rigid-body-consistent ones is
      consistent too, so the robot accelerates (and ramps down on a timeout or E-stop) along its
      current arc instead of turning while the slower wheels finish early and the faster ones
      still push (tyre scrub, an unplanned stopping path);
    * the price: the wheel with the largest change sets the pace for all of them. The stopping time
      is still ``max|v| / a_max``, which is what the watchdog bound promises.

    ``round`` of a value between 0 and a whole ``Δ_i`` can neither exceed ``step_i`` nor overshoot
    the target, and the explicit clip keeps that true against float noise.

    :returns: the new raw speeds and whether the limit acted.
    """
    return _move_together(target, last, steps)


def _move_together(
    target: Sequence[int], last: Sequence[int], steps: Sequence[int]
) -> tuple[tuple[int, ...], bool]:
    """``last`` toward ``target`` by ``k = min(1, min_i step_i / |Δ_i|)`` of the way, rounded
    (never past ``step_i`` nor the target); and whether ``k < 1``."""
    k = 1.0
    for tgt, prev, step in zip(target, last, steps, strict=True):
        delta = abs(tgt - prev)
        if delta > step:
            k = min(k, step / delta)
    if k >= 1.0:
        return tuple(target), False
    out = []
    for tgt, prev, step in zip(target, last, steps, strict=True):
        delta = min(max(round(k * (tgt - prev)), -step), step)
        out.append(prev + delta)
    return tuple(out), True
