"""A candump ``-L`` log as one observer sees the bus: its receive order, its clock.

Why not the frames' own timestamps: on the zenoh virtual bus a frame carries its *sender's* send
time (``bridge.can.zenoh_bus``), and with several senders (the VCU, the sim's wheel modules) on a busy
machine a frame sent earlier by one process can arrive after a frame sent later by another. Written
as they arrive, those stamps go backwards (measured: 78 lines in one demo, by up to 3.0 ms), which
a candump log never does — candump stamps each frame when *its* socket receives it, and tools that
read the log (``can.logger`` replays, cantools, plotters) assume time only moves forward.

So this writer stamps every line itself, at the moment it is written, with a receive clock that
cannot go backwards: the wall clock read once at start, advanced by ``time.monotonic``. The lines
keep the epoch-based stamps candump writes (comparable with other logs), in the exact order the
frames were received. The alternative, clamping the senders' stamps to the last one written, was
rejected: it would write times that are neither when a frame was sent nor when it was received.
The senders' stamps are not lost — the bus checker uses them (limits hold between frames as sent).
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable
from typing import IO

import can

CAN_ERR_FLAG = 0x2000_0000
CAN_ERR_BUSERROR = 0x0000_0080
CANFD_BRS = 0x01
CANFD_ESI = 0x02


def format_candump(msg: can.Message, channel: str) -> str:
    """One frame as a ``candump -L`` line: ``(ts) channel ID#DATA`` (``##F`` for FD, ``#R`` remote).

    IDs are upper-case hex, 3 digits for 11-bit and 8 for 29-bit frames (cantools needs upper case).
    Error frames carry candump's error flag in the ID, as candump writes them.
    """
    if msg.is_error_frame:
        can_id = CAN_ERR_FLAG | ((msg.arbitration_id & 0x1FFF_FFFF) or CAN_ERR_BUSERROR)
        ident = f"{can_id:08X}"
    elif msg.is_extended_id:
        ident = f"{msg.arbitration_id:08X}"
    else:
        ident = f"{msg.arbitration_id:03X}"
    if msg.is_remote_frame:
        body = f"R{msg.dlc}" if msg.dlc else "R"
    else:
        body = bytes(msg.data or b"").hex().upper()
        if msg.is_fd:
            flags = (CANFD_BRS if msg.bitrate_switch else 0) | (CANFD_ESI if msg.error_state_indicator else 0)
            body = f"#{flags:X}{body}"
    return f"({msg.timestamp:.6f}) {channel} {ident}#{body}"


class ReceiveClock:
    """Seconds since the epoch that never decrease: ``time.time()`` at creation plus monotonic time.

    A wall clock alone can step back (NTP, a user setting the time); the monotonic clock cannot.
    """

    def __init__(self, wall: Callable[[], float] = time.time, mono: Callable[[], float] = time.monotonic) -> None:
        self._mono = mono
        self._offset = wall() - mono()

    def __call__(self) -> float:
        return self._offset + self._mono()


class CandumpWriter:
    """Writes each received frame as a ``candump -L`` line stamped by ``clock`` (receive time).

    Not thread-safe by itself: the caller serialises :meth:`write` (the recorder holds its lock).
    Stamps are non-decreasing even with a clock that is not (a defensive ``max`` with the last one).
    ``stream`` may be None when only :meth:`line` is used (``caws dump`` writes stdout and a log).
    """

    def __init__(self, stream: IO[str] | None, channel: str, clock: Callable[[], float] | None = None) -> None:
        self.stream = stream
        self.channel = channel
        self.clock = clock or ReceiveClock()
        self.last = float("-inf")
        self.lines = 0

    def line(self, msg: can.Message) -> str:
        """``msg`` as a candump line stamped now (the caller's frame keeps its own stamp)."""
        stamp = max(self.last, float(self.clock()))
        self.last = stamp
        seen = copy.copy(msg)
        seen.timestamp = stamp
        self.lines += 1
        return format_candump(seen, self.channel)

    def write(self, msg: can.Message) -> float:
        """Write ``msg`` stamped now; returns the stamp written."""
        assert self.stream is not None, "CandumpWriter without a stream: use line()"
        self.stream.write(self.line(msg) + "\n")
        return self.last
