"""A cross-process virtual CAN bus carried over zenoh, registered as python-can interface ``zenoh``.

Why it exists: the stack's development and CI hosts have no SocketCAN (``socket(AF_CAN)`` fails
with errno 97), python-can's ``virtual`` bus is in-process only, and ``udp_multicast`` sprays a LAN
multicast group. This bus gives every process on the host (and every python-can tool:
``python -m can.logger -i zenoh -c vcan0``, ``cantools monitor -i zenoh -c vcan0``) one shared
bus per channel, routed by the stack's own zenoh router on loopback.

Semantics (chosen to match SocketCAN as far as a software bus can):

* Channel ``<ch>`` is the zenoh key ``caws/<robot>/can/<ch>/frames`` (DESIGN §4). Every bus
  instance opens its own client session, so two instances in one process see each other's frames
  exactly like two SocketCAN sockets do; an instance never sees its own frames unless
  ``receive_own_messages=True`` (then a copy with ``is_rx=False`` is queued locally on send).
* Delivery is reliable and in order per sender (zenoh reliable channel, congestion control
  ``BLOCK``: a sender waits rather than drops when the transport is congested). Every frame carries
  the sender's random 64-bit id and a per-sender sequence number, so any loss anywhere on the path
  is *observable*: receivers count gaps (:attr:`ZenohCanBus.stats`) and log them. Closing a bus
  first waits (``close_timeout``) until its sent frames have reached the router, so a sender that
  exits right after a burst loses nothing (zenoh itself drops what is still queued at close).
* Timestamps are the sender's ``time.time()`` at :meth:`~ZenohCanBus.send` (all processes share
  the host clock), which also makes one-way latency measurable.
* The receive queue is bounded (``receive_queue_size``, default 65,536 frames, about a minute of
  the stack's traffic). A reader that falls further behind loses the *newest* frames, like a full
  SocketCAN socket buffer; each loss is counted in ``stats.rx_overruns`` and logged as a warning
  (never silent). We deliberately do not push back on the sender: a paused ``caws dump | less``
  must never stall the VCU's wheel commands, and blocking zenoh's delivery thread for long makes
  the router drop the link (``wait_before_close``), which would lose far more.
* A payload on the key that is not a valid frame is counted (``stats.malformed``), logged once per
  burst and dropped; it never reaches :meth:`recv` and never raises.

The wire format (:func:`encode_frame` / :func:`decode_frame`) is a fixed 28-byte little-endian
header followed by the data bytes::

    u8 version (=1) | u8 flags | u8 dlc | u8 reserved (=0) | u32 arbitration id |
    u64 sender id | u32 sequence | f64 timestamp (s since the epoch) | data (0..64 bytes)

``flags``: 0x01 extended id, 0x02 remote, 0x04 error frame, 0x08 CAN FD, 0x10 bit-rate switch,
0x20 error-state indicator; other bits must be zero. It is public so the CAN⇄zenoh mirror of a
real SocketCAN bus publishes the very same frames.
"""

from __future__ import annotations

import logging
import math
import os
import queue
import secrets
import socket
import struct
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import Any, NamedTuple

import can
import zenoh
from can.bus import BusState, CanProtocol
from can.typechecking import AutoDetectedConfig, CanFilters

from bridge.burst_log import BurstLog
from bridge.errors import StackError
from bridge.net.session import LOOPBACK, flush_to_router, open_session, resolve_port
from bridge.net.topics import Keys, resolve_robot

log = logging.getLogger(__name__)

__all__ = [
    "DEFAULT_CHANNEL",
    "DEFAULT_QUEUE_SIZE",
    "HEADER_SIZE",
    "WIRE_VERSION",
    "DecodedFrame",
    "WireFormatError",
    "ZenohCanBus",
    "ZenohCanStats",
    "decode_frame",
    "encode_frame",
]

DEFAULT_CHANNEL = "vcan0"
#: Frames held for a slow reader before new ones are dropped (and counted).
DEFAULT_QUEUE_SIZE = 65_536
#: zenoh ``express`` (send each frame in its own transport batch at once) is off: zenoh's automatic
#: batching only coalesces frames that are already queued, so it costs no latency at the stack's
#: rates and triples throughput. Measured with benchmarks/zenoh_can_bench.py, 2-core dev machine,
#: two processes: express on ~31k frames/s, p99 0.49-0.52 ms at 1 kHz; express off ~87k frames/s,
#: p99 0.52-0.56 ms at 1 kHz.
DEFAULT_EXPRESS = False

