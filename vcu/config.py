"""The VCU core's tunables (:class:`VcuConfig`) and their defaults; the cycle comes from the DBC.

:data:`DEFAULT_PERIOD_S` is the ``GenMsgCycleTime`` of the VCU's frames
(:func:`bridge.can.codec.cycle_time_s`): every WHEEL_CMD_* and VCU_STATUS must share it (checked at
import), since one VCU cycle sends them all.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from bridge.can.codec import VCU_STATUS, WHEEL_CMD, WHEELS, DbcContractError, cycle_time_s
from bridge.errors import ConfigError

__all__ = ["DEFAULT_CMD_TIMEOUT_S", "DEFAULT_PERIOD_S", "VcuConfig"]


def _vcu_cycle_s() -> float:
    """The one cycle time of every frame the VCU sends (WHEEL_CMD_*, VCU_STATUS), from the DBC."""
    periods = {name: cycle_time_s(name) for name in (*(WHEEL_CMD[w] for w in WHEELS), VCU_STATUS)}
    if len(set(periods.values())) != 1:
        raise DbcContractError(f"the VCU sends its frames in one cycle, but their GenMsgCycleTime differ: {periods}")
    return periods[VCU_STATUS]


DEFAULT_PERIOD_S = _vcu_cycle_s()  #: s, the DBC's GenMsgCycleTime of WHEEL_CMD_* and VCU_STATUS (20 ms)
DEFAULT_CMD_TIMEOUT_S = 0.3  #: 3 follower periods (DESIGN §6)


@dataclass(frozen=True, slots=True)
class VcuConfig:
    """Tunables of the VCU core.

    :ivar period_s: nominal cycle (s); the per-frame limits are ``limit × period`` at most.
    :ivar cmd_timeout_s: a twist older than this stops the vehicle (TIMEOUT).
    :ivar expect_feedback: WHEEL_FB frames are expected: once a wheel's feedback has been seen,
        losing it (stale, bad counter history) or a STEER/DRIVE fault → MODE FAULT. False
        (``--no-feedback``): feedback is reported but never stops the vehicle.
    :ivar bound_factor: commands beyond this many times a vehicle limit are rejected as invalid.
    :ivar match_drive_lag: give the steering the drives' response. A drive's speed loop lags its
        command more than a steering servo does (vehicle ``[actuators]``: 0.10 s against 0.05 s for
        the presets), so after each new twist the wheels would point along the new twist while
        still rolling at the old one's speeds — a set of wheel velocities no rigid body has: the
        tyres scrub. With this on, the angle targets pass a lead-lag ``(1 + τ_s·s)/(1 + τ_d·s)``
        that turns the servo's response into the drive's (:func:`vcu.stages.match_drive_lag`),
        before the rate limit. Not for align twists (the wheels do not roll) and not when the
        steering is the slower one (the speeds are never delayed: a stop must not wait for a
        filter). A lead-lag rather than a plain first-order lag of τ_d − τ_s: two lags in series
        are not one (the README has the measured slide ratios of both).
    :ivar startup_feedback_wait_s: a (re)started VCU sends no wheel frame until every wheel has
        reported, for at most this long, and then starts from the *measured* angles at zero speed:
        a VCU restarted mid-crab must not command 0° to wheels standing at 47° (its first frames
        would swing them while they still roll). After the wait it starts from 0° for the wheels
        that never reported (none may be there).
    :ivar mismatch_steer_deg, mismatch_speed_mps, mismatch_time_s: a wheel whose measured angle or
        speed differs from what the VCU commanded — passed through the vehicle's actuator lags —
        by more than these tolerances (speed: plus 10 % of the command) for ``mismatch_time_s``
        without a break latches ``fb_mismatch`` (MODE FAULT until an E-stop clear): the wheel
        obeys someone else, or cannot do what it is told. With the presets' lags the prediction
        error of a healthy wheel at the rate and acceleration limits is ≈ 3° and ≈ 0.25 m/s.
    :ivar foreign_quiet_s: a frame on the VCU's own IDs that it did not send (a second VCU, a
        spoofer) latches ``foreign_cmd``; an E-stop clear releases it only after this long without
        one.
    """

    period_s: float = DEFAULT_PERIOD_S
    cmd_timeout_s: float = DEFAULT_CMD_TIMEOUT_S
    expect_feedback: bool = True
    bound_factor: float = 2.0
    match_drive_lag: bool = True
    startup_feedback_wait_s: float = 0.5
    mismatch_steer_deg: float = 10.0
    mismatch_speed_mps: float = 0.3
    mismatch_time_s: float = 0.5
    foreign_quiet_s: float = 1.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.period_s) and 0.0005 <= self.period_s <= 1.0):
            raise ConfigError(f"VCU period must be in 0.5 ms .. 1 s, got {self.period_s!r} s")
        if not (math.isfinite(self.cmd_timeout_s) and self.cmd_timeout_s > 0.0):
            raise ConfigError(f"command timeout must be > 0 s, got {self.cmd_timeout_s!r}")
        if not (math.isfinite(self.bound_factor) and self.bound_factor >= 1.0):
            raise ConfigError(f"bound factor must be >= 1, got {self.bound_factor!r}")
        for name in ("startup_feedback_wait_s", "mismatch_steer_deg", "mismatch_speed_mps", "mismatch_time_s",
                     "foreign_quiet_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ConfigError(f"VcuConfig.{name} must be a finite number >= 0, got {value!r}")
