"""Fault injection against real processes (issue 10, bridge side): the promises hold when things break.

Each test runs a real ``caws launch --only vcu,sim --can zenoh:vcan0`` on its own router port and
breaks something: ``kill -9`` of the launcher, a second launch, a 10 MB or deeply nested payload,
replayed / stale / future twists, a minimal ``ZENOH_CONFIG``. The children's PIDs are read from
/proc before anything is broken, and every process a test started is killed by PID at the end,
pass or fail. Conditions are polled with generous bounds (a loaded 2-core machine); no timing is
asserted beyond "within N seconds".
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from bridge.pytest_plugin import free_loopback_port
from sim.stack_probe import alive as _alive
from sim.stack_probe import children as _children
from sim.stack_probe import poll as _poll

pytestmark = [pytest.mark.faults, pytest.mark.integration]

READY_S = 120.0








class Launch:
    """A ``caws launch`` subprocess with its output collected and its PIDs known."""

    def __init__(self, port: int, *, env: dict[str, str] | None = None, nodes: str = "vcu,sim") -> None:
        self.port = port
        self.lines: list[str] = []
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "bridge.cli", "launch", "--can", "zenoh:vcan0", "--zenoh-port", str(port),
             "--only", nodes],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
            env=env or dict(os.environ),
        )
        self.pids: set[int] = set()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line)

    @property
    def text(self) -> str:
        return "".join(self.lines)

    def wait_ready(self) -> list[int]:
        _poll(lambda: "caws launch: ready" in self.text or self.proc.poll() is not None, READY_S, "ready")
        assert "caws launch: ready" in self.text, self.text
        kids = _children(self.proc.pid)
        self.pids.update(kids)
        return kids

    def kill_all(self) -> None:
        for pid in [self.proc.pid, *self.pids, *_children(self.proc.pid)]:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        self.proc.wait(timeout=30)
        self._reader.join(timeout=5)


@pytest.fixture
def launches(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Iterator[Callable[..., Launch]]:
    monkeypatch.delenv("ZENOH_CONFIG", raising=False)
    started: list[Launch] = []

    def start(port: int, **kw: Any) -> Launch:
        launch = Launch(port, **kw)
        started.append(launch)
        return launch

    try:
        yield start
    finally:
        for launch in started:
            launch.kill_all()


# ------------------------------------------------------------------ item 4: orphans

def test_kill_9_of_the_launcher_leaves_no_node_running(launches: Callable[..., Launch]) -> None:
    launch = launches(free_loopback_port())
    kids = launch.wait_ready()
    assert len(kids) == 2, launch.text
    os.kill(launch.proc.pid, signal.SIGKILL)
    _poll(lambda: not any(_alive(p) for p in kids), 5.0, f"nodes {kids} gone after kill -9 of the launcher")


def test_relaunch_while_nodes_of_the_robot_are_alive_refuses(launches: Callable[..., Launch]) -> None:
    port = free_loopback_port()
    first = launches(port)
    kids = first.wait_ready()
    second = launches(port)
    rc = second.proc.wait(timeout=120)
    second._reader.join(timeout=5)
    assert rc != 0
    refusal = [ln for ln in second.lines if "already running" in ln]
    assert len(refusal) == 1 and all(str(p) in refusal[0] for p in kids), second.text
    assert "Traceback" not in second.text and "caws launch: ready" not in second.text
    assert all(_alive(p) for p in kids)  # the first stack is untouched


# ------------------------------------------------------------------ items 7 and 10: a real VCU

class Rig:
    """Client session, zenoh CAN bus and VCU status of a launched stack."""

    def __init__(self, port: int) -> None:
        from bridge.can.bus import open_bus
        from bridge.can.codec import CanCodec
        from bridge.net.session import open_session
        from bridge.net.topics import Keys

        self.keys = Keys("robot0")
        self.codec = CanCodec()
        self.session = open_session(port)
        self.bus = open_bus("zenoh:vcan0", zenoh_port=port, robot="robot0")
        self.status: list[dict[str, Any]] = []
        self.frames: list[tuple[float, dict[str, Any]]] = []  # WHEEL_CMD_FL: (t, signals)
        self._fl = self.codec.message_id("WHEEL_CMD_FL")
        self._stop = threading.Event()
        self._sub = self.session.declare_subscriber(self.keys.vcu_status, self._on_status)
        self._thread = threading.Thread(target=self._recv, daemon=True)
        self._thread.start()

    def _on_status(self, sample: Any) -> None:
        self.status.append(json.loads(sample.payload.to_bytes()))

    def _recv(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(timeout=0.2)
            if msg is not None and msg.arbitration_id == self._fl:
                try:
                    self.frames.append((time.monotonic(), dict(self.codec.decode(msg).signals)))
                except Exception:
                    continue

    def rejected(self) -> int:
        return int(self.status[-1]["counters"]["twist_payloads_rejected"]) if self.status else -1

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self._sub.undeclare()
        self.bus.shutdown()
        self.session.close()


@pytest.fixture
def rig(launches: Callable[..., Launch]) -> Iterator[Rig]:
    port = free_loopback_port()
    launches(port).wait_ready()
    r = Rig(port)
    try:
        _poll(lambda: r.status and r.frames, 60, "VCU status and wheel frames")
        yield r
    finally:
        r.close()


def test_huge_and_deep_payloads_are_counted_and_frames_keep_coming(rig: Rig) -> None:
    before = _poll(lambda: rig.rejected() >= 0 and rig.rejected() + 1, 30, "a status") - 1
    huge = b"[" + b"0," * (5 * 1024 * 1024) + b"0]"  # 10 MB JSON array
    deep = b"[" * 1500 + b"]" * 1500
    rig.session.put(rig.keys.body_twist, huge)
    for _ in range(5):
        rig.session.put(rig.keys.body_twist, deep)
    _poll(lambda: rig.rejected() >= before + 6, 60, "the 6 bad payloads counted in the VCU status")
    n = len(rig.frames)
    _poll(lambda: len(rig.frames) >= n + 20, 30, "wheel frames after the bad payloads")
    assert rig.status[-1]["mode"] in ("INIT", "TIMEOUT")  # none of it drove


def test_replayed_stale_and_future_twists_do_not_drive(rig: Rig) -> None:
    from bridge.model.messages import Outbox

    def twist(stamp: float, seq: int, src: str = "feedfacefeedface") -> bytes:
        return json.dumps({"schema": "caws.body_twist/1", "seq": seq, "stamp": stamp, "src": src,
                           "vx": 1.0, "vy": 0.0, "wz": 0.0}).encode()

    # a zero twist with a high seq from one publisher: later lower seqs of it are replays
    rig.session.put(rig.keys.body_twist, json.dumps({
        "schema": "caws.body_twist/1", "seq": 10_000, "stamp": time.time(), "src": "feedfacefeedface",
        "vx": 0.0, "vy": 0.0, "wz": 0.0}).encode())
    before = rig.rejected()
    t_start = time.monotonic()
    recorded = Outbox("caws.body_twist/1").make(vx=1.0, vy=0.0, wz=0.0)
    time.sleep(0.6)  # the recording is now stale (the zero twist's publisher is remembered 1.75 s)
    sent = 0
    for i in range(30):
        now = time.time()
        for payload in (
            twist(now - 3600, 20_000 + i, "a1"),  # 1 h old
            twist(1.0, 20_000 + i, "a2"),  # 1970
            twist(now + 86_400, 20_000 + i, "a3"),  # a day ahead
            twist(now, 100 + i),  # fresh, but seq below the publisher's last: replay
            twist(now, 10_000),  # repeated seq
            recorded,  # a recorded message played back later
        ):
            rig.session.put(rig.keys.body_twist, payload)
            sent += 1
        time.sleep(0.05)
    _poll(lambda: rig.rejected() >= before + sent, 60, f"{sent} rejections counted")
    _poll(lambda: rig.status[-1]["mode"] == "TIMEOUT", 30, "the zero twist timed out, nothing newer")
    after = [s for t, s in rig.frames if t >= t_start]
    assert len(after) > 10
    assert all(abs(s["WHEEL_SPEED"]) < 1e-6 for s in after), max(abs(s["WHEEL_SPEED"]) for s in after)


# ------------------------------------------------------------------ item 11: ZENOH_CONFIG

def test_minimal_zenoh_config_keeps_the_launch_on_loopback(
    launches: Callable[..., Launch], tmp_path: Path
) -> None:
    port = free_loopback_port()
    path = tmp_path / "minimal.json5"
    path.write_text(f'{{ mode: "client", connect: {{ endpoints: ["tcp/127.0.0.1:{port}"] }} }}')
    env = dict(os.environ, ZENOH_CONFIG=str(path))
    env.pop("CAWS_ZENOH_OPEN", None)
    launch = launches(port, env=env)
    kids = launch.wait_ready()
    assert f"router on tcp/127.0.0.1:{port}," in launch.text
    for pid in [launch.proc.pid, *kids]:
        listening, udp = _inet_of(pid)
        if pid == launch.proc.pid:
            assert listening == [f"127.0.0.1:{port}"], listening
        else:
            assert listening == [], (pid, listening)
        assert udp == [], (pid, udp)  # no multicast scouting socket


def _inet_of(pid: int) -> tuple[list[str], list[str]]:
    """(listening TCP sockets as host:port, UDP sockets) of one process, from /proc."""
    import ipaddress

    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    listening, udp = [], []
    for table in ("tcp", "tcp6", "udp", "udp6"):
        for line in Path(f"/proc/{pid}/net/{table}").read_text().splitlines()[1:]:
            f = line.split()
            if len(f) <= 9 or f[9] not in inodes:
                continue
            host_hex, port_hex = f[1].split(":")
            raw = bytes.fromhex(host_hex)
            host = str(ipaddress.IPv4Address(raw[::-1])) if len(raw) == 4 else "v6:" + host_hex
            if table.startswith("udp"):
                udp.append(f"{host}:{int(port_hex, 16)}")
            elif f[3] == "0A":
                listening.append(f"{host}:{int(port_hex, 16)}")
    return listening, udp
