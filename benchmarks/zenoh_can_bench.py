"""Benchmark of the zenoh-carried virtual CAN bus between two OS processes.

What it measures (both processes on the same host clock, router hosted in this process):

* **burst**: the sender pushes ``--frames`` frames as fast as ``send()`` goes; the receiver (a
  separate process started with ``subprocess``) checks that every frame arrived, in order, with
  intact data, and reports the sustained rate = frames / (last arrival - first send).
* **latency**: the sender paces frames at ``--rate`` Hz for ``--duration`` s; the receiver records
  ``arrival time.time() - frame timestamp`` (the wire timestamp is the sender's ``time.time()`` at
  send) and reports p50 / p99 / max.

The receiver reads through the public path (``bus.recv()`` on a ``ZenohCanBus``), so the figures
include decoding, the receive queue and python-can's filtering, i.e. what a stack node sees.

Run: ``.venv/bin/python benchmarks/zenoh_can_bench.py`` (``--help`` for the knobs, e.g.
``--express`` to compare with zenoh batching off, ``--handler fifo`` to compare a raw FifoChannel
subscriber with the bus's callback-fed queue).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import can

from bridge.can.zenoh_bus import ZenohCanBus, decode_frame
from bridge.net.session import PORT_ENV, host_router, open_session
from sim.calibration import calibrate

CHANNEL = "bench0"
FRAME_ID = 0x123
STOP_ID = 0x7FF
_PAYLOAD = struct.Struct("<II")  # index, index ^ 0xA5A5A5A5 (a data-integrity check)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _percentile(sorted_values: list[float], q: float) -> float:
    if not sorted_values:
        return float("nan")
    k = min(len(sorted_values) - 1, max(0, round(q / 100.0 * (len(sorted_values) - 1))))
    return sorted_values[k]


# -- receiver process ------------------------------------------------------------------------


def _receive_bus(args: argparse.Namespace) -> dict[str, Any]:
    """Receive through ZenohCanBus.recv() until the stop frame; check order and data."""
    arrivals: list[tuple[float, float, int]] = []  # (arrival, sender timestamp, index)
    errors = 0
    with ZenohCanBus(CHANNEL, express=args.express) as bus:
        print("READY", flush=True)
        expected = 0
        while True:
            msg = bus.recv(timeout=30.0)
            if msg is None:
                break
            now = time.time()
            if msg.arbitration_id == STOP_ID:
                break
            index, check = _PAYLOAD.unpack(msg.data)
            if index != expected or check != index ^ 0xA5A5A5A5:
                errors += 1
            expected = index + 1
            arrivals.append((now, msg.timestamp, index))
        stats = bus.stats.as_dict()
    return {"arrivals": arrivals, "errors": errors, "stats": stats}


def _receive_fifo(args: argparse.Namespace) -> dict[str, Any]:
    """Same measurement with a raw zenoh FifoChannel subscriber (for comparing handler types)."""
    import zenoh

    from bridge.net.topics import Keys, resolve_robot

    arrivals: list[tuple[float, float, int]] = []
    errors = 0
    with open_session() as session:
        key = Keys(resolve_robot()).can_frames(CHANNEL)
        sub = session.declare_subscriber(key, zenoh.handlers.FifoChannel(65536))
        print("READY", flush=True)
        expected = 0
        for sample in sub:
            now = time.time()
            msg = decode_frame(sample.payload.to_bytes()).message
            if msg.arbitration_id == STOP_ID:
                break
            index, check = _PAYLOAD.unpack(msg.data)
            if index != expected or check != index ^ 0xA5A5A5A5:
                errors += 1
            expected = index + 1
            arrivals.append((now, msg.timestamp, index))
        sub.undeclare()
    return {"arrivals": arrivals, "errors": errors, "stats": {}}


def receiver_main(args: argparse.Namespace) -> int:
    result = _receive_fifo(args) if args.handler == "fifo" else _receive_bus(args)
    arrivals = result.pop("arrivals")
    received = len(arrivals)
    out: dict[str, Any] = {"received": received, **result}
    if arrivals:
        out["first_sent"] = arrivals[0][1]
        out["last_arrival"] = arrivals[-1][0]
        lat = sorted((a - t) * 1e3 for a, t, _ in arrivals[args.warmup :])
        out["lat_ms"] = {
            "p50": _percentile(lat, 50),
            "p99": _percentile(lat, 99),
            "p999": _percentile(lat, 99.9),
            "max": lat[-1] if lat else float("nan"),
        }
        out["in_order"] = all(arrivals[i][2] == i for i in range(received))
    print("RESULT " + json.dumps(out), flush=True)
    return 0


# -- sender side (this process also hosts the router) ----------------------------------------


def _start_receiver(args: argparse.Namespace, port: int, warmup: int) -> subprocess.Popen[str]:
    env = {**os.environ, PORT_ENV: str(port)}
    env.pop("ZENOH_CONFIG", None)
    cmd = [
        sys.executable, str(Path(__file__).resolve()), "--role", "receiver",
        "--handler", args.handler, "--warmup", str(warmup),
        "--express" if args.express else "--no-express",
    ]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if line.strip() != "READY":
        proc.kill()
        raise RuntimeError(f"receiver did not start: {line!r}")
    return proc


def _finish_receiver(proc: subprocess.Popen[str]) -> dict[str, Any]:
    try:
        out, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    for line in out.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[len("RESULT ") :])
    raise RuntimeError(f"receiver gave no result (exit {proc.returncode})")


def _frame(i: int) -> can.Message:
    return can.Message(arbitration_id=FRAME_ID, is_extended_id=False, data=_PAYLOAD.pack(i, i ^ 0xA5A5A5A5))


def run_burst(args: argparse.Namespace, port: int) -> dict[str, Any]:
    proc = _start_receiver(args, port, warmup=0)
    try:
        with ZenohCanBus(CHANNEL, zenoh_port=port, express=args.express) as bus:
            if not bus.wait_for_peers(10):
                raise RuntimeError("receiver never subscribed")
            frames = [_frame(i) for i in range(args.frames)]
            t0 = time.perf_counter()
            for msg in frames:
                bus.send(msg)
            send_s = time.perf_counter() - t0
            bus.send(can.Message(arbitration_id=STOP_ID, is_extended_id=False))
            result = _finish_receiver(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    span = result["last_arrival"] - result["first_sent"] if result.get("received") else float("nan")
    result["send_rate"] = args.frames / send_s
    result["sustained_rate"] = result["received"] / span if span > 0 else float("nan")
    return result


def run_latency(args: argparse.Namespace, port: int) -> dict[str, Any]:
    warmup = int(args.rate * 0.2)
    proc = _start_receiver(args, port, warmup=warmup)
    n = int(args.rate * args.duration) + warmup
    try:
        with ZenohCanBus(CHANNEL, zenoh_port=port, express=args.express) as bus:
            if not bus.wait_for_peers(10):
                raise RuntimeError("receiver never subscribed")
            period = 1.0 / args.rate
            start = time.perf_counter() + 0.05
            late = 0
            for i in range(n):
                deadline = start + i * period
                delay = deadline - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                elif delay < -period:
                    late += 1
                bus.send(_frame(i))
            bus.send(can.Message(arbitration_id=STOP_ID, is_extended_id=False))
            result = _finish_receiver(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    result["sent"] = n
    result["sender_late"] = late
    return result


def main(argv: list[str] | None = None) -> int:
    print(calibrate(), flush=True)  # one line: how fast this machine is (sim.calibration)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--role", choices=["bench", "receiver"], default="bench", help=argparse.SUPPRESS)
    p.add_argument("--warmup", type=int, default=0, help=argparse.SUPPRESS)
    p.add_argument("--frames", type=int, default=50_000, help="frames in the burst test (default 50000)")
    p.add_argument("--rate", type=float, default=1000.0, help="paced rate of the latency test, Hz")
    p.add_argument("--duration", type=float, default=10.0, help="length of the latency test, s")
    p.add_argument("--express", action=argparse.BooleanOptionalAction, default=False,
                   help="zenoh express flag on the publishers (default off, like the bus)")
    p.add_argument("--handler", choices=["bus", "fifo"], default="bus",
                   help="receiver: ZenohCanBus.recv() (default) or a raw zenoh FifoChannel")
    p.add_argument("--only", choices=["burst", "latency"], help="run one test only")
    args = p.parse_args(argv)
    if args.role == "receiver":
        return receiver_main(args)

    port = _free_port()
    os.environ[PORT_ENV] = str(port)
    os.environ.pop("ZENOH_CONFIG", None)
    print(f"zenoh CAN bench: router tcp/127.0.0.1:{port} in this process, receiver in a subprocess; "
          f"express={args.express}, receiver={args.handler}, {os.cpu_count()} CPUs")
    ok = True
    with host_router(port):
        if args.only in (None, "burst"):
            r = run_burst(args, port)
            lost = args.frames - r["received"]
            ok &= lost == 0 and r["errors"] == 0 and r.get("in_order", False)
            print(f"burst   : {r['received']}/{args.frames} frames received, lost {lost}, "
                  f"order/data errors {r['errors']}, in order {r.get('in_order')}")
            print(f"          sustained {r['sustained_rate']:,.0f} frames/s end to end "
                  f"(sender send() loop {r['send_rate']:,.0f} frames/s)")
            if r.get("stats"):
                print(f"          receiver stats {r['stats']}")
        if args.only in (None, "latency"):
            r = run_latency(args, port)
            lat = r.get("lat_ms", {})
            lost = r["sent"] - r["received"]
            ok &= lost == 0 and r["errors"] == 0
            print(f"latency : {r['received']}/{r['sent']} frames at {args.rate:.0f} Hz "
                  f"for {args.duration:.0f} s, lost {lost}, sender late {r['sender_late']}")
            print(f"          one-way p50 {lat.get('p50', float('nan')):.3f} ms, "
                  f"p99 {lat.get('p99', float('nan')):.3f} ms, p99.9 {lat.get('p999', float('nan')):.3f} ms, "
                  f"max {lat.get('max', float('nan')):.3f} ms")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
