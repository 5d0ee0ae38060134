"""The VCU as a real OS process on the CAN bus (zenoh virtual bus; vcan0 where it exists).

Every test starts its own router and VCU (``caws_stack``), drives it over zenoh and CAN from this
process (and, for the watchdog, from a child process killed with SIGKILL), records every frame
on the bus and checks them with the independent :mod:`sim.bus_check`. Conditions are polled with
generous timeouts; nothing synchronises on a fixed sleep.
"""

from __future__ import annotations

import json
import math
import os
import random
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import can
import pytest

from bridge.can.codec import ESTOP, WHEEL_FB, WHEELS, CanCodec
from bridge.model.messages import Inbox, Outbox
from sim.bus_check import LimitChecker
from sim.stack_probe import poll as stack_poll

pytestmark = pytest.mark.integration

BUSES = ["zenoh:vcan0", "socketcan:vcan0"]
VEHICLE = "baggage_carrier"
#: Slack on the checker's elapsed-time term. The VCU limits with its cycle time, the bus stamps the
#: send time, and a stall between a cycle's start and its sends (a loaded 2-core host) makes the
#: *next* stamped interval look shorter by the stall. One period of slack reduces the check to the
#: exact per-frame cap (limit × 20 ms), the contract a wheel module sees; the elapsed-time term is
#: checked exactly in lockstep (tests/test_vcu_core.py), where the stamps are the cycle times.
JITTER_S = 0.020
CARRIER = [("FL", 1.26, 0.55), ("FR", 1.26, -0.55), ("RL", -1.26, 0.55), ("RR", -1.26, -0.55)]


def poll(cond: Callable[[], Any], timeout: float, what: str) -> Any:
    return stack_poll(cond, timeout, what, every=0.02)  # frames come every 20 ms


def closed_form(vx: float, vy: float, wz: float) -> dict[str, tuple[float, float]]:
    """Independent wheel (angle deg, speed m/s) for the ±75° carrier, folded by the 180° flip."""
    out = {}
    for name, x, y in CARRIER:
        vwx, vwy = vx - wz * y, vy + wz * x
        a, s = math.atan2(vwy, vwx), math.hypot(vwx, vwy)
        if a > math.pi / 2:
            a, s = a - math.pi, -s
        elif a <= -math.pi / 2:
            a, s = a + math.pi, -s
        out[name] = (math.degrees(a), s)
    return out


class Recorder:
    """Records every frame on the bus with its receive time; decodes with cantools (the checker's DB)."""

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self.db = LimitChecker(VEHICLE).db
        self.frames: list[tuple[can.Message, float]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(0.1)
            except Exception:
                return
            if msg is not None:
                with self._lock:
                    self.frames.append((msg, time.monotonic()))

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)

    def snapshot(self, since: float = -math.inf) -> list[tuple[can.Message, float]]:
        with self._lock:
            return [f for f in self.frames if f[1] >= since]

    def decoded(self, name: str, since: float = -math.inf) -> list[tuple[dict[str, Any], float]]:
        fid = self.db.get_message_by_name(name).frame_id

        def plain(sig: dict[str, Any]) -> dict[str, Any]:  # choice names as str (hashable)
            return {k: v if isinstance(v, (int, float)) else str(v) for k, v in sig.items()}

        return [
            (plain(self.db.decode_message(fid, bytes(m.data))), t)
            for m, t in self.snapshot(since)
            if m.arbitration_id == fid
        ]

    def latest(self, name: str) -> dict[str, Any] | None:
        got = self.decoded(name)
        return got[-1][0] if got else None

    def wheels(self) -> dict[str, dict[str, Any]] | None:
        out = {w: self.latest(f"WHEEL_CMD_{w}") for w in WHEELS}
        return None if any(v is None for v in out.values()) else out  # type: ignore[return-value]

    def check(self, since: float = -math.inf) -> Any:
        checker = LimitChecker(VEHICLE, time_tolerance_s=JITTER_S)
        for m, _t in self.snapshot(since):
            checker.add(m)  # frame timestamps: the sender's clock at send (VCU side)
        return checker.report()


