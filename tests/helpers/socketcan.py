"""Shared helpers of the SocketCAN tests (tests/test_socketcan.py, tests/test_socketcan_faults.py):
the vcan fixtures, a raw ``AF_CAN`` socket that reads frames independently of the stack, the node
launcher rig and polling. A helper module rather than conftest.py (that file belongs to everyone)
and rather than one test module importing another."""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import socket
import struct
import subprocess
import sys
import threading
import uuid
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import pytest

from bridge.can.bus import socketcan_available
from sim.stack_probe import poll

REPO = Path(__file__).resolve().parents[2]
DBC = REPO / "dbc" / "caws.dbc"
_OK, _REASON = socketcan_available("vcan0")
_STRICT = os.environ.get("TEST_SOCKETCAN", "").lower() in ("1", "true", "yes")
CAN_FRAME = struct.Struct("=IB3x8s")  # struct can_frame: id, dlc, pad, data
CAN_EFF_FLAG = 0x80000000
WHEEL_CMD_IDS = {0x100: "FL", 0x101: "FR", 0x102: "RL", 0x103: "RR"}
VCU_STATUS_ID = 0x120
#: Bounds for conditions on a loaded 2-core host, or an emulated guest ~12x slower: generous.
SLOW = 120.0


def unavailable(reason: str) -> None:
    if _STRICT:
        pytest.fail(f"TEST_SOCKETCAN is set but {reason}")  # a vcan CI host must not skip
    pytest.skip(f"{reason}; create vcan0 to run")


@pytest.fixture
def vcan0() -> str:
    if not _OK:
        unavailable(_REASON)
    return "socketcan:vcan0"



# ---- a raw AF_CAN socket, independent of python-can ---------------------------------------------

class RawCan:
    """A raw CAN socket bound to one interface, frames unpacked with ``struct`` (no python-can)."""

    def __init__(self, ifname: str) -> None:
        self.sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        self.sock.bind((ifname,))
        self.sock.settimeout(0.2)

    def recv(self) -> tuple[int, bytes] | None:
        try:
            raw = self.sock.recv(CAN_FRAME.size)
        except TimeoutError:
            return None
        can_id, dlc, data = CAN_FRAME.unpack(raw)
        return can_id, data[:dlc]

    def send(self, can_id: int, data: bytes) -> None:
        self.sock.send(CAN_FRAME.pack(can_id, len(data), data.ljust(8, b"\x00")))

    def collect(self, until: Callable[[list[tuple[int, bytes]]], bool], timeout: float, what: str
                ) -> list[tuple[int, bytes]]:
        frames: list[tuple[int, bytes]] = []

        def step() -> bool:
            got = self.recv()
            if got is not None:
                frames.append(got)
            return until(frames)

        poll(step, timeout, what, every=0.0)
        return frames

    def close(self) -> None:
        self.sock.close()


@contextlib.contextmanager
def raw_can(ifname: str) -> Iterator[RawCan]:
    sock = RawCan(ifname)
    try:
        yield sock
    finally:
        sock.close()


def dbc() -> Any:
    import cantools

    return cantools.database.load_file(str(DBC), strict=True)


# ---- private interfaces (tests that break one must not break vcan0) ---------------------------

def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30, check=check)


def tc(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["tc", *args], capture_output=True, text=True, timeout=30, check=True)


@pytest.fixture
def private_vcan(vcan0: str) -> Iterator[str]:
    """A fresh vcan interface of this test only (created, up; deleted at teardown). Needs root."""
    name = f"vct{uuid.uuid4().hex[:6]}"
    if shutil.which("ip") is None:
        unavailable("iproute2's ip is not installed")
    made = subprocess.run(["ip", "link", "add", "dev", name, "type", "vcan"], capture_output=True, text=True)
    if made.returncode != 0:
        unavailable(f"cannot create a vcan interface ({made.stderr.strip()}): needs root and the vcan module")
    try:
        ip("link", "set", "up", name)
        yield name
    finally:
        ip("link", "del", name, check=False)


