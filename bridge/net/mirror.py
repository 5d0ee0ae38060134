"""The CAN ⇄ zenoh mirror (``python -m bridge``, ``caws bridge``).

Mirrors a real CAN bus (SocketCAN vcan0 by default) onto ``caws/<robot>/can/<channel>/frames``
in the zenoh virtual bus's wire format, so remote python-can tools (``-i zenoh -c vcan0``) see the
robot's bus; optionally publishes each frame's decoded signals as JSON on
``caws/<robot>/can/<channel>/signals/<MESSAGE>`` (schema ``caws.can_signals/1``).

Writing from zenoh onto the CAN bus is off by default. With ``--allow-write NAME[,NAME…]`` only
frames whose ID belongs to one of those DBC messages are written; anything else (other messages,
unknown IDs) is refused and counted. A remote tool can never command the wheels by accident.
"""

from __future__ import annotations

import argparse
import logging
import threading
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import can

from bridge.can.codec import CanCodec
from bridge.errors import CodecError, ConfigError

HELP = "mirror a CAN bus onto zenoh (read-only unless --allow-write lists DBC messages)"
log = logging.getLogger("bridge.net.mirror")


@dataclass
class MirrorCore:
    """Pure decisions of the mirror: what to forward, what to decode, what to refuse."""

    codec: CanCodec
    allow_write: frozenset[str] = frozenset()
    decode: bool = False
    counters: Counter[str] = field(default_factory=Counter)

    def __post_init__(self) -> None:
        unknown = sorted(n for n in self.allow_write if n not in self.codec.message_names)
        if unknown:
            raise ConfigError(
                f"--allow-write: {', '.join(unknown)} not in the DBC; messages: "
                f"{', '.join(self.codec.message_names)}"
            )
        self._allowed_ids = frozenset(self.codec.message_id(n) for n in self.allow_write)

    def from_can(self, msg: can.Message) -> tuple[str, dict[str, Any]] | None:
        """Count a frame seen on CAN; with decoding on, return (message name, signals)."""
        self.counters["can_rx"] += 1
        if not self.decode or msg.is_error_frame or msg.is_remote_frame:
            return None
        try:
            frame = self.codec.decode(msg)
        except CodecError:
            self.counters["decode_errors"] += 1
            return None
        return frame.name, dict(frame.signals)

    def may_write(self, msg: can.Message) -> bool:
        """True when a frame arriving from zenoh may be written to the CAN bus."""
        ok = (
            not msg.is_error_frame
            and not msg.is_extended_id
            and msg.arbitration_id in self._allowed_ids
        )
        self.counters["zenoh_written" if ok else "zenoh_refused"] += 1
        return ok


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from bridge.shell.node import add_common_arguments

    add_common_arguments(parser)
    parser.add_argument("--channel", default=None,
                        help="zenoh channel name to mirror onto (default: the source bus's channel)")
    parser.add_argument("--decode", action="store_true", help="also publish decoded signals as JSON")
    parser.add_argument("--allow-write", default="", metavar="NAMES",
                        help="comma-separated DBC messages that zenoh may write onto CAN (default: none)")


def _forward(src: can.BusABC, dst: can.BusABC, stop: threading.Event, on_frame: Any, what: str) -> None:
    errors = 0
    while not stop.is_set():
        try:
            msg = src.recv(timeout=0.2)
        except can.CanError as exc:
            errors += 1
            if errors <= 5:
                log.warning("%s: receive failed: %s", what, exc)
            continue
        if msg is None or not on_frame(msg):
            continue
        try:
            dst.send(msg)
        except can.CanError as exc:
            errors += 1
            if errors <= 5 or errors % 1000 == 0:
                log.warning("%s: send failed (%d so far): %s", what, errors, exc)


def run(args: argparse.Namespace) -> int:
    from bridge.can.bus import open_bus, parse_bus_spec
    from bridge.model.messages import Outbox
    from bridge.net.session import open_session
    from bridge.shell.node import apply_common, declare_alive, setup_node_logging, stop_event

    setup_node_logging("bridge", args.verbose)
    keys = apply_common(args)
    spec = parse_bus_spec(args.can or "socketcan:vcan0")
    channel = args.channel or spec.channel
    if spec.interface == "zenoh" and channel == spec.channel:
        raise ConfigError(
            f"--can {spec}: mirroring a zenoh bus onto itself would loop; give --channel OTHER"
        )
    allow = frozenset(n.strip() for n in args.allow_write.split(",") if n.strip())
    core = MirrorCore(CanCodec(), allow, args.decode)
    stop = stop_event()
    with open_bus(str(spec)) as source, open_session() as session:
        zbus = open_bus(f"zenoh:{channel}", robot=keys.robot)
        outboxes: dict[str, Outbox] = {}

        def on_can(msg: can.Message) -> bool:
            decoded = core.from_can(msg)
            if decoded is not None:
                name, signals = decoded
                box = outboxes.setdefault(name, Outbox("caws.can_signals/1"))
                session.put(keys.can_signals(channel, name), box.make(message=name, signals=signals))
            return True

        threads = [
            threading.Thread(target=_forward, args=(source, zbus, stop, on_can, "can→zenoh"), daemon=True),
            threading.Thread(target=_forward, args=(zbus, source, stop, core.may_write, "zenoh→can"), daemon=True),
        ]
        for t in threads:
            t.start()
        token = declare_alive(session, keys, "bridge")
        log.info("mirroring %s onto %s (write: %s)", spec, keys.can_frames(channel),
                 ", ".join(sorted(allow)) or "off")
        stop.wait()
        for t in threads:
            t.join(timeout=2.0)
        token.undeclare()
        zbus.shutdown()
        log.info("stopped; %s", dict(core.counters))
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m bridge``."""
    from bridge.shell.node import node_main

    return node_main("bridge", HELP, add_arguments, run, argv)