class Statuses:
    """The latest ``caws/<robot>/vcu/status`` messages."""

    def __init__(self, session: Any, key: str) -> None:
        self.inbox = Inbox("caws.vcu_status/1", key)
        self.items: list[dict[str, Any]] = []
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, sample: Any) -> None:
        msg = self.inbox.decode(sample.payload.to_bytes())
        if msg is not None:
            self.items.append(msg)

    @property
    def last(self) -> dict[str, Any] | None:
        return self.items[-1] if self.items else None

    def mode(self) -> str | None:
        return self.last["mode"] if self.last else None

    def close(self) -> None:
        self.sub.undeclare()


class Streamer:
    """Publishes the current twist at 20 Hz from a thread (a follower stand-in)."""

    def __init__(self, stack: Any) -> None:
        self.stack = stack
        self.twist: tuple[float, float, float] | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        out = Outbox("caws.body_twist/1")
        while not self._stop.wait(0.05):
            tw = self.twist
            if tw is not None:
                self.stack.session.put(self.stack.keys.body_twist, out.make(vx=tw[0], vy=tw[1], wz=tw[2]))

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)


class Rig:
    """A running VCU and the helpers around it."""

    def __init__(self, caws_stack: Callable[..., Any], can_spec: str, args: list[str]) -> None:
        self.stack = caws_stack(nodes=("vcu",), can=can_spec, vehicle=VEHICLE, node_args={"vcu": args})
        self.rec = Recorder(self.stack.bus())
        self.status = Statuses(self.stack.session, self.stack.keys.vcu_status)
        self.streamer = Streamer(self.stack)

    def close(self) -> None:
        self.streamer.stop()
        self.status.close()
        self.rec.stop()


def start_vcu(caws_stack: Callable[..., Any], can_spec: str, args: list[str] | None = None) -> Rig:
    rig = Rig(caws_stack, can_spec, args or [])
    try:
        poll(lambda: rig.rec.wheels(), 20, "the first WHEEL_CMD frames")
    except BaseException:
        rig.close()
        raise
    return rig


@pytest.fixture(params=BUSES)
def vcu(request: pytest.FixtureRequest, caws_stack: Callable[..., Any]) -> Iterator[Rig]:
    """A running VCU (own router and process) on each bus; cleaned up after the test."""
    rig = start_vcu(caws_stack, request.param)
    try:
        yield rig
    finally:
        rig.close()


def _moving(rig: Rig, at_least: float) -> bool:
    w = rig.rec.wheels()
    return bool(w) and all(abs(f["WHEEL_SPEED"]) >= at_least for f in w.values())


def _stopped(rig: Rig) -> bool:
    w = rig.rec.wheels()
    return bool(w) and all(f["WHEEL_SPEED"] == 0 for f in w.values())


# ------------------------------------------------------------------------------------------------


def test_steady_twist_settles_on_the_kinematics(vcu: Rig) -> None:
    t_start = time.monotonic()
    assert vcu.rec.latest("VCU_STATUS")["MODE"] == "INIT"
    vcu.streamer.twist = (1.0, 0.3, 0.2)
    want = closed_form(1.0, 0.3, 0.2)

    def settled() -> bool:
        w = vcu.rec.wheels()
        return bool(w) and all(
            abs(w[n]["STEER_ANGLE"] - want[n][0]) <= 0.011 and abs(w[n]["WHEEL_SPEED"] - want[n][1]) <= 0.0011
            for n in WHEELS
        )

    poll(settled, 15, f"wheel frames matching {want}")
    poll(lambda: vcu.status.mode() == "ACTIVE", 5, "zenoh status ACTIVE")
    status = vcu.rec.latest("VCU_STATUS")
    assert status["MODE"] == "ACTIVE" and status["CMD_AGE"] < 300
    assert not any(v for k, v in status.items() if k.startswith(("LIMIT_", "FAULT_")))
    report = vcu.rec.check(t_start)
    assert report.ok, report.summary()


