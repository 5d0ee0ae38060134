"""The stateful receive side of the CAN codec: counter sequence, freshness, error statistics.

:class:`FrameReceiver` is one per receiving node: it keeps per message the last COUNTER, the time
of the last valid frame and that frame, so it can say whether a message is stale (after
:data:`STALE_CYCLES` of its DBC cycle time) or valid (fresh and with a healthy counter). Time is
always passed in (no clock reads), so it runs in lockstep simulations and tests deterministically.
The stateless checks (ID, DLC, CRC, range) are the codec's (:meth:`~bridge.can.codec.CanCodec.decode`).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Protocol

import can

from bridge.can.dbc_model import DecodedFrame, MessageSpec
from bridge.can.errors import (
    ChecksumError,
    CounterError,
    CounterErrorKind,
    DlcError,
    UnknownFrameError,
    UnknownMessageError,
)
from bridge.errors import CodecError


class FrameDecoder(Protocol):
    """What the receiver needs of a codec (:class:`bridge.can.codec.CanCodec` is one): the stateless
    checks and the message specs. A Protocol, so the codec can build receivers without a cycle."""

    @property
    def message_names(self) -> tuple[str, ...]: ...

    def spec(self, name: str) -> MessageSpec: ...

    def is_known(self, msg: can.Message) -> bool: ...

    def decode(self, msg: can.Message, *, check_range: bool = True, decode_choices: bool = True) -> DecodedFrame: ...

__all__ = ["MAX_COUNTER_FAULTS", "STALE_CYCLES", "FrameReceiver", "RxStats"]

logger = logging.getLogger("bridge.can.codec")  # the codec's logger: one switch for the CAN checks

#: A message is stale after this many cycle times without a valid frame (opendbc / panda use 10).
STALE_CYCLES = 10.0

#: Counter-fault hysteresis of :meth:`FrameReceiver.valid`: +1 per COUNTER error, -1 per frame
#: received in sequence; the message is not valid while the score is at this value (opendbc's
#: ``MAX_BAD_COUNTER``). It keeps a sender with a stuck or erratic counter out, even though each
#: time it goes stale one of its frames is accepted as a "restart".
MAX_COUNTER_FAULTS = 5


@dataclass(frozen=True, slots=True)
class RxStats:
    """Counts of a :class:`FrameReceiver` since it started (a snapshot; publish it as-is).

    :ivar accepted: frames that passed every check.
    :ivar ignored: well-formed IDs of the DBC that this receiver does not track.
    :ivar unknown: IDs not in the DBC (or non-data / extended / FD frames).
    :ivar dlc: wrong length.
    :ivar checksum: CRC mismatch.
    :ivar counter_repeated: COUNTER equal to the last one.
    :ivar counter_skipped: COUNTER not last + 1.
    :ivar range: a value outside the DBC range.
    """

    accepted: int = 0
    ignored: int = 0
    unknown: int = 0
    dlc: int = 0
    checksum: int = 0
    counter_repeated: int = 0
    counter_skipped: int = 0
    range: int = 0

    @property
    def counter(self) -> int:
        """All COUNTER errors."""
        return self.counter_repeated + self.counter_skipped

    @property
    def errors(self) -> int:
        """All rejected frames (ignored frames are not errors)."""
        return self.unknown + self.dlc + self.checksum + self.counter + self.range


class _RxState:
    __slots__ = ("counter_faults", "last_counter", "last_time", "latest", "spec", "timeout_s")

    def __init__(self, spec: MessageSpec, timeout_s: float) -> None:
        self.spec = spec
        self.timeout_s = timeout_s
        self.last_counter: int | None = None
        self.last_time: float | None = None
        self.latest: DecodedFrame | None = None
        self.counter_faults = 0

    def clear(self) -> None:
        self.last_counter = None
        self.last_time = None
        self.latest = None
        self.counter_faults = 0


class FrameReceiver:
    """Receive-side checks of one node: counter sequence, freshness, statistics.

    Per tracked message it keeps the last COUNTER, the time of the last *valid* frame and that
    frame. A frame failing any check never replaces the stored frame or its time, so a stream of
    bad frames makes a message go stale. The first frame of a message, and the first after it went
    stale, accepts any COUNTER (a restarted sender must be able to rejoin).

    After a *skipped* COUNTER the reference moves to the new value (the frame is still rejected),
    so one lost frame costs one more frame instead of locking the stream out. A *repeated* COUNTER
    leaves the reference alone.

    Because a stale message accepts any COUNTER, a sender whose counter is stuck still gets one
    frame in about eleven through. :meth:`valid` adds the hysteresis that keeps such a sender out:
    use :meth:`valid` (not just ``not stale``) to decide whether to trust a message.

    All times are given by the caller (seconds, any monotonic base, the same one for every call).

    :param codec: the codec of the DBC.
    :param names: messages to track (default: all of the DBC). Frames of other DBC messages are
        counted as ``ignored`` and :meth:`receive` returns ``None`` for them.
    :param stale_cycles: a message is stale after this many of its cycle times without a valid frame.
    :param check_range: passed to :meth:`bridge.can.codec.CanCodec.decode`.
    :param decode_choices: passed to :meth:`bridge.can.codec.CanCodec.decode`.
    :raises UnknownMessageError: if a name is not in the DBC.
    """

    def __init__(
        self,
        codec: FrameDecoder,
        names: Iterable[str] | None = None,
        *,
        stale_cycles: float = STALE_CYCLES,
        check_range: bool = True,
        decode_choices: bool = True,
    ) -> None:
        self._codec = codec
        self._check_range = check_range
        self._decode_choices = decode_choices
        wanted = codec.message_names if names is None else tuple(names)
        self._states: dict[int, _RxState] = {}
        self._by_name: dict[str, _RxState] = {}
        for name in wanted:
            spec = codec.spec(name)
            state = _RxState(spec, stale_cycles * spec.cycle_time_s)
            self._states[spec.frame_id] = state
            self._by_name[name] = state
        self._n = dict.fromkeys(RxStats.__dataclass_fields__, 0)

    @property
    def names(self) -> tuple[str, ...]:
        """The tracked messages."""
        return tuple(self._by_name)

    def _state(self, name: str) -> _RxState:
        state = self._by_name.get(name)
        if state is None:
            raise UnknownMessageError(name, self._by_name)
        return state

    def receive(self, msg: can.Message, now: float) -> DecodedFrame | None:
        """Check one frame and, if it passes, store it as the latest of its message.

        :param msg: the received frame.
        :param now: reception time in the caller's time base (the one given to :meth:`stale`).
        :returns: the decoded frame, or ``None`` if it belongs to an untracked DBC message.
        :raises UnknownFrameError: ID not in the DBC (or not a classic data frame).
        :raises DlcError: wrong length.
        :raises ChecksumError: CRC mismatch.
        :raises SignalRangeError: a value outside the DBC range.
        :raises CounterError: repeated or skipped COUNTER (``kind``, ``expected``, ``got``).
        """
        n = self._n
        state = self._states.get(msg.arbitration_id)
        if state is None:
            if self._codec.is_known(msg):
                n["ignored"] += 1
                return None
            n["unknown"] += 1
            logger.debug("rejected frame 0x%03X: unknown ID", msg.arbitration_id)
            raise UnknownFrameError("ID not in the DBC", arbitration_id=msg.arbitration_id)
        try:
            frame = self._codec.decode(msg, check_range=self._check_range, decode_choices=self._decode_choices)
        except CodecError as exc:
            key = {UnknownFrameError: "unknown", DlcError: "dlc", ChecksumError: "checksum"}.get(
                type(exc), "range"
            )
            n[key] += 1
            logger.debug("rejected frame: %s", exc)
            raise
        last = state.last_counter
        in_sequence = last is not None and not self._is_stale(state, now)
        if in_sequence and last is not None:  # (in_sequence implies it; mypy cannot see that)
            expected = (last + 1) & state.spec.counter_mask
            got = frame.counter
            if got != expected:
                kind = CounterErrorKind.REPEATED if got == last else CounterErrorKind.SKIPPED
                if kind is CounterErrorKind.REPEATED:
                    n["counter_repeated"] += 1
                else:
                    n["counter_skipped"] += 1
                    state.last_counter = got
                state.counter_faults = min(state.counter_faults + 1, MAX_COUNTER_FAULTS)
                err = CounterError(
                    arbitration_id=state.spec.frame_id,
                    message=state.spec.name,
                    kind=kind,
                    expected=expected,
                    got=got,
                    frame=frame,
                )
                logger.debug("rejected frame: %s", err)
                raise err
        if in_sequence and state.counter_faults:
            state.counter_faults -= 1
        state.last_counter = frame.counter
        state.last_time = now
        state.latest = frame
        n["accepted"] += 1
        return frame

    @staticmethod
    def _is_stale(state: _RxState, now: float) -> bool:
        return state.last_time is None or now - state.last_time > state.timeout_s

    def stale(self, name: str, now: float) -> bool:
        """Whether message ``name`` had no valid frame for more than its stale timeout at ``now``.

        A message never received is stale.
        """
        return self._is_stale(self._state(name), now)

    def valid(self, name: str, now: float) -> bool:
        """Whether message ``name`` can be trusted at ``now``: fresh and with a healthy COUNTER.

        False while :meth:`stale`, and while the counter-fault score is at
        :data:`MAX_COUNTER_FAULTS` (it falls by one per frame received in sequence).
        """
        state = self._state(name)
        return not self._is_stale(state, now) and state.counter_faults < MAX_COUNTER_FAULTS

    def counter_faults(self, name: str) -> int:
        """The counter-fault score of message ``name`` (0 = healthy, see :meth:`valid`)."""
        return self._state(name).counter_faults

    def any_stale(self, now: float, names: Iterable[str] | None = None) -> bool:
        """Whether any of ``names`` (default: every tracked message) is stale at ``now``."""
        states = self._by_name.values() if names is None else (self._state(n) for n in names)
        return any(self._is_stale(s, now) for s in states)

    def stale_timeout_s(self, name: str) -> float:
        """The stale timeout of message ``name`` in seconds (cycle time × ``stale_cycles``)."""
        return self._state(name).timeout_s

    def latest(self, name: str) -> DecodedFrame | None:
        """The last valid frame of ``name`` (``None`` before the first); check :meth:`stale` too."""
        return self._state(name).latest

    def last_rx_time(self, name: str) -> float | None:
        """The ``now`` of the last valid frame of ``name``."""
        return self._state(name).last_time

    def __iter__(self) -> Iterator[DecodedFrame]:
        """The latest valid frame of every tracked message received so far."""
        return (s.latest for s in self._by_name.values() if s.latest is not None)

    @property
    def stats(self) -> RxStats:
        """A snapshot of the counts (accepted, ignored and per error kind)."""
        return RxStats(**self._n)

    def reset(self) -> None:
        """Forget every message's history and the counts (a restarted receiver)."""
        for state in self._by_name.values():
            state.clear()
        for key in self._n:
            self._n[key] = 0