#: seconds :meth:`ZenohCanBus.shutdown` waits for sent frames to reach the router. The router
#: closes a link that stays blocked for 5 s (zenoh's ``wait_before_close``), so a longer wait only
#: matters with a custom ``ZENOH_CONFIG``.
DEFAULT_CLOSE_TIMEOUT = 10.0

WIRE_VERSION = 1
_HEADER = struct.Struct("<BBBxIQId")
HEADER_SIZE = _HEADER.size  # 28

FLAG_EXTENDED = 0x01
FLAG_REMOTE = 0x02
FLAG_ERROR = 0x04
FLAG_FD = 0x08
FLAG_BRS = 0x10
FLAG_ESI = 0x20
_KNOWN_FLAGS = 0x3F

_SEQ_MASK = 0xFFFF_FFFF
_SEQ_HALF = 0x8000_0000
_MAX_STD_ID = 0x7FF
_MAX_EXT_ID = 0x1FFF_FFFF
_FD_LENGTHS = frozenset((0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64))
#: Senders remembered for gap detection; the oldest is forgotten beyond this (restarted nodes).
_MAX_TRACKED_SENDERS = 1024
_ENCODING = zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema("caws/can_frame/1")


class WireFormatError(ValueError):
    """A payload on a CAN frames key is not a valid frame of :data:`WIRE_VERSION`."""


class DecodedFrame(NamedTuple):
    """One frame off the wire: the python-can message plus the transport metadata."""

    message: can.Message
    sender_id: int
    seq: int


def _frame_problem(flags: int, dlc: int, arbitration_id: int, data_len: int) -> str | None:
    """Why these frame fields are invalid, or None. Shared by encoder and decoder."""
    if flags & ~_KNOWN_FLAGS:
        return f"unknown flag bits 0x{flags & ~_KNOWN_FLAGS:02x}"
    if flags & FLAG_ERROR or flags & FLAG_EXTENDED:
        if not 0 <= arbitration_id <= _MAX_EXT_ID:
            return f"arbitration id 0x{arbitration_id:x} exceeds 29 bits"
    elif not 0 <= arbitration_id <= _MAX_STD_ID:
        return f"arbitration id 0x{arbitration_id:x} exceeds 11 bits (not an extended frame)"
    fd = bool(flags & FLAG_FD)
    if not fd and flags & (FLAG_BRS | FLAG_ESI):
        return "bit-rate switch / error-state indicator set on a classic CAN frame"
    if flags & FLAG_REMOTE:
        if fd:
            return "CAN FD has no remote frames"
        if flags & FLAG_ERROR:
            return "a frame cannot be both remote and error"
        if data_len:
            return f"remote frame carries {data_len} data bytes"
        if not 0 <= dlc <= 8:
            return f"remote frame DLC {dlc} outside 0..8"
        return None
    if dlc != data_len:
        return f"DLC {dlc} does not match {data_len} data bytes"
    if fd:
        if data_len not in _FD_LENGTHS:
            return f"{data_len} data bytes is not a CAN FD length"
    elif data_len > 8:
        return f"{data_len} data bytes on a classic CAN frame (max 8)"
    return None


def encode_frame(msg: can.Message, sender_id: int, seq: int, timestamp: float) -> bytes:
    """Serialise ``msg`` to the wire format.

    :raises ValueError: the message cannot be a CAN frame (id too large, too much data, ...).
    """
    flags = (
        (FLAG_EXTENDED if msg.is_extended_id else 0)
        | (FLAG_REMOTE if msg.is_remote_frame else 0)
        | (FLAG_ERROR if msg.is_error_frame else 0)
        | (FLAG_FD if msg.is_fd else 0)
        | (FLAG_BRS if msg.bitrate_switch else 0)
        | (FLAG_ESI if msg.error_state_indicator else 0)
    )
    data = bytes(msg.data) if msg.data else b""
    dlc = msg.dlc if msg.dlc is not None else len(data)
    problem = _frame_problem(flags, dlc, msg.arbitration_id, len(data))
    if problem:
        raise ValueError(f"cannot send {msg!r}: {problem}")
    header = _HEADER.pack(WIRE_VERSION, flags, dlc, msg.arbitration_id, sender_id, seq & _SEQ_MASK, timestamp)
    return header + data


