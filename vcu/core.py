"""The VCU emulator's pure core: body twist in, limited ``WHEEL_CMD_*`` and ``VCU_STATUS`` frames out.

:class:`VcuCore` reads no clock and does no I/O: every input carries its receive time and every call
gets the current time ``t`` (s, any monotonic base, the same for all inputs). The real-time shell
(:mod:`vcu.node`) and a lockstep benchmark run the very same code. One call is one cycle::

    out = core.step(CommandInput(twists=..., estops=...), FeedbackInput(frames=..., tx_failed=...), t)
    for msg in out.frames: bus.send(msg)        # report failures in the next call's tx_failed

Safety behaviour (DESIGN §6), in pipeline order — each stage is a function of :mod:`vcu.stages`:

0. **Start-up and faults around the pipeline** (this module and :mod:`vcu.supervisor`): no wheel frame until every wheel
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
time (``limit × Δt``), whatever the timing of the calls (:mod:`vcu.transmit`). See
``vcu/__init__.py`` for the decisions on feedback faults, E-stop frames and event-triggered frames.

Where things are: :mod:`vcu.interface` (inputs, outputs, :class:`Mode` and the status names,
derived from the DBC), :mod:`vcu.config` (:class:`VcuConfig`, the cycle from the DBC),
:mod:`vcu.supervisor` (E-stop, faults, mode), :mod:`vcu.transmit` (sent-frame reference, encoding),
:mod:`vcu.stages` (the limiting stages), this module (:class:`VcuCore`: one cycle as named steps).
This module is the entry point ``caws.cores: vcu = "vcu.core"``: it re-exports every name a
caller of the core needs (the lockstep runner uses ``VcuCore``, ``CommandInput``,
``FeedbackInput``, ``RxFrame``, ``TwistCommand``).
"""
from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import TYPE_CHECKING

import can

from bridge.burst_log import BurstLog
from bridge.can.codec import ESTOP, VCU_STATUS, WHEEL_CMD, WHEEL_FB, CanCodec
from bridge.model.kinematics import direction_twist
from bridge.model.vehicle import Vehicle
from vcu import stages
from vcu.config import DEFAULT_CMD_TIMEOUT_S, DEFAULT_PERIOD_S, VcuConfig
from vcu.interface import (
    CMD_AGE_MAX_MS,
    FAULT_NAMES,
    LATCHED_FAULTS,
    LIMIT_NAMES,
    STATE_FAULTS,
    WHEEL_FAULTS_STOPPING,
    CommandInput,
    EstopRequest,
    FeedbackInput,
    Mode,
    RxFrame,
    StepOutput,
    TwistCommand,
    VcuStatus,
    WheelOutput,
)
from vcu.stages import CommandBounds, RawLimits
from vcu.supervisor import Supervisor
from vcu.transmit import Sent, Transmitter

