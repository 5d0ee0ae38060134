"""The zenoh-carried virtual CAN bus: wire format, python-can semantics, and two real OS processes.

Every test that needs zenoh gets its own router on a free loopback port (``router_port``) and its
own channel name, so tests cannot see each other's frames. Child processes are started with
``subprocess`` (zenoh sessions are not fork-safe) and are always reaped, even on failure.
"""

from __future__ import annotations

import json
import math
import os
import select
import signal
import struct
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from importlib.metadata import entry_points
from pathlib import Path

import can
import pytest

from bridge.can.zenoh_bus import (
    FLAG_EXTENDED,
    FLAG_FD,
    HEADER_SIZE,
    WIRE_VERSION,
    WireFormatError,
    ZenohCanBus,
    decode_frame,
    encode_frame,
)
from bridge.net.session import open_session
from tests.helpers.net import free_port
from tests.helpers.zenoh_can_peer import PAYLOAD, check_word

PEER = Path(__file__).parent / "helpers" / "zenoh_can_peer.py"

_HDR = struct.Struct("<BBBxIQId")


# -- helpers ---------------------------------------------------------------------------------


def poll(predicate: Callable[[], bool], timeout: float = 10.0, interval: float = 0.01) -> bool:
    """Wait until ``predicate()`` is true (generous timeout, no fixed sleeps)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval)
    return predicate()


def recv_all(bus: can.BusABC, count: int, timeout: float = 60.0) -> list[can.Message]:
    out: list[can.Message] = []
    deadline = time.monotonic() + timeout
    while len(out) < count and time.monotonic() < deadline:
        msg = bus.recv(timeout=0.5)
        if msg is not None:
            out.append(msg)
    return out


def recv_until(bus: can.BusABC, arbitration_id: int, timeout: float = 10.0) -> list[can.Message]:
    """Frames up to and including the first one with ``arbitration_id`` (a sentinel)."""
    out: list[can.Message] = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        msg = bus.recv(timeout=0.5)
        if msg is None:
            continue
        out.append(msg)
        if msg.arbitration_id == arbitration_id:
            return out
    raise AssertionError(f"sentinel 0x{arbitration_id:x} never arrived; got {out}")


def std(arbitration_id: int, data: bytes = b"") -> can.Message:
    return can.Message(arbitration_id=arbitration_id, is_extended_id=False, data=data)


@pytest.fixture
def channel() -> str:
    return f"t{uuid.uuid4().hex[:10]}"


@pytest.fixture
def buses(router_port: int, channel: str) -> Iterator[Callable[..., ZenohCanBus]]:
    """Factory of buses on the test's channel; all are shut down at the end."""
    made: list[ZenohCanBus] = []

    def make(**kwargs: object) -> ZenohCanBus:
        bus = ZenohCanBus(kwargs.pop("channel", channel), **kwargs)  # type: ignore[arg-type]
        made.append(bus)
        return bus

    try:
        yield make
    finally:
        for bus in made:
            bus.shutdown()


class Peers:
    """Child processes running tests/helpers/zenoh_can_peer.py; reaped in ``close``.

    Pipes are unbuffered bytes so reading the READY line never swallows later output that
    ``communicate`` would then miss.
    """

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen[bytes]] = []

    def start(self, *args: str) -> subprocess.Popen[bytes]:
        proc = subprocess.Popen(
            [sys.executable, str(PEER), *args],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, bufsize=0, env=dict(os.environ),
        )
        self.procs.append(proc)
        return proc

    @staticmethod
    def wait_ready(proc: subprocess.Popen[bytes], timeout: float = 30.0) -> None:
        assert proc.stdout is not None
        ready, _, _ = select.select([proc.stdout], [], [], timeout)
        line = proc.stdout.readline() if ready else b""  # raw pipe: reads exactly one line
        if line.strip() != b"READY":
            proc.kill()
            _, err = proc.communicate(timeout=10)
            raise AssertionError(f"peer not ready (got {line!r}); stderr:\n{err.decode()}")

    @staticmethod
    def result(proc: subprocess.Popen[bytes], timeout: float = 120.0) -> dict[str, object]:
        out_b, err_b = proc.communicate(timeout=timeout)
        out, err = out_b.decode(), err_b.decode()
        assert proc.returncode == 0, f"peer exited {proc.returncode}; stderr:\n{err}"
        lines = [ln for ln in out.splitlines() if ln.startswith("RESULT ")]
        assert lines, f"peer printed no result; stdout {out!r}, stderr:\n{err}"
        return json.loads(lines[-1][len("RESULT "):])

    def close(self) -> None:
        for proc in self.procs:
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(timeout=5)
            for stream in (proc.stdout, proc.stderr):
                if stream is not None:
                    stream.close()