def _random_commands(vcu: Rig, n: int, seed: int, interval_s: float) -> tuple[int, int, int]:
    """Publish ``n`` random twists (steps, reversals, infeasible directions, absurd values, NaN)."""
    rng = random.Random(seed)
    session, key = vcu.stack.session, vcu.stack.keys.body_twist
    out = Outbox("caws.body_twist/1")
    sent = nan = huge = 0
    for i in range(n):
        r = rng.random()
        if r < 0.04:
            payload = json.dumps({"schema": "caws.body_twist/1", "seq": i, "stamp": time.time(),
                                  "vx": float("nan"), "vy": 0.0, "wz": 0.0}).encode()  # NaN: not JSON
            nan += 1
        elif r < 0.10:
            payload = out.make(vx=rng.uniform(6, 50) * rng.choice([-1, 1]), vy=0.0, wz=0.0)  # absurd
            huge += 1
        elif r < 0.35:
            a = math.radians(rng.choice([75, -75, 80, -80, 90, -90, 105]))
            s = rng.uniform(-3.0, 3.0)
            payload = out.make(vx=s * math.cos(a), vy=s * math.sin(a), wz=0.0)
        elif r < 0.5:
            payload = out.make(vx=rng.choice([-2.4, 2.4]), vy=0.0, wz=rng.choice([0.0, 0.6]))  # reversals
        else:
            payload = out.make(vx=rng.uniform(-3, 3), vy=rng.uniform(-3, 3), wz=rng.uniform(-1.5, 1.5))
        session.put(key, payload)
        sent += 1
        time.sleep(interval_s)
    return sent, nan, huge


def test_random_commands_over_zenoh_never_break_a_limit(vcu: Rig) -> None:
    t_start = time.monotonic()
    sent, nan, huge = _random_commands(vcu, 1000, 7, 0.005)
    # hold an infeasible, too-fast direction: the flags must stay up while the limits hold
    vcu.streamer.twist = (0.0, -2.8, 0.0)
    poll(lambda: (s := vcu.rec.latest("VCU_STATUS")) and s["LIMIT_STEER_ANGLE"] and s["LIMIT_WHEEL_SPEED"]
         and all(abs(w["STEER_ANGLE"] + 75.0) < 1e-6 for w in vcu.rec.wheels().values()),
         10, "steering held at -75° with LIMIT_STEER_ANGLE and LIMIT_WHEEL_SPEED")
    report = vcu.rec.check(t_start)
    assert report.ok, report.summary()
    assert sum(report.frames.values()) >= 4 * 200
    for flag in ("LIMIT_STEER_ANGLE", "LIMIT_STEER_RATE", "LIMIT_WHEEL_SPEED", "LIMIT_WHEEL_ACCEL",
                 "FAULT_CMD_INVALID"):
        assert report.flags[flag] > 0, (flag, dict(report.flags))
    assert report.peak["rate"] > 0.9 and report.peak["accel"] > 0.9  # the limits were reached
    poll(lambda: vcu.status.last and vcu.status.last["counters"]["twists_rejected"] >= huge, 5, "rejections")
    counters = vcu.status.last["counters"]
    assert counters["twist_payloads_rejected"] >= nan
    assert counters["twists_accepted"] + counters["twists_rejected"] >= sent - nan - 5


def test_event_frames_keep_every_limit(caws_stack: Callable[..., Any]) -> None:
    vcu = start_vcu(caws_stack, "zenoh:vcan0", ["--event-frames"])
    try:
        t_start = time.monotonic()
        _random_commands(vcu, 300, 11, 0.013)
        vcu.streamer.twist = (1.0, 0.0, 0.0)
        poll(lambda: _moving(vcu, 0.99), 10, "settled after the random commands")
        report = vcu.rec.check(t_start)
        assert report.ok, report.summary()
        n_wheel = sum(report.frames.values()) / 4
        assert n_wheel > 1.2 * report.status_frames, (n_wheel, report.status_frames)  # events happened
        poll(lambda: vcu.status.last and vcu.status.last["counters"]["event_steps"] > 50, 5, "event steps")
    finally:
        vcu.close()