# ---- processes ------------------------------------------------------------------------------

class Output:
    """Thread-safe line sink for the launcher's prefixed child output."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._parts: list[str] = []

    def write(self, text: str) -> int:
        with self._lock:
            self._parts.append(text)
        return len(text)

    def flush(self) -> None:
        pass

    def text(self) -> str:
        with self._lock:
            return "".join(self._parts)


class StatusWatch:
    """The latest ``caws/<robot>/vcu/status`` messages, decoded."""

    def __init__(self, session: Any, key: str) -> None:
        self._lock = threading.Lock()
        self.messages: list[dict[str, Any]] = []
        self._sub = session.declare_subscriber(key, self._on)

    def _on(self, sample: Any) -> None:
        msg = json.loads(sample.payload.to_bytes())
        with self._lock:
            self.messages.append(msg)

    def latest(self) -> dict[str, Any] | None:
        with self._lock:
            return self.messages[-1] if self.messages else None

    def counter(self, name: str) -> int:
        last = self.latest()
        return int(last["counters"].get(name, 0)) if last else -1

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._sub.undeclare()


class Rig:
    """A launcher with its router in this process, nodes as real processes, their output kept."""

    def __init__(self, launcher: Any, output: Output) -> None:
        self.launcher = launcher
        self.output = output
        self.status = StatusWatch(launcher.session, launcher.keys.vcu_status)
        self._twist: tuple[float, float, float] | None = None
        self._stop = threading.Event()
        self._pump: threading.Thread | None = None

    def drive(self, vx: float, vy: float = 0.0, wz: float = 0.0) -> None:
        """Publish this twist at 10 Hz from now on (like a follower)."""
        from bridge.model.messages import Outbox

        self._twist = (vx, vy, wz)
        if self._pump is None:
            box = Outbox("caws.body_twist/1")

            def pump() -> None:
                while not self._stop.is_set():
                    if self._twist is not None:
                        vx_, vy_, wz_ = self._twist
                        self.launcher.session.put(self.launcher.keys.body_twist, box.make(vx=vx_, vy=vy_, wz=wz_))
                    self._stop.wait(0.1)

            self._pump = threading.Thread(target=pump, daemon=True)
            self._pump.start()

    def alive(self, node: str) -> bool:
        child = self.launcher.children.get(node)
        return child is not None and child.proc.poll() is None

    def close(self) -> None:
        self._stop.set()
        if self._pump is not None:
            self._pump.join(timeout=2.0)
        self.status.close()
        self.launcher.stop()


@contextlib.contextmanager
def launched(nodes: Sequence[str], can: str, node_args: dict[str, list[str]] | None = None,
             ready_timeout: float = 240.0) -> Iterator[Rig]:
    """Router + nodes on ``can``, each on a fresh loopback port; every child stopped at the end."""
    from bridge.pytest_plugin import free_loopback_port
    from bridge.shell.launch import NODES, LaunchConfig, Launcher

    output = Output()
    cfg = LaunchConfig(nodes=[NODES[n] for n in nodes], can=can, zenoh_port=free_loopback_port(),
                       node_args=node_args or {}, output=output)  # type: ignore[arg-type]
    launcher = Launcher(cfg)
    rig: Rig | None = None
    try:
        launcher.start_router()
        rig = Rig(launcher, output)
        launcher.start_all()
        launcher.wait_ready(ready_timeout)
        yield rig
    except BaseException:
        sys.stderr.write(f"---- node output ----\n{output.text()[-4000:]}\n")
        raise
    finally:
        if rig is not None:
            rig.close()
        else:
            launcher.stop()


def assert_clean_log(text: str) -> None:
    """No traceback and no ERROR line in a node's output."""
    assert "Traceback" not in text, text[-3000:]
    assert not re.search(r"^\[\w+\] E ", text, re.M), text[-3000:]