__all__ = [
    "ALIGN_STILL_SPEED",
    "ALIGN_STILL_TIMEOUT_S",
    "CMD_AGE_MAX_MS",
    "DEFAULT_CMD_TIMEOUT_S",
    "DEFAULT_PERIOD_S",
    "FAULT_NAMES",
    "LATCHED_FAULTS",
    "LIMIT_NAMES",
    "LOG_BURST_S",
    "STATE_FAULTS",
    "WHEEL_FAULTS_STOPPING",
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

#: m/s: an align command turns the wheels only once every wheel's measured speed is below this
#: (and every commanded speed is zero): turning a rolling wheel scrubs it sideways. Two DBC steps
#: of WHEEL_SPEED (0.001 m/s): at 0.01 m/s a drive's lag tail still rolled while the wheels turned.
#: The optimizer budgets the wait (``planner.ocp.ModelOptions.dwell_settle_s``).
ALIGN_STILL_SPEED = 0.002
#: s: an align turn starts at the latest this long after every commanded speed became zero, whatever
#: the feedback says (a drive stops in ~0.5 s from the plans' speeds).
ALIGN_STILL_TIMEOUT_S = 1.5
#: Repeated warnings of one kind are logged at most once per this many seconds (core time).
LOG_BURST_S = 5.0

#: Keys of :attr:`VcuCore.counters` that the core counts itself (the receiver adds ``rx_*``).
_COUNTER_NAMES = (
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
)


@dataclass(slots=True)
class _Targets:
    """What steps 3–4 of one cycle want, before the rate and acceleration limits (raw units)."""

    steer: tuple[int, ...]  #: angle targets
    speed: tuple[float, ...]  #: wheel speeds wanted (m/s)
    lagged: bool  #: the angles get the drives' response (plain twists only, not align)
    limits: dict[str, bool]  #: LIMIT_NAMES → acted this step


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
        #: IDs only this VCU may send: seeing one that it did not send is a foreign sender
        self._own_ids = frozenset(self.codec.message_id(n) for n in (*self._cmd_names, VCU_STATUS))
        self._n: dict[str, int] = dict.fromkeys(_COUNTER_NAMES, 0)
        self.supervisor = Supervisor(
            vehicle, self.config, self.codec, self._n,
            fb_names=self._fb_names, own_ids=self._own_ids, estop_latched=estop_latched,
        )
        self.receiver = self.supervisor.receiver
        self.tx = Transmitter(self.codec, self.limits, self._names, self._cmd_names, self._n)
        self._started = False  #: a wheel frame was produced (the start-up wait is over)
        self._start_t = start_t
        self._last_twist: TwistCommand | None = None  # last accepted (valid) twist
        self._cmd_invalid = False
        self._t: float | None = None
        self._mode_now = Mode.INIT
        self._burst_log = BurstLog(log, LOG_BURST_S)
        self._targets_memo: tuple[tuple[float, float, float, tuple[int, ...]], stages.WheelTargets] | None = None
        self._align_settled = False  # an align command found every wheel still: it may turn them
        self._wheels_out: tuple[WheelOutput, ...] = self.tx.wheel_outputs(
            [s.steer_raw for s in self.tx.sent], [0] * len(self.tx.sent), False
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
        estop_id = self.codec.message_id(ESTOP)
        ids = sorted({*(self.codec.message_id(n) for n in self._fb_names), estop_id, *self._own_ids})
        return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids]

    @property
    def estop_latched(self) -> bool:
        """Whether the E-stop is latched now (what the shell persists)."""
        return self.supervisor.estop

    @property
    def latched_faults(self) -> frozenset[str]:
        """The :data:`LATCHED_FAULTS` in force (released by an E-stop clear)."""
        return frozenset(self.supervisor.latched)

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
        t = self._advance_clock(t)
        faults = self._take_inputs(command or CommandInput(), feedback or FeedbackInput())  # 0, 1
        mode = self._supervise(t, faults)  # 0, 2
        first_frame = not self._started
        may_send = self._start_from_feedback(t)  # 0: the start-up wait and take-over
        first_frame = first_frame and may_send
        last_steer = tuple(s.steer_raw for s in self.tx.sent)
        last_speed = tuple(s.speed_raw for s in self.tx.sent)
        targets = self._targets(mode, t, last_steer, last_speed)  # 3, 4
        steer_new, speed_new = self._limit(targets, t, last_steer, last_speed)  # 5, 6, 7
        if first_frame:  # the take-over frame: where the wheels are, at rest; the ramp starts next cycle
            steer_new, speed_new = last_steer, (0,) * len(last_speed)
        enable = mode is Mode.ACTIVE or any(v != 0 for v in speed_new)
        changed = steer_new != last_steer or speed_new != last_speed
        frames = self._emit(  # 8
            mode, t, faults, targets.limits, steer_new, speed_new, enable, may_send and (cyclic or changed), cyclic
        )
        status = VcuStatus(
            mode=mode,
            limits=MappingProxyType(targets.limits),
            faults=MappingProxyType(faults),
            cmd_age_s=self._cmd_age(t),
            counters=MappingProxyType(self.counters),
            wheels=self._wheels_out,
            t=t,
        )
        return StepOutput(tuple(frames), status)

    def _advance_clock(self, t: float) -> float:
        """The step time, held if it went backwards (the step then allows no change); the start."""
        if self._t is not None and t < self._t:
            self._n["time_backwards"] += 1
            self._burst_log.warning(
                "time", "step time went backwards (%.6f < %.6f): no change allowed", t, self._t, now=self._t
            )
            t = self._t
        self._t = t
        self._n["steps"] += 1
        if self._start_t is None:
            self._start_t = t
        elif self._n["steps"] == 1:  # only twists issued after our start
            self.supervisor.release_t = max(self.supervisor.release_t, self._start_t)
        return t

    def _take_inputs(self, command: CommandInput, feedback: FeedbackInput) -> dict[str, bool]:
        """Confirm the last step's frames, check the received ones, apply E-stops in receive order,
        validate the twists (step 1). Returns this step's faults so far."""
        self.tx.commit(feedback.tx_failed, feedback.tx_times)
        faults = dict.fromkeys(FAULT_NAMES, False)
        if feedback.tx_failed:
            faults["can_tx"] = True
        estops = self.supervisor.receive_frames(feedback.frames, faults)
        estops.extend(command.estops)
        estops.sort(key=lambda e: e.t)  # stable: zenoh and CAN requests in arrival order
        for req in estops:
            self.supervisor.apply_estop(req)
        if command.rejected > 0:
            self._n["twists_rejected"] += command.rejected
            self._cmd_invalid = True
        for twist in command.twists:
            self._accept_twist(twist)
        faults["cmd_invalid"] = self._cmd_invalid
        return faults

    def _supervise(self, t: float, faults: dict[str, bool]) -> Mode:
        """Feedback health, latched faults and the mode of this step (step 2)."""
        sup = self.supervisor
        health = sup.feedback_health(t)
        faults["fb_stale"] = health[0]
        faults["fb_wheel_fault"] = health[2]
        res_a, res_s = self.limits.angle_res_deg, self.limits.speed_res
        sup.check_mismatch(t, [(s.steer_raw * res_a, s.speed_raw * res_s) for s in self.tx.sent], self._started)
        for name in LATCHED_FAULTS:
            faults[name] = name in sup.latched
        sup.update_fault(t, health)
        mode = sup.mode(t, self._last_twist)
        self._mode_now = mode
        return mode

    def _targets(
        self, mode: Mode, t: float, last_steer: tuple[int, ...], last_speed: tuple[int, ...]
    ) -> _Targets:
        """Body limits, kinematics and the steering-limit guard (steps 3–4); outside ACTIVE the
        steering holds (INIT: slews to the measured angles) and the speeds go to 0."""
        limits = dict.fromkeys(LIMIT_NAMES, False)
        if mode is not Mode.ACTIVE:
            self._align_settled = False
            steer_target = self._measured_steer(t, last_steer) if mode is Mode.INIT else last_steer
            return _Targets(steer_target, (0.0,) * len(last_steer), False, limits)
        tw = self._last_twist
        assert tw is not None
        body = stages.body_limits(self.vehicle, tw.vx, tw.vy, tw.wz)
        limits["vy_dropped"] = body.vy_dropped
        limits["yaw_rate"] = body.yaw_limited and not tw.align
        # an align twist: its direction only (normalised after S-AWS dropped vy)
        vx, vy, wz = body.vx, body.vy, body.wz
        if tw.align:
            vx, vy, wz = direction_twist(self.vehicle, vx, vy, wz)
        key = (vx, vy, wz, last_steer)
        if self._targets_memo is not None and self._targets_memo[0] == key:
            tg = self._targets_memo[1]  # steady state: same twist, same angles (saves ~1/4 step)
        else:
            prev = [self.limits.angle_rad(r) for r in last_steer]
            tg = stages.wheel_targets(self.vehicle, vx, vy, wz, prev)
            self._targets_memo = (key, tg)
        limits["steer_angle"] = any(tg.infeasible)
        steer_target = stages.quantise_steer(tg.steer, self.limits)
        if not tw.align:
            self._align_settled = False
            return _Targets(steer_target, tg.speed, self._match_lag, limits)
        # turning a rolling wheel scrubs: stop first. Latched once still, so measurement noise (or
        # a scrub radius) does not make the turn stop and go.
        self._align_settled = self._align_settled or not self._rolling(t, last_speed)
        if not self._align_settled:
            steer_target = last_steer
        return _Targets(steer_target, (0.0,) * len(tg.speed), False, limits)

    def _limit(
        self, targets: _Targets, t: float, last_steer: tuple[int, ...], last_speed: tuple[int, ...]
    ) -> tuple[tuple[int, ...], tuple[int, ...]]:
        """Steering rate (with the drives' lag), alignment, desaturation, acceleration (steps 5–7),
        in raw units from the last frame sent. Sets the stages' flags in ``targets.limits``."""
        limits = targets.limits
        dts = [self._dt(s, t) for s in self.tx.sent]
        steer_goal = targets.steer  # where the wheels must point (the speeds are scaled by it)
        steer_target = targets.steer
        if targets.lagged:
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
        speed_aligned = stages.align_speed(targets.speed, steer_goal, steer_new, self.limits)
        speed_target, limits["wheel_speed"] = stages.desaturate(speed_aligned, self.limits)
        speed_new, limits["wheel_accel"] = stages.limit_accel(
            speed_target, last_speed, [self.limits.speed_step(dt) for dt in dts]
        )
        return steer_new, speed_new

    def _emit(
        self,
        mode: Mode,
        t: float,
        faults: dict[str, bool],
        limits: dict[str, bool],
        steer: tuple[int, ...],
        speed: tuple[int, ...],
        enable: bool,
        wheel_frames: bool,
        cyclic: bool,
    ) -> list[can.Message]:
        """Encode this step's frames (step 8): the wheels' if ``wheel_frames``, VCU_STATUS if cyclic."""
        frames: list[can.Message] = []
        if wheel_frames:
            frames.extend(self.tx.encode_wheels(steer, speed, enable, t, faults))
            self._wheels_out = self.tx.wheel_outputs(steer, speed, enable)
        self.tx.accumulate(limits, faults)
        if cyclic:
            status_frame = self.tx.encode_status(mode, t, faults, self._cmd_age(t))
            if status_frame is not None:
                frames.append(status_frame)
        return frames

    # ---- commands --------------------------------------------------------------------------

    def _accept_twist(self, twist: TwistCommand) -> None:
        reason = stages.validate_twist(self.vehicle, self.bounds, twist.vx, twist.vy, twist.wz, align=twist.align)
        if reason is not None:
            self._n["twists_rejected"] += 1
            self._burst_log.warning(
                "twist", "rejected body twist: %s (keeping the last valid command)", reason, now=twist.t
            )
            self._cmd_invalid = True
            return
        self._n["twists_accepted"] += 1
        self._cmd_invalid = False
        if self._last_twist is None or twist.t >= self._last_twist.t:
            self._last_twist = twist

    # ---- start-up and the wheels' state ----------------------------------------------------

    def _start_from_feedback(self, t: float) -> bool:
        """Whether wheel frames may go out. Before the first one: wait (at most
        :attr:`VcuConfig.startup_feedback_wait_s`) for every wheel's feedback, then start from the
        measured angles at zero speed — a restarted VCU takes over from where the wheels are."""
        if self._started:
            return True
        sent = self.tx.sent
        measured = self._measured_steer(t, tuple(s.steer_raw for s in sent))
        heard = all(self.receiver.valid(n, t) for n in self._fb_names)
        waited = self._start_t is not None and t - self._start_t >= self.config.startup_feedback_wait_s
        if self.config.expect_feedback and not heard and not waited:
            return False
        for i, raw in enumerate(measured):
            sent[i].steer_raw = raw
        self._steer_filter = None
        self._targets_memo = None
        self._started = True
        if heard:
            log.info("starting from the measured wheel angles %s (deg)",
                     [round(r * self.limits.angle_res_deg, 2) for r in measured])
        else:
            log.info("starting without feedback from %s", [n for n in self._fb_names if not self.receiver.valid(n, t)])
        return True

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

    def _cmd_age(self, t: float) -> float | None:
        tw = self._last_twist
        return None if tw is None else max(0.0, t - tw.t)

    def _dt(self, sent: Sent, t: float) -> float:
        if sent.t is None:
            return self.config.period_s
        return max(0.0, min(t - sent.t, self.config.period_s))


if TYPE_CHECKING:
    # The contract of the ``caws.cores`` entry point ``vcu`` (bridge.model.cores): mypy checks here
    # that this module and its core offer what the lockstep runner uses, so a refactor of the core
    # cannot break sim/closed_loop.py unseen.
    import vcu.core as _this_module
    from bridge.model.cores import VcuCoreLike, VcuModule

    _module_contract: VcuModule[TwistCommand, RxFrame, CommandInput, FeedbackInput] = _this_module
    _core_contract: type[VcuCoreLike[CommandInput, FeedbackInput]] = VcuCore