@pytest.fixture
def peers() -> Iterator[Peers]:
    p = Peers()
    try:
        yield p
    finally:
        p.close()


# -- wire format (no zenoh needed) -----------------------------------------------------------


@pytest.mark.parametrize(
    "msg",
    [
        can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\xde\xad\xbe\xef"),
        can.Message(arbitration_id=0x7FF, is_extended_id=False, data=b""),
        can.Message(arbitration_id=0x1ABCDEF0, is_extended_id=True, data=bytes(range(8))),
        can.Message(arbitration_id=0x321, is_extended_id=False, is_remote_frame=True, dlc=5),
        can.Message(arbitration_id=0x80, is_extended_id=False, is_error_frame=True, data=bytes(8)),
        can.Message(arbitration_id=0x456, is_extended_id=False, is_fd=True, bitrate_switch=True,
                    error_state_indicator=True, data=bytes(range(64))),
        can.Message(arbitration_id=0x1FFFFFFF, is_extended_id=True, is_fd=True, data=bytes(12)),
    ],
    ids=["std", "empty", "ext", "remote", "error", "fd64-brs-esi", "fd12-ext"],
)
def test_wire_roundtrip(msg: can.Message) -> None:
    payload = encode_frame(msg, sender_id=0xFEEDFACECAFEBEEF, seq=0xFFFFFFFF, timestamp=1700000000.123456)
    assert len(payload) == HEADER_SIZE + len(msg.data)
    out, sender, seq = decode_frame(payload, channel="vcan0")
    assert (sender, seq) == (0xFEEDFACECAFEBEEF, 0xFFFFFFFF)
    assert out.timestamp == 1700000000.123456
    assert out.channel == "vcan0" and out.is_rx
    for attr in ("arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "is_fd",
                 "bitrate_switch", "error_state_indicator", "dlc"):
        assert getattr(out, attr) == getattr(msg, attr), attr
    assert bytes(out.data) == bytes(msg.data)


def _raw(flags: int = 0, dlc: int = 2, arb: int = 0x100, data: bytes = b"\x01\x02",
         version: int = WIRE_VERSION, ts: float = 1.0) -> bytes:
    return _HDR.pack(version, flags, dlc, arb, 1, 0, ts) + data


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"", "shorter"),
        (b"\x01" * (HEADER_SIZE - 1), "shorter"),
        (_raw(version=2), "version"),
        (_raw()[:3] + b"\x01" + _raw()[4:], "reserved"),
        (_raw(flags=0x40), "flag"),
        (_raw(dlc=3), "DLC"),
        (_raw(arb=0x800), "11 bits"),
        (_raw(flags=FLAG_EXTENDED, arb=0x20000000), "29 bits"),
        (_raw(dlc=9, data=bytes(9)), "classic"),
        (_raw(flags=FLAG_FD, dlc=9, data=bytes(9)), "CAN FD length"),
        (_raw(flags=0x02, dlc=2), "remote"),
        (_raw(flags=0x10), "bit-rate switch"),
        (_raw(ts=math.nan), "timestamp"),
        (_raw(ts=-1.0), "timestamp"),
    ],
)
def test_decode_rejects_malformed(payload: bytes, reason: str) -> None:
    with pytest.raises(WireFormatError, match=reason):
        decode_frame(payload)