COMMANDER = """
import sys, time
from bridge.model.messages import Outbox
from bridge.net.topics import Keys
from bridge.net.session import open_session
keys = Keys(sys.argv[1])
out = Outbox("caws.body_twist/1")
with open_session(int(sys.argv[2])) as s:
    pub = s.declare_publisher(keys.body_twist)
    while True:
        pub.put(out.make(vx=1.5, vy=0.0, wz=0.3))
        print(time.monotonic(), flush=True)  # CLOCK_MONOTONIC is system-wide: comparable in the test
        time.sleep(0.05)
"""


def test_watchdog_stops_when_the_commander_is_killed(vcu: Rig) -> None:
    proc = subprocess.Popen(
        [sys.executable, "-c", COMMANDER, vcu.stack.keys.robot, str(vcu.stack.port)],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, start_new_session=True,
    )
    try:
        want = closed_form(1.5, 0.0, 0.3)
        poll(lambda: _moving(vcu, 1.2), 20, "wheels up to speed from the commander process")
        # settled: the angles too (the VCU gives them the drives' lag, whose tail is the longer)
        poll(lambda: all(abs(vcu.rec.wheels()[n]["WHEEL_SPEED"] - want[n][1]) < 0.0011
                         and abs(vcu.rec.wheels()[n]["STEER_ANGLE"] - want[n][0]) < 0.0051 for n in WHEELS),
             10, "settled speeds and angles")
        held = {n: f["STEER_ANGLE"] for n, f in vcu.rec.wheels().items()}
        os.kill(proc.pid, signal.SIGKILL)
        t_kill = time.monotonic()
        proc.wait(10)
        assert proc.stdout is not None
        t_last_pub = float(proc.stdout.read().split()[-1])  # the last put the commander completed
        v_max = max(abs(s) for _, s in want.values())
        bound = 0.3 + v_max / 2.5
        poll(lambda: _stopped(vcu), bound + 3.0, "wheel speeds at zero after the kill")
        after = vcu.rec.decoded("WHEEL_CMD_FR", t_kill)
        first_ramp = next(t for f, t in after if abs(f["WHEEL_SPEED"] - want["FR"][1]) > 0.0011)
        first_zero = next(t for f, t in after if f["WHEEL_SPEED"] == 0)
        # not before the timeout: the last twist received is the last one published, or (if the
        # kill beat its delivery) the one 50 ms before it
        assert first_ramp - t_last_pub >= 0.3 - 0.05, (first_ramp - t_last_pub)
        assert first_zero - t_kill <= bound + 1.0, (first_zero - t_kill, bound)  # + slack for the load
        for n in WHEELS:  # steering held all the way down
            assert {f["STEER_ANGLE"] for f, _ in vcu.rec.decoded(f"WHEEL_CMD_{n}", t_kill)} == {held[n]}
        modes = {f["MODE"] for f, t in vcu.rec.decoded("VCU_STATUS", first_ramp)}
        assert modes == {"TIMEOUT"}, modes
        poll(lambda: vcu.status.mode() == "TIMEOUT", 5, "zenoh status TIMEOUT")
        report = vcu.rec.check()
        assert report.ok, report.summary()
        # fresh commands recover
        vcu.streamer.twist = (1.0, 0.0, 0.0)
        poll(lambda: _moving(vcu, 0.5) and vcu.rec.latest("VCU_STATUS")["MODE"] == "ACTIVE", 10, "recovery")
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(10)
        if proc.stdout is not None:
            proc.stdout.close()


