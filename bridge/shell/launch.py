"""The launcher: hosts the zenoh router and runs each node as its own OS process.

Nodes are started by module name (``python -m vcu``), never imported, so :mod:`bridge` stays free
of imports of the other packages. Each child gets its own process group (``start_new_session``),
its output is prefixed with the node name, and it counts as *ready* once its liveliness token
``caws/<robot>/alive/<node>`` appears. A child that dies is reported; unless a restart policy
says otherwise the launcher then stops the rest and exits non-zero. On SIGINT/SIGTERM every child
gets SIGINT, then SIGTERM, then SIGKILL (each after a grace period): no orphans, no hang.

When the launcher itself dies (``kill -9``) its children follow (see :mod:`bridge.shell.node`): they get
``CAWS_LAUNCHER_PID`` and watch the launcher's liveliness token ``caws/<robot>/alive/launcher``.
Children are forked from one long-lived thread, since the kernel's parent-death signal fires when
the forking *thread* ends. A launcher refuses to start while nodes of the same robot and port
are alive (orphans of an older launcher, or a second launch), naming their pids.

:class:`Launcher` is the reusable core of ``caws launch``, ``caws demo`` and the pytest fixtures.
"""

from __future__ import annotations

import contextlib
import importlib.util
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import IO, Any

from bridge.errors import ConfigError, StackError
from bridge.net.session import (
    PORT_ENV,
    TLS_DIR_ENV,
    TLS_ROLE_ENV,
    RouterOptions,
    bound_tcp_listeners,
    host_router,
    listen_endpoints,
    resolve_port,
    router_config,
)
from bridge.net.topics import ROBOT_ENV, Keys
from bridge.shell.node import LAUNCHER_PID_ENV, LAUNCHER_TOKEN_ENV, launcher_token_name

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class NodeSpec:
    """How to start one node: its module and which common flags it takes."""

    name: str
    module: str
    takes_can: bool = True
    takes_map: bool = False
    takes_start: bool = False  #: the sim: ``--x/--y/--yaw`` from :attr:`LaunchConfig.start`
    extra: tuple[str, ...] = ()


#: The nodes of the stack, in start order (data, not imports). A node whose module is not
#: installed is skipped with a notice, so the table can name nodes of optional packages.
NODES: dict[str, NodeSpec] = {
    "sim": NodeSpec("sim", "sim", takes_map=True, takes_start=True),
    "vcu": NodeSpec("vcu", "vcu"),
    "planner": NodeSpec("planner", "planner", takes_can=False, takes_map=True),
    "follower": NodeSpec("follower", "planner.follower", takes_can=False),
    "bridge": NodeSpec("bridge", "bridge"),
}
#: Nodes started when neither --only nor --without is given (the mirror only makes sense on a
#: real SocketCAN bus, where it is added automatically).
DEFAULT_NODES = ("sim", "vcu", "planner", "follower")


def module_available(module: str) -> bool:
    """True when ``python -m <module>`` can run in this environment."""
    try:
        spec = importlib.util.find_spec(module)
        if spec is None:
            return False
        if spec.submodule_search_locations is not None:  # a package runs through its __main__
            return importlib.util.find_spec(f"{module}.__main__") is not None
        return True
    except (ImportError, ValueError):
        return False


def select_nodes(
    only: Iterable[str] | None = None, without: Iterable[str] | None = None, *, socketcan: bool = False
) -> list[NodeSpec]:
    """The nodes to start, in start order.

    :raises ConfigError: an unknown node name.
    """
    only_l = [n for n in (only or []) if n]
    without_l = [n for n in (without or []) if n]
    for n in [*only_l, *without_l]:
        if n not in NODES:
            raise ConfigError(f"unknown node {n!r}; nodes: {', '.join(NODES)}")
    if only_l:
        names = [n for n in NODES if n in only_l]
    else:
        names = list(DEFAULT_NODES) + (["bridge"] if socketcan else [])
    names = [n for n in names if n not in without_l]
    specs = []
    for n in names:
        spec = NODES[n]
        if module_available(spec.module):
            specs.append(spec)
        elif only_l:
            raise ConfigError(f"node {n!r} is not available in this installation (module {spec.module})")
        else:
            log.info("node %s not available (module %s not installed): skipped", n, spec.module)
    return specs


