"""VCU benchmark: command-to-frame latency, cycle jitter, CPU of the VCU process, core step time.

Runs the real ``python -m vcu`` process on the zenoh virtual bus (router hosted here), once on the
fixed 20 ms cycle (the default, DESIGN §5) and once with ``--event-frames``, and prints:

* **latency**: from publishing a *changed* twist (wall clock just before ``put``) to the first
  ``WHEEL_CMD_FL`` frame whose speed moved toward it — "tx" uses the frame's timestamp (the VCU's
  wall clock at send), "rx" the time this process received it (adds the bus transport);
* **cycle jitter**: |period − 20 ms| of consecutive ``VCU_STATUS`` frames (always cyclic), from the
  VCU's send timestamps;
* **CPU**: utime + stime of the VCU process from ``/proc/<pid>/stat`` over the latency run (twists
  at 20 Hz) and over an idle window, as % of one core;
* **core**: µs per :meth:`VcuCore.step` in lockstep (no I/O), steady and random commands.

Usage: ``.venv/bin/python benchmarks/vcu_bench.py [--samples 100] [--only fixed|event] [--realtime]``.
This is a script: it prints its figures.
"""

from __future__ import annotations

import argparse
import itertools
import math
import os
import random
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from bridge.can.codec import VCU_STATUS, cycle_time_s
from sim.calibration import calibrate

ROBOT = "bench"
VCU_PERIOD_S = cycle_time_s(VCU_STATUS)  #: the DBC's cycle of the VCU's frames (20 ms)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def pct(values: list[float], q: float) -> float:
    if not values:
        return math.nan
    s = sorted(values)
    return s[min(len(s) - 1, max(0, math.ceil(q / 100.0 * len(s)) - 1))]


def cpu_seconds(pid: int) -> float:
    """utime + stime of ``pid`` in seconds (fields 14 and 15 of /proc/<pid>/stat)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class Frames:
    """Receives every frame on the bus: (message, receive wall time)."""

    def __init__(self, bus: Any) -> None:
        self.bus = bus
        self.items: list[tuple[Any, float]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._cond = threading.Condition(self._lock)
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(0.1)
            except Exception:
                return
            if msg is not None:
                t = time.time()
                with self._cond:
                    self.items.append((msg, t))
                    self._cond.notify_all()

    def wait_for(self, pred: Any, start: int, timeout: float) -> tuple[Any, float] | None:
        deadline = time.monotonic() + timeout
        with self._cond:
            i = start
            while True:
                while i < len(self.items):
                    if pred(self.items[i][0]):
                        return self.items[i]
                    i += 1
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)

    def __len__(self) -> int:
        with self._lock:
            return len(self.items)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)


def run_mode(router: Any, port: int, event_frames: bool, samples: int, realtime: bool = False) -> dict[str, Any]:
    from bridge.can.bus import open_bus
    from bridge.can.codec import CanCodec
    from bridge.model.messages import Outbox
    from bridge.net.topics import Keys

    keys = Keys(ROBOT)
    codec = CanCodec()
    fl_id, status_id = codec.message_id("WHEEL_CMD_FL"), codec.message_id("VCU_STATUS")
    alive = threading.Event()
    sub = router.liveliness().declare_subscriber(
        keys.alive("vcu"), lambda s: alive.set() if str(s.kind).endswith("PUT") else None, history=True
    )
    argv = [sys.executable, "-m", "vcu", "--can", "zenoh:vcan0", "--zenoh-port", str(port), "--robot", ROBOT,
            "--no-feedback"] + (["--event-frames"] if event_frames else []) + (["--realtime"] if realtime else [])
    proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    bus = open_bus("zenoh:vcan0", robot=ROBOT, zenoh_port=port)
    frames = Frames(bus)
    out = Outbox("caws.body_twist/1")
    pub = router.declare_publisher(keys.body_twist)
    try:
        if not alive.wait(60):
            raise RuntimeError("the VCU did not come up")
        # idle CPU (INIT, no commands)
        time.sleep(1.0)
        c0, w0 = cpu_seconds(proc.pid), time.monotonic()
        time.sleep(5.0)
        idle_cpu = 100.0 * (cpu_seconds(proc.pid) - c0) / (time.monotonic() - w0)
        # get moving at 0.5 m/s
        target = 0.5
        for _ in range(20):
            pub.put(out.make(vx=target, vy=0.0, wz=0.0))
            time.sleep(0.05)
        rng = random.Random(1)
        lat_tx: list[float] = []
        lat_rx: list[float] = []
        c0, w0 = cpu_seconds(proc.pid), time.monotonic()
        for _ in range(samples):
            time.sleep(rng.uniform(0.0, VCU_PERIOD_S))  # random phase against the VCU cycle
            prev = target
            target = 0.6 if prev == 0.5 else 0.5
            start = len(frames)
            t_pub = time.time()
            pub.put(out.make(vx=target, vy=0.0, wz=0.0))
            want_sign = 1.0 if target > prev else -1.0

            def moved(m: Any, prev: float = prev, sign: float = want_sign) -> bool:
                if m.arbitration_id != fl_id:
                    return False
                speed = float(codec.decode(m)["WHEEL_SPEED"])
                return (speed - prev) * sign > 1e-9

            got = frames.wait_for(moved, start, 1.0)
            if got is not None:
                msg, t_rx = got
                lat_tx.append(msg.timestamp - t_pub)
                lat_rx.append(t_rx - t_pub)
            for _ in range(3):  # keep the command fresh while it settles (20 Hz)
                time.sleep(0.05)
                pub.put(out.make(vx=target, vy=0.0, wz=0.0))
        busy_cpu = 100.0 * (cpu_seconds(proc.pid) - c0) / (time.monotonic() - w0)
        with frames._lock:
            stamps = [m.timestamp for m, _ in frames.items if m.arbitration_id == status_id]
            rx_stamps = [t for m, t in frames.items if m.arbitration_id == status_id]
        periods = [b - a for a, b in itertools.pairwise(stamps)]
        rx_periods = [b - a for a, b in itertools.pairwise(rx_stamps)]
        return {
            "mode": ("event frames" if event_frames else "fixed cycle") + (", --realtime" if realtime else ""),
            "lat_tx": lat_tx,
            "lat_rx": lat_rx,
            "missed": samples - len(lat_tx),
            "jitter": [abs(p - VCU_PERIOD_S) for p in periods],
            "rx_jitter": [abs(p - VCU_PERIOD_S) for p in rx_periods],
            "mean_period": statistics.fmean(periods) if periods else math.nan,
            "idle_cpu": idle_cpu,
            "busy_cpu": busy_cpu,
        }
    finally:
        frames.stop()
        bus.shutdown()
        pub.undeclare()
        sub.undeclare()
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10)


BASELINE = """
import threading, time
c = threading.Condition()
late, nxt = [], time.monotonic()
for _ in range(250):
    nxt += 0.02
    with c:
        while (now := time.monotonic()) < nxt:
            c.wait(nxt - now)
    late.append(time.monotonic() - nxt)
