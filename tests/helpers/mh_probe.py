"""A probe process for the multi-host tests, run inside a network-namespace host.

``python -m tests.helpers.mh_probe MODE ...`` with the identity of ``CAWS_TLS_DIR`` /
``CAWS_TLS_ROLE`` (or none) and the router port of ``CAWS_ZENOH_PORT``. Every mode prints JSON
lines on stdout, so the test (in the machine's namespace) reads what happened inside:

- ``frames``: watch the zenoh CAN bus of ``--robot``; every 0.2 s one line
  ``{"t": s, "n": WHEEL_CMD frames, "max_speed": m/s, "marked": frames with --mark-id}``.
- ``inject``: put frames with ``--mark-id`` on the zenoh CAN bus at 50 Hz for ``--seconds``.
- ``twist VX VY WZ``: publish body twists at 10 Hz until stopped; one line per 10 sent.
- ``estop-clear`` / ``estop``: publish 10 E-stop clears (on the clear key) or engages.
- ``join [--connect EP]``: try to open a session (``--connect``: a client of that endpoint
  directly) and subscribe to ``caws/**``, then publish one twist; ``{"open": bool, "seen": n}``.
- ``latency``: see benchmarks/multihost_bench.py.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import threading
import time
from typing import Any


def _emit(**fields: Any) -> None:
    print(json.dumps(fields), flush=True)


def _frames(args: argparse.Namespace) -> int:
    from bridge.can.codec import CanCodec
    from bridge.can.zenoh_bus import ZenohCanBus

    codec = CanCodec()
    ids = {codec.message_id(f"WHEEL_CMD_{w}") for w in ("FL", "FR", "RL", "RR")}
    bus = ZenohCanBus(channel="vcan0", robot=args.robot)
    t0 = time.monotonic()
    try:
        while time.monotonic() - t0 < args.seconds:
            end = time.monotonic() + 0.2
            n, top, marked = 0, 0.0, 0
            while (left := end - time.monotonic()) > 0:
                msg = bus.recv(left)
                if msg is None:
                    continue
                if msg.arbitration_id == args.mark_id:
                    marked += 1
                elif msg.arbitration_id in ids:
                    n += 1
                    top = max(top, abs(float(codec.decode(msg).signals["WHEEL_SPEED"])))
            _emit(t=round(time.monotonic() - t0, 3), n=n, max_speed=top, marked=marked)
    finally:
        bus.shutdown()
    return 0


def _inject(args: argparse.Namespace) -> int:
    """Put frames with ``--mark-id`` on the zenoh CAN bus at 50 Hz (as whatever role this is)."""
    import can

    from bridge.can.zenoh_bus import ZenohCanBus

    bus = ZenohCanBus(channel="vcan0", robot=args.robot)
    sent = 0
    try:
        t0 = time.monotonic()
        while time.monotonic() - t0 < args.seconds:
            bus.send(can.Message(arbitration_id=args.mark_id, data=bytes(8), is_extended_id=False))
            sent += 1
            time.sleep(0.02)
    finally:
        bus.shutdown()
    _emit(sent=sent)
    return 0


def _twist(args: argparse.Namespace) -> int:
    from bridge.model.messages import Outbox
    from bridge.net.session import open_session
    from bridge.net.topics import Keys

    keys = Keys(args.robot)
    out = Outbox("caws.body_twist/1")
    sent = 0
    with open_session() as s:
        t0 = time.monotonic()
        while time.monotonic() - t0 < args.seconds:
            s.put(keys.body_twist, out.make(vx=args.vx, vy=args.vy, wz=args.wz))
            sent += 1
            if sent % 10 == 0:
                _emit(sent=sent)
            time.sleep(0.1)
    return 0


def _estop(args: argparse.Namespace, clear: bool) -> int:
    from bridge.model.messages import Outbox
    from bridge.net.session import flush_to_router, open_session
    from bridge.net.topics import Keys

    keys = Keys(args.robot)
    out = Outbox("caws.estop/1")
    with open_session() as s:
        for _ in range(10):
            key = keys.estop_clear if clear and not args.on_estop_key else keys.estop
            s.put(key, out.make(engage=not clear, source="mh_probe"))
            time.sleep(0.1)
        flush_to_router(s, 3.0)
    _emit(sent=10)
    return 0


def _join(args: argparse.Namespace) -> int:
    import zenoh

    from bridge.net.session import client_config, open_session
    from bridge.net.topics import Keys

    seen = []
    try:
        if args.connect:
            cfg = client_config()
            cfg.insert_json5("connect/endpoints", json.dumps([args.connect]))
            s = zenoh.open(cfg)
        else:
            s = open_session()
    except Exception as exc:
        _emit(open=False, error=str(exc).splitlines()[0][:200])
        return 0
    with s:
        sub = s.declare_subscriber("caws/**", lambda sample: seen.append(str(sample.key_expr)))
        s.put(Keys(args.robot).body_twist, b"{}")
        time.sleep(args.seconds)
        sub.undeclare()
    _emit(open=True, seen=len(seen))
    return 0


def _latency(args: argparse.Namespace) -> int:
    """Twist → first WHEEL_CMD frame whose speed reflects it, repeated; one line per sample (ms)."""
    from bridge.can.codec import CanCodec
    from bridge.can.zenoh_bus import ZenohCanBus
    from bridge.model.messages import Outbox
    from bridge.net.session import open_session
    from bridge.net.topics import Keys

    keys = Keys(args.robot)
    codec = CanCodec()
    fl = codec.message_id("WHEEL_CMD_FL")
    out = Outbox("caws.body_twist/1")
    lock = threading.Lock()
    waiting: dict[str, Any] = {}

    bus = ZenohCanBus(channel="vcan0", robot=args.robot)

    def reader() -> None:
        while not stop.is_set():
            msg = bus.recv(0.1)
            if msg is None or msg.arbitration_id != fl:
                continue
            speed = float(codec.decode(msg).signals["WHEEL_SPEED"])
            with lock:
                if "sign" in waiting and "t" not in waiting and speed * waiting["sign"] > 0.005:
                    waiting["t"] = time.perf_counter()

    stop = threading.Event()
    th = threading.Thread(target=reader, daemon=True)
    th.start()
    try:
        with open_session() as s:
            for i in range(args.samples):
                sign = 1.0 if i % 2 == 0 else -1.0
                # hold zero until the wheel frames show standstill, then step
                t_end = time.monotonic() + 3.0
                while time.monotonic() < t_end:
                    s.put(keys.body_twist, out.make(vx=0.0, vy=0.0, wz=0.0))
                    time.sleep(0.05)
                with lock:
                    waiting.clear()
                    waiting["sign"] = sign
                t_send = time.perf_counter()
                s.put(keys.body_twist, out.make(vx=0.3 * sign, vy=0.0, wz=0.0))
                deadline = time.monotonic() + 2.0
                got = None
                while time.monotonic() < deadline:
                    with lock:
                        got = waiting.get("t")
                    if got is not None:
                        break
                    time.sleep(0.001)
                _emit(i=i, ms=None if got is None else round(1000 * (got - t_send), 3))
    finally:
        stop.set()
        th.join(1.0)
        bus.shutdown()
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="mh_probe")
    p.add_argument("mode", choices=("frames", "inject", "twist", "estop", "estop-clear", "join", "latency"))
    p.add_argument("--mark-id", type=lambda t: int(t, 0), default=0x7AB,
                   help="CAN id that `inject` sends and `frames` counts as marked")
    p.add_argument("--robot", default="robot0")
    p.add_argument("--seconds", type=float, default=math.inf)
    p.add_argument("--vx", type=float, default=0.3)
    p.add_argument("--vy", type=float, default=0.0)
    p.add_argument("--wz", type=float, default=0.0)
    p.add_argument("--connect", default=None)
    p.add_argument("--samples", type=int, default=20)
    p.add_argument("--on-estop-key", action="store_true",
                   help="estop-clear: put the clear on cmd/estop (which a --secure-estop VCU refuses)")
    args = p.parse_args(argv)
    if args.mode == "join" and math.isinf(args.seconds):
        args.seconds = 2.0
    try:
        if args.mode == "frames":
            return _frames(args)
        if args.mode == "inject":
            return _inject(args)
        if args.mode == "twist":
            return _twist(args)
        if args.mode in ("estop", "estop-clear"):
            return _estop(args, args.mode == "estop-clear")
        if args.mode == "join":
            return _join(args)
        return _latency(args)
    except KeyboardInterrupt:
        return 0
    except Exception as exc:  # one line for the test's log
        print(f"mh_probe: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