@dataclass
class Child:
    """A running node process."""

    spec: NodeSpec
    argv: list[str]
    proc: subprocess.Popen[bytes]
    started: float
    restarts: int = 0
    ready: bool = False
    reader: threading.Thread | None = None

    @property
    def pid(self) -> int:
        return self.proc.pid


@dataclass
class LaunchConfig:
    """What the launcher starts and how."""

    nodes: Sequence[NodeSpec]
    can: str = "socketcan:vcan0"
    vehicle: str | None = None
    map: str | None = None
    #: the robot's initial pose (x m, y m, yaw rad) for the sim; None: the sim's own default
    start: tuple[float, float, float] | None = None
    robot: str = "robot0"
    zenoh_port: int | None = None
    restart: str = "never"  #: "never" or "on-failure"
    max_restarts: int = 3
    node_args: dict[str, list[str]] = field(default_factory=dict)  #: extra argv per node
    env: dict[str, str] = field(default_factory=dict)
    output: IO[str] | None = None  #: where prefixed child output goes (default stderr)
    python: str = sys.executable
    #: links to other hosts' routers, TLS and access control (None: loopback only)
    router: RouterOptions | None = None
    #: certificate directory: each node then authenticates with ``roles/<node>.crt``
    tls_dir: str | None = None
    #: this host's name (for the denial counts' key); default: the host certificate's name
    host_name: str = "local"


#: s between publications of the router's denial counts
DENIALS_PERIOD_S = 1.0


