"""``caws twist VX VY WZ [--for SECONDS] [--align]``: drive the robot by hand through the VCU
(or, with ``--align``, only point its wheels as that twist needs)."""

from __future__ import annotations

import argparse
import math
import sys
import time

from bridge.errors import ConfigError

HELP = "publish a body twist (m/s, m/s, rad/s, body frame) at 10 Hz, then zero"


def _finite(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not finite")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("vx", type=_finite, help="forward speed, m/s")
    parser.add_argument("vy", type=_finite, help="leftward speed, m/s")
    parser.add_argument("wz", type=_finite, help="yaw rate, rad/s (counter-clockwise +)")
    parser.add_argument("--for", dest="duration", type=_finite, default=2.0, metavar="SECONDS",
                        help="how long to drive before sending zero (default 2 s)")
    parser.add_argument("--align", action="store_true",
                        help="steer only: turn the wheels to this twist's angles at zero wheel speed")
    parser.add_argument("--rate", type=_finite, default=10.0, help="publish rate in Hz (default 10)")
    parser.add_argument("--robot", default=None, help="robot name (default $CAWS_ROBOT or robot0)")
    parser.add_argument("--zenoh-port", type=int, default=None, help="router port (default 7447)")


def run(args: argparse.Namespace) -> int:
    from bridge.model.messages import Outbox
    from bridge.net.session import flush_to_router, open_session
    from bridge.net.topics import Keys, resolve_robot
    from bridge.shell.node import stop_event

    if args.duration < 0 or args.rate <= 0:
        raise ConfigError("--for must be >= 0 and --rate > 0")
    keys = Keys(resolve_robot(args.robot))
    out = Outbox("caws.body_twist/1")
    stop = stop_event()
    period = 1.0 / args.rate
    with open_session(args.zenoh_port) as session:
        pub = session.declare_publisher(keys.body_twist)
        # Validate once before driving: an out-of-range twist is refused here, not by the VCU.
        extra = {"align": True} if args.align else {}
        out.make(vx=args.vx, vy=args.vy, wz=args.wz, **extra)
        out.seq = 0
        end = time.monotonic() + args.duration
        next_t = time.monotonic()
        sent = 0
        while not stop.is_set() and time.monotonic() < end:
            pub.put(out.make(vx=args.vx, vy=args.vy, wz=args.wz, **extra))
            sent += 1
            next_t += period
            stop.wait(max(0.0, next_t - time.monotonic()))
        for _ in range(3):  # zero, a few times: one lost sample must not leave the robot moving
            pub.put(out.make(vx=0.0, vy=0.0, wz=0.0))  # (after --align: the VCU holds the angles)
            time.sleep(period)
        flush_to_router(session, 2.0)  # the final zeros must leave before the session closes
        pub.undeclare()
    what = "align commands" if args.align else "commands"
    print(f"caws twist: sent {sent} {what} on {keys.body_twist}, then zero", file=sys.stderr)
    return 0