def decode_frame(payload: bytes, channel: str | None = None) -> DecodedFrame:
    """Parse one wire payload. Never trusts the input: every field is range-checked.

    :raises WireFormatError: the payload is not a valid frame.
    """
    if len(payload) < HEADER_SIZE:
        raise WireFormatError(f"{len(payload)}-byte payload is shorter than the {HEADER_SIZE}-byte header")
    version, flags, dlc, arbitration_id, sender_id, seq, timestamp = _HEADER.unpack_from(payload)
    if version != WIRE_VERSION:
        raise WireFormatError(f"wire version {version}, expected {WIRE_VERSION}")
    if payload[3] != 0:
        raise WireFormatError("reserved header byte is not zero")
    data = payload[HEADER_SIZE:]
    problem = _frame_problem(flags, dlc, arbitration_id, len(data))
    if problem:
        raise WireFormatError(problem)
    if not math.isfinite(timestamp) or timestamp < 0.0:
        raise WireFormatError(f"timestamp {timestamp!r} is not a finite time")
    msg = can.Message(
        timestamp=timestamp,
        arbitration_id=arbitration_id,
        is_extended_id=bool(flags & FLAG_EXTENDED),
        is_remote_frame=bool(flags & FLAG_REMOTE),
        is_error_frame=bool(flags & FLAG_ERROR),
        channel=channel,
        dlc=dlc,
        data=data,
        is_fd=bool(flags & FLAG_FD),
        is_rx=True,
        bitrate_switch=bool(flags & FLAG_BRS),
        error_state_indicator=bool(flags & FLAG_ESI),
    )
    return DecodedFrame(msg, sender_id, seq)


@dataclass(slots=True)
class ZenohCanStats:
    """Counters of one bus instance. Loss anywhere on the path shows up in one of them."""

    #: Frames handed to zenoh by :meth:`ZenohCanBus.send`.
    sent: int = 0
    #: Valid frames from other bus instances that arrived (before filtering).
    received: int = 0
    #: Frames dropped by this bus's filters before queueing.
    filtered: int = 0
    #: Payloads on the key that were not valid frames (dropped).
    malformed: int = 0
    #: Frames that arrived with this instance's own sender id (dropped; should stay 0).
    own_echoes: int = 0
    #: Number of sequence gaps seen (each is one burst of lost frames from one sender).
    seq_gaps: int = 0
    #: Sum of frames missing in those gaps.
    frames_missing: int = 0
    #: Frames that arrived with an old or repeated sequence number (delivered anyway).
    out_of_order: int = 0
    #: Frames dropped because the receive queue was full (reader too slow).
    rx_overruns: int = 0
    #: Senders seen on the bus so far.
    senders: int = 0

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


_CLOSED = object()