class Launcher:
    """Host the router, start the nodes, watch them, stop them. Use as a context manager."""

    def __init__(self, config: LaunchConfig, *, host_router_here: bool = True) -> None:
        if config.restart not in ("never", "on-failure"):
            raise ConfigError(f"restart policy must be 'never' or 'on-failure', got {config.restart!r}")
        self.config = config
        self.port = resolve_port(config.zenoh_port)
        self.keys = Keys(config.robot)
        self.children: dict[str, Child] = {}
        self._router: Any = None
        self._host = host_router_here
        self._alive: set[str] = set()
        self._alive_cv = threading.Condition()
        self._liveliness_sub: Any = None
        self._out_lock = threading.Lock()
        self.failures: list[str] = []
        self._stopping = False
        self._token: Any = None
        #: The endpoints the router listens on (read back from the kernel where possible).
        self.endpoints: list[str] = []
        # Every child is forked from this one thread: PR_SET_PDEATHSIG fires when the forking
        # thread exits, so a short-lived caller thread must not be the children's "parent".
        self._spawner = ThreadPoolExecutor(max_workers=1, thread_name_prefix="caws-spawn")
        self._tap: Any = None
        self._denials: Any = None
        self._denials_stop = threading.Event()
        self._denials_thread: threading.Thread | None = None

    # ------------------------------------------------------------------ lifecycle

    def __enter__(self) -> Launcher:
        self.start_router()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def token_name(self) -> str:
        """This launcher's liveliness token node name (``launcher``, or ``launcher-<host>``)."""
        return launcher_token_name(self.config.host_name)

    @property
    def _multi_host(self) -> bool:
        r = self.config.router
        return r is not None and bool(r.listen or r.connect or r.extra)

    @property
    def session(self) -> Any:
        """The router's own zenoh session (usable for publishing/subscribing in-process)."""
        return self._router

    def start_router(self) -> None:
        """Host (or join) the router; refuse when nodes of this robot are alive already.

        :raises StackError: nodes of the same robot are running (one line with their pids).
        """
        if self._router is not None:
            return
        stray = find_launched_nodes(self.keys.robot, self.port)
        if stray:
            raise StackError(_refusal(self.keys.robot, self.port, stray))
        if self._host:
            opts = self.config.router
            if opts is not None and opts.log_denials:
                self._start_denial_tap()
            before = set(bound_tcp_listeners() or [])
            try:
                self._router = host_router(self.port, opts)
            except BaseException:
                self._stop_denial_tap()
                raise
            bound = bound_tcp_listeners()
            new = [e for e in bound if e not in before] if bound is not None else []
            configured = listen_endpoints(router_config(self.port, opts))
            self.endpoints = _label_tls(new, configured) or configured
        else:
            from bridge.net.session import open_session

            self._router = open_session(self.port)
        try:
            present = self._alive_now()
            if self._multi_host:
                # other hosts' nodes of this robot are expected; only a duplicate of ours conflicts
                present &= {self.token_name, *(n.name for n in self.config.nodes)}
            if present:
                raise StackError(_refusal(self.keys.robot, self.port, [(0, n) for n in sorted(present)]))
            self._liveliness_sub = self._router.liveliness().declare_subscriber(
                self.keys.alive_all, self._on_liveliness, history=True
            )
            self._token = self._router.liveliness().declare_token(self.keys.alive(self.token_name))
        except BaseException:
            self._router.close()
            self._router = None
            self._stop_denial_tap()
            raise
        if self._denials is not None:
            self._denials_thread = threading.Thread(target=self._publish_denials, daemon=True,
                                                    name="caws-acl-counts")
            self._denials_thread.start()
        log.info("zenoh router on %s", ", ".join(self.endpoints) or f"port {self.port}")

    def _start_denial_tap(self) -> None:
        from bridge.net.acl import DenialCounts, tap_denials

        self._denials = DenialCounts()
        tap_denials(self._denials)

    def _stop_denial_tap(self) -> None:
        """The tap stays (see :func:`bridge.net.acl.tap_denials`); only the publication stops."""
        self._tap = None

    def denial_counts(self) -> dict[str, Any] | None:
        """What this host's router denied for this robot's keys (None: not counted)."""
        return None if self._denials is None else self._denials.snapshot(self.keys.robot)

    def _publish_denials(self) -> None:
        """Publish the counts every second (a late subscriber, e.g. ``caws status``, sees them soon)."""
        import json

        key = self.keys.acl_denials(self.config.host_name)
        seq = 0
        while not self._denials_stop.wait(DENIALS_PERIOD_S):
            snap = self.denial_counts()
            router = self._router
            if snap is None or router is None:
                continue
            seq += 1
            payload = {"schema": "caws.acl_denials/1", "seq": seq, "stamp": time.time(),
                       "host": self.config.host_name, **snap}
            try:
                router.put(key, json.dumps(payload))
            except Exception as exc:  # shutting down
                log.debug("denial counts not published: %s", exc)

    def _alive_now(self, timeout: float = 1.0) -> set[str]:
        """Liveliness tokens of this robot present right now (another launch, or its orphans)."""
        names = set()
        try:
            for reply in self._router.liveliness().get(self.keys.alive_all, timeout=timeout):
                if reply.ok is not None:
                    names.add(str(reply.ok.key_expr).rsplit("/", 1)[-1])
        except Exception as exc:  # a failed query must not block a launch: the /proc scan ran
            log.debug("liveliness query failed: %s", exc)
        return names

    def _on_liveliness(self, sample: Any) -> None:
        node = str(sample.key_expr).rsplit("/", 1)[-1]
        kind = str(sample.kind)
        with self._alive_cv:
            if kind.endswith("PUT"):
                self._alive.add(node)
            else:
                self._alive.discard(node)
            self._alive_cv.notify_all()

    def alive_nodes(self) -> set[str]:
        with self._alive_cv:
            return set(self._alive)

    def _argv(self, spec: NodeSpec) -> list[str]:
        c = self.config
        argv = [c.python, "-m", spec.module, "--robot", c.robot, "--zenoh-port", str(self.port)]
        if c.vehicle:
            argv += ["--vehicle", c.vehicle]
        if spec.takes_can:
            argv += ["--can", c.can]
        if spec.takes_map and c.map:
            argv += ["--map", c.map]
        if spec.takes_start and c.start is not None:
            x, y, yaw = (float(v) for v in c.start)  # the '=' form: a negative value is not an option
            argv += [f"--x={x!r}", f"--y={y!r}", f"--yaw={yaw!r}"]
        if spec.name == "vcu" and c.router is not None and c.router.acl is not None:
            argv += ["--secure-estop"]  # clears only on cmd/estop/clear, which the ACL gives the operator
        argv += list(spec.extra) + list(c.node_args.get(spec.name, []))
        return argv

    def start(self, spec: NodeSpec) -> Child:
        """Start one node (own process group, output prefixed)."""
        argv = self._argv(spec)
        env = dict(os.environ)
        env.update(self.config.env)
        env[PORT_ENV] = str(self.port)
        env[ROBOT_ENV] = self.config.robot
        env[LAUNCHER_PID_ENV] = str(os.getpid())
        env[LAUNCHER_TOKEN_ENV] = self.token_name
        if self.config.tls_dir:
            env[TLS_DIR_ENV] = self.config.tls_dir
            env[TLS_ROLE_ENV] = spec.name  # the role certificate is named after the node
        env.setdefault("PYTHONUNBUFFERED", "1")
        log.debug("starting %s: %s", spec.name, " ".join(argv))
        proc = self._spawner.submit(
            subprocess.Popen, argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT, env=env, start_new_session=True,
        ).result()
        child = Child(spec, argv, proc, time.monotonic())
        prev = self.children.get(spec.name)
        if prev is not None:
            child.restarts = prev.restarts + 1
        child.reader = threading.Thread(target=self._pump, args=(spec.name, proc), daemon=True)
        child.reader.start()
        self.children[spec.name] = child
        return child

    def _pump(self, name: str, proc: subprocess.Popen[bytes]) -> None:
        out = self.config.output or sys.stderr
        assert proc.stdout is not None
        for raw in iter(proc.stdout.readline, b""):
            line = raw.decode("utf-8", "replace").rstrip("\n")
            with self._out_lock:
                try:
                    out.write(f"[{name}] {line}\n")
                    out.flush()
                except (ValueError, OSError):  # output closed during shutdown
                    pass

    def start_all(self) -> None:
        for spec in self.config.nodes:
            self.start(spec)

    def wait_ready(self, timeout: float = 60.0, names: Iterable[str] | None = None) -> None:
        """Block until every node's liveliness token is up.

        :raises StackError: a node died first, or the timeout passed (naming the late nodes).
        """
        want = set(names) if names is not None else set(self.children)
        deadline = time.monotonic() + timeout
        with self._alive_cv:
            while True:
                missing = want - self._alive
                if not missing:
                    break
                for n in missing:
                    rc = self.children[n].proc.poll() if n in self.children else None
                    if rc is not None:
                        raise StackError(f"node {n} exited with code {rc} before it was ready")
                left = deadline - time.monotonic()
                if left <= 0:
                    raise StackError(
                        f"nodes not ready after {timeout:.0f} s: {', '.join(sorted(missing))}"
                    )
                self._alive_cv.wait(min(left, 0.2))
        for n in want:
            if n in self.children:
                self.children[n].ready = True

    def check(self) -> list[str]:
        """Reap dead children; restart them per policy. Returns failure messages (new ones)."""
        new: list[str] = []
        for name, child in list(self.children.items()):
            rc = child.proc.poll()
            if rc is None or self._stopping:
                continue
            msg = f"node {name} (pid {child.pid}) exited with code {rc}"
            if rc < 0:
                msg += f" (killed by {signal.Signals(-rc).name})"
            log.error(msg)
            if self.config.restart == "on-failure" and rc != 0 and child.restarts < self.config.max_restarts:
                log.warning("restarting %s (%d/%d)", name, child.restarts + 1, self.config.max_restarts)
                self.start(child.spec)
                continue
            del self.children[name]
            new.append(msg)
        self.failures.extend(new)
        return new

    def run(self, stop: threading.Event, on_tick: Callable[[], None] | None = None) -> int:
        """Supervise until ``stop`` is set or a node fails. Returns the exit code."""
        while not stop.is_set():
            if self.check():
                return 1
            if not self.children and self.config.nodes:
                log.error("no node left running")
                return 1
            if on_tick is not None:
                on_tick()
            stop.wait(0.2)
        return 0

    def stop(self, grace_s: float = 5.0) -> None:
        """Stop every child (SIGINT → SIGTERM → SIGKILL per process group), then the router."""
        self._stopping = True
        children = list(self.children.values())
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            live = [c for c in children if c.proc.poll() is None]
            if not live:
                break
            for c in live:
                try:
                    os.killpg(c.pid, sig)  # the child's own group: it leads it (new session)
                except ProcessLookupError:
                    pass
            deadline = time.monotonic() + (grace_s if sig != signal.SIGKILL else 5.0)
            while time.monotonic() < deadline and any(c.proc.poll() is None for c in live):
                time.sleep(0.05)
            if sig != signal.SIGKILL and any(c.proc.poll() is None for c in live):
                log.warning(
                    "nodes still running after %s: %s", sig.name,
                    ", ".join(c.spec.name for c in live if c.proc.poll() is None),
                )
        for c in children:
            if c.reader is not None:
                c.reader.join(timeout=2.0)
            if c.proc.stdout is not None:
                c.proc.stdout.close()
        self.children.clear()
        self._spawner.shutdown(wait=True)
        if self._token is not None:
            with contextlib.suppress(Exception):
                self._token.undeclare()
            self._token = None
        if self._liveliness_sub is not None:
            with contextlib.suppress(Exception):
                self._liveliness_sub.undeclare()
            self._liveliness_sub = None
        self._denials_stop.set()
        if self._denials_thread is not None:
            self._denials_thread.join(timeout=3.0)
            self._denials_thread = None
        if self._router is not None:
            self._router.close()
            self._router = None
        self._stop_denial_tap()


