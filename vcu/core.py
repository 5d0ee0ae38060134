"""The VCU emulator's pure core: body twist in, limited ``WHEEL_CMD_*`` and ``VCU_STATUS`` frames out.

:class:`VcuCore` reads no clock and does no I/O: every input carries its receive time and every call
gets the current time ``t`` (s, any monotonic base, the same for all inputs). The real-time shell
(:mod:`vcu.node`) and a lockstep benchmark run the very same code. One call is one cycle::

    out = core.step(CommandInput(twists=..., estops=...), FeedbackInput(frames=..., tx_failed=...), t)
    for msg in out.frames: bus.send(msg)        # report failures in the next call's tx_failed

Safety behaviour (DESIGN §6), in pipeline order — each stage is a function of :mod:`vcu.stages`:

0. **Start-up and faults around the pipeline** (this module): no wheel frame until every wheel
   reported (at most :attr:`VcuConfig.startup_feedback_wait_s`), then one *take-over* frame — the
   measured angles at zero speed — before the pipeline runs from there; only twists issued after
   the start count; an E-stop latched before a restart is passed in (``estop_latched``) and holds;
   a frame on the VCU's own IDs that it did not send (``foreign_cmd``) or a wheel that does not
   follow its lagged command (``fb_mismatch``) latches MODE FAULT until an E-stop clear.

1. **Validate** each twist: non-finite or absurd (beyond twice a limit of the vehicle file) →
   rejected, ``FAULT_CMD_INVALID`` (until the next valid twist), the last good command is kept.
2. **Mode**: ``ESTOP`` (latched) > ``FAULT`` > ``INIT`` (no usable command yet) > ``TIMEOUT`` (the
   command is older than ``cmd_timeout_s``) > ``ACTIVE``. In every mode but ACTIVE the target
   speed is 0 and the steering is held, and the acceleration stage turns that into a ramp at
   the acceleration limit.
3. **Body limits**: S-AWS drops vy (flag); the yaw-rate limit scales the whole twist.
4. **Kinematics** with the 180° flip and hold-heading at zero speed, and the **steering-limit
   guard** (nearest feasible angle, speed × cos(angle error), ``LIMIT_STEER_ANGLE``). An *align*
   twist (``TwistCommand.align``) gets the angles of its direction and a wheel speed of 0; the
   steering holds until every wheel has stopped rolling (:data:`ALIGN_STILL_SPEED`).
5. **Steering-rate limit**: on a plain (non-align) twist the angle targets first get the drives'
   response (a lead-lag, :func:`vcu.stages.match_drive_lag`, which only ever slows a turn: the
   angles arrive with the speeds, see
   :attr:`VcuConfig.match_drive_lag`); then one common fraction of the way for all wheels (they
   turn together, see :func:`vcu.stages.limit_steer_rate`); then speed × cos(remaining angle
   error) (0 beyond 90°).
6. **Desaturate**: one common factor so no wheel exceeds the speed limit.
7. **Acceleration limit**: one common fraction of the way for all wheels (see
   :func:`vcu.stages.limit_accel` for why common).
8. **Encode** with the COUNTER of the last frame *actually sent* + 1.

Stages 5–8 work on raw DBC integers, starting from the raw values of the last frame of each wheel
that was actually sent (a frame reported in ``tx_failed`` is rolled back: neither its values nor
its COUNTER count), and with ``dt = min(t − t_sent, period)``. So every frame is within every limit
relative to the previous frame on the bus, both per frame (``limit × period``) and per elapsed
time (``limit × Δt``), whatever the timing of the calls. See ``vcu/__init__.py`` for the decisions
on feedback faults, E-stop frames and event-triggered frames.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from enum import IntEnum
from types import MappingProxyType

import can

from bridge.can.codec import (
    ESTOP,
    VCU_STATUS,
    WHEEL_CMD,
    WHEEL_FB,
    CanCodec,
    ChecksumError,
    CodecError,
    CounterError,
    FrameReceiver,
)
from bridge.errors import ConfigError
from bridge.model.kinematics import direction_twist
from bridge.model.vehicle import Vehicle
from vcu import stages
from vcu.stages import CommandBounds, RawLimits

__all__ = [
    "DEFAULT_CMD_TIMEOUT_S",
    "DEFAULT_PERIOD_S",
    "FAULT_NAMES",
    "LIMIT_NAMES",
    "STATE_FAULTS",
    "CommandInput",
    "EstopRequest",
    "FeedbackInput",
    "Mode",
    "RxFrame",
    "StepOutput",
    "TwistCommand",
    "VcuConfig",
    "VcuCore",
    "VcuStatus",
    "WheelOutput",
]

log = logging.getLogger(__name__)

DEFAULT_PERIOD_S = 0.02  #: 50 Hz, the DBC's GenMsgCycleTime of WHEEL_CMD_* and VCU_STATUS
DEFAULT_CMD_TIMEOUT_S = 0.3  #: 3 follower periods (DESIGN §6)
#: ``CMD_AGE`` saturates here (ms); it also means "never received".
CMD_AGE_MAX_MS = 10_000
#: WHEEL_FB FAULT values that stop the vehicle (the module itself says it cannot steer or drive).
#: CMD_TIMEOUT / CMD_INVALID are about our frames (expected at start-up) and are only counted.
WHEEL_FAULTS_STOPPING = frozenset({"STEER_FAULT", "DRIVE_FAULT"})
#: m/s: an align command turns the wheels only once every wheel's measured speed is below this
#: (and every commanded speed is zero): turning a rolling wheel scrubs it sideways. Two DBC steps
#: of WHEEL_SPEED (0.001 m/s): at 0.01 m/s a drive's lag tail still rolled while the wheels turned
#: (15 car-park pairs: 8.0e-8 of C-AWS's slide ratio at rest, 2.1e-8 with this value). The
#: optimizer budgets the wait (``planner.ocp.ModelOptions.dwell_settle_s``).
ALIGN_STILL_SPEED = 0.002
#: s: an align turn starts at the latest this long after every commanded speed became zero, whatever
#: the feedback says (a drive stops in ~0.5 s from the plans' speeds; measured ≤ 0.55 s in lockstep).
ALIGN_STILL_TIMEOUT_S = 1.5
#: Repeated warnings of one kind are logged at most once per this many seconds (core time).
LOG_BURST_S = 5.0

#: Keys of :attr:`VcuStatus.limits` (zenoh status); the CAN flag each maps to is in ``_CAN_LIMIT``.
LIMIT_NAMES = ("steer_angle", "steer_rate", "wheel_speed", "wheel_accel", "yaw_rate", "vy_dropped")
#: Keys of :attr:`VcuStatus.faults`.
FAULT_NAMES = (
    "cmd_invalid", "fb_crc", "fb_counter", "fb_stale", "fb_wheel_fault", "can_tx", "foreign_cmd", "fb_mismatch",
)
# CAN has four LIMIT bits: S-AWS's dropped vy is a steering-geometry limit and the yaw-rate limit
# slows the wheels, so they are reported on the nearest bit rather than hidden from CAN listeners.
_CAN_LIMIT = {
    "LIMIT_STEER_ANGLE": ("steer_angle", "vy_dropped"),
    "LIMIT_STEER_RATE": ("steer_rate",),
    "LIMIT_WHEEL_SPEED": ("wheel_speed", "yaw_rate"),
    "LIMIT_WHEEL_ACCEL": ("wheel_accel",),
}
_CAN_FAULT = {
    "FAULT_CMD_INVALID": "cmd_invalid",
    "FAULT_FB_CRC": "fb_crc",
    "FAULT_FB_COUNTER": "fb_counter",
    "FAULT_FB_STALE": "fb_stale",
    "FAULT_CAN_TX": "can_tx",
    "FAULT_FOREIGN_CMD": "foreign_cmd",
    "FAULT_FB_MISMATCH": "fb_mismatch",
}
#: Faults that describe a state (reported as they are now); the others are events since the last
#: report ("since the last VCU_STATUS", DBC comments).
STATE_FAULTS = frozenset({"cmd_invalid", "fb_stale", "fb_wheel_fault", "foreign_cmd", "fb_mismatch"})
#: Faults that latch MODE FAULT until an E-stop CLEAR (a reset an operator gives on purpose): the
#: bus itself is not trustworthy (:attr:`VcuConfig.foreign_quiet_s`) or a wheel does not do what it
#: is told (:attr:`VcuConfig.mismatch_time_s`) — neither heals by waiting.
LATCHED_FAULTS = ("foreign_cmd", "fb_mismatch")


class Mode(IntEnum):
    """``VCU_STATUS.MODE`` (the DBC's ``VAL_`` table)."""

    INIT = 0
    ACTIVE = 1
    TIMEOUT = 2
    ESTOP = 3
    FAULT = 4


# --------------------------------------------------------------------------------------------------
# Inputs and outputs
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class TwistCommand:
    """A body-twist command as received (not yet validated: may be NaN or absurd)."""

    vx: float  #: m/s, body frame, forward +
    vy: float  #: m/s, body frame, left +
    wz: float  #: rad/s, counter-clockwise +
    t: float  #: s, receive time (core time base)
    #: steer only: turn the wheels to this twist's angles (its direction; the magnitude does not
    #: matter) and hold them there at zero wheel speed — pre-steering at rest without scrubbing
    align: bool = False
    #: s, when the publisher sent it (its ``stamp``) in the core time base; None = ``t``. A twist
    #: is obeyed only if it was *sent* after the VCU started and after the last E-stop clear or
    #: fault recovery: one in flight across a restart or a clear must not resume a drive.
    sent_t: float | None = None

    @property
    def issued_t(self) -> float:
        """When the command was issued (``sent_t``, else the receive time)."""
        return self.t if self.sent_t is None else min(self.sent_t, self.t)


@dataclass(frozen=True, slots=True)
class EstopRequest:
    """An E-stop request from zenoh (``caws.estop/1``); CAN ``ESTOP`` frames come as raw frames."""

    engage: bool  #: True = engage (latch), False = clear
    t: float  #: s, receive time
    source: str = "zenoh"


@dataclass(frozen=True, slots=True)
class CommandInput:
    """Commands received since the previous step, oldest first."""

    twists: tuple[TwistCommand, ...] = ()
    estops: tuple[EstopRequest, ...] = ()
    #: twist payloads the shell rejected since the last step (malformed, oversized, stale, from
    #: the future, replayed): they raise ``cmd_invalid`` like an invalid twist, unless a valid one
    #: arrived too
    rejected: int = 0


@dataclass(frozen=True, slots=True)
class RxFrame:
    """A CAN frame as received from the bus, with its receive time (core time base)."""

    msg: can.Message
    t: float


@dataclass(frozen=True, slots=True)
class FeedbackInput:
    """What came back from the bus since the previous step.

    :ivar frames: received frames, oldest first (WHEEL_FB_*, ESTOP; anything else is counted).
    :ivar tx_failed: names of frames returned by the *previous* step that could not be sent.
    :ivar tx_times: name → when each frame of the previous step actually left (after ``bus.send``
        returned, core time base). The limits of the next frame count from there, not from the
        step time: a send that was late must not let the next frame follow it closely with a full
        period's change (the limits hold between frames *as timed on the bus*).
    """

    frames: tuple[RxFrame, ...] = ()
    tx_failed: frozenset[str] = frozenset()
    tx_times: Mapping[str, float] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class WheelOutput:
    """One wheel's set-point as put in its frame."""

    name: str  #: wheel name (FL, FR, RL, RR)
    steer: float  #: rad
    speed: float  #: m/s, signed contact speed along the heading
    enable: bool
    steer_raw: int  #: STEER_ANGLE in raw DBC units (0.01°)
    speed_raw: int  #: WHEEL_SPEED in raw DBC units (0.001 m/s)


@dataclass(frozen=True, slots=True)
class VcuStatus:
    """The VCU's state after one step (what ``caws/<robot>/vcu/status`` publishes).

    :ivar mode: the mode this step ran in.
    :ivar limits: :data:`LIMIT_NAMES` → whether the limit acted *this step*.
    :ivar faults: :data:`FAULT_NAMES` → state faults as they are now, event faults if they
        happened this step.
    :ivar cmd_age_s: s since the last accepted twist was received; None if none ever was.
    :ivar counters: cumulative counts (commands, frames, errors).
    :ivar wheels: the set-points of this step's frames (vehicle order); the last sent values
        when this step sent no wheel frame.
    :ivar t: s, the step time.
    """

    mode: Mode
    limits: Mapping[str, bool]
    faults: Mapping[str, bool]
    cmd_age_s: float | None
    counters: Mapping[str, int]
    wheels: tuple[WheelOutput, ...]
    t: float

    def to_message(self) -> dict[str, object]:
        """The fields of a ``caws.vcu_status/1`` message (``Outbox.make(**status.to_message())``)."""
        return {
            "mode": self.mode.name,
            "limits": dict(self.limits),
            "faults": dict(self.faults),
            "cmd_age_s": self.cmd_age_s,
            "counters": dict(self.counters),
            "wheels": [
                {"name": w.name, "steer": w.steer, "speed": w.speed, "enable": w.enable} for w in self.wheels
            ],
        }


@dataclass(frozen=True, slots=True)
class StepOutput:
    """Frames to send this cycle (WHEEL_CMD FL, FR, RL, RR, then VCU_STATUS) and the status."""

    frames: tuple[can.Message, ...]
    status: VcuStatus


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
        filter). Measured in lockstep on 15 car-park pairs (every 7th): slide ratio 5.3e-6 →
        3.6e-7 (C-AWS), 3.7e-6 → 4.5e-7 (S-AWS); a plain first-order lag of τ_d − τ_s in its place
        (an approximation: two lags in series are not one) reached 6.6e-7 and 5.0e-7.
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


