"""Network-namespace hosts for the multi-host tests: real, separate network stacks on one machine.

:class:`Hosts` makes one namespace per host plus a switch namespace with a Linux bridge; every
host gets ``eth0`` (a veth whose peer is a port of that bridge) with ``10.<net>.0.<n>/24`` and
its own ``lo`` up. The veth pairs are created directly inside the namespaces (``ip link add …
netns``), so no interface or address ever appears in the machine's own namespace. Names carry the
test run's pid, so parallel runs and leftovers never collide, and :meth:`Hosts.close` (called by
the fixture's finalizer, also on failure) kills every process started through :meth:`Hosts.popen`
by pid and deletes the namespaces.

``unavailable()`` gives the reason the tests must skip (not root, no ``ip``, no netns support), or
None.
"""

from __future__ import annotations

import itertools
import os
import shutil
import signal
import subprocess
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

_SEQ = itertools.count(1)


def _ip(*args: str, ns: str | None = None, check: bool = True) -> subprocess.CompletedProcess[str]:
    argv = ["ip", *(("-n", ns) if ns else ()), *args]
    res = subprocess.run(argv, capture_output=True, text=True, check=False)
    if check and res.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)}: {res.stderr.strip()}")
    return res


def unavailable() -> str | None:
    """Why network-namespace hosts cannot be made here (None: they can)."""
    if shutil.which("ip") is None:
        return "iproute2 (`ip`) is not installed"
    if os.geteuid() != 0:
        return "network namespaces need root"
    probe = f"cawsprobe{os.getpid()}"
    res = _ip("netns", "add", probe, check=False)
    if res.returncode != 0:
        return f"`ip netns add` failed: {res.stderr.strip()}"
    _ip("netns", "del", probe, check=False)
    return None


class Hosts:
    """Namespaces ``<prefix>-<host>`` on one bridge; ``addr[host]`` is the host's IPv4 address."""

    def __init__(self, names: Sequence[str], tag: str = "") -> None:
        run = f"c{os.getpid() % 100000}{next(_SEQ)}{tag}"
        self.prefix = run
        self.net = 100 + (os.getpid() + next(_SEQ)) % 100
        self.names = list(names)
        self.ns = {h: f"{run}-{h}" for h in names}
        self.switch = f"{run}-sw"
        self.addr = {h: f"10.{self.net}.0.{i + 1}" for i, h in enumerate(names)}
        self.procs: list[subprocess.Popen[Any]] = []
        self._made: list[str] = []
        try:
            self._build()
        except BaseException:
            self.close()
            raise

    def _build(self) -> None:
        _ip("netns", "add", self.switch)
        self._made.append(self.switch)
        _ip("link", "add", "br0", "type", "bridge", ns=self.switch)
        _ip("link", "set", "br0", "up", ns=self.switch)
        for i, h in enumerate(self.names):
            ns = self.ns[h]
            _ip("netns", "add", ns)
            self._made.append(ns)
            _ip("link", "set", "lo", "up", ns=ns)
            port = f"p{i}"
            _ip("link", "add", "eth0", "netns", ns, "type", "veth", "peer", "name", port, "netns", self.switch)
            _ip("link", "set", port, "master", "br0", ns=self.switch)
            _ip("link", "set", port, "up", ns=self.switch)
            _ip("addr", "add", f"{self.addr[h]}/24", "dev", "eth0", ns=ns)
            _ip("link", "set", "eth0", "up", ns=ns)

    def link(self, host: str, up: bool) -> None:
        """Cut (``up=False``) or restore the host's only link (its switch port)."""
        port = f"p{self.names.index(host)}"
        _ip("link", "set", port, "up" if up else "down", ns=self.switch)

    def argv(self, host: str, argv: Sequence[str]) -> list[str]:
        return ["ip", "netns", "exec", self.ns[host], *argv]

    def popen(self, host: str, argv: Sequence[str], *, env: dict[str, str] | None = None,
              log: Path | None = None, cwd: str | None = None) -> subprocess.Popen[Any]:
        """Start ``argv`` inside the host's namespace (own session; stdout+stderr to ``log``)."""
        out: Any = open(log, "ab") if log is not None else subprocess.DEVNULL  # noqa: SIM115 - closed in close()
        proc = subprocess.Popen(self.argv(host, argv), stdin=subprocess.DEVNULL, stdout=out,
                                stderr=subprocess.STDOUT, env=env, cwd=cwd, start_new_session=True)
        proc._caws_log = out  # type: ignore[attr-defined]
        self.procs.append(proc)
        return proc

    def run(self, host: str, argv: Sequence[str], *, env: dict[str, str] | None = None,
            timeout: float = 120.0, cwd: str | None = None) -> subprocess.CompletedProcess[str]:
        """Run ``argv`` in the host's namespace to completion (killed at ``timeout``)."""
        proc = subprocess.Popen(self.argv(host, argv), stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, env=env, cwd=cwd, start_new_session=True)
        self.procs.append(proc)
        try:
            out, err = proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            stop(proc)
            out, err = proc.communicate()
        return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)

    def listeners(self, host: str) -> list[str]:
        """``ss`` lines of every listening TCP/UDP socket inside the host's namespace."""
        res = subprocess.run(self.argv(host, ["ss", "-Hltun"]), capture_output=True, text=True, check=False)
        return [line for line in res.stdout.splitlines() if line.strip()]

    def close(self) -> None:
        for p in reversed(self.procs):
            stop(p)
            log = getattr(p, "_caws_log", None)
            if log is not None and log is not subprocess.DEVNULL:
                log.close()
        self.procs.clear()
        for ns in reversed(self._made):
            # processes still inside (none should be) would keep it alive: kill them by pid
            res = subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True, check=False)
            for pid in res.stdout.split():
                try:
                    os.kill(int(pid), signal.SIGKILL)
                except (ProcessLookupError, ValueError):
                    pass
            _ip("netns", "del", ns, check=False)
        self._made.clear()


def stop(proc: subprocess.Popen[Any], grace_s: float = 15.0) -> None:
    """SIGINT, then SIGTERM, then SIGKILL to the process's own group (it leads it: new session)."""
    for sig, wait in ((signal.SIGINT, grace_s), (signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
        if proc.poll() is not None:
            return
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        deadline = time.monotonic() + wait
        while time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.05)
