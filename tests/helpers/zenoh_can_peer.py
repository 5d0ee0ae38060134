"""Child-process peer on the zenoh virtual CAN bus, for tests that need two real OS processes.

Run as ``python tests/helpers/zenoh_can_peer.py send|recv ...`` with ``CAWS_ZENOH_PORT`` naming the
test's router, or ``router --port P`` to host a router that a test can kill and restart. Protocol on stdout:
``READY`` once the bus is open (a sender additionally waits
until a receiver is subscribed), then one ``RESULT {json}`` line at the end. Diagnostics go to
stderr. Exit status 0 on success.

Frame payloads (8 bytes) are ``index (u32 LE) | check (u32 LE)`` with ``check = f(tag, index)``,
so the receiver can verify order per sender and data integrity without any shared state.
"""

from __future__ import annotations

import argparse
import json
import struct
import sys
import time

import can

from bridge.can.zenoh_bus import ZenohCanBus

PAYLOAD = struct.Struct("<II")


def check_word(tag: int, index: int) -> int:
    """A per-(tag, index) 32-bit word that a corrupted or misrouted frame would not reproduce."""
    return ((index * 2654435761) ^ (tag * 0x9E3779B9) ^ 0x5A5A5A5A) & 0xFFFFFFFF


def frame(tag: int, index: int, arbitration_id: int, extended: bool = False) -> can.Message:
    return can.Message(
        arbitration_id=arbitration_id,
        is_extended_id=extended,
        data=PAYLOAD.pack(index, check_word(tag, index)),
    )


def send(args: argparse.Namespace) -> dict[str, object]:
    kwargs = {} if args.close_timeout is None else {"close_timeout": args.close_timeout}
    with ZenohCanBus(args.channel, **kwargs) as bus:
        if not bus.wait_for_peers(args.wait):
            raise SystemExit("no receiver subscribed")
        print("READY", flush=True)
        for i in range(args.count):
            bus.send(frame(args.tag, i, args.id, args.extended))
        return {"sent": args.count, "stats": bus.stats.as_dict()}


def recv(args: argparse.Namespace) -> dict[str, object]:
    received = 0
    out_of_order = 0
    bad_data = 0
    bad_id = 0
    last_ts = 0.0
    ts_backwards = 0
    with ZenohCanBus(args.channel) as bus:
        print("READY", flush=True)
        deadline = time.monotonic() + args.wait
        while received < args.count and time.monotonic() < deadline:
            msg = bus.recv(timeout=0.5)
            if msg is None:
                continue
            index, check = PAYLOAD.unpack(msg.data)
            if index != received:
                out_of_order += 1
            if check != check_word(args.tag, index):
                bad_data += 1
            if msg.arbitration_id != args.id:
                bad_id += 1
            if msg.timestamp < last_ts:
                ts_backwards += 1
            last_ts = msg.timestamp
            received += 1
        return {
            "received": received,
            "out_of_order": out_of_order,
            "bad_data": bad_data,
            "bad_id": bad_id,
            "ts_backwards": ts_backwards,
            "stats": bus.stats.as_dict(),
        }


def router(args: argparse.Namespace) -> int:
    """Host the stack's router until SIGTERM, then close it (zenoh sessions must be closed)."""
    import signal
    import threading

    from bridge.net.session import host_router

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with host_router(args.port):
        print("READY", flush=True)
        while not stop.wait(0.1):
            pass
    return 0


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("mode", choices=["send", "recv", "router"])
    p.add_argument("--port", type=int, default=None, help="router mode: port to listen on")
    p.add_argument("--channel", default="vcan0")
    p.add_argument("--count", type=int, default=0)
    p.add_argument("--tag", type=int, default=1)
    p.add_argument("--id", type=lambda s: int(s, 0), default=0x123)
    p.add_argument("--extended", action="store_true")
    p.add_argument("--wait", type=float, default=60.0, help="seconds to wait for peers / frames")
    p.add_argument("--close-timeout", type=float, default=None, help="send mode: the bus's close_timeout")
    args = p.parse_args()
    if args.mode == "router":
        return router(args)
    result = send(args) if args.mode == "send" else recv(args)
    print("RESULT " + json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
