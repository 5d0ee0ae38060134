"""The wheel modules' actuators: a set-point, and the closed-form servo/drive response to it.

Why closed form: the lockstep benchmark and the real-time shell may step the plant with different
step sizes and must agree, and a first-order lag solved exactly can never overshoot its target.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["WheelCommand", "rate_limited_lag"]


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
