"""Shared shell of every node process: common flags, signals, the periodic loop, liveliness.

A node's ``__main__`` parses its flags with :func:`add_common_arguments`, opens its zenoh session
with :func:`bridge.zenoh_session.open_session`, does its set-up, then declares its liveliness token
``caws/<robot>/alive/<node>`` (:func:`declare_alive`) — the launcher treats the token as "ready".
SIGINT and SIGTERM set a stop event (:func:`stop_event`) so the node leaves its loop, closes its
bus and session, and exits 0.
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

from bridge.topics import Keys, resolve_robot
from bridge.zenoh_session import PORT_ENV, resolve_port

log = logging.getLogger(__name__)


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
    logging.basicConfig(level=level, format=f"%(levelname).1s {node}: %(message)s")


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


def declare_alive(session: Any, keys: Keys, node: str) -> Any:
    """Declare the node's liveliness token; keep the returned object alive while the node runs."""
    token = session.liveliness().declare_token(keys.alive(node))
    log.info("ready: %s", keys.alive(node))
    return token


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
