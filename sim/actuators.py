"""The wheel modules' actuators: a set-point, the closed-form servo/drive response to it, and the
modules' command handling (:class:`WheelModules`) that both plants share.

Why closed form: the lockstep benchmark and the real-time shell may step the plant with different
step sizes and must agree, and a first-order lag solved exactly can never overshoot its target.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

log = logging.getLogger(__name__)

__all__ = ["WheelCommand", "WheelModules", "rate_limited_lag"]


@dataclass(frozen=True, slots=True)
class WheelCommand:
    """A set-point for one wheel module (what one ``WHEEL_CMD_*`` frame carries)."""

    steer: float  #: rad, body frame, CCW +, 0 = rolling along +x
    speed: float  #: m/s, signed contact-point speed along the wheel heading
    enable: bool = True  #: False: hold the steering angle and brake to standstill



def rate_limited_lag(x: float, target: float, tau: float, rate: float, dt: float) -> float:
    """Exact solution of ``dx/dt = clip((target − x)/τ, −rate, rate)`` after ``dt`` (target constant).

    Why closed form and not an Euler step: the result is then independent of the step size (the
    lockstep benchmark and the real-time shell may step differently and must agree), and it can
    never overshoot the target. While ``|target − x| > rate·τ`` the state ramps at ``rate``; from
    there on it decays exponentially with time constant ``τ``. ``τ = 0`` is a pure rate limiter.

    :param x: current value.
    :param target: set-point, held over the step.
    :param tau: s, time constant (≥ 0).
    :param rate: maximum |dx/dt| (> 0).
    :param dt: s, step (≥ 0).
    """
    err = target - x
    mag = abs(err)
    if mag == 0.0 or dt <= 0.0:
        return x
    knee = rate * tau  # error at which the lag's own rate drops to the rate limit
    if mag > knee:
        t_ramp = (mag - knee) / rate
        if dt <= t_ramp or tau == 0.0:
            return target if rate * dt >= mag else x + math.copysign(rate * dt, err)
        dt -= t_ramp
        err = math.copysign(knee, err)
    return target - err * math.exp(-dt / tau)


class WheelModules:
    """The wheel modules' command handling, shared by both plants: accept, watchdog, set-point shaping.

    Why one class: the kinematic plant (:class:`sim.plant.Plant`) and the rigid-body plant
    (:class:`sim.dynamics.DynamicPlant`) must answer a command identically — the same rejection of
    non-finite values, the same clamping and counting of out-of-range ones, the same per-module
    watchdog and ENABLE handling — so that a difference between their runs is physics, never
    bookkeeping. The kinematic plant takes the shaped set-points as the wheel states themselves;
    the dynamic plant feeds them to its steering servos and drive motors.

    Shaping (:meth:`advance`): a fresh, enabled command moves the steering set-point towards the
    commanded angle with the steering lag and rate limit, and the speed set-point towards the
    commanded speed with the drive lag and the acceleration limit (:func:`rate_limited_lag`); a
    stale (watchdog) or disabled module holds its steering set-point and brakes the speed
    set-point to 0 at the acceleration limit.

    :param names: wheel names (log messages only).
    :param steer_lo: rad, per-wheel lower steering limits. :param steer_hi: rad, upper limits.
    :param max_speed: m/s, |speed| limit. :param max_steer_rate: rad/s. :param max_accel: m/s².
    :param steer_tau: s, steering lag. :param drive_tau: s, drive lag.
    :param watchdog_s: s without a command after which a module stops on its own.
    :param steer_tolerance: rad, :param speed_tolerance: m/s: clamping beyond these counts as invalid.
    """

    def __init__(
        self,
        names: Sequence[str],
        steer_lo: np.ndarray,
        steer_hi: np.ndarray,
        *,
        max_speed: float,
        max_steer_rate: float,
        max_accel: float,
        steer_tau: float,
        drive_tau: float,
        watchdog_s: float,
        steer_tolerance: float,
        speed_tolerance: float,
    ) -> None:
        self.names = tuple(names)
        self.n = len(self.names)
        self._lo = np.array(steer_lo, dtype=float)
        self._hi = np.array(steer_hi, dtype=float)
        self.max_speed = max_speed
        self.max_steer_rate = max_steer_rate
        self.max_accel = max_accel
        self.steer_tau = steer_tau
        self.drive_tau = drive_tau
        self.watchdog_s = watchdog_s
        self.steer_tolerance = steer_tolerance
        self.speed_tolerance = speed_tolerance
        #: commands rejected (non-finite) or clamped (out of range), per wheel, cumulative
        self.invalid = [0] * self.n
        self.steer: np.ndarray  #: rad, steering set-points (the kinematic plant's steering angles)
        self.speed: np.ndarray  #: m/s, contact-speed set-points
        self.reset()

    def reset(self) -> None:
        """Set-points at rest (speed 0, steering 0 or the nearest limit), no command held."""
        self.steer = np.clip(0.0, self._lo, self._hi).astype(float)
        self.speed = np.zeros(self.n)
        self._cmd: list[WheelCommand | None] = [None] * self.n
        self._cmd_t = [-math.inf] * self.n

    def accept(self, i: int, cmd: WheelCommand, now: float) -> None:
        """Take a new command for wheel ``i`` at ``now``: reject non-finite values, clamp out-of-range ones."""
        steer, speed = float(cmd.steer), float(cmd.speed)
        if not (math.isfinite(steer) and math.isfinite(speed)):
            # A wheel module cannot act on NaN; it keeps the last good command and lets its
            # watchdog run, exactly as for a frame that never arrived.
            self.invalid[i] += 1
            log.debug("wheel %s: non-finite command %r ignored", self.names[i], cmd)
            return
        lo, hi = float(self._lo[i]), float(self._hi[i])
        vmax = self.max_speed
        clamped_steer = min(max(steer, lo), hi)
        clamped_speed = min(max(speed, -vmax), vmax)
        if abs(clamped_steer - steer) > self.steer_tolerance or abs(clamped_speed - speed) > self.speed_tolerance:
            # The servo hits its stop and the motor its top speed anyway; the count makes the
            # VCU's mistake visible (FAULT = CMD_INVALID) instead of hiding it.
            self.invalid[i] += 1
        self._cmd[i] = WheelCommand(clamped_steer, clamped_speed, bool(cmd.enable))
        self._cmd_t[i] = now

    def accept_all(self, commands: Sequence[WheelCommand | None] | None, now: float) -> None:
        """Per wheel a new command or ``None`` (nothing new); ``None`` for the whole argument: nothing new.

        :raises ValueError: the wrong number of commands.
        """
        if commands is None:
            return
        if len(commands) != self.n:
            raise ValueError(f"expected {self.n} wheel commands (one per wheel, or None), got {len(commands)}")
        for i, cmd in enumerate(commands):
            if cmd is not None:
                self.accept(i, cmd, now)

    def advance(self, now: float, dt: float) -> tuple[list[bool], list[bool]]:
        """Shape the set-points over ``[now, now + dt]``; returns per wheel (enabled, timed_out)."""
        n = self.n
        enabled = [False] * n
        timed_out = [False] * n
        for i in range(n):
            cmd = self._cmd[i]
            # The age at the start of the step; a tiny tolerance keeps float sums of 0.01 from
            # deciding whether the 20th or the 21st tick times out.
            stale = cmd is None or now - self._cmd_t[i] > self.watchdog_s + 1e-9
            timed_out[i] = stale
            if not stale and cmd is not None and cmd.enable:
                enabled[i] = True
                self.steer[i] = rate_limited_lag(
                    float(self.steer[i]), cmd.steer, self.steer_tau, self.max_steer_rate, dt
                )
                self.speed[i] = rate_limited_lag(
                    float(self.speed[i]), cmd.speed, self.drive_tau, self.max_accel, dt
                )
            else:
                # Stopped or disabled: steering stays where it is, the drive brakes at the limit.
                self.speed[i] = rate_limited_lag(float(self.speed[i]), 0.0, 0.0, self.max_accel, dt)
        return enabled, timed_out