class EstopNode:
    """An E-stop sender: repeats its current request every 100 ms (the DBC's CyclicIfActive)."""

    def __init__(self, stack: Any, via: str) -> None:
        self.stack, self.via = stack, via
        self.codec = CanCodec()  # its own COUNTER sequence
        self.bus = stack.bus() if via == "can" else None
        self.out = Outbox("caws.estop/1")
        self.request: bool | None = None  # True engage, False clear, None silent
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def send(self, engage: bool, counter: int | None = None) -> None:
        with self._lock:
            if self.bus is None:
                self.stack.session.put(self.stack.keys.estop, self.out.make(engage=engage, source="test"))
            else:
                self.bus.send(self.codec.encode(ESTOP, {"REQUEST": "ENGAGE" if engage else "CLEAR"}, counter=counter))

    def replay_clear(self) -> None:
        """A CLEAR carrying the COUNTER of the frame before it (repeated): must be ignored."""
        with self._lock:
            repeated = (self.codec.next_counter(ESTOP) - 1) & 0xF
            # encode(counter=c) continues the sequence at c + 1: the sender's next frame is in order
            self.bus.send(self.codec.encode(ESTOP, {"REQUEST": "CLEAR"}, counter=repeated))  # type: ignore[union-attr]

    def _run(self) -> None:
        while not self._stop.wait(0.1):
            if self.request is not None:
                self.send(self.request)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)


@pytest.mark.parametrize("via", ["zenoh", "can"])
def test_estop_latches_ramps_and_clears_only_when_commanded(vcu: Rig, via: str) -> None:
    node = EstopNode(vcu.stack, via)
    try:
        vcu.streamer.twist = (1.0, 0.0, 0.0)
        poll(lambda: _moving(vcu, 0.99), 15, "moving at 1 m/s")
        t_engage = time.monotonic()
        node.send(True)
        node.request = True
        poll(lambda: _stopped(vcu), 0.3 + 1.0 / 2.5 + 3.0, "stopped by the E-stop")
        assert time.monotonic() - t_engage <= 1.0 / 2.5 + 1.5
        poll(lambda: vcu.rec.latest("VCU_STATUS")["MODE"] == "ESTOP", 5, "VCU_STATUS ESTOP")
        poll(lambda: vcu.status.mode() == "ESTOP", 5, "zenoh status ESTOP")
        # twists keep coming: still zero, still ESTOP; nor does the latch time out when the sender
        # goes silent
        node.request = None
        t_hold = time.monotonic()
        poll(lambda: time.monotonic() - t_hold > 1.5, 10, "1.5 s while latched")
        held = vcu.rec.decoded("VCU_STATUS", t_hold)
        assert len(held) >= 40 and {f["MODE"] for f, _ in held} == {"ESTOP"}
        assert all(f["WHEEL_SPEED"] == 0 for f, _ in vcu.rec.decoded("WHEEL_CMD_FL", t_hold))
        if via == "can":
            engaged = vcu.status.last["counters"]["estop_engaged"]
            node.request = True  # a live stream again, then a CLEAR with a repeated COUNTER
            poll(lambda: vcu.status.last["counters"]["estop_engaged"] >= engaged + 3, 5, "engage stream seen")
            node.replay_clear()
            t_replay = time.monotonic()
            poll(lambda: vcu.status.last["counters"]["rx_counter_repeated"] >= 1, 5, "replayed CLEAR counted")
            poll(lambda: len(vcu.rec.decoded("VCU_STATUS", t_replay)) >= 10, 5, "frames after the replay")
            assert {f["MODE"] for f, _ in vcu.rec.decoded("VCU_STATUS", t_replay)} == {"ESTOP"}
        node.request = False  # clear, repeated until it takes
        poll(lambda: _moving(vcu, 0.5) and vcu.rec.latest("VCU_STATUS")["MODE"] == "ACTIVE", 10, "moving after clear")
        node.request = None
        report = vcu.rec.check(t_engage - 1.0)
        assert report.ok, report.summary()
    finally:
        node.stop()