@dataclass(slots=True)
class _Sent:
    """The last frame of one wheel that was actually sent (the reference of every limit)."""

    steer_raw: int
    speed_raw: int
    t: float | None  # None: nothing sent yet (the first frame may use one full period)
    counter: int  # COUNTER of the next frame


@dataclass(slots=True)
class _Pending:
    """Frames returned by the last step, not yet confirmed sent."""

    wheels: dict[int, _Sent] = field(default_factory=dict)  # vehicle index → state if sent
    status_counter: int | None = None
    status_events: dict[str, bool] = field(default_factory=dict)


# --------------------------------------------------------------------------------------------------
# The core
# --------------------------------------------------------------------------------------------------


class VcuCore:
    """Deterministic VCU: see the module docstring for the pipeline.

    :param vehicle: the vehicle (wheels FL, FR, RL, RR; any order in the file).
    :param config: :class:`VcuConfig`.
    :param codec: the DBC codec (default: the shipped DBC). The core sets COUNTER itself.
    :param estop_latched: start with the E-stop latched (the shell persists the latch: it survives
        a crash and restart of the VCU until an explicit clear).
    :param start_t: when the VCU started (core time base; default: the first step's ``t``). Only
        twists issued after it are obeyed.
    :raises ConfigError: a vehicle the DBC cannot carry.
    """

    def __init__(
        self,
        vehicle: Vehicle,
        config: VcuConfig | None = None,
        codec: CanCodec | None = None,
        *,
        estop_latched: bool = False,
        start_t: float | None = None,
    ) -> None:
        self.vehicle = vehicle
        self.config = config or VcuConfig()
        self.codec = codec or CanCodec()
        self.limits = RawLimits.from_vehicle(vehicle, self.codec)
        self.bounds = CommandBounds.for_vehicle(vehicle, self.config.bound_factor)
        #: shape the angles like the drives respond (VcuConfig.match_drive_lag; only if they are slower)
        self._match_lag = self.config.match_drive_lag and vehicle.drive_time_constant > vehicle.steer_time_constant
        self._steer_filter: tuple[float, ...] | None = None  #: the lead-lag's state (raw units)
        self._filter_t = 0.0  #: when the lead-lag last advanced
        self._zero_since: float | None = None  #: since when every commanded speed is zero
        self._names = vehicle.wheel_names
        self._cmd_names = tuple(WHEEL_CMD[w] for w in self._names)
        self._fb_names = tuple(WHEEL_FB[w] for w in self._names)
        self._cmd_index = {n: i for i, n in enumerate(self._cmd_names)}
        #: IDs only this VCU may send: seeing one that it did not send is a foreign sender
        self._own_ids = frozenset(self.codec.message_id(n) for n in (*self._cmd_names, VCU_STATUS))
        self._foreign_last = -math.inf  #: receive time of the last foreign frame
        self._latched: set[str] = set()  #: LATCHED_FAULTS in force
        self._started = False  #: a wheel frame was produced (the start-up wait is over)
        self._start_t = start_t
        #: per wheel: the commanded angle (deg) and speed (m/s) through the actuator lags
        self._predicted: list[tuple[float, float]] | None = None
        self._predicted_t = 0.0
        self._mismatch_since: list[float | None] = [None] * len(self._names)
        self.receiver = FrameReceiver(self.codec, [*self._fb_names, ESTOP])
        self._estop_id = self.codec.message_id(ESTOP)
        self._counter_mask = 0xF
        # Start at 0 (or the nearest angle inside the limits), speed 0.
        self._sent = [
            _Sent(min(max(0, lo), hi), 0, None, 0)
            for lo, hi in zip(self.limits.angle_lo, self.limits.angle_hi, strict=True)
        ]
        self._status_counter = 0
        self._pending = _Pending()
        self._last_twist: TwistCommand | None = None  # last accepted (valid) twist
        self._cmd_invalid = False
        self._release_t = -math.inf  # twists received at or before this are not obeyed
        self._estop = bool(estop_latched)
        self._fault = False
        self._t: float | None = None
        self._mode_now = Mode.INIT
        self._log_state: dict[str, tuple[float, int]] = {}
        self._targets_memo: tuple[tuple[float, float, float, tuple[int, ...]], stages.WheelTargets] | None = None
        self._align_settled = False  # an align command found every wheel still: it may turn them
        self._events = dict.fromkeys(FAULT_NAMES, False)  # event faults since the last VCU_STATUS
        self._limits_acc = dict.fromkeys(LIMIT_NAMES, False)  # limits since the last VCU_STATUS
        self._wheels_out: tuple[WheelOutput, ...] = self._wheel_outputs(
            [s.steer_raw for s in self._sent], [0] * len(self._sent), False
        )
        self._n: dict[str, int] = dict.fromkeys(
            (
                "steps",
                "twists_accepted",
                "twists_rejected",
                "estop_engaged",
                "estop_cleared",
                "estop_ignored",
                "frames_encoded",
                "tx_failed",
                "encode_errors",
                "time_backwards",
                "foreign_frames",
                "twists_before_start",
            ),
            0,
        )

    # ---- public state ----------------------------------------------------------------------

    @property
    def mode(self) -> Mode:
        """The mode of the last step (INIT before the first)."""
        return self._mode_now

    def can_filters(self) -> list[dict[str, int | bool]]:
        """python-can filters for the IDs this core reads: feedback, E-stop, and its own IDs (to see a
        foreign sender). A flood of other IDs then costs nothing here (in the kernel on SocketCAN,
        on the frame header on the zenoh bus)."""
        ids = sorted({*(self.codec.message_id(n) for n in self._fb_names), self._estop_id, *self._own_ids})
        return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids]

    @property
    def estop_latched(self) -> bool:
        """Whether the E-stop is latched now (what the shell persists)."""
        return self._estop

    @property
    def latched_faults(self) -> frozenset[str]:
        """The :data:`LATCHED_FAULTS` in force (released by an E-stop clear)."""
        return frozenset(self._latched)

    @property
    def counters(self) -> dict[str, int]:
        """Cumulative counts of the core and of its CAN receiver (``rx_*``)."""
        rx = self.receiver.stats
        return {
            **self._n,
            "rx_accepted": rx.accepted,
            "rx_ignored": rx.ignored,
            "rx_unknown": rx.unknown,
            "rx_dlc": rx.dlc,
            "rx_checksum": rx.checksum,
            "rx_counter_repeated": rx.counter_repeated,
            "rx_counter_skipped": rx.counter_skipped,
            "rx_range": rx.range,
        }

    # ---- the cycle -------------------------------------------------------------------------

    def step(
        self, command: CommandInput | None, feedback: FeedbackInput | None, t: float, *, cyclic: bool = True
    ) -> StepOutput:
        """Run one cycle at time ``t``.

        :param command: twists and zenoh E-stop requests received since the last step.
        :param feedback: CAN frames received since the last step, and which of the last step's
            frames failed to send.
        :param t: s, now (same base as the inputs' receive times; must not go backwards — if it
            does, the step allows no change at all).
        :param cyclic: True for the fixed cycle (wheel frames and VCU_STATUS). False for an
            event-triggered step on a fresh command: wheel frames only, and only if a set-point
            changed (the limits hold all the same: they use the time since the last frame).
        """
        command = command or CommandInput()
        feedback = feedback or FeedbackInput()
        if self._t is not None and t < self._t:
            self._n["time_backwards"] += 1
            self._warn("time", self._t, "step time went backwards (%.6f < %.6f): no change allowed", t, self._t)
            t = self._t
        self._t = t
        self._n["steps"] += 1
        if self._start_t is None:
            self._start_t = t
        elif self._n["steps"] == 1:
            self._release_t = max(self._release_t, self._start_t)  # only twists issued after our start

        self._commit(feedback.tx_failed, feedback.tx_times)
        step_faults = dict.fromkeys(FAULT_NAMES, False)
        if feedback.tx_failed:
            step_faults["can_tx"] = True
        estops = self._receive_frames(feedback.frames, step_faults)
        estops.extend(command.estops)
        estops.sort(key=lambda e: e.t)  # stable: zenoh and CAN requests in arrival order
        for req in estops:
            self._apply_estop(req)
        if command.rejected > 0:
            self._n["twists_rejected"] += command.rejected
            self._cmd_invalid = True
        for twist in command.twists:
            self._accept_twist(twist)
        step_faults["cmd_invalid"] = self._cmd_invalid

        # ---- mode
        fb_stale, fb_invalid, wheel_fault = self._feedback_health(t)
        step_faults["fb_stale"] = fb_stale
        step_faults["fb_wheel_fault"] = wheel_fault
        self._check_mismatch(t)
        for name in LATCHED_FAULTS:
            step_faults[name] = name in self._latched
        fault = bool(self._latched) or (self.config.expect_feedback and (fb_invalid or wheel_fault))
        if self._fault and not fault:
            self._release_t = t  # recovered: obey only twists received from now on
            log.info("feedback fault cleared; waiting for a fresh command")
        elif fault and not self._fault:
            log.warning("fault: stopping (stale=%s invalid=%s wheel=%s latched=%s)", fb_stale, fb_invalid,
                        wheel_fault, sorted(self._latched))
        self._fault = fault
        mode = self._mode(t)
        self._mode_now = mode

        # ---- targets
        limits = dict.fromkeys(LIMIT_NAMES, False)
        lagged = False  # the angles get the drives' response (plain twists only, not align)
        first_frame = not self._started
        may_send = self._start_from_feedback(t)
        first_frame = first_frame and may_send
        last_steer = [s.steer_raw for s in self._sent]
        last_speed = [s.speed_raw for s in self._sent]
        if mode is Mode.ACTIVE:
            assert self._last_twist is not None
            tw = self._last_twist
            body = stages.body_limits(self.vehicle, tw.vx, tw.vy, tw.wz)
            limits["vy_dropped"] = body.vy_dropped
            limits["yaw_rate"] = body.yaw_limited and not tw.align
            # an align twist: its direction only (normalised after S-AWS dropped vy)
            vx, vy, wz = body.vx, body.vy, body.wz
            if tw.align:
                vx, vy, wz = direction_twist(self.vehicle, vx, vy, wz)
            key = (vx, vy, wz, tuple(last_steer))
            if self._targets_memo is not None and self._targets_memo[0] == key:
                tg = self._targets_memo[1]  # steady state: same twist, same angles (saves ~1/4 step)
            else:
                prev = [self.limits.angle_rad(r) for r in last_steer]
                tg = stages.wheel_targets(self.vehicle, vx, vy, wz, prev)
                self._targets_memo = (key, tg)
            limits["steer_angle"] = any(tg.infeasible)
            steer_target = stages.quantise_steer(tg.steer, self.limits)
            speed_wanted = tg.speed
            if tw.align:
                speed_wanted = (0.0,) * len(tg.speed)
                # turning a rolling wheel scrubs: stop first. Latched once still, so measurement
                # noise (or a scrub radius) does not make the turn stop and go.
                self._align_settled = self._align_settled or not self._rolling(t, last_speed)
                if not self._align_settled:
                    steer_target = tuple(last_steer)
            else:
                self._align_settled = False
                lagged = self._match_lag
        else:
            self._align_settled = False
            steer_target = tuple(last_steer)
            if mode is Mode.INIT:
                steer_target = self._measured_steer(t, steer_target)
            speed_wanted = (0.0,) * len(last_steer)

        # ---- rate, alignment, speed, acceleration (raw units, from the last frame sent)
        dts = [self._dt(s, t) for s in self._sent]
        steer_goal = steer_target  # where the wheels must point (the speeds are scaled by it)
        if lagged:
            if self._steer_filter is None:  # from where the wheels were sent to, one cycle ago
                self._steer_filter = tuple(float(v) for v in last_steer)
                dt_f = max(dts)
            else:  # its own clock: sent frames may lag (TX errors, event steps without a change)
                dt_f = min(max(t - self._filter_t, 0.0), self.config.period_s)
            self._filter_t = t
            steer_target, self._steer_filter = stages.match_drive_lag(
                steer_target, self._steer_filter, last_steer, dt_f,
                self.vehicle.steer_time_constant, self.vehicle.drive_time_constant,
            )
        else:
            self._steer_filter = None
        steer_new, limits["steer_rate"] = stages.limit_steer_rate(
            steer_target, last_steer, [self.limits.steer_step(dt) for dt in dts]
        )
        speed_aligned = stages.align_speed(speed_wanted, steer_goal, steer_new, self.limits)
        speed_target, limits["wheel_speed"] = stages.desaturate(speed_aligned, self.limits)
        speed_new, limits["wheel_accel"] = stages.limit_accel(
            speed_target, last_speed, [self.limits.speed_step(dt) for dt in dts]
        )
        if first_frame:  # the take-over frame: where the wheels are, at rest; the ramp starts next cycle
            steer_new, speed_new = tuple(last_steer), (0,) * len(last_speed)
        enable = mode is Mode.ACTIVE or any(v != 0 for v in speed_new)

        # ---- frames
        changed = steer_new != tuple(last_steer) or speed_new != tuple(last_speed)
        frames: list[can.Message] = []
        if may_send and (cyclic or changed):
            frames.extend(self._encode_wheels(steer_new, speed_new, enable, t, step_faults))
            self._wheels_out = self._wheel_outputs(steer_new, speed_new, enable)
        for k, v in limits.items():
            self._limits_acc[k] = self._limits_acc[k] or v
        for k in FAULT_NAMES:
            if k not in STATE_FAULTS and step_faults[k]:
                self._events[k] = True
        if cyclic:
            status_frame = self._encode_status(mode, t, step_faults)
            if status_frame is not None:
                frames.append(status_frame)
        status = VcuStatus(
            mode=mode,
            limits=MappingProxyType(limits),
            faults=MappingProxyType(step_faults),
            cmd_age_s=self._cmd_age(t),
            counters=MappingProxyType(self.counters),
            wheels=self._wheels_out,
            t=t,
        )
        return StepOutput(tuple(frames), status)

    # ---- commands --------------------------------------------------------------------------

    def _accept_twist(self, twist: TwistCommand) -> None:
        reason = stages.validate_twist(self.vehicle, self.bounds, twist.vx, twist.vy, twist.wz, align=twist.align)
        if reason is not None:
            self._n["twists_rejected"] += 1
            self._warn("twist", twist.t, "rejected body twist: %s (keeping the last valid command)", reason)
            self._cmd_invalid = True
            return
        self._n["twists_accepted"] += 1
        self._cmd_invalid = False
        if self._last_twist is None or twist.t >= self._last_twist.t:
            self._last_twist = twist

    def _warn(self, key: str, t: float, fmt: str, *args: object) -> None:
        """Log at most once per :data:`LOG_BURST_S` of core time per ``key`` (a flood of bad input
        must stay visible without drowning the log), with the count suppressed since."""
        last, suppressed = self._log_state.get(key, (-math.inf, 0))
        if t - last < LOG_BURST_S:
            self._log_state[key] = (last, suppressed + 1)
            return
        if suppressed:
            fmt += " (%d similar not logged)"
            args = (*args, suppressed)
        self._log_state[key] = (t, 0)
        log.warning(fmt, *args)

    def _apply_estop(self, req: EstopRequest) -> None:
        if req.engage:
            self._n["estop_engaged"] += 1
            if not self._estop:
                log.warning("E-stop engaged (%s)", req.source)
            self._estop = True
            return
        self._n["estop_cleared"] += 1
        released = False
        if self._estop:
            log.warning("E-stop cleared (%s); waiting for a fresh command", req.source)
            self._estop = False
            released = True
        if self._latched:  # the clear is also the operator's fault reset
            if "foreign_cmd" in self._latched and req.t - self._foreign_last < self.config.foreign_quiet_s:
                log.warning("clear (%s): a foreign sender was on the VCU's IDs %.2f s ago; fault kept",
                            req.source, req.t - self._foreign_last)
                self._latched.discard("fb_mismatch")
            else:
                log.warning("clear (%s): latched faults %s reset; waiting for a fresh command",
                            req.source, sorted(self._latched))
                self._latched.clear()
                self._mismatch_since = [None] * len(self._names)
            released = True
        if released:
            self._release_t = req.t

    def _receive_frames(self, frames: tuple[RxFrame, ...], faults: dict[str, bool]) -> list[EstopRequest]:
        """Check every frame; bad ones are counted and dropped. Returns the E-stop requests.

        ESTOP frames: ENGAGE is honoured even with a bad COUNTER (a repeated or replayed stop can
        only stop the robot). CLEAR only in sequence on a live stream: with a good COUNTER *and*
        after another valid ESTOP frame within the stream's timeout — the receiver accepts any
        COUNTER as the first frame after silence, so a lone replayed CLEAR would pass the counter
        check alone. (A sender repeats its request every 100 ms, DBC; its second CLEAR clears.)
        A bad CRC means the REQUEST bits cannot be trusted at all: dropped.
        """
        estops: list[EstopRequest] = []
        estop_id = self._estop_id
        for rx in frames:
            if rx.msg.arbitration_id in self._own_ids and not rx.msg.is_extended_id:
                # the VCU's bus never delivers its own frames (no receive_own_messages), so every
                # one here is foreign; python-can's is_rx cannot tell (SocketCAN marks frames of
                # any socket on this host is_rx=False)
                self._foreign(rx, faults)
                continue
            live = rx.msg.arbitration_id == estop_id and not self.receiver.stale(ESTOP, rx.t)
            try:
                frame = self.receiver.receive(rx.msg, rx.t)
            except CounterError as exc:
                if exc.message == ESTOP:
                    if exc.frame["REQUEST"] == "ENGAGE":
                        estops.append(EstopRequest(True, rx.t, "CAN (counter error)"))
                    else:
                        self._n["estop_ignored"] += 1
                else:
                    faults["fb_counter"] = True
                continue
            except ChecksumError as exc:
                if exc.message in self._fb_names:
                    faults["fb_crc"] = True
                continue
            except CodecError:
                continue  # unknown ID, DLC, range: counted by the receiver
            if frame is None or frame.name != ESTOP:
                continue
            request = frame["REQUEST"]
            if request == "ENGAGE" or (request == "CLEAR" and live):
                estops.append(EstopRequest(request == "ENGAGE", rx.t, "CAN"))
            else:
                self._n["estop_ignored"] += 1  # NONE is invalid by the DBC; a lone CLEAR, see above
        return estops

    def _foreign(self, rx: RxFrame, faults: dict[str, bool]) -> None:
        """A frame on our own IDs that we did not send: a second VCU or a spoofer. Like a production
        safety layer's relay-malfunction check, the bus is then not ours alone: latch a FAULT (the
        wheel modules may be obeying the other sender)."""
        self._n["foreign_frames"] += 1
        self._foreign_last = rx.t
        faults["foreign_cmd"] = True
        if "foreign_cmd" not in self._latched:
            name = self.codec.message_name(rx.msg.arbitration_id)
            log.error("foreign sender: a %s frame this VCU did not send (a second VCU or a spoofer on the bus); "
                      "FAULT until the bus is quiet for %g s and an E-stop clear", name, self.config.foreign_quiet_s)
            self._latched.add("foreign_cmd")

    def _start_from_feedback(self, t: float) -> bool:
        """Whether wheel frames may go out. Before the first one: wait (at most
        :attr:`VcuConfig.startup_feedback_wait_s`) for every wheel's feedback, then start from the
        measured angles at zero speed — a restarted VCU takes over from where the wheels are."""
        if self._started:
            return True
        measured = self._measured_steer(t, tuple(s.steer_raw for s in self._sent))
        heard = all(self.receiver.valid(n, t) for n in self._fb_names)
        waited = self._start_t is not None and t - self._start_t >= self.config.startup_feedback_wait_s
        if self.config.expect_feedback and not heard and not waited:
            return False
        for i, raw in enumerate(measured):
            self._sent[i].steer_raw = raw
        self._steer_filter = None
        self._targets_memo = None
        self._started = True
        if heard:
            log.info("starting from the measured wheel angles %s (deg)",
                     [round(r * self.limits.angle_res_deg, 2) for r in measured])
        else:
            log.info("starting without feedback from %s", [n for n in self._fb_names if not self.receiver.valid(n, t)])
        return True

    def _check_mismatch(self, t: float) -> None:
        """Latch ``fb_mismatch`` when a wheel's valid feedback disagrees with its lagged command."""
        if not (self.config.expect_feedback and self._started):
            return
        res_a, res_s = self.limits.angle_res_deg, self.limits.speed_res
        cmd = [(s.steer_raw * res_a, s.speed_raw * res_s) for s in self._sent]
        if self._predicted is None:
            self._predicted, self._predicted_t = cmd, t
            return
        dt = max(0.0, t - self._predicted_t)
        self._predicted_t = t
        ka = 1.0 - math.exp(-dt / max(self.vehicle.steer_time_constant, 1e-6))
        ks = 1.0 - math.exp(-dt / max(self.vehicle.drive_time_constant, 1e-6))
        self._predicted = [(pa + (ca - pa) * ka, ps + (cs - ps) * ks)
                           for (pa, ps), (ca, cs) in zip(self._predicted, cmd, strict=True)]
        cfg = self.config
        for i, name in enumerate(self._fb_names):
            if not self.receiver.valid(name, t):
                self._mismatch_since[i] = None
                continue
            latest = self.receiver.latest(name)
            assert latest is not None
            pa, ps = self._predicted[i]
            bad = (abs(float(latest["STEER_ANGLE"]) - pa) > cfg.mismatch_steer_deg
                   or abs(float(latest["WHEEL_SPEED"]) - ps) > cfg.mismatch_speed_mps + 0.1 * abs(ps))
            if not bad:
                self._mismatch_since[i] = None
                continue
            since = self._mismatch_since[i]
            if since is None:
                self._mismatch_since[i] = t
            elif t - since >= cfg.mismatch_time_s and "fb_mismatch" not in self._latched:
                log.error("wheel %s does not follow its commands for %.2f s (measured %.1f deg %.3f m/s, "
                          "expected %.1f deg %.3f m/s): FAULT until an E-stop clear", self._names[i], t - since,
                          float(latest["STEER_ANGLE"]), float(latest["WHEEL_SPEED"]), pa, ps)
                self._latched.add("fb_mismatch")

    def _feedback_health(self, t: float) -> tuple[bool, bool, bool]:
        """(stale, invalid, stopping wheel fault) over the wheels whose feedback was ever seen.

        A wheel never heard from counts as none of these: before the first feedback frame (or
        with no wheel modules at all) the VCU runs; losing feedback it had is what is a fault.
        """
        stale = invalid = wheel_fault = False
        rx = self.receiver
        for name in self._fb_names:
            latest = rx.latest(name)
            if latest is None:
                continue
            is_stale = rx.stale(name, t)
            stale = stale or is_stale
            invalid = invalid or not rx.valid(name, t)
            if not is_stale and latest["FAULT"] in WHEEL_FAULTS_STOPPING:
                wheel_fault = True
        if not self.config.expect_feedback:
            stale = False
        return stale, invalid, wheel_fault

    def _rolling(self, t: float, last_speed: Sequence[int]) -> bool:
        """Whether any wheel still rolls: a speed in the last frames sent, or (where feedback is
        valid) a measured speed above :data:`ALIGN_STILL_SPEED` — a drive lags its command. Not
        longer than :data:`ALIGN_STILL_TIMEOUT_S` after the commanded speeds reached zero: a speed
        reading that never settles (noise, an offset) must not block the turn for good."""
        if any(v != 0 for v in last_speed):
            self._zero_since = None
            return True
        if self._zero_since is None:
            self._zero_since = t
        if t - self._zero_since >= ALIGN_STILL_TIMEOUT_S:
            return False
        for name in self._fb_names:
            if self.receiver.valid(name, t):
                latest = self.receiver.latest(name)
                assert latest is not None
                if abs(float(latest["WHEEL_SPEED"])) > ALIGN_STILL_SPEED:
                    return True
        return False

    def _measured_steer(self, t: float, held: tuple[int, ...]) -> tuple[int, ...]:
        """INIT: steer toward the measured angles (rate-limited later), so the first ACTIVE frame
        starts where the wheels really are instead of stepping them to our start value."""
        out = list(held)
        for i, name in enumerate(self._fb_names):
            if self.receiver.valid(name, t):
                latest = self.receiver.latest(name)
                assert latest is not None
                deg = float(latest["STEER_ANGLE"])
                raw = round(deg / self.limits.angle_res_deg)
                out[i] = min(max(raw, self.limits.angle_lo[i]), self.limits.angle_hi[i])
        return tuple(out)

    def _mode(self, t: float) -> Mode:
        if self._estop:
            return Mode.ESTOP
        if self._fault:
            return Mode.FAULT
        tw = self._last_twist
        if tw is None or tw.issued_t <= self._release_t:
            return Mode.INIT
        if t - tw.t > self.config.cmd_timeout_s:
            return Mode.TIMEOUT
        return Mode.ACTIVE

    def _cmd_age(self, t: float) -> float | None:
        tw = self._last_twist
        return None if tw is None else max(0.0, t - tw.t)

    def _dt(self, sent: _Sent, t: float) -> float:
        if sent.t is None:
            return self.config.period_s
        return max(0.0, min(t - sent.t, self.config.period_s))

    # ---- transmit bookkeeping --------------------------------------------------------------

    def _commit(self, failed: frozenset[str], tx_times: Mapping[str, float]) -> None:
        """Make the last step's frames the reference, except those that failed to send; each sent
        frame counts from when it actually left (``tx_times``), if later than its step."""
        pending = self._pending
        for i, state in pending.wheels.items():
            name = self._cmd_names[i]
            if name in failed:
                self._n["tx_failed"] += 1
            else:
                sent_at = tx_times.get(name)
                if sent_at is not None and state.t is not None and sent_at > state.t:
                    state.t = sent_at
                self._sent[i] = state
        if pending.status_counter is not None:
            if VCU_STATUS in failed:
                self._n["tx_failed"] += 1
                # The report did not go out: its events are still unreported.
                for k, v in pending.status_events.items():
                    self._events[k] = self._events[k] or v
            else:
                self._status_counter = (pending.status_counter + 1) & self._counter_mask
        unknown = failed - {*self._cmd_names, VCU_STATUS}
        if unknown:
            log.debug("tx_failed names not sent by the last step: %s", sorted(unknown))
        self._pending = _Pending()

    def _encode_wheels(
        self, steer: tuple[int, ...], speed: tuple[int, ...], enable: bool, t: float, faults: dict[str, bool]
    ) -> list[can.Message]:
        out = []
        res_a, res_s = self.limits.angle_res_deg, self.limits.speed_res
        for i, name in enumerate(self._cmd_names):
            counter = self._sent[i].counter
            try:
                msg = self.codec.encode(
                    name,
                    {"STEER_ANGLE": steer[i] * res_a, "WHEEL_SPEED": speed[i] * res_s, "ENABLE": int(enable)},
                    counter=counter,
                    timestamp=t,
                )
            except CodecError as exc:  # cannot happen with in-range raw values; never crash the loop
                self._n["encode_errors"] += 1
                faults["can_tx"] = True
                log.error("cannot encode %s: %s (frame not sent)", name, exc)
                continue
            self._n["frames_encoded"] += 1
            self._pending.wheels[i] = _Sent(steer[i], speed[i], t, (counter + 1) & self._counter_mask)
            out.append(msg)
        return out

    def _encode_status(self, mode: Mode, t: float, faults: dict[str, bool]) -> can.Message | None:
        signals: dict[str, int] = {"MODE": int(mode)}
        for flag, names in _CAN_LIMIT.items():
            signals[flag] = int(any(self._limits_acc[n] for n in names))
        for flag, name in _CAN_FAULT.items():
            value = faults[name] if name in STATE_FAULTS else self._events[name] or faults[name]
            signals[flag] = int(value)
        age = self._cmd_age(t)
        signals["CMD_AGE"] = CMD_AGE_MAX_MS if age is None else min(int(age * 1000.0), CMD_AGE_MAX_MS)
        try:
            msg = self.codec.encode(VCU_STATUS, signals, counter=self._status_counter, timestamp=t)
        except CodecError as exc:
            self._n["encode_errors"] += 1
            log.error("cannot encode %s: %s", VCU_STATUS, exc)
            return None
        self._n["frames_encoded"] += 1
        self._pending.status_counter = self._status_counter
        self._pending.status_events = dict(self._events)
        self._events = dict.fromkeys(FAULT_NAMES, False)
        self._limits_acc = dict.fromkeys(LIMIT_NAMES, False)
        return msg

    def _wheel_outputs(self, steer: Sequence[int], speed: Sequence[int], enable: bool) -> tuple[WheelOutput, ...]:
        res_s = self.limits.speed_res
        return tuple(
            WheelOutput(name, self.limits.angle_rad(a), round(v * res_s, 6), enable, a, v)
            for name, a, v in zip(self._names, steer, speed, strict=True)
        )