print(" ".join(repr(x) for x in late))
"""


def host_wakeup_lateness() -> list[float]:
    """Lateness of a bare Python 50 Hz loop in its own process: the floor of any Python cycle here."""
    out = subprocess.run([sys.executable, "-c", BASELINE], capture_output=True, text=True, timeout=60, check=True)
    return [float(x) for x in out.stdout.split()]


def core_step_times() -> tuple[float, float]:
    """Median µs per lockstep step: steady twist, and random twists every step."""
    from bridge.model.vehicle import load_vehicle
    from vcu.core import CommandInput, TwistCommand, VcuCore

    def run(twist_of: Any, n: int = 3000) -> float:
        core = VcuCore(load_vehicle("baggage_carrier"))
        times = []
        for k in range(n):
            t = k * VCU_PERIOD_S
            cmd = CommandInput(twists=(TwistCommand(*twist_of(k), t),))
            t0 = time.perf_counter()
            core.step(cmd, None, t)
            times.append(time.perf_counter() - t0)
        return statistics.median(times) * 1e6

    rng = random.Random(2)
    steady = run(lambda k: (1.0, 0.2, 0.3))
    rand = run(lambda k: (rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(-1.5, 1.5)))
    return steady, rand


def main(argv: list[str] | None = None) -> int:
    print(calibrate(), flush=True)  # one line: how fast this machine is (sim.calibration)
    import logging

    logging.basicConfig(level=logging.WARNING)
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--samples", type=int, default=100, help="latency samples per mode (default 100)")
    parser.add_argument("--only", choices=["fixed", "event"], default=None)
    parser.add_argument("--realtime", action="store_true",
                        help="also run each mode with the VCU's --realtime (SCHED_FIFO), if permitted")
    args = parser.parse_args(argv)

    from bridge.net.session import host_router

    steady, rand = core_step_times()
    print(f"core step (lockstep, no I/O): median {steady:.0f} µs steady twist, {rand:.0f} µs random twists")
    base = host_wakeup_lateness()
    print(f"host baseline: bare Python 50 Hz loop wakes late by p50 {pct(base, 50) * 1e3:.2f} ms, "
          f"p99 {pct(base, 99) * 1e3:.2f} ms, max {max(base) * 1e3:.2f} ms (load average "
          f"{os.getloadavg()[0]:.2f})")
    port = free_port()
    os.environ["CAWS_ZENOH_PORT"] = str(port)
    modes = [False, True] if args.only is None else [args.only == "event"]
    runs = [(m, False) for m in modes] + ([(m, True) for m in modes] if args.realtime else [])
    with host_router(port) as router:
        for event_frames, realtime in runs:
            r = run_mode(router, port, event_frames, args.samples, realtime)
            ms = 1e3
            print(f"\n== {r['mode']} ({args.samples} changed twists, {os.cpu_count()} cores)")
            print(f"  latency tx  p50 {pct(r['lat_tx'], 50) * ms:6.2f} ms  p99 {pct(r['lat_tx'], 99) * ms:6.2f} ms  "
                  f"max {max(r['lat_tx'], default=math.nan) * ms:6.2f} ms  (missed {r['missed']})")
            print(f"  latency rx  p50 {pct(r['lat_rx'], 50) * ms:6.2f} ms  p99 {pct(r['lat_rx'], 99) * ms:6.2f} ms  "
                  f"max {max(r['lat_rx'], default=math.nan) * ms:6.2f} ms")
            print(f"  cycle jitter (VCU_STATUS, send stamps) p50 {pct(r['jitter'], 50) * ms:5.2f} ms  "
                  f"p99 {pct(r['jitter'], 99) * ms:5.2f} ms  max {max(r['jitter'], default=math.nan) * ms:5.2f} ms  "
                  f"mean period {r['mean_period'] * ms:.3f} ms  ({len(r['jitter'])} periods)")
            print(f"  cycle jitter (receive times)           p50 {pct(r['rx_jitter'], 50) * ms:5.2f} ms  "
                  f"p99 {pct(r['rx_jitter'], 99) * ms:5.2f} ms")
            print(f"  VCU CPU: {r['busy_cpu']:.1f} % of one core with twists at 20 Hz, {r['idle_cpu']:.1f} % idle")
    return 0


if __name__ == "__main__":
    sys.exit(main())
