"""Shared shell of every node process: common flags, signals, the periodic loop, liveliness.

A node's ``__main__`` parses its flags with :func:`add_common_arguments`, opens its zenoh session
with :func:`bridge.net.session.open_session`, does its set-up, then declares its liveliness token
``caws/<robot>/alive/<node>`` (:func:`declare_alive`) — the launcher treats the token as "ready".
SIGINT and SIGTERM set a stop event (:func:`stop_event`) so the node leaves its loop, closes its
bus and session, and exits 0.

A node started by a launcher dies with it (issue 10: orphans reconnected to the next router and
drove a second VCU on the same bus). The launcher passes its pid in ``CAWS_LAUNCHER_PID``; then
:func:`node_main` asks the kernel for SIGTERM when the parent dies (``prctl(PR_SET_PDEATHSIG)``,
Linux) and re-checks ``getppid()`` to close the race with a launcher that died before that call,
and :func:`declare_alive` also watches the launcher's liveliness token ``caws/<robot>/alive/launcher``
(where prctl is unavailable, or the parent is not the launcher) and stops the node when it goes
away or never shows up. Both paths end in the ordinary SIGTERM stop.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from bridge.net.session import PORT_ENV, resolve_port
from bridge.net.topics import Keys, resolve_robot

log = logging.getLogger(__name__)

#: Set by the launcher for its children: the launcher's pid.
LAUNCHER_PID_ENV = "CAWS_LAUNCHER_PID"
#: Node name of the launcher's own liveliness token (``caws/<robot>/alive/launcher``).
LAUNCHER_NODE = "launcher"
#: Set by a launcher whose token has another name: with one launcher per host (README "Across
#: hosts") each host's launcher is ``launcher-<host>``, so a node watches its own host's launcher.
LAUNCHER_TOKEN_ENV = "CAWS_LAUNCHER_TOKEN"


def launcher_token_name(host: str | None = None) -> str:
    """``launcher`` on a single host, ``launcher-<host>`` for a named host of a multi-host set."""
    return LAUNCHER_NODE if host in (None, "", "local") else f"{LAUNCHER_NODE}-{host}"
#: How long a launched node waits for the launcher's token before it takes the launcher for gone.
LAUNCHER_TOKEN_WAIT_S = 20.0
_PR_SET_PDEATHSIG = 1

#: Whether this process was started by a launcher it must not outlive (set by node_main).
_launched_by: int | None = None


def set_parent_death_signal(sig: int = signal.SIGTERM) -> bool:
    """Ask the kernel to send ``sig`` to this process when its parent *thread* dies (Linux).

    :returns: False where prctl is unavailable (not Linux, no libc): the liveliness watch remains.
    """
    import ctypes
    import ctypes.util
    import sys

    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        if libc.prctl(_PR_SET_PDEATHSIG, int(sig), 0, 0, 0) != 0:
            log.debug("prctl(PR_SET_PDEATHSIG) failed: errno %d", ctypes.get_errno())
            return False
    except (OSError, AttributeError) as exc:
        log.debug("prctl unavailable: %s", exc)
        return False
    return True


def guard_launcher(environ: dict[str, str] | None = None) -> bool:
    """Tie this process to the launcher named in ``CAWS_LAUNCHER_PID``; False if it is gone already.

    The variable is removed from the environment so that processes this node starts are not
    taken for launched nodes themselves.
    """
    global _launched_by
    env = os.environ if environ is None else environ
    raw = env.pop(LAUNCHER_PID_ENV, None)
    if not raw:
        return True
    try:
        launcher = int(raw)
    except ValueError:
        log.warning("ignoring %s=%r (not a pid)", LAUNCHER_PID_ENV, raw)
        return True
    _launched_by = launcher
    return die_with_parent(launcher)


def die_with_parent(parent: int, sig: int = signal.SIGTERM) -> bool:
    """Get ``sig`` from the kernel when the parent ``parent`` dies; False if it is gone already.

    The parent may die between our start and the prctl call: we were then re-parented, which the
    ``getppid()`` checks before and after see.
    """
    if os.getppid() != parent:  # the parent is not (any longer) ``parent``
        return False
    set_parent_death_signal(sig)
    return os.getppid() == parent


def _stop_self(why: str) -> None:
    """Stop this node the way a launcher would: SIGTERM to itself (the stop handler runs)."""
    log.error("%s; stopping", why)
    os.kill(os.getpid(), signal.SIGTERM)


class AliveHandle:
    """The node's liveliness token plus, for a launched node, the watch of its launcher's token."""

    def __init__(self, token: Any, watch: Any = None, timer: threading.Timer | None = None) -> None:
        self.token = token
        self.watch = watch
        self.timer = timer

    def undeclare(self) -> None:
        if self.timer is not None:
            self.timer.cancel()
        if self.watch is not None:
            try:
                self.watch.undeclare()
            except Exception as exc:  # best effort at shutdown
                log.debug("undeclare launcher watch: %s", exc)
        self.token.undeclare()


def add_common_arguments(parser: argparse.ArgumentParser, *, can: bool = True) -> None:
    """The flags every node understands (the launcher passes them all)."""
    parser.add_argument("--robot", default=None, help="robot name in the zenoh keys (default $CAWS_ROBOT or robot0)")
    parser.add_argument(
        "--zenoh-port", type=int, default=None,
        help=f"port of the stack's zenoh router on 127.0.0.1 (default ${PORT_ENV} or 7447)",
    )
    parser.add_argument("--vehicle", default=None, help="vehicle preset name or .toml file (default baggage_carrier)")
    if can:
        parser.add_argument(
            "--can", default=None, metavar="SPEC",
            help="CAN bus: socketcan:vcan0 (default), zenoh:<channel> or virtual:<channel>",
        )
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv: debug)")


def setup_node_logging(node: str, verbosity: int = 0) -> None:
    """Plain line logs on stderr; the launcher prefixes them with the node name."""
    level = max(logging.INFO - 10 * verbosity, logging.DEBUG)
    # force: `caws <node>` configured logging for the CLI (WARNING) before it knew it runs a node
    logging.basicConfig(level=level, format=f"%(levelname).1s {node}: %(message)s", force=True)


def apply_common(args: argparse.Namespace) -> Keys:
    """Resolve robot and port from flags/env once; export the port for anything started later."""
    if args.zenoh_port is not None:
        os.environ[PORT_ENV] = str(resolve_port(args.zenoh_port))
    return Keys(resolve_robot(args.robot))


def stop_event() -> threading.Event:
    """An event set by SIGINT or SIGTERM (install once, in the main thread)."""
    ev = threading.Event()

    def _handler(signum: int, _frame: Any) -> None:
        log.info("received %s, stopping", signal.Signals(signum).name)
        ev.set()

    signal.signal(signal.SIGINT, _handler)
    signal.signal(signal.SIGTERM, _handler)
    return ev


def declare_alive(session: Any, keys: Keys, node: str) -> AliveHandle:
    """Declare the node's liveliness token; keep the returned object alive while the node runs.

    In a process started by a launcher this also watches the launcher's token: when it goes away
    (the launcher died, and with it the router) or has not appeared within
    :data:`LAUNCHER_TOKEN_WAIT_S`, the node stops itself. Call ``undeclare()`` on the result.
    """
    watch = timer = None
    launcher_node = os.environ.get(LAUNCHER_TOKEN_ENV) or LAUNCHER_NODE
    if _launched_by is not None:
        seen = threading.Event()
        gone = threading.Event()

        def on_launcher(sample: Any) -> None:
            if str(sample.kind).endswith("PUT"):
                seen.set()
            elif seen.is_set() and not gone.is_set():
                gone.set()
                _stop_self(f"launcher (pid {_launched_by}) is gone: its token {sample.key_expr} left")

        def never_seen() -> None:
            if not seen.is_set():
                _stop_self(f"launcher (pid {_launched_by}) token not seen within {LAUNCHER_TOKEN_WAIT_S:g} s")

        watch = session.liveliness().declare_subscriber(keys.alive(launcher_node), on_launcher, history=True)
        timer = threading.Timer(LAUNCHER_TOKEN_WAIT_S, never_seen)
        timer.daemon = True
        timer.start()
    token = session.liveliness().declare_token(keys.alive(node))
    log.info("ready: %s", keys.alive(node))
    return AliveHandle(token, watch, timer)


@dataclass
class LoopStats:
    """Timing of a periodic loop, for status messages and benchmarks."""

    cycles: int = 0
    overruns: int = 0  #: cycles whose work took longer than the period
    max_work_s: float = 0.0
    periods: list[float] = field(default_factory=list)  #: recent actual periods (s), bounded

    def record(self, period: float, work: float, budget: float) -> None:
        self.cycles += 1
        self.max_work_s = max(self.max_work_s, work)
        if work > budget:
            self.overruns += 1
        self.periods.append(period)
        if len(self.periods) > 4096:
            del self.periods[:2048]


def run_periodic(
    period_s: float,
    step: Callable[[float], None],
    stop: threading.Event,
    *,
    clock: Callable[[], float] = time.monotonic,
    stats: LoopStats | None = None,
) -> LoopStats:
    """Call ``step(now)`` every ``period_s`` on absolute deadlines (no drift) until ``stop`` is set.

    A step that overruns is not made up for with a burst: the next deadline skips ahead, since
    bunched-up control frames are worse than a missed one. Exceptions in ``step`` are logged and
    the loop goes on (a node must not die of one bad cycle).
    """
    stats = stats or LoopStats()
    next_t = clock()
    last = None
    errors = 0
    while not stop.is_set():
        now = clock()
        t0 = now
        try:
            step(now)
        except Exception:
            errors += 1
            if errors <= 5 or errors % 1000 == 0:
                log.exception("cycle failed (%d so far)", errors)
        work = clock() - t0
        stats.record(now - last if last is not None else period_s, work, period_s)
        last = now
        next_t += period_s
        late = clock() - next_t
        if late > 0:
            next_t += period_s * (int(late / period_s) + 1)
        stop.wait(max(0.0, next_t - clock()))
    return stats


def node_main(
    node: str,
    description: str,
    add_arguments: Callable[[argparse.ArgumentParser], None],
    run: Callable[[argparse.Namespace], int],
    argv: list[str] | None = None,
) -> int:
    """The ``python -m <node>`` entry of every node: flags, logging, and exit codes.

    A :class:`~bridge.errors.ConfigError` (bad input) becomes one log line and exit 2, another
    :class:`~bridge.errors.StackError` exit 1, Ctrl-C exit 130 — never a traceback.
    """
    from bridge.errors import ConfigError, StackError

    parser = argparse.ArgumentParser(prog=f"python -m {node}", description=description)
    add_arguments(parser)
    args = parser.parse_args(argv)
    setup_node_logging(node.rsplit(".", 1)[-1], args.verbose)
    if not guard_launcher():
        log.error("the launcher (pid %s) that started this node is gone; not starting", _launched_by)
        return 1
    try:
        return int(run(args) or 0)
    except KeyboardInterrupt:
        return 130
    except ConfigError as exc:
        log.error("%s", exc)
        return 2
    except StackError as exc:
        log.error("%s", exc)
        return 1
