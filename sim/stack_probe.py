"""A real ``caws launch`` to break things against, with eyes on the bus and the VCU status.

Used by the fault-injection tests (``tests/test_faults_*.py``) and ``benchmarks/faults_bench.py``:
one implementation of "run the stack as a user does, then measure what it puts on the bus".

:class:`LaunchedStack` starts ``python -m bridge.cli launch`` as a subprocess (own session, own
router port, own robot name and state dir), opens a zenoh client session and a zenoh-bus
receiver beside it, records every CAN frame with its receive time, keeps the latest VCU status,
and can stream body twists at 10 Hz like a follower. ``close()`` kills every process it started,
by PID, whatever happened (use it as a context manager).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import can

from bridge.can.codec import CanCodec
from bridge.model.messages import Inbox, Outbox
from bridge.net.topics import Keys

if TYPE_CHECKING:
    import zenoh


READY_S = 120.0


def alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie does not)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[-1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state != "Z"


def children(pid: int) -> list[int]:
    """Direct children of ``pid`` (Linux /proc)."""
    out: list[int] = []
    try:
        tasks = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for task in tasks:
        try:
            with open(f"/proc/{pid}/task/{task}/children", encoding="ascii") as fh:
                out += [int(c) for c in fh.read().split()]
        except OSError:
            continue
    return out


def descendants(pid: int) -> list[int]:
    """Every process below ``pid`` (children, their children, ...): what a test must clean up."""
    out: list[int] = []
    todo = [pid]
    while todo:
        kids = children(todo.pop())
        out += kids
        todo += kids
    return out


def rss_bytes(pids: list[int]) -> int:
    """Summed resident set size of ``pids`` (VmRSS from /proc; gone processes count 0)."""
    total = 0
    for p in pids:
        try:
            with open(f"/proc/{p}/status", encoding="ascii") as fh:
                total += next(int(line.split()[1]) * 1024 for line in fh if line.startswith("VmRSS:"))
        except (OSError, StopIteration):
            continue
    return total


def stop_process(proc: subprocess.Popen[Any], *, grace_s: float = 20.0, pids: list[int] | None = None) -> None:
    """SIGTERM ``proc`` (a process we started), SIGKILL it after ``grace_s``, then SIGKILL ``pids``
    (its children known before, e.g. planner workers) in case they outlived it. Never raises."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)
    for pid in pids or ():
        try:
            os.kill(pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass


def poll(cond: Callable[[], Any], timeout: float, what: str, every: float = 0.05) -> Any:
    """The first truthy ``cond()`` within ``timeout`` s, else AssertionError naming ``what``."""
    deadline = time.monotonic() + timeout
    while True:
        value = cond()
        if value:
            return value
        if time.monotonic() >= deadline:
            raise AssertionError(f"not within {timeout:g} s: {what}")
        time.sleep(every)


class LaunchedStack:
    """``caws launch --can zenoh:vcan0 --only NODES`` plus a session, a bus recorder and a streamer."""

    def __init__(self, port: int, robot: str, state_dir: Path, *, nodes: str = "vcu,sim",
                 extra: tuple[str, ...] = ("--restart", "on-failure")) -> None:
        self.port, self.robot, self.state_dir = port, robot, state_dir
        self.keys = Keys(robot)
        self.codec = CanCodec()
        env = {**os.environ, "CAWS_STATE_DIR": str(state_dir), "CAWS_ROBOT": robot, "CAWS_ZENOH_PORT": str(port)}
        env.pop("ZENOH_CONFIG", None)
        self.env = env
        self.lines: list[str] = []
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "bridge.cli", "launch", "--can", "zenoh:vcan0", "--robot", robot,
             "--zenoh-port", str(port), "--only", nodes, *extra],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True, env=env,
        )
        self._threads: list[threading.Thread] = []
        self._start(self._read_log)
        self.frames: list[tuple[can.Message, float]] = []
        self.statuses: list[tuple[dict[str, Any], float]] = []
        self.twist: tuple[float, float, float] | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.session: Any = None
        self.bus: can.BusABC | None = None
        self._subs: list[Any] = []
        self.known_pids: set[int] = set()

    # ---- set-up ------------------------------------------------------------------------------

    def _start(self, target: Callable[[], None]) -> None:
        th = threading.Thread(target=target, daemon=True)
        th.start()
        self._threads.append(th)

    def _read_log(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line)

    @property
    def log(self) -> str:
        return "".join(self.lines)

    def wait_ready(self) -> None:
        """Wait for ``caws launch: ready``, then attach the session, the bus and the streamer."""
        poll(lambda: "caws launch: ready" in self.log or self.proc.poll() is not None, READY_S, "launch ready")
        assert "caws launch: ready" in self.log, self.log
        self.known_pids.update(self.node_pids().values())
        from bridge.can.bus import open_bus
        from bridge.net.session import open_session

        self.session = open_session(self.port)
        inbox = Inbox("caws.vcu_status/1", self.keys.vcu_status)

        def on_status(sample: zenoh.Sample) -> None:
            msg = inbox.decode_sample(sample)
            if msg is not None:
                with self._lock:
                    self.statuses.append((msg, time.monotonic()))

        self._subs.append(self.session.declare_subscriber(self.keys.vcu_status, on_status))
        self.bus = open_bus("zenoh:vcan0", robot=self.robot, zenoh_port=self.port)
        self._start(self._record)
        self._start(self._stream)

    def _record(self) -> None:
        assert self.bus is not None
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(0.1)
            except Exception:
                return
            if msg is not None:
                with self._lock:
                    self.frames.append((msg, time.monotonic()))

    def _stream(self) -> None:
        out = Outbox("caws.body_twist/1")
        while not self._stop.wait(0.1):
            if self.twist is not None and self.session is not None:
                vx, vy, wz = self.twist
                try:
                    self.session.put(self.keys.body_twist, out.make(vx=vx, vy=vy, wz=wz))
                except Exception:
                    return

    # ---- observations ------------------------------------------------------------------------

    def node_pids(self) -> dict[str, int]:
        """node module → pid of the launcher's live children."""
        from bridge.shell.launch import find_launched_nodes

        return {name: pid for pid, name in find_launched_nodes(self.robot, self.port)}

    def restart_vcu(self) -> tuple[int, float]:
        """kill -9 the VCU and wait for the launcher's replacement (``--restart on-failure``).

        Returns (the new pid, the time of the kill on the monotonic clock)."""
        old = self.node_pids()["vcu"]
        os.kill(old, signal.SIGKILL)
        t_kill = time.monotonic()
        poll(lambda: not alive(old), 10, "the killed VCU gone")
        new = poll(lambda: (p := self.node_pids().get("vcu")) is not None and p != old and p, 60, "a restarted VCU")
        self.known_pids.add(new)
        return new, t_kill

    def status(self) -> dict[str, Any] | None:
        with self._lock:
            return self.statuses[-1][0] if self.statuses else None

    def statuses_with_times(self) -> list[tuple[dict[str, Any], float]]:
        with self._lock:
            return list(self.statuses)

    def decoded(self, name: str, since: float = -1e18) -> list[tuple[dict[str, Any], float, can.Message]]:
        fid = self.codec.message_id(name)
        with self._lock:
            frames = [(m, t) for m, t in self.frames if t >= since and m.arbitration_id == fid]
        return [(dict(self.codec.decode(m).signals), t, m) for m, t in frames]

    def publish_estop(self, engage: bool) -> None:
        self.session.put(self.keys.estop, Outbox("caws.estop/1").make(engage=engage, source="test"))

    # ---- teardown ----------------------------------------------------------------------------

    def close(self) -> None:
        self._stop.set()
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:
                pass
        if self.bus is not None:
            try:
                self.bus.shutdown()
            except Exception:
                pass
        if self.session is not None:
            try:
                self.session.close()
            except Exception:
                pass
        pids = {self.proc.pid, *self.known_pids, *self.node_pids().values()}
        for pid in pids:
            try:
                os.kill(pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            pass
        for th in self._threads:
            th.join(timeout=2)

    def __enter__(self) -> LaunchedStack:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