class ZenohCanBus(can.BusABC):
    """python-can bus over zenoh: ``can.Bus(interface="zenoh", channel="vcan0")``.

    :param channel: CAN channel name (a key chunk: letters, digits, ``_-.``), default ``vcan0``.
    :param can_filters: python-can filters; applied as frames arrive, so filtered-out frames never
        take room in the receive queue.
    :param receive_own_messages: also receive the frames this instance sends (``is_rx=False``).
    :param robot: robot name of the key (default ``$CAWS_ROBOT`` or ``robot0``).
    :param zenoh_port: router port on 127.0.0.1 (default ``$CAWS_ZENOH_PORT`` or 7447).
    :param fd: advertise CAN FD (:attr:`protocol`); FD frames are carried either way.
    :param receive_queue_size: frames kept for a slow reader; beyond it new frames are dropped and
        counted in ``stats.rx_overruns``. 0 means unbounded (memory grows with the backlog).
    :param express: zenoh ``express`` flag of the publisher (see :data:`DEFAULT_EXPRESS`; off by
        default, which measured as fast in latency and three times the throughput).
    :param close_timeout: how long :meth:`shutdown` waits for frames already sent to leave this
        process (see :meth:`flush_sent`), like a SocketCAN socket whose queued frames still go
        out after ``close()``. 0 closes at once and may lose the tail of a burst.
    :param kwargs: other python-can settings (``bitrate``, ``single_handle``, ...) mean nothing on
        a software bus and are ignored.
    :raises ValueError: a bad channel, robot name or port.
    :raises can.CanInitializationError: the zenoh router is not reachable.
    """

    def __init__(
        self,
        channel: str | int | None = None,
        can_filters: CanFilters | None = None,
        receive_own_messages: bool = False,
        robot: str | None = None,
        zenoh_port: int | str | None = None,
        fd: bool = False,
        receive_queue_size: int = DEFAULT_QUEUE_SIZE,
        express: bool = DEFAULT_EXPRESS,
        close_timeout: float = DEFAULT_CLOSE_TIMEOUT,
        **kwargs: Any,
    ) -> None:
        # State first: the zenoh callback may fire as soon as the subscriber exists.
        self._session: zenoh.Session | None = None
        self._publisher: zenoh.Publisher | None = None
        self._subscriber: zenoh.Subscriber[None] | None = None
        self._closed = False
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._queue_limit = max(0, int(receive_queue_size))
        self._tx_lock = threading.Lock()
        self._seq = 0
        self._flushed_seq = 0
        self._close_timeout = max(0.0, float(close_timeout))
        self._sender_id = secrets.randbits(64)
        self._last_seq: dict[int, int] = {}
        self._stats = ZenohCanStats()
        self._burst_log = BurstLog(log)  # keys: "malformed", "gap", "overrun"
        self.receive_own_messages = bool(receive_own_messages)
        ignored = {k: v for k, v in kwargs.items() if v is not None}
        if ignored:
            log.debug("zenoh CAN bus ignores settings %s (meaningless on a software bus)", ignored)

        try:
            self.channel = str(DEFAULT_CHANNEL if channel is None else channel)
            self.robot = resolve_robot(robot)
            self.key = Keys(self.robot).can_frames(self.channel)
            self.port = resolve_port(None if zenoh_port is None else int(zenoh_port))
        except (StackError, TypeError, ValueError) as exc:
            raise ValueError(f"zenoh CAN bus: {exc}") from exc
        self._can_protocol = CanProtocol.CAN_FD if fd else CanProtocol.CAN_20
        self.channel_info = f"zenoh virtual CAN {self.channel} ({self.key} via tcp/{LOOPBACK}:{self.port})"

        super().__init__(channel=self.channel, can_filters=can_filters, **kwargs)
        try:
            self._open(express)
        except BaseException:
            self.shutdown()
            raise
        log.debug("opened %s, sender id %016x", self.channel_info, self._sender_id)

    def _open(self, express: bool) -> None:
        try:
            self._session = open_session(self.port)
        except StackError as exc:
            raise can.CanInitializationError(str(exc)) from exc
        # REMOTE on both ends: this session never delivers to itself; own frames are looped back
        # in send() (only when asked), everything else goes through the router, including other
        # bus instances of this process (they have their own sessions). The subscriber uses a
        # plain callback (zenoh runs it in one Python thread, in arrival order): measured faster
        # than a direct (indirect=False) callback, and unlike a FifoChannel it lets recv() wait
        # with a timeout on our own queue instead of polling.
        try:
            self._subscriber = self._session.declare_subscriber(
                self.key, self._on_sample, allowed_origin=zenoh.Locality.REMOTE
            )
            self._publisher = self._session.declare_publisher(
                self.key,
                encoding=_ENCODING,
                congestion_control=zenoh.CongestionControl.BLOCK,
                express=express,
                allowed_destination=zenoh.Locality.REMOTE,
            )
        except zenoh.ZError as exc:
            raise can.CanInitializationError(f"cannot declare zenoh entities on {self.key}: {exc}") from exc

    # -- receive path -------------------------------------------------------------------------

    def _on_sample(self, sample: zenoh.Sample) -> None:
        """zenoh delivery callback (one thread per subscriber, in arrival order). Never raises."""
        try:
            if sample.kind != zenoh.SampleKind.PUT:
                raise WireFormatError(f"{sample.kind} sample instead of a frame")
            payload = sample.payload.to_bytes()
            if self._filters is not None and len(payload) >= HEADER_SIZE and payload[0] == WIRE_VERSION:
                # filter on the header alone: a flood of frames nobody here wants costs a struct
                # unpack each, not a can.Message (sequences are still tracked: no false losses)
                _v, flags, _dlc, arbitration_id, sender, seq, _ts = _HEADER.unpack_from(payload)
                if sender != self._sender_id and not self._id_wanted(arbitration_id, bool(flags & FLAG_EXTENDED)):
                    self._stats.received += 1
                    self._track_sequence(sender, seq)
                    self._stats.filtered += 1
                    return
            msg, sender, seq = decode_frame(payload, self.channel)
        except WireFormatError as exc:
            self._stats.malformed += 1
            self._burst_log.warning("malformed", "%s: dropped malformed payload: %s", self.key, exc)
            return
        except Exception:  # pragma: no cover - defensive: a callback must not die
            self._stats.malformed += 1
            log.exception("%s: unexpected error decoding a payload", self.key)
            return
        if sender == self._sender_id:
            self._stats.own_echoes += 1
            return
        self._stats.received += 1
        self._track_sequence(sender, seq)
        self._deliver(msg)

    def _track_sequence(self, sender: int, seq: int) -> None:
        last = self._last_seq.get(sender)
        if last is None:
            self._stats.senders += 1
            if len(self._last_seq) >= _MAX_TRACKED_SENDERS:
                self._last_seq.pop(next(iter(self._last_seq)))
            self._last_seq[sender] = seq
            return
        step = (seq - last) & _SEQ_MASK
        if step == 1:
            self._last_seq[sender] = seq
        elif step == 0 or step >= _SEQ_HALF:
            self._stats.out_of_order += 1
        else:
            self._stats.seq_gaps += 1
            self._stats.frames_missing += step - 1
            self._last_seq[sender] = seq
            self._burst_log.warning(
                "gap",
                "%s: %d frame(s) from sender %016x lost before seq %d (total gaps %d, missing %d)",
                self.key, step - 1, sender, seq, self._stats.seq_gaps, self._stats.frames_missing,
            )

    def _id_wanted(self, arbitration_id: int, extended: bool) -> bool:
        """python-can's filter rule (``_matches_filters``) on an ID alone."""
        for f in self._filters or ():
            if "extended" in f and f["extended"] != extended:
                continue
            mask = f["can_mask"]
            if (arbitration_id & mask) == (f["can_id"] & mask):
                return True
        return False

    def _deliver(self, msg: can.Message) -> None:
        if self._filters is not None and not self._matches_filters(msg):
            self._stats.filtered += 1
            return
        if self._queue_limit and self._queue.qsize() >= self._queue_limit:
            self._stats.rx_overruns += 1
            self._burst_log.warning(
                "overrun",
                "%s: receive queue full (%d frames): reader too slow, %d frame(s) dropped so far",
                self.key, self._queue_limit, self._stats.rx_overruns,
            )
            return
        self._queue.put(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._closed:
            raise can.CanOperationError("Cannot operate on a closed bus")
        try:
            if timeout is None:
                item = self._queue.get()
            elif timeout <= 0:
                item = self._queue.get_nowait()
            else:
                item = self._queue.get(timeout=timeout)
        except queue.Empty:
            return None, False
        if item is _CLOSED:
            self._queue.put(_CLOSED)  # wake any other blocked reader too
            raise can.CanOperationError("the bus was shut down while receiving")
        # Filters were applied on arrival; BusABC re-checks (cheap) in case they changed since.
        return item, False

    # -- transmit path ------------------------------------------------------------------------

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Publish ``msg`` to every other bus instance on the channel.

        ``timeout`` is accepted for API compatibility but cannot bound the call: with congestion
        control BLOCK the put returns once zenoh has queued the frame, and waits only while the
        transport's queue is full (back-pressure instead of loss).

        :raises ValueError: ``msg`` is not a valid CAN frame.
        :raises can.CanOperationError: the bus is shut down or zenoh refused the frame.
        """
        if self._closed or self._publisher is None:
            raise can.CanOperationError("Cannot operate on a closed bus")
        now = time.time()
        with self._tx_lock:  # sequence order == wire order, also with send_periodic threads
            payload = encode_frame(msg, self._sender_id, self._seq, now)
            try:
                self._publisher.put(payload)
            except zenoh.ZError as exc:
                raise can.CanOperationError(f"zenoh refused the frame on {self.key}: {exc}") from exc
            self._seq = (self._seq + 1) & _SEQ_MASK
            self._stats.sent += 1
        if self.receive_own_messages:
            own = can.Message(
                timestamp=now,
                arbitration_id=msg.arbitration_id,
                is_extended_id=msg.is_extended_id,
                is_remote_frame=msg.is_remote_frame,
                is_error_frame=msg.is_error_frame,
                channel=self.channel,
                dlc=msg.dlc,
                data=bytes(msg.data or b""),
                is_fd=msg.is_fd,
                is_rx=False,
                bitrate_switch=msg.bitrate_switch,
                error_state_indicator=msg.error_state_indicator,
            )
            self._deliver(own)

    # -- introspection ------------------------------------------------------------------------

    @property
    def stats(self) -> ZenohCanStats:
        """A snapshot of this instance's counters."""
        return ZenohCanStats(**self._stats.as_dict())

    @property
    def sender_id(self) -> int:
        """This instance's random 64-bit sender id (on every frame it sends)."""
        return self._sender_id

    @property
    def state(self) -> BusState:
        """ACTIVE while connected to the router; ERROR when shut down or the router is gone."""
        if self._closed or self._session is None:
            return BusState.ERROR
        try:
            connected = bool(self._session.info.routers_zid())
        except Exception:
            connected = False
        return BusState.ACTIVE if connected else BusState.ERROR

    @state.setter
    def state(self, new_state: BusState) -> None:
        raise NotImplementedError("a software bus has no controller state to set")

    def has_peers(self) -> bool:
        """Whether at least one other bus instance (any process) is subscribed to this channel."""
        if self._publisher is None:
            return False
        # zenoh 1.x's stub types matching_status as bool; at runtime it is a MatchingStatus
        return bool(self._publisher.matching_status.matching)  # type: ignore[attr-defined]

    def wait_for_peers(self, timeout: float = 5.0) -> bool:
        """Wait until another instance listens on the channel (zenoh matching status).

        A frame sent before any receiver has subscribed reaches nobody, as on a real bus with no
        other node; tests and benchmarks use this to start only once the receiver is there.
        """
        deadline = time.monotonic() + timeout
        while not self.has_peers():
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.005)
        return True

    def flush_sent(self, timeout: float = DEFAULT_CLOSE_TIMEOUT) -> bool:
        """Wait until every frame sent so far has left this process for the router.

        :meth:`send` returns once zenoh has queued a frame; a process that exits right after a
        burst could otherwise lose the frames still queued (measured: half of a 100,000-frame
        burst to a slow reader). After this returns True the frames are the router's to
        deliver, whatever this process does next. Cheap when nothing was sent since the last
        call. :meth:`shutdown` calls it with ``close_timeout``.

        :returns: False if the router did not take them within ``timeout`` (a receiver stalled
            for seconds makes the router push back on every sender).
        """
        session = self._session
        with self._tx_lock:
            seq = self._seq
        if session is None or seq == self._flushed_seq:
            return True
        ok = flush_to_router(session, timeout)
        if ok:
            self._flushed_seq = seq
        return ok

    def shutdown(self) -> None:
        """Close the zenoh session. Idempotent; wakes a reader blocked in :meth:`recv`.

        Frames already sent are flushed to the router first (up to ``close_timeout``), so a
        short-lived sender (a ``cansend``-like tool, a test peer) never loses its last frames.
        """
        if self._closed:
            return
        if self._close_timeout > 0 and self._session is not None and not self.flush_sent(self._close_timeout):
            log.warning("%s: frames sent in the last %.1f s may be lost: the router did not take them "
                        "before close (a receiver is stalled)", self.key, self._close_timeout)
        self._closed = True
        super().shutdown()
        session, self._session = self._session, None
        self._publisher = None
        self._subscriber = None
        if session is not None:
            try:
                session.close()
            except Exception as exc:  # pragma: no cover - closing must not raise
                log.debug("closing the zenoh session of %s: %s", self.key, exc)
        self._queue.put(_CLOSED)
        stats = self._stats
        if stats.seq_gaps or stats.malformed or stats.rx_overruns:
            log.warning("%s closed with losses: %s", self.key, stats.as_dict())

    @staticmethod
    def _detect_available_configs() -> Sequence[AutoDetectedConfig]:
        """The default channel if the stack's router accepts a TCP connection, else nothing.

        A plain TCP probe (no zenoh session) keeps ``can.detect_available_configs()`` cheap.
        """
        try:
            port = resolve_port()
        except StackError:
            return []
        try:
            with socket.create_connection((LOOPBACK, port), timeout=0.2):
                pass
        except OSError:
            return []
        robot = os.environ.get("CAWS_ROBOT") or None
        cfg: dict[str, Any] = {"interface": "zenoh", "channel": DEFAULT_CHANNEL}
        if robot:
            cfg["robot"] = robot
        return [cfg]  # type: ignore[list-item]