def test_bad_frames_and_payloads_are_counted_ignored_and_the_cycle_kept(vcu: Rig) -> None:
    codec = CanCodec()  # the wheel modules' codec
    bus = vcu.stack.bus()
    stop = threading.Event()
    n_bad = 25
    injected = {"crc": 0, "repeat": 0, "dlc": 0, "unknown": 0, "estop_crc": 0}

    cmd_ids = {codec.message_id(f"WHEEL_CMD_{w}"): w for w in WHEELS}

    def commanded() -> dict[str, tuple[float, float]]:
        """The last WHEEL_CMD of each wheel (ideal modules do what they are told: the VCU checks)."""
        out: dict[str, tuple[float, float]] = {}
        for m, _t in reversed(vcu.rec.snapshot(time.monotonic() - 0.5)):
            w = cmd_ids.get(m.arbitration_id)
            if w is not None and w not in out:
                sig = codec.decode(m)
                out[w] = (float(sig["STEER_ANGLE"]), float(sig["WHEEL_SPEED"]))
        return out

    def wheel_modules() -> None:
        """Valid feedback at 50 Hz, with one bad frame of each kind now and then."""
        k = 0
        last: dict[str, can.Message] = {}
        while not stop.wait(0.02):
            cmd = commanded()
            for w in WHEELS:
                angle, speed = cmd.get(w, (0.0, 0.0))
                msg = codec.encode(WHEEL_FB[w], {"STEER_ANGLE": angle, "WHEEL_SPEED": speed, "FAULT": "NONE"})
                bus.send(msg)
                last[w] = msg
            k += 1
            if k % 3 or injected["crc"] >= n_bad:
                continue
            bad = can.Message(arbitration_id=last["FL"].arbitration_id, data=bytearray(last["FL"].data),
                              is_extended_id=False)
            bad.data[1] ^= 0x04
            bus.send(bad)
            bus.send(last["FR"])  # the same frame again: a stale (repeated) COUNTER
            bus.send(can.Message(arbitration_id=last["RL"].arbitration_id, data=bytes(last["RL"].data[:7]),
                                 is_extended_id=False))  # DLC 7
            bus.send(can.Message(arbitration_id=0x7AB, data=bytes(8), is_extended_id=False))  # unknown ID
            engage = codec.encode(ESTOP, {"REQUEST": "ENGAGE"})
            engage.data[0] ^= 0x01  # a corrupted stop request must not be obeyed either
            bus.send(engage)
            for key in injected:
                injected[key] += 1

    thread = threading.Thread(target=wheel_modules, daemon=True)
    thread.start()
    try:
        vcu.streamer.twist = (0.5, 0.0, 0.0)
        session, keys = vcu.stack.session, vcu.stack.keys
        bad_payloads = [b"\xff\xfe not json", b'{"schema": "caws.body_twist/1", "vx": 1}',
                        b'{"schema":"caws.pose/1","seq":0,"stamp":1,"x":0,"y":0,"yaw":0,"vx":0,"vy":0,"wz":0}']
        poll(lambda: injected["crc"] >= 5, 10, "injection under way")
        t0 = time.monotonic()
        for i in range(30):
            session.put(keys.body_twist, bad_payloads[i % 3])
            session.put(keys.estop, b"[1, 2, 3]")
            time.sleep(0.03)
        poll(lambda: injected["crc"] >= n_bad, 20, "all bad frames injected")
        t1 = time.monotonic()
        rate = len(vcu.rec.decoded("VCU_STATUS", t0)) / (t1 - t0)
        assert 35.0 <= rate <= 65.0, f"VCU_STATUS at {rate:.1f} Hz during the injection"
        want = {"rx_checksum": 2 * n_bad, "rx_counter_repeated": n_bad, "rx_dlc": n_bad,
                "twist_payloads_rejected": 30, "estop_payloads_rejected": 30}

        def counted() -> bool:
            c = vcu.status.last["counters"] if vcu.status.last else {}
            return all(c.get(k, 0) >= v for k, v in want.items())

        poll(counted, 10, f"counters {want} in the zenoh status (last: {vcu.status.last})")
        last = vcu.status.last
        assert last["mode"] == "ACTIVE" and last["counters"]["estop_engaged"] == 0
        # unknown IDs never reach the core: the VCU's bus filter drops them (kernel or frame header)
        assert last["counters"]["rx_unknown"] == 0
        assert last["counters"]["step_errors"] == 0
        assert _moving(vcu, 0.49)
        flags = vcu.rec.check(t0).flags
        assert flags["FAULT_FB_CRC"] > 0 and flags["FAULT_FB_COUNTER"] > 0 and not flags["FAULT_FB_STALE"]
        report = vcu.rec.check()
        assert report.ok, report.summary()
    finally:
        stop.set()
        thread.join(5)