def _label_tls(bound: list[str], configured: list[str]) -> list[str]:
    """Kernel listeners (always ``tcp/``) relabelled ``tls/`` where the config asked for TLS there. Pure."""
    tls = {e.split("/", 1)[1] for e in configured if e.startswith("tls/")}
    return [f"tls/{e.split('/', 1)[1]}" if e.split("/", 1)[1] in tls else e for e in bound]


def _read_environ(pid: int) -> dict[str, str]:
    try:
        with open(f"/proc/{pid}/environ", "rb") as fh:
            raw = fh.read()
    except OSError:
        return {}
    out = {}
    for item in raw.split(b"\0"):
        key, sep, value = item.partition(b"=")
        if sep:
            out[key.decode("utf-8", "replace")] = value.decode("utf-8", "replace")
    return out


def _net_ns(pid: int) -> str | None:
    """The network namespace of ``pid`` (``net:[4026531840]``), None where unreadable."""
    try:
        return os.readlink(f"/proc/{pid}/ns/net")
    except OSError:
        return None


def _node_name(pid: int) -> str:
    """``vcu`` for ``python -m vcu ...`` (from /proc/<pid>/cmdline), else the executable name."""
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as fh:
            argv = [a.decode("utf-8", "replace") for a in fh.read().split(b"\0") if a]
    except OSError:
        return "?"
    if "-m" in argv[:-1]:
        return argv[argv.index("-m") + 1]
    return os.path.basename(argv[0]) if argv else "?"


