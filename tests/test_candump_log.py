"""The demo's candump log is one observer's view: stamps never go backwards, frames in receive order.

Regression for issue 16 (78 lines of one demo's log went back by up to 3.0 ms: the recorder wrote
the senders' stamps, which interleave out of order across senders).
"""

from __future__ import annotations

import io
import itertools
import re
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from bridge.can.candump import CandumpWriter, ReceiveClock
from bridge.model.vehicle import load_vehicle
from sim.bus_check import LimitChecker
from sim.realtime import _bus_pump, _Recorder

LINE = re.compile(r"^\((\d+\.\d{6})\) (\S+) ([0-9A-F]{3}|[0-9A-F]{8})#([0-9A-F]*)$")
PEER = Path(__file__).parent / "helpers" / "zenoh_can_peer.py"


def parse(text: str) -> list[tuple[float, str, int, bytes]]:
    """candump -L lines → (stamp, channel, id, data); fails on any line not of that form."""
    out = []
    for line in text.splitlines():
        m = LINE.match(line)
        assert m, f"not a candump -L line: {line!r}"
        out.append((float(m[1]), m[2], int(m[3], 16), bytes.fromhex(m[4])))
    return out


def frame(arb: int, data: bytes, sender_stamp: float) -> can.Message:
    return can.Message(arbitration_id=arb, is_extended_id=False, data=data, timestamp=sender_stamp)


def recorder(stream: io.StringIO | None) -> _Recorder:
    vehicle = load_vehicle(None)
    return _Recorder(vehicle, LimitChecker(vehicle.source or vehicle.name), stream, "vcan0")


def test_log_stamps_are_receive_order_even_when_sender_stamps_go_back() -> None:
    # Two senders interleaved as they arrive: B's frames were sent up to 3 ms before A's.
    t0 = 1_700_000_000.0
    arrivals = [(0x101, t0 + 0.010), (0x201, t0 + 0.007), (0x101, t0 + 0.020), (0x201, t0 + 0.017),
                (0x201, t0 + 0.018), (0x101, t0 + 0.030)]
    stream = io.StringIO()
    rec = recorder(stream)
    for k, (arb, ts) in enumerate(arrivals):
        rec.on_frame(frame(arb, bytes([k]), ts))
    rows = parse(stream.getvalue())
    assert [r[2] for r in rows] == [a for a, _ in arrivals]  # receive order kept
    assert [r[3] for r in rows] == [bytes([k]) for k in range(len(arrivals))]
    stamps = [r[0] for r in rows]
    assert all(b >= a for a, b in itertools.pairwise(stamps)), stamps
    assert rec.frames == len(arrivals)
    # the stamps are this observer's epoch clock, not the senders' (which were in 2023)
    assert abs(stamps[0] - time.time()) < 60.0


def test_writer_never_goes_back_with_a_clock_that_does() -> None:
    ticks = iter([5.0, 5.5, 4.0, 6.0])  # a receive clock stepping back (never ours: defensive)
    stream = io.StringIO()
    w = CandumpWriter(stream, "can1", clock=lambda: next(ticks))
    msg = frame(0x7FF, b"\x01\x02", 99.0)
    assert [w.write(msg) for _ in range(4)] == [5.0, 5.5, 5.5, 6.0]
    assert msg.timestamp == 99.0  # the caller's frame keeps its sender's stamp (the bus checker needs it)
    assert [r[:3] for r in parse(stream.getvalue())] == [(5.0, "can1", 0x7FF), (5.5, "can1", 0x7FF),
                                                       (5.5, "can1", 0x7FF), (6.0, "can1", 0x7FF)]


def test_receive_clock_is_the_wall_clock_advanced_monotonically() -> None:
    mono = iter([100.0, 100.0, 101.5])
    clock = ReceiveClock(wall=lambda: 1_000.0, mono=lambda: next(mono))
    assert clock() == 1_000.0 and clock() == 1_001.5


@pytest.fixture
def kids() -> Iterator[list[subprocess.Popen[bytes]]]:
    procs: list[subprocess.Popen[bytes]] = []
    try:
        yield procs
    finally:
        for p in procs:  # by PID, even when the test failed
            if p.poll() is None:
                p.kill()
            p.wait(timeout=10)
            for s in (p.stdout, p.stderr):
                if s is not None:
                    s.close()


@pytest.mark.integration
def test_a_two_sender_recording_on_the_zenoh_bus_is_non_decreasing(
        router_port: int, tmp_path: Path, kids: list[subprocess.Popen[bytes]]) -> None:
    """As in the demo: the recorder's pump on the zenoh bus, two sender processes at once."""
    from bridge.can.zenoh_bus import ZenohCanBus

    n = 1500
    log_path = tmp_path / "candump.log"
    stop = threading.Event()
    with open(log_path, "w", encoding="utf-8") as log_file, ZenohCanBus("vcan0") as bus:
        rec = recorder(log_file)  # type: ignore[arg-type]
        pump = threading.Thread(target=_bus_pump, args=(bus, rec, stop), daemon=True)
        pump.start()
        t_start = time.time()
        try:
            for tag, arb in ((1, 0x101), (2, 0x102)):
                kids.append(subprocess.Popen(
                    [sys.executable, str(PEER), "send", "--channel", "vcan0", "--count", str(n), "--tag", str(tag),
                     "--id", hex(arb)], stdout=subprocess.PIPE, stderr=subprocess.PIPE))
            deadline = time.monotonic() + 180.0
            while rec.frames < 2 * n and time.monotonic() < deadline:
                assert all(k.poll() in (None, 0) for k in kids), [k.stderr.read() for k in kids if k.stderr]
                time.sleep(0.1)
        finally:
            stop.set()
            pump.join(timeout=10)
        t_end = time.time()
    rows = parse(log_path.read_text())
    assert len(rows) == 2 * n, f"{len(rows)} of {2 * n} frames recorded"
    stamps = [r[0] for r in rows]
    back = [(a, b) for a, b in itertools.pairwise(stamps) if b < a]
    assert not back, f"{len(back)} lines go back, e.g. {back[:3]}"
    assert t_start - 1.0 <= stamps[0] and stamps[-1] <= t_end + 1.0
    for arb in (0x101, 0x102):  # each sender's frames in its send order (payload: u32 index first)
        idx = [int.from_bytes(r[3][:4], "little") for r in rows if r[2] == arb]
        assert idx == list(range(n))
