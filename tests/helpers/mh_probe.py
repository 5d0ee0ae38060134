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
- ``inject --rate HZ``: any rate (0: as fast as ``send()`` goes), for flood tests.
- ``latency``: twist → first ``WHEEL_CMD_FL`` frame that reflects it, ``--samples`` times: the
  wheels are held at standstill (zero twists until the frames show zero speed), then one step
  twist of ±``--vx`` is put; one line ``{"i", "ms", "tx_ms"}`` per sample: ``ms`` from just
  before ``put`` to this process receiving the frame, ``tx_ms`` to the frame's own stamp (the
  VCU's wall clock at send: meaningful when both hosts share a clock, as namespaces do); None
  when no frame reflected the twist within 2 s. Used by benchmarks/multihost_bench.py.
"""

from __future__ import annotations

import argparse
import json
import math
import random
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
    """Put frames with ``--mark-id`` on the zenoh CAN bus at ``--rate`` Hz (as whatever role this is)."""
    import can

    from bridge.can.zenoh_bus import ZenohCanBus

    bus = ZenohCanBus(channel="vcan0", robot=args.robot)
    period = 1.0 / args.rate if args.rate > 0 else 0.0
    sent = 0
    try:
        t0 = time.monotonic()
        while (now := time.monotonic()) - t0 < args.seconds:
            bus.send(can.Message(arbitration_id=args.mark_id, data=bytes(8), is_extended_id=False))
            sent += 1
            if period:
                # paced on the start time, so a slow send() does not lower the rate
                time.sleep(max(0.0, t0 + sent * period - now))
        elapsed = time.monotonic() - t0
    finally:
        bus.shutdown()
    _emit(sent=sent, seconds=round(elapsed, 3))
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
    """Twist → first WHEEL_CMD_FL frame whose speed reflects it, repeated; one line per sample (ms)."""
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
    # "sign": the step being waited for; "t"/"stamp": when its first frame arrived / was sent;
    # "still": monotonic time since which every FL frame showed zero speed (None: moving)
    state: dict[str, Any] = {"still": None}
    stop = threading.Event()
    rng = random.Random(args.seed)
    bus = ZenohCanBus(channel="vcan0", robot=args.robot)

    def reader() -> None:
        while not stop.is_set():
            msg = bus.recv(0.1)
            if msg is None or msg.arbitration_id != fl:
                continue
            t_rx = time.time()
            speed = float(codec.decode(msg).signals["WHEEL_SPEED"])
            with lock:
                if abs(speed) < 1e-6:
                    if state["still"] is None:
                        state["still"] = time.monotonic()
                else:
                    state["still"] = None
                if "sign" in state and "t" not in state and speed * state["sign"] > 0.005:
                    state["t"], state["stamp"] = t_rx, float(msg.timestamp)

    def standstill_for(seconds: float) -> bool:
        with lock:
            since = state["still"]
        return since is not None and time.monotonic() - since >= seconds

    th = threading.Thread(target=reader, daemon=True)
    th.start()
    try:
        with open_session() as s:
            for i in range(args.samples):
                sign = 1.0 if i % 2 == 0 else -1.0
                # zero twists (inside the VCU's 0.3 s watchdog) until the frames show standstill
                t_hold = time.monotonic()
                while time.monotonic() - t_hold < args.hold_max:
                    s.put(keys.body_twist, out.make(vx=0.0, vy=0.0, wz=0.0))
                    time.sleep(0.05)
                    if time.monotonic() - t_hold >= args.hold_min and standstill_for(0.2):
                        break
                # a random phase against the VCU's 20 ms cycle (the hold loop's 50 ms period is
                # a multiple of it: without this every step would land at the same cycle phase)
                time.sleep(rng.uniform(0.0, 0.05))
                with lock:
                    for k in ("t", "stamp"):
                        state.pop(k, None)
                    state["sign"] = sign
                t_send = time.time()
                s.put(keys.body_twist, out.make(vx=args.vx * sign, vy=0.0, wz=0.0))
                deadline = time.monotonic() + 2.0
                got: tuple[float, float] | None = None
                while time.monotonic() < deadline:
                    with lock:
                        if "t" in state:
                            got = (state["t"], state["stamp"])
                    if got is not None:
                        break
                    time.sleep(0.001)
                with lock:
                    state.pop("sign", None)
                if got is None:
                    _emit(i=i, ms=None, tx_ms=None)
                else:
                    _emit(i=i, ms=round(1000 * (got[0] - t_send), 3), tx_ms=round(1000 * (got[1] - t_send), 3))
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
    p.add_argument("--seed", type=int, default=0, help="latency: seed of the random step phase")
    p.add_argument("--rate", type=float, default=50.0, help="inject: frames per second (0: as fast as possible)")
    p.add_argument("--hold-min", type=float, default=0.5, help="latency: least zero-twist time between steps (s)")
    p.add_argument("--hold-max", type=float, default=3.0, help="latency: most zero-twist time between steps (s)")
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
