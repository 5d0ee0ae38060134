"""``caws status``: live view of the VCU status and of which nodes are alive; readiness for scripts.

Across hosts it also shows what each host's router denied (``acl <host>: denied N (...)``, from
``caws/<robot>/net/acl/<host>``, see :mod:`bridge.net.acl`).

``--once`` prints one snapshot; ``--wait [S]`` waits (default 60 s) until the needed nodes are
alive and reporting, then prints it. Both exit :data:`EXIT_OK` (0) when every node of ``--need``
(default ``vcu``) is ready and :data:`EXIT_NOT_READY` (3) when one is not (also when no router is
reachable), with one line on stderr naming what is missing; bad input is 2. "Ready" is the node's
liveliness token, and for the nodes that stream their state the stream too: the VCU its status
(``vcu/status``), the sim its pose (``state/pose``), each received within :data:`FRESH_S`.
So ``caws launch ... & caws status --wait 120 --need vcu,sim,planner,follower && caws goal ...``
starts driving only once the stack can.
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from typing import Any

HELP = "live view of VCU status and node liveliness (Ctrl-C to quit); --once/--wait for scripts"

EXIT_OK = 0
EXIT_NOT_READY = 3
#: s, a reporting node's latest message must be this recent to count as reporting
FRESH_S = 2.0
#: s, default of a bare ``--wait``
DEFAULT_WAIT_S = 60.0
#: node → the stream (besides its liveliness token) that shows it works
STREAMS = {"vcu": "status on vcu/status", "sim": "pose on state/pose"}
#: node names ``--need`` accepts (the launcher's nodes and the launcher itself)
KNOWN_NODES = ("sim", "vcu", "planner", "follower", "bridge", "launcher")


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"{text!r}: give a number of seconds >= 0")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robot", default=None, help="robot name (default $CAWS_ROBOT or robot0)")
    parser.add_argument("--zenoh-port", type=int, default=None, help="router port (default 7447)")
    parser.add_argument("--once", action="store_true",
                        help=f"print one snapshot after --timeout and exit ({EXIT_NOT_READY} when a --need node "
                             f"is not ready)")
    parser.add_argument("--wait", type=_seconds, nargs="?", const=DEFAULT_WAIT_S, default=None, metavar="S",
                        help=f"wait up to S s (default {DEFAULT_WAIT_S:g}) until the --need nodes are alive and "
                             f"reporting, print a snapshot, exit 0 (else {EXIT_NOT_READY})")
    parser.add_argument("--need", default="vcu", metavar="NODES",
                        help=f"comma-separated nodes that must be ready for exit 0 (default vcu; "
                             f"known: {', '.join(KNOWN_NODES)})")
    parser.add_argument("--timeout", type=_seconds, default=1.5, help="seconds to collect for --once")


def parse_need(text: str) -> tuple[str, ...]:
    """``"vcu,sim"`` → ``("vcu", "sim")``.

    :raises ConfigError: an unknown node name (with the known ones).
    """
    from bridge.errors import ConfigError

    names = tuple(dict.fromkeys(n.strip() for n in text.split(",") if n.strip()))
    for n in names:
        if n not in KNOWN_NODES:
            raise ConfigError(f"--need: unknown node {n!r}; nodes: {', '.join(KNOWN_NODES)}")
    return names


def not_ready(need: tuple[str, ...], alive: set[str], reported: dict[str, float], now: float) -> list[str]:
    """What keeps each needed node from being ready, one phrase per node (empty: all ready). Pure.

    :param reported: node → monotonic time of its latest streamed message (vcu status, sim pose).
    """
    out = []
    for n in need:
        if n not in alive:
            out.append(f"{n} (no liveliness token)")
        elif n in STREAMS and now - reported.get(n, -math.inf) > FRESH_S:
            out.append(f"{n} (alive, but no {STREAMS[n]} within {FRESH_S:g} s)")
    return out


def format_status(alive: set[str], vcu: dict[str, Any] | None, follower: dict[str, Any] | None,
                  pose: dict[str, Any] | None = None, denials: dict[str, dict[str, Any]] | None = None) -> str:
    """One block of text describing the stack (pure, testable).

    :param denials: host → that host's router's access-control denial counts
        (``caws.acl_denials/1``: ``denied``, ``by`` "subject message key" → n).
    """
    lines = [f"nodes alive: {', '.join(sorted(alive)) if alive else '(none)'}"]
    if vcu is None:
        lines.append("vcu: no status received")
    else:
        active = [k for k, v in vcu.get("limits", {}).items() if v]
        faults = [k for k, v in vcu.get("faults", {}).items() if v]
        age = vcu.get("cmd_age_s")
        lines.append(
            f"vcu: mode {vcu['mode']}, command age {'-' if age is None else f'{age:.2f} s'}, "
            f"limits [{', '.join(active) or 'none'}], faults [{', '.join(faults) or 'none'}]"
        )
        counters = {k: v for k, v in vcu.get("counters", {}).items() if v}
        if counters:
            lines.append("     counters " + ", ".join(f"{k}={v}" for k, v in sorted(counters.items())))
        for w in vcu.get("wheels", []) or []:
            if isinstance(w, dict) and {"name", "steer", "speed"} <= w.keys():
                lines.append(f"     {w['name']}: steer {w['steer']:+.4f} rad, speed {w['speed']:+.3f} m/s")
    if pose is not None:
        lines.append(f"sim: pose ({pose['x']:.3f} m, {pose['y']:.3f} m, {pose['yaw']:.3f} rad), "
                     f"speed {math.hypot(pose['vx'], pose['vy']):.2f} m/s")
    if follower is not None:
        lines.append(
            f"follower: {follower['state']}, progress {100 * follower['progress']:.0f} %, "
            f"error {follower.get('tracking_error_m') or 0:.3f} m"
        )
    for host, d in sorted((denials or {}).items()):
        by = d.get("by") or {}
        top = sorted(by.items(), key=lambda kv: -kv[1])[:3]
        detail = "; ".join(f"{what} ×{n}" for what, n in top)
        lines.append(f"acl {host}: denied {d.get('denied', 0)}" + (f" ({detail})" if detail else ""))
    return "\n".join(lines)


#: bytes, the largest denial-count payload read (it lists at most a few hundred kinds)
MAX_DENIALS_BYTES = 64 * 1024


def decode_denials(raw: bytes) -> dict[str, Any] | None:
    """A ``caws.acl_denials/1`` payload, or None when it is not one (bad input is dropped). Pure."""
    import json

    if len(raw) > MAX_DENIALS_BYTES:
        return None
    try:
        msg = json.loads(raw)
    except ValueError:
        return None
    if not isinstance(msg, dict) or msg.get("schema") != "caws.acl_denials/1":
        return None
    if not isinstance(msg.get("denied"), int) or not isinstance(msg.get("by"), dict) \
            or not isinstance(msg.get("host"), str):
        return None
    return msg


class _View:
    """What the subscriptions have seen (zenoh threads write, the main thread reads)."""

    def __init__(self, keys: Any) -> None:
        from bridge.model.messages import Inbox

        self.lock = threading.Lock()
        self.alive: set[str] = set()
        self.latest: dict[str, dict[str, Any] | None] = {"vcu": None, "follower": None, "sim": None}
        self.reported: dict[str, float] = {}
        self.denials: dict[str, dict[str, Any]] = {}
        self.boxes = {"vcu": Inbox("caws.vcu_status/1", keys.vcu_status),
                      "follower": Inbox("caws.follower_status/1", keys.follower_status),
                      "sim": Inbox("caws.pose/1", keys.pose)}

    def on_alive(self, sample: Any) -> None:
        node = str(sample.key_expr).rsplit("/", 1)[-1]
        with self.lock:
            (self.alive.add if str(sample.kind).endswith("PUT") else self.alive.discard)(node)

    def on_denials(self, sample: Any) -> None:
        msg = decode_denials(bytes(sample.payload.to_bytes()))
        if msg is not None:
            with self.lock:
                self.denials[msg["host"]] = msg

    def handler(self, which: str) -> Any:
        def on_sample(sample: Any) -> None:
            msg = self.boxes[which].decode_sample(sample)
            if msg is not None:
                with self.lock:
                    self.latest[which] = msg
                    self.reported[which] = time.monotonic()
        return on_sample

    def text(self) -> str:
        with self.lock:
            return format_status(set(self.alive), self.latest["vcu"], self.latest["follower"], self.latest["sim"],
                                 dict(self.denials))

    def missing(self, need: tuple[str, ...]) -> list[str]:
        with self.lock:
            return not_ready(need, set(self.alive), dict(self.reported), time.monotonic())

    def declare(self, session: Any, keys: Any) -> list[Any]:
        return [
            session.liveliness().declare_subscriber(keys.alive_all, self.on_alive, history=True),
            session.declare_subscriber(keys.vcu_status, self.handler("vcu")),
            session.declare_subscriber(keys.follower_status, self.handler("follower")),
            session.declare_subscriber(keys.pose, self.handler("sim")),
            session.declare_subscriber(keys.acl_denials_all, self.on_denials),
        ]


def _open_until(port: int | None, deadline: float, stop: threading.Event) -> tuple[Any, str]:
    """A session, retried until ``deadline`` (a stack being launched has no router yet); else the reason."""
    from bridge.errors import ConfigError
    from bridge.net.session import open_session

    while True:
        try:
            return open_session(port), ""
        except ConfigError as exc:
            if time.monotonic() >= deadline or stop.is_set():
                return None, str(exc)
        stop.wait(0.5)


def _snapshot(args: argparse.Namespace, keys: Any, need: tuple[str, ...], stop: threading.Event) -> int:
    """``--once`` / ``--wait``: one snapshot and the readiness exit code."""
    waiting = args.wait is not None
    t0 = time.monotonic()
    deadline = t0 + (args.wait if waiting else 0.0)
    session, why = _open_until(args.zenoh_port, deadline, stop)
    if session is None:
        print(f"caws status: not ready: {why}", file=sys.stderr)
        return EXIT_NOT_READY
    view = _View(keys)
    with session:
        subs = view.declare(session, keys)
        if waiting:
            # at least one collection window, so the snapshot shows the streams, not just the tokens
            floor = time.monotonic() + min(args.timeout, max(deadline - time.monotonic(), 0.0))
            while not stop.is_set():
                now = time.monotonic()
                if now >= floor and not view.missing(need):
                    break
                if now >= deadline and now >= floor:
                    break
                stop.wait(0.1)
        else:
            stop.wait(args.timeout)
        print(view.text(), flush=True)
        missing = view.missing(need)
        for s in subs:
            s.undeclare()
    if missing:
        after = f" after {time.monotonic() - t0:.1f} s" if waiting else ""
        print(f"caws status: not ready{after}: {', '.join(missing)}", file=sys.stderr)
        return EXIT_NOT_READY
    if waiting:
        print(f"caws status: ready after {time.monotonic() - t0:.1f} s: {', '.join(need) or '(nothing needed)'}",
              file=sys.stderr)
    return EXIT_OK


def run(args: argparse.Namespace) -> int:
    from bridge.net.session import open_session
    from bridge.net.topics import Keys, resolve_robot
    from bridge.shell.node import stop_event

    keys = Keys(resolve_robot(args.robot))
    need = parse_need(args.need)
    stop = stop_event()
    if args.once or args.wait is not None:
        return _snapshot(args, keys, need, stop)
    view = _View(keys)
    with open_session(args.zenoh_port) as session:
        subs = view.declare(session, keys)
        tty = sys.stdout.isatty()
        while not stop.is_set():
            text = view.text()
            if tty:
                sys.stdout.write("\x1b[H\x1b[J")
            print(time.strftime("%H:%M:%S ") + text, flush=True)
            stop.wait(0.5)
        for s in subs:
            s.undeclare()
    return EXIT_OK
