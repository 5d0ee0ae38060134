"""``caws estop [--clear]``: engage (latched) or clear the VCU's emergency stop."""

from __future__ import annotations

import argparse
import sys
import time
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import zenoh

HELP = "engage the VCU's E-stop (latched), or clear it with --clear"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--clear", action="store_true", help="clear a latched E-stop")
    parser.add_argument("--robot", default=None, help="robot name (default $CAWS_ROBOT or robot0)")
    parser.add_argument("--zenoh-port", type=int, default=None, help="router port (default 7447)")
    parser.add_argument("--wait", type=float, default=3.0,
                        help="seconds to wait for the VCU status to confirm (0: don't wait)")


def run(args: argparse.Namespace) -> int:
    from bridge.model.messages import Inbox, Outbox
    from bridge.net.session import flush_to_router, open_session
    from bridge.net.topics import Keys, resolve_robot

    keys = Keys(resolve_robot(args.robot))
    engage = not args.clear
    out = Outbox("caws.estop/1")
    inbox = Inbox("caws.vcu_status/1", keys.vcu_status)
    modes: list[str] = []

    def on_status(sample: zenoh.Sample) -> None:
        msg = inbox.decode_sample(sample)
        if msg is not None:
            modes.append(msg["mode"])

    with open_session(args.zenoh_port) as session:
        sub = session.declare_subscriber(keys.vcu_status, on_status)
        deadline = time.monotonic() + max(args.wait, 0.0)
        confirmed = False
        while True:
            # Repeated until confirmed: a single sample may be lost before the VCU subscribed.
            # a clear goes on its own key: with access control on, only the operator may put there
            session.put(keys.estop if engage else keys.estop_clear, out.make(engage=engage, source="caws estop"))
            time.sleep(0.1)
            if modes and ((modes[-1] == "ESTOP") == engage):
                confirmed = True
                break
            if time.monotonic() >= deadline:
                break
        flush_to_router(session, 2.0)  # the last request must leave before the session closes
        sub.undeclare()
    what = "engaged" if engage else "cleared"
    if args.wait <= 0:
        print(f"caws estop: {what} (sent)", file=sys.stderr)
        return 0
    if confirmed:
        print(f"caws estop: {what}; VCU mode {modes[-1]}", file=sys.stderr)
        return 0
    seen = modes[-1] if modes else "no VCU status received"
    print(f"caws estop: sent, but not confirmed within {args.wait:g} s ({seen})", file=sys.stderr)
    return 1