def find_launched_nodes(robot: str, port: int, exclude: Iterable[int] = ()) -> list[tuple[int, str]]:
    """``(pid, module)`` of live processes a launcher started for ``robot`` on ``port`` (Linux /proc).

    They are recognised by the environment the launcher gave them (``CAWS_LAUNCHER_PID``,
    ``CAWS_ROBOT``, ``CAWS_ZENOH_PORT``), which /proc keeps as it was at exec. Empty where /proc
    is not readable (the liveliness query still applies).
    """
    skip = {os.getpid(), *exclude}
    found = []
    own_net = _net_ns(os.getpid())
    try:
        pids = [int(d) for d in os.listdir("/proc") if d.isdigit()]
    except OSError:
        return []
    for pid in pids:
        if pid in skip:
            continue
        if own_net is not None and _net_ns(pid) not in (own_net, None):
            continue  # another network namespace is another host (its 127.0.0.1 is not ours)
        env = _read_environ(pid)
        if LAUNCHER_PID_ENV not in env or env.get(ROBOT_ENV) != robot or env.get(PORT_ENV) != str(port):
            continue
        try:
            with open(f"/proc/{pid}/stat", encoding="ascii", errors="replace") as fh:
                if fh.read().rsplit(")", 1)[-1].split()[0] == "Z":
                    continue  # a zombie waits for its parent to reap it: not running
        except OSError:
            continue
        found.append((pid, _node_name(pid)))
    return found


def _refusal(robot: str, port: int, stray: Sequence[tuple[int, str]]) -> str:
    what = ", ".join(f"{name} (pid {pid})" if pid else name for pid, name in stray)
    pids = " ".join(str(pid) for pid, _ in stray if pid)
    fix = f"stop them (kill {pids})" if pids else "stop them"
    return (f"nodes of robot {robot!r} on port {port} are already running: {what}; {fix}, "
            f"or use another --robot or --zenoh-port")
