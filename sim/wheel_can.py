"""The wheel modules' CAN side: ``WHEEL_CMD_*`` frames in (checked), ``WHEEL_FB_*`` frames out. Pure.

:class:`WheelCanAdapter` checks received frames (CRC, counter, DLC, range, via
:class:`bridge.can.codec.FrameReceiver`; bad frames are counted and ignored), turns them into
:class:`sim.actuators.WheelCommand` objects, and encodes the feedback (measured angle and speed,
``FAULT``) from a :class:`sim.plant.PlantState`.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from enum import Enum
from typing import TYPE_CHECKING

from bridge.can.codec import WHEEL_CMD, WHEEL_FB, WHEELS, CanCodec, CodecError, FrameReceiver
from bridge.errors import ConfigError
from bridge.model.vehicle import Vehicle
from sim.actuators import WheelCommand

if TYPE_CHECKING:
    import can

    from sim.plant import PlantState

log = logging.getLogger(__name__)

__all__ = ["AdapterStats", "WheelCanAdapter", "WheelFault"]


class WheelFault(str, Enum):
    """``WHEEL_FB_*.FAULT`` as the DBC names it (the codec maps the names to raw values)."""

    NONE = "NONE"
    STEER_FAULT = "STEER_FAULT"
    DRIVE_FAULT = "DRIVE_FAULT"
    CMD_TIMEOUT = "CMD_TIMEOUT"
    CMD_INVALID = "CMD_INVALID"


@dataclass
class AdapterStats:
    """What the wheel modules' receive side saw (cumulative)."""

    accepted: int = 0  #: WHEEL_CMD frames taken as commands
    rejected: int = 0  #: WHEEL_CMD frames that failed CRC, counter, DLC or range (ignored)
    untrusted: int = 0  #: well-formed frames dropped because their counter history is bad
    unknown: int = 0  #: frames whose ID is not in the DBC
    per_wheel_rejected: dict[str, int] = field(default_factory=dict)


class WheelCanAdapter:
    """The four wheel modules' CAN interface: ``WHEEL_CMD_*`` in, ``WHEEL_FB_*`` out. Pure.

    ``FAULT`` in the feedback, per wheel, in order of precedence: ``CMD_TIMEOUT`` while the wheel's
    watchdog holds it stopped (also before the first command: "no valid WHEEL_CMD for 10 cycles");
    ``CMD_INVALID`` when, since the previous feedback frame, a command frame of that wheel failed a
    check or the plant had to clamp or reject its values; else ``NONE``.

    :param vehicle: its wheels must be exactly FL, FR, RL, RR (the DBC's wheel modules).
    :param codec: the DBC codec (one per transmitting process: it owns the FB counters).
    :raises ConfigError: the vehicle's wheels do not match the DBC's.
    """

    def __init__(self, vehicle: Vehicle, codec: CanCodec | None = None) -> None:
        names = vehicle.wheel_names
        if sorted(names) != sorted(WHEELS):
            raise ConfigError(
                f"the CAN bus carries exactly the wheel modules {', '.join(WHEELS)}; "
                f"vehicle {vehicle.name!r} has {', '.join(names)}"
            )
        self.vehicle = vehicle
        self.codec = codec or CanCodec()
        self._index = {w: names.index(w) for w in WHEELS}  # DBC wheel → vehicle index
        self._cmd_names = [WHEEL_CMD[w] for w in WHEELS]
        self._wheel_of_id = {self.codec.message_id(WHEEL_CMD[w]): w for w in WHEELS}
        self.receiver = FrameReceiver(self.codec, self._cmd_names, decode_choices=False)
        self._fresh: list[WheelCommand | None] = [None] * vehicle.n_wheels
        n = vehicle.n_wheels
        self._bad = [0] * n  # frame-level rejections per vehicle wheel, cumulative
        self._bad_at_fb = [0] * n
        self._invalid_at_fb = [0] * n
        self.stats = AdapterStats(per_wheel_rejected=dict.fromkeys(WHEELS, 0))

    def can_filters(self) -> list[dict[str, int | bool]]:
        """python-can filters for the WHEEL_CMD IDs, the only frames the wheel modules read: a flood
        of other IDs must not starve their feedback (in the kernel on SocketCAN, on the frame header
        on the zenoh bus)."""
        return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in sorted(self._wheel_of_id)]

    def receive(self, msg: can.Message, now: float) -> None:
        """Check one received frame; keep it as its wheel's newest command if it passes.

        Frames of other DBC messages (VCU_STATUS, ESTOP, other wheel modules' feedback) are ignored
        silently; frames that fail a check are counted and ignored, never raised.

        :param now: s, reception time in the same time base as :meth:`SimCore.step`.
        """
        wheel = self._wheel_of_id.get(msg.arbitration_id) if not msg.is_extended_id else None
        try:
            frame = self.receiver.receive(msg, now)
        except CodecError as exc:
            if wheel is None:
                self.stats.unknown += 1
                return
            self.stats.rejected += 1
            self.stats.per_wheel_rejected[wheel] += 1
            self._bad[self._index[wheel]] += 1
            log.debug("wheel %s: frame rejected: %s", wheel, exc)
            return
        if frame is None or wheel is None:
            return
        if not self.receiver.valid(frame.name, now):
            # A sender whose counter keeps failing must not keep the wheel alive with the odd
            # frame that gets through as a "restart" (see FrameReceiver.valid).
            self.stats.untrusted += 1
            self._bad[self._index[wheel]] += 1
            return
        self.stats.accepted += 1
        sig = frame.signals
        self._fresh[self._index[wheel]] = WheelCommand(
            steer=math.radians(float(sig["STEER_ANGLE"])),
            speed=float(sig["WHEEL_SPEED"]),
            enable=int(sig["ENABLE"]) == 1,
        )

    def take_commands(self) -> list[WheelCommand | None]:
        """The newest command per wheel (vehicle order) received since the last call, else None."""
        out, self._fresh = self._fresh, [None] * self.vehicle.n_wheels
        return out

    def clear(self) -> None:
        """Drop commands received but not yet taken (after a reset)."""
        self._fresh = [None] * self.vehicle.n_wheels

    def fault(self, state: PlantState, i: int) -> WheelFault:
        """The FAULT the next feedback frame of vehicle wheel ``i`` reports (does not consume it)."""
        if state.timed_out[i]:
            return WheelFault.CMD_TIMEOUT
        if self._bad[i] > self._bad_at_fb[i] or state.invalid_commands[i] > self._invalid_at_fb[i]:
            return WheelFault.CMD_INVALID
        return WheelFault.NONE

    def feedback(self, state: PlantState, now: float) -> tuple[can.Message, ...]:
        """Encode the four ``WHEEL_FB_*`` frames (DBC wheel order) for ``state``.

        :param now: s, the frames' timestamp (a bus stamps its own time on send anyway).
        """
        frames = []
        for w in WHEELS:
            i = self._index[w]
            name = WHEEL_FB[w]
            lim = self.codec.limits(name)
            lo_a, hi_a = lim["STEER_ANGLE"]
            lo_s, hi_s = lim["WHEEL_SPEED"]
            fault = self.fault(state, i)
            frames.append(
                self.codec.encode(
                    name,
                    {
                        "STEER_ANGLE": min(max(math.degrees(state.steer[i]), lo_a), hi_a),
                        "WHEEL_SPEED": min(max(state.speed[i], lo_s), hi_s),
                        "FAULT": fault.value,
                    },
                    timestamp=now,
                )
            )
            self._bad_at_fb[i] = self._bad[i]
            self._invalid_at_fb[i] = state.invalid_commands[i]
        return tuple(frames)