def test_encode_rejects_impossible_frames() -> None:
    with pytest.raises(ValueError, match="11 bits"):
        encode_frame(can.Message(arbitration_id=0x800, is_extended_id=False), 1, 0, 0.0)
    with pytest.raises(ValueError, match="classic"):
        encode_frame(can.Message(arbitration_id=1, is_extended_id=False, data=bytes(9)), 1, 0, 0.0)


# -- python-can integration ------------------------------------------------------------------


def test_registered_as_python_can_interface(router_port: int, channel: str) -> None:
    eps = {ep.name: ep.value for ep in entry_points(group="can.interface")}
    assert eps.get("zenoh") == "bridge.can.zenoh_bus:ZenohCanBus"
    assert "zenoh" in can.interfaces.VALID_INTERFACES
    with can.Bus(interface="zenoh", channel=channel, bitrate=500000, single_handle=True) as bus:
        assert isinstance(bus, ZenohCanBus)
        assert bus.key == f"caws/robot0/can/{channel}/frames"
        assert bus.port == router_port
        assert bus.state == can.BusState.ACTIVE
        assert channel in bus.channel_info
    assert bus.state == can.BusState.ERROR


def test_robot_and_port_from_kwargs_and_env(router_port: int, channel: str,
                                            monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CAWS_ROBOT", "envbot")
    with ZenohCanBus(channel) as a, ZenohCanBus(channel, robot="kwbot", zenoh_port=str(router_port)) as b:
        assert a.key == f"caws/envbot/can/{channel}/frames"
        assert b.key == f"caws/kwbot/can/{channel}/frames"


def test_default_channel_and_bad_arguments(router_port: int) -> None:
    with ZenohCanBus() as bus:
        assert bus.channel == "vcan0"
    with pytest.raises(ValueError, match="CAN channel"):
        ZenohCanBus("bad/channel")
    with pytest.raises(ValueError, match="port"):
        ZenohCanBus("vcan0", zenoh_port=70000)


def test_unreachable_router_is_an_initialization_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("ZENOH_CONFIG", raising=False)
    t0 = time.monotonic()
    with pytest.raises(can.CanInitializationError, match="cannot reach the zenoh router"):
        ZenohCanBus("vcan0", zenoh_port=free_port())
    assert time.monotonic() - t0 < 10


def test_no_loopback_to_own_bus_but_other_bus_receives(buses: Callable[..., ZenohCanBus]) -> None:
    a, b = buses(), buses()
    assert a.wait_for_peers(10) and b.wait_for_peers(10)
    a.send(std(0x123, b"\x01\x02"))
    got = b.recv(timeout=10)
    assert got is not None and got.arbitration_id == 0x123 and bytes(got.data) == b"\x01\x02"
    assert got.is_rx and got.channel == b.channel
    # b's frame reaching a proves a's receive path is live, and that a's own frame was not queued.
    b.send(std(0x124))
    first = a.recv(timeout=10)
    assert first is not None and first.arbitration_id == 0x124
    assert a.recv(timeout=0.2) is None
    assert a.stats.own_echoes == 0 and a.stats.sent == 1


def test_receive_own_messages(buses: Callable[..., ZenohCanBus]) -> None:
    a, b = buses(receive_own_messages=True), buses()
    assert a.wait_for_peers(10)
    a.send(std(0x111, b"\xaa"))
    own = a.recv(timeout=5)
    assert own is not None and own.arbitration_id == 0x111 and not own.is_rx
    other = b.recv(timeout=10)
    assert other is not None and other.arbitration_id == 0x111 and other.is_rx
    assert own.timestamp == other.timestamp  # both carry the sender's send time


def test_timestamps_are_the_senders_clock(buses: Callable[..., ZenohCanBus]) -> None:
    a, b = buses(), buses()
    assert a.wait_for_peers(10)
    before = time.time()
    a.send(std(0x1))
    after = time.time()
    got = b.recv(timeout=10)
    assert got is not None and before <= got.timestamp <= after


def test_filters_id_mask_and_extended(buses: Callable[..., ZenohCanBus]) -> None:
    filters = [
        {"can_id": 0x100, "can_mask": 0x7F0, "extended": False},   # 0x100..0x10F, 11-bit only
        {"can_id": 0x1ABCDE, "can_mask": 0x1FFFFFFF, "extended": True},
        {"can_id": 0x7FF, "can_mask": 0x7FF},                      # the sentinel, either kind
    ]
    a, b = buses(), buses(can_filters=filters)
    assert a.wait_for_peers(10)
    sent = [
        std(0x100), std(0x10F), std(0x110), std(0x200),
        can.Message(arbitration_id=0x100, is_extended_id=True),      # extended: first filter skips it
        can.Message(arbitration_id=0x1ABCDE, is_extended_id=True),
        can.Message(arbitration_id=0x1ABCDF, is_extended_id=True),
        std(0x7FF),
    ]
    for msg in sent:
        a.send(msg)
    got = recv_until(b, 0x7FF)
    assert [(m.arbitration_id, m.is_extended_id) for m in got] == [
        (0x100, False), (0x10F, False), (0x1ABCDE, True), (0x7FF, False),
    ]
    assert b.stats.filtered == 4
    # Filters can change at run time; None lets everything through again.
    b.set_filters(None)
    a.send(std(0x200))
    a.send(std(0x7FF))
    assert [m.arbitration_id for m in recv_until(b, 0x7FF)] == [0x200, 0x7FF]


def test_malformed_payloads_are_counted_and_dropped(router_port: int, buses: Callable[..., ZenohCanBus]) -> None:
    b = buses()
    good = encode_frame(std(0x321, b"ok"), sender_id=42, seq=0, timestamp=time.time())
    bad = [b"", b"not a frame", b"\x02" + good[1:], good[:-1], good + b"\x00" * 7]
    with open_session(router_port) as raw:
        pub = raw.declare_publisher(b.key)
        assert poll(lambda: pub.matching_status.matching)
        for payload in bad:
            pub.put(payload)
        pub.put(good)
        got = b.recv(timeout=10)
        assert got is not None and got.arbitration_id == 0x321 and bytes(got.data) == b"ok"
        assert b.recv(timeout=0.2) is None
        raw_del = raw.declare_publisher(b.key)
        raw_del.delete()  # a DELETE sample on the key is not a frame either
        assert poll(lambda: b.stats.malformed == len(bad) + 1)
    assert b.stats.received == 1
    assert b.state == can.BusState.ACTIVE


def test_sequence_gaps_are_reported(router_port: int, buses: Callable[..., ZenohCanBus]) -> None:
    b = buses()
    now = time.time()
    with open_session(router_port) as raw:
        pub = raw.declare_publisher(b.key)
        assert poll(lambda: pub.matching_status.matching)
        for seq in (7, 8, 12, 10, 13, 1013, 5):
            pub.put(encode_frame(std(0x10, bytes([seq & 0xFF])), sender_id=99, seq=seq, timestamp=now))
        # A second sender wraps around 2**32 without a gap.
        for seq in (0xFFFFFFFE, 0xFFFFFFFF, 0, 1):
            pub.put(encode_frame(std(0x20), sender_id=100, seq=seq, timestamp=now))
        frames = recv_all(b, 11, timeout=10)
    assert len(frames) == 11  # a gap is reported, never hidden by dropping what did arrive
    s = b.stats
    assert s.senders == 2
    # 8 -> 12 misses 3 frames, 13 -> 1013 misses 999; 10 and 5 are late (serial-number arithmetic).
    assert s.seq_gaps == 2
    assert s.frames_missing == 3 + 999
    assert s.out_of_order == 2


def test_recv_timeout_is_honoured(buses: Callable[..., ZenohCanBus]) -> None:
    bus = buses()
    for timeout in (0.05, 0.3):
        t0 = time.monotonic()
        assert bus.recv(timeout=timeout) is None
        elapsed = time.monotonic() - t0
        assert timeout * 0.9 <= elapsed < timeout + 0.5
    t0 = time.monotonic()
    assert bus.recv(timeout=0) is None
    assert time.monotonic() - t0 < 0.05


def test_slow_reader_overrun_is_counted_not_silent(buses: Callable[..., ZenohCanBus],
                                                   caplog: pytest.LogCaptureFixture) -> None:
    a, b = buses(), buses(receive_queue_size=10)
    assert a.wait_for_peers(10)
    for i in range(50):
        a.send(std(0x100, i.to_bytes(2, "little")))
    assert poll(lambda: b.stats.received == 50)
    assert b.stats.rx_overruns == 40
    kept = recv_all(b, 10, timeout=5)
    assert [int.from_bytes(m.data, "little") for m in kept] == list(range(10))
    assert b.recv(timeout=0.1) is None
    assert any("receive queue full" in r.getMessage() for r in caplog.records)


def test_shutdown_is_idempotent_and_wakes_a_blocked_reader(buses: Callable[..., ZenohCanBus]) -> None:
    bus = buses()
    errors: list[BaseException] = []

    def reader() -> None:
        try:
            bus.recv()  # no timeout: only shutdown can end this
        except BaseException as exc:
            errors.append(exc)

    t = threading.Thread(target=reader, daemon=True)
    t.start()
    time.sleep(0.1)  # let the reader block (not a correctness wait: the assertion polls)
    bus.shutdown()
    t.join(timeout=5)
    assert not t.is_alive()
    assert len(errors) == 1 and isinstance(errors[0], can.CanOperationError)
    bus.shutdown()
    bus.shutdown()
    assert bus.state == can.BusState.ERROR
    with pytest.raises(can.CanOperationError):
        bus.send(std(0x1))
    with pytest.raises(can.CanOperationError):
        bus.recv(timeout=0)


def test_fd_and_extended_frames_cross_buses(buses: Callable[..., ZenohCanBus]) -> None:
    a, b = buses(fd=True), buses(fd=True)
    assert a.protocol == can.CanProtocol.CAN_FD
    assert a.wait_for_peers(10)
    fd = can.Message(arbitration_id=0x1234567, is_extended_id=True, is_fd=True, bitrate_switch=True,
                     data=bytes(range(64)))
    a.send(fd)
    got = b.recv(timeout=10)
    assert got is not None
    for attr in ("arbitration_id", "is_extended_id", "is_fd", "bitrate_switch", "error_state_indicator", "dlc"):
        assert getattr(got, attr) == getattr(fd, attr), attr
    assert bytes(got.data) == bytes(range(64))


def test_send_rejects_invalid_frame(buses: Callable[..., ZenohCanBus]) -> None:
    with pytest.raises(ValueError, match="11 bits"):
        buses().send(std(0x800))


def test_detect_available_configs(router_port: int, monkeypatch: pytest.MonkeyPatch) -> None:
    assert can.detect_available_configs(interfaces=["zenoh"]) == [{"interface": "zenoh", "channel": "vcan0"}]
    monkeypatch.setenv("CAWS_ZENOH_PORT", str(free_port()))
    assert can.detect_available_configs(interfaces=["zenoh"]) == []


# -- two OS processes ------------------------------------------------------------------------


def _check_stream(frames: list[can.Message], tag: int, count: int, arbitration_id: int) -> None:
    indices = [PAYLOAD.unpack(m.data)[0] for m in frames]
    assert len(frames) == count, f"lost {count - len(frames)} frames"
    assert indices == list(range(count)), "frames out of order"
    bad = [m for m, i in zip(frames, indices, strict=True) if PAYLOAD.unpack(m.data)[1] != check_word(tag, i)]
    assert not bad, f"{len(bad)} frames with corrupted data, e.g. {bad[0]}"
    assert all(m.arbitration_id == arbitration_id and not m.is_extended_id for m in frames)
    ts = [m.timestamp for m in frames]
    assert ts == sorted(ts)


@pytest.mark.integration
def test_10k_frames_from_a_child_process(buses: Callable[..., ZenohCanBus], channel: str, peers: Peers) -> None:
    rx = buses()
    child = peers.start("send", "--channel", channel, "--count", "10000", "--tag", "7", "--id", "0x155")
    peers.wait_ready(child)
    frames = recv_all(rx, 10_000, timeout=120)
    result = peers.result(child)
    assert result["sent"] == 10_000
    _check_stream(frames, 7, 10_000, 0x155)
    s = rx.stats
    assert (s.seq_gaps, s.frames_missing, s.malformed, s.rx_overruns, s.senders) == (0, 0, 0, 0, 1)
    assert rx.recv(timeout=0.2) is None


@pytest.mark.integration
def test_10k_frames_to_a_child_process(buses: Callable[..., ZenohCanBus], channel: str, peers: Peers) -> None:
    child = peers.start("recv", "--channel", channel, "--count", "10000", "--tag", "3", "--id", "0x2AA")
    peers.wait_ready(child)
    tx = buses()
    assert tx.wait_for_peers(30)
    from tests.helpers.zenoh_can_peer import frame

    for i in range(10_000):
        tx.send(frame(3, i, 0x2AA))
    result = peers.result(child)
    assert result["received"] == 10_000
    assert (result["out_of_order"], result["bad_data"], result["bad_id"], result["ts_backwards"]) == (0, 0, 0, 0)
    stats = result["stats"]
    assert isinstance(stats, dict)
    assert (stats["seq_gaps"], stats["frames_missing"], stats["malformed"], stats["rx_overruns"]) == (0, 0, 0, 0)


@pytest.mark.integration
def test_two_child_senders_keep_per_publisher_order(buses: Callable[..., ZenohCanBus], channel: str,
                                                   peers: Peers) -> None:
    rx = buses()
    n = 5000
    kids = [
        peers.start("send", "--channel", channel, "--count", str(n), "--tag", str(tag), "--id", hex(arb))
        for tag, arb in ((1, 0x101), (2, 0x102))
    ]
    for kid in kids:
        peers.wait_ready(kid)
    frames = recv_all(rx, 2 * n, timeout=120)
    for kid in kids:
        assert peers.result(kid)["sent"] == n
    by_id = {0x101: [m for m in frames if m.arbitration_id == 0x101],
             0x102: [m for m in frames if m.arbitration_id == 0x102]}
    assert rx.stats.seq_gaps == 0 and rx.stats.rx_overruns == 0, rx.stats.as_dict()
    _check_stream(by_id[0x101], 1, n, 0x101)
    _check_stream(by_id[0x102], 2, n, 0x102)
    assert rx.stats.senders == 2


@pytest.mark.integration
def test_a_sender_that_exits_after_a_burst_loses_nothing(peers: Peers, monkeypatch: pytest.MonkeyPatch,
                                                         channel: str) -> None:
    """Frames queued when a sender closes still arrive (regression: half a burst was lost).

    The receiver is a plain zenoh subscriber whose callback is slow, so zenoh pushes back and
    the sender's last frames are still queued in its own process when it closes the bus. The
    router is a third process, as in the running stack.
    """
    import zenoh

    from bridge.can.zenoh_bus import decode_frame
    from bridge.net.session import open_session
    from bridge.net.topics import Keys, resolve_robot

    n = 60_000
    seqs: list[int] = []

    def slow(sample: zenoh.Sample) -> None:
        time.sleep(0.0001)
        seqs.append(decode_frame(sample.payload.to_bytes(), channel)[2])

    port = free_port()
    monkeypatch.setenv("CAWS_ZENOH_PORT", str(port))
    monkeypatch.delenv("ZENOH_CONFIG", raising=False)
    router = peers.start("router", "--port", str(port))
    peers.wait_ready(router)
    with open_session(port) as session:
        sub = session.declare_subscriber(Keys(resolve_robot(None)).can_frames(channel), slow)
        kid = peers.start("send", "--channel", channel, "--count", str(n), "--tag", "4", "--id", "0x44")
        peers.wait_ready(kid)
        assert peers.result(kid)["sent"] == n  # the sender has exited: its session is gone
        deadline = time.monotonic() + 120
        while len(seqs) < n and time.monotonic() < deadline:
            before = len(seqs)
            time.sleep(2.0)
            if len(seqs) == before:  # nothing more in flight
                break
        sub.undeclare()
    assert len(seqs) == n, f"lost {n - len(seqs)} of {n} frames at the sender's close"
    assert seqs == sorted(seqs)


@pytest.mark.integration
def test_router_restart_is_visible_and_loss_is_counted(peers: Peers, monkeypatch: pytest.MonkeyPatch,
                                                      channel: str) -> None:
    """A router that dies and comes back: state goes ERROR then ACTIVE, the lost frame is a gap."""
    port = free_port()
    monkeypatch.setenv("CAWS_ZENOH_PORT", str(port))
    monkeypatch.delenv("ZENOH_CONFIG", raising=False)
    router = peers.start("router", "--port", str(port))
    peers.wait_ready(router)
    with ZenohCanBus(channel) as a, ZenohCanBus(channel) as b:
        assert a.wait_for_peers(10)
        a.send(std(0x1))
        assert (got := b.recv(timeout=10)) is not None and got.arbitration_id == 0x1
        router.terminate()
        router.wait(timeout=30)
        assert poll(lambda: a.state == can.BusState.ERROR and b.state == can.BusState.ERROR, timeout=30)
        a.send(std(0x2))  # nobody can receive this one: no router
        router = peers.start("router", "--port", str(port))
        peers.wait_ready(router)
        assert poll(lambda: a.state == can.BusState.ACTIVE and b.state == can.BusState.ACTIVE, timeout=60)
        assert a.wait_for_peers(30)
        a.send(std(0x3))
        assert (got := b.recv(timeout=10)) is not None and got.arbitration_id == 0x3
        assert (b.stats.seq_gaps, b.stats.frames_missing) == (1, 1)


@pytest.mark.integration
def test_python_can_logger_attaches(buses: Callable[..., ZenohCanBus], channel: str, tmp_path: Path,
                                    peers: Peers) -> None:
    """``python -m can.logger -i zenoh -c <ch>`` shows what a stack process sends."""
    console = tmp_path / "console.txt"
    with console.open("w") as out:
        logger = subprocess.Popen(
            [sys.executable, "-m", "can.logger", "-i", "zenoh", "-c", channel],
            stdout=out, stderr=subprocess.STDOUT, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
    peers.procs.append(logger)  # type: ignore[arg-type]
    tx = buses()
    assert tx.wait_for_peers(30), "can.logger never subscribed"
    for i in range(5):
        tx.send(std(0x300 + i, bytes([i, 0xAB])))
    assert poll(lambda: console.read_text().count("ID:") >= 5, timeout=30), console.read_text()
    logger.send_signal(signal.SIGINT)  # can.logger's own way to stop; it closes the bus
    assert logger.wait(timeout=30) == 0, console.read_text()
    lines = [ln.split() for ln in console.read_text().splitlines() if "ID:" in ln]
    # "Timestamp: <t> ID: <hex> S Rx DL: 2 <bytes...> Channel: <ch>"
    seen = [(int(f[f.index("ID:") + 1], 16), f[f.index("DL:") + 2 : f.index("DL:") + 4]) for f in lines]
    assert seen == [(0x300 + i, [f"{i:02x}", "ab"]) for i in range(5)]
    assert all(channel in ln for ln in console.read_text().splitlines() if "ID:" in ln)
