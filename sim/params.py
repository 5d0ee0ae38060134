"""The simulator's tunables (:class:`SimParams`), with the defaults ``python -m sim`` uses.

The feedback/pose period is the DBC's ``GenMsgCycleTime`` of ``WHEEL_FB_*``, read from the codec
(:func:`bridge.can.codec.cycle_time_s`), so the sim cannot disagree with the DBC and the VCU about it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

from bridge.can.codec import WHEEL_FB, cycle_time_s
from bridge.errors import ConfigError

__all__ = ["PLANTS", "SimParams", "feedback_period_s"]

#: the plants :attr:`SimParams.plant` names
PLANTS = ("kinematic", "dynamic")


def feedback_period_s() -> float:
    """s, the DBC's cycle time of the ``WHEEL_FB_*`` frames (the wheel modules' feedback, 50 Hz)."""
    return cycle_time_s(WHEEL_FB["FL"])


@dataclass(frozen=True, slots=True)
class SimParams:
    """Every tunable of the simulator, with the defaults ``python -m sim`` uses.

    The actuator *limits* (steering rate, wheel acceleration, wheel speed, steering range) are not
    here: they belong to the vehicle description (DESIGN §3), so the sim cannot disagree with the
    planner and the VCU about them.

    :ivar steer_time_constant_s: s, first-order lag of a steering servo below its rate limit; 0 gives
        a pure rate limiter. None (default): the vehicle file's ``[actuators]`` value (0.05 s for
        the presets: a stiff position loop of an industrial steering actuator, bandwidth ≈ 3 Hz),
        which the VCU also knows; set it to model a plant that differs from its description.
    :ivar drive_time_constant_s: s, first-order lag of a drive's speed loop below its acceleration
        limit; 0 gives a pure ramp. None (default): the vehicle's (0.10 s for the presets: a
        traction motor with a heavy vehicle on it).
    :ivar watchdog_timeout_s: s without a valid command after which a wheel module stops on its own
        (holds the steering, brakes at the acceleration limit) and reports ``CMD_TIMEOUT``. 0.2 s =
        10 ``WHEEL_CMD`` cycles of 20 ms, the DBC's definition of ``CMD_TIMEOUT``.
    :ivar physics_period_s: s, fixed integration step of :class:`SimCore` (100 Hz).
    :ivar output_period_s: s, period of ``WHEEL_FB_*`` frames and pose messages (50 Hz, the DBC's
        ``GenMsgCycleTime`` of ``WHEEL_FB_*``); a whole multiple of ``physics_period_s``.
    :ivar steer_tolerance_rad: rad, how far beyond its mechanical limit a commanded angle may lie and
        still count as valid (one 0.01° DBC step of rounding, plus margin). Beyond it the wheel still
        goes to its stop, and the feedback reports ``CMD_INVALID``.
    :ivar speed_tolerance_mps: m/s, the same for the commanded speed beyond ``max_wheel_speed``.
    :ivar max_catchup_s: s, the most simulated time one :meth:`SimCore.step` call catches up; after a
        longer stall (a suspended process) the clock skips ahead instead of replaying the gap.
    :ivar plant: which physics: ``"kinematic"`` (:class:`sim.plant.Plant`: the least-squares twist of
        the wheels, fast, no mass) or ``"dynamic"`` (:class:`sim.dynamics.DynamicPlant`: a MuJoCo
        rigid body with the vehicle file's ``[dynamics]`` mass, inertia and tyre friction).
    :ivar dynamic_timestep_s: s, the dynamic plant's MuJoCo step (at most; each physics tick is cut
        into whole steps). 2 ms: a fifth of the servos' and contacts' time scales, and 5 steps a tick.
    """

    steer_time_constant_s: float | None = None
    drive_time_constant_s: float | None = None
    watchdog_timeout_s: float = 0.20
    physics_period_s: float = 0.01
    output_period_s: float = field(default_factory=feedback_period_s)
    steer_tolerance_rad: float = math.radians(0.02)
    speed_tolerance_mps: float = 0.002
    max_catchup_s: float = 0.5
    plant: str = "kinematic"
    dynamic_timestep_s: float = 0.002

    def __post_init__(self) -> None:
        if self.plant not in PLANTS:
            raise ConfigError(f"must be one of {', '.join(PLANTS)}, got {self.plant!r}", field="SimParams.plant")
        for f in fields(self):
            if f.name == "plant":
                continue
            value = getattr(self, f.name)
            if value is None and f.name.endswith("_time_constant_s"):
                continue
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0.0):
                raise ConfigError(f"must be a finite number >= 0, got {value!r}", field=f"SimParams.{f.name}")
        for name in ("physics_period_s", "output_period_s", "dynamic_timestep_s"):
            if getattr(self, name) <= 0.0:
                raise ConfigError("must be > 0", field=f"SimParams.{name}")
        ratio = self.output_period_s / self.physics_period_s
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ConfigError(
                f"must be a whole multiple of physics_period_s ({self.physics_period_s} s)",
                field="SimParams.output_period_s",
            )

    @property
    def output_every(self) -> int:
        """Physics ticks per output (feedback frames, pose)."""
        return round(self.output_period_s / self.physics_period_s)

