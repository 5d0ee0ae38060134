"""The VCU's transmit bookkeeping: what was actually sent, the COUNTERs, and the frames to send.

Every limit of the pipeline counts from the last frame of each wheel that was *actually sent*
(:class:`Sent`): a frame the shell reports in ``tx_failed`` is rolled back (neither its values nor
its COUNTER count), and a sent frame counts from when it left (``tx_times``). :class:`Transmitter`
keeps that reference, encodes the WHEEL_CMD_* and VCU_STATUS frames of a step, and collects the
limit flags and event faults a VCU_STATUS reports "since the last VCU_STATUS" (the DBC's words).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import can

from bridge.can.codec import VCU_STATUS, CanCodec, CodecError
from vcu.interface import (
    CAN_FAULT_FLAGS,
    CAN_LIMIT_FLAGS,
    CMD_AGE_MAX_MS,
    FAULT_NAMES,
    LIMIT_NAMES,
    STATE_FAULTS,
    Mode,
    WheelOutput,
)
from vcu.stages import RawLimits

__all__ = ["Pending", "Sent", "Transmitter"]

log = logging.getLogger(__name__)


@dataclass(slots=True)
class Sent:
    """The last frame of one wheel that was actually sent (the reference of every limit)."""

    steer_raw: int
    speed_raw: int
    t: float | None  # None: nothing sent yet (the first frame may use one full period)
    counter: int  # COUNTER of the next frame


@dataclass(slots=True)
class Pending:
    """Frames returned by the last step, not yet confirmed sent."""

    wheels: dict[int, Sent] = field(default_factory=dict)  # vehicle index → state if sent
    status_counter: int | None = None
    status_events: dict[str, bool] = field(default_factory=dict)


class Transmitter:
    """Sent-frame reference, COUNTERs and encoding of one VCU's frames.

    :param codec: the DBC codec.
    :param limits: the raw DBC limits (resolutions, the steering range the start value must fit).
    :param names: wheel names in vehicle order.
    :param cmd_names: their WHEEL_CMD message names.
    :param counters: the core's counter dict, updated in place (``tx_failed``, ``frames_encoded``,
        ``encode_errors``).
    """

    def __init__(
        self,
        codec: CanCodec,
        limits: RawLimits,
        names: tuple[str, ...],
        cmd_names: tuple[str, ...],
        counters: dict[str, int],
    ) -> None:
        self.codec = codec
        self.limits = limits
        self._names = names
        self._cmd_names = cmd_names
        self._n = counters
        self._counter_mask = 0xF
        # Start at 0 (or the nearest angle inside the limits), speed 0.
        self.sent = [
            Sent(min(max(0, lo), hi), 0, None, 0) for lo, hi in zip(limits.angle_lo, limits.angle_hi, strict=True)
        ]
        self._status_counter = 0
        self._pending = Pending()
        self._events = dict.fromkeys(FAULT_NAMES, False)  # event faults since the last VCU_STATUS
        self._limits_acc = dict.fromkeys(LIMIT_NAMES, False)  # limits since the last VCU_STATUS

    def commit(self, failed: frozenset[str], tx_times: Mapping[str, float]) -> None:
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
                self.sent[i] = state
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
        self._pending = Pending()

    def accumulate(self, limits: Mapping[str, bool], faults: Mapping[str, bool]) -> None:
        """Add this step's limit flags and event faults to what the next VCU_STATUS reports."""
        for k, v in limits.items():
            self._limits_acc[k] = self._limits_acc[k] or v
        for k in FAULT_NAMES:
            if k not in STATE_FAULTS and faults[k]:
                self._events[k] = True

    def encode_wheels(
        self, steer: tuple[int, ...], speed: tuple[int, ...], enable: bool, t: float, faults: dict[str, bool]
    ) -> list[can.Message]:
        """One WHEEL_CMD frame per wheel, COUNTER = last sent + 1 (pending until confirmed)."""
        out = []
        res_a, res_s = self.limits.angle_res_deg, self.limits.speed_res
        for i, name in enumerate(self._cmd_names):
            counter = self.sent[i].counter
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
            self._pending.wheels[i] = Sent(steer[i], speed[i], t, (counter + 1) & self._counter_mask)
            out.append(msg)
        return out

    def encode_status(
        self, mode: Mode, t: float, faults: Mapping[str, bool], cmd_age_s: float | None
    ) -> can.Message | None:
        """The VCU_STATUS frame: mode, the limits and event faults since the last one, state faults
        as they are now, the command age."""
        signals: dict[str, int] = {"MODE": int(mode)}
        for flag, names in CAN_LIMIT_FLAGS.items():
            signals[flag] = int(any(self._limits_acc[n] for n in names))
        for flag, name in CAN_FAULT_FLAGS.items():
            value = faults[name] if name in STATE_FAULTS else self._events[name] or faults[name]
            signals[flag] = int(value)
        age = cmd_age_s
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

    def wheel_outputs(self, steer: Sequence[int], speed: Sequence[int], enable: bool) -> tuple[WheelOutput, ...]:
        """The set-points as reported in the status (physical units and raw)."""
        res_s = self.limits.speed_res
        return tuple(
            WheelOutput(name, self.limits.angle_rad(a), round(v * res_s, 6), enable, a, v)
            for name, a, v in zip(self._names, steer, speed, strict=True)
        )
