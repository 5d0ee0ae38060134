"""``caws status``: live view of the VCU status and of which nodes are alive."""

from __future__ import annotations

import argparse
import sys
import threading
import time
from typing import Any

HELP = "live view of VCU status and node liveliness (Ctrl-C to quit)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robot", default=None, help="robot name (default $CAWS_ROBOT or robot0)")
    parser.add_argument("--zenoh-port", type=int, default=None, help="router port (default 7447)")
    parser.add_argument("--once", action="store_true", help="print one snapshot after --timeout and exit")
    parser.add_argument("--timeout", type=float, default=1.5, help="seconds to collect for --once")


def format_status(alive: set[str], vcu: dict[str, Any] | None, follower: dict[str, Any] | None) -> str:
    """One block of text describing the stack (pure, testable)."""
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
    if follower is not None:
        lines.append(
            f"follower: {follower['state']}, progress {100 * follower['progress']:.0f} %, "
            f"error {follower.get('tracking_error_m') or 0:.3f} m"
        )
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from bridge.messages import Inbox
    from bridge.node import stop_event
    from bridge.topics import Keys, resolve_robot
    from bridge.zenoh_session import open_session

    keys = Keys(resolve_robot(args.robot))
    lock = threading.Lock()
    alive: set[str] = set()
    latest: dict[str, dict[str, Any] | None] = {"vcu": None, "follower": None}
    boxes = {"vcu": Inbox("caws.vcu_status/1", keys.vcu_status),
             "follower": Inbox("caws.follower_status/1", keys.follower_status)}

    def on_alive(sample: Any) -> None:
        node = str(sample.key_expr).rsplit("/", 1)[-1]
        with lock:
            (alive.add if str(sample.kind).endswith("PUT") else alive.discard)(node)

    def handler(which: str) -> Any:
        def on_sample(sample: Any) -> None:
            msg = boxes[which].decode_sample(sample)
            if msg is not None:
                with lock:
                    latest[which] = msg
        return on_sample

    stop = stop_event()
    with open_session(args.zenoh_port) as session:
        subs = [
            session.liveliness().declare_subscriber(keys.alive_all, on_alive, history=True),
            session.declare_subscriber(keys.vcu_status, handler("vcu")),
            session.declare_subscriber(keys.follower_status, handler("follower")),
        ]
        if args.once:
            stop.wait(args.timeout)
            with lock:
                print(format_status(set(alive), latest["vcu"], latest["follower"]))
        else:
            tty = sys.stdout.isatty()
            while not stop.is_set():
                with lock:
                    text = format_status(set(alive), latest["vcu"], latest["follower"])
                if tty:
                    sys.stdout.write("\x1b[H\x1b[J")
                print(time.strftime("%H:%M:%S ") + text, flush=True)
                stop.wait(0.5)
        for s in subs:
            s.undeclare()
    return 0
