"""Safety under faults, measured: the figures of README's safety section (issue 10).

Runs the real process set (``caws launch --only vcu,sim --can zenoh:vcan0``, own port and state
dir, via :class:`sim.stack_probe.LaunchedStack`) and breaks it on purpose, then prints:

* **fuzz**: random and hostile twists through the VCU core in lockstep, every frame checked by the
  independent :class:`sim.bus_check.LimitChecker` (count and violations);
* **commander loss**: streaming 1 m/s, then silence: time from the last twist to every WHEEL_CMD
  at zero speed, and whether the steering was held;
* **restart**: E-stop latched through a kill -9 of the VCU (max commanded speed after the
  restart), first-frame angle error against the measured angles after a kill mid-crab;
* **spoofer**: time from the first synchronised spoofed WHEEL_CMD_FL to VCU_STATUS FAULT;
* **cycle under stress**: WHEEL_CMD_FL period p50/p99/max (sender timestamps = the VCU's send
  times, and this process's receive times) and the share of VCU_STATUS frames in FAULT, quiet,
  under a 10,000 frames/s flood of a foreign ID, and under CPU load (two busy loops plus a new
  Python process every 0.5 s);
* a one-line machine calibration, so figures from two machines can be compared.

The planner under load (latency, RSS) is ``benchmarks/planner_load_bench.py``; the 10 MB payload
is ``benchmarks/payload_bench.py``. ``--all`` runs them after this one.

Usage: ``.venv/bin/python benchmarks/faults_bench.py [--seconds 10] [--only fuzz,loss,restart,spoof,stress] [--all]``
"""

from __future__ import annotations

import argparse
import math
import os
import random
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from sim.calibration import calibrate

ROOT = Path(__file__).resolve().parents[1]
FLOOD_SRC = r"""
import sys, time, can
from bridge.can.bus import open_bus
bus = open_bus("zenoh:vcan0", robot=sys.argv[1], zenoh_port=int(sys.argv[2]), close_timeout=0)
rate, until = float(sys.argv[3]), time.monotonic() + float(sys.argv[4])
msg = can.Message(arbitration_id=0x7AB, data=bytes(8), is_extended_id=False)
n, t0 = 0, time.monotonic()
while time.monotonic() < until:
    bus.send(msg); n += 1
    ahead = n / rate - (time.monotonic() - t0)
    if ahead > 0.001: time.sleep(ahead)
print(n / (time.monotonic() - t0), flush=True)
bus.shutdown()
"""


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else math.nan




# ---- fuzz (lockstep) -----------------------------------------------------------------------------


def bench_fuzz(n: int = 30_000) -> None:
    import logging

    from bridge.model.vehicle import load_vehicle
    from sim.bus_check import LimitChecker
    from vcu.core import DEFAULT_PERIOD_S, CommandInput, FeedbackInput, TwistCommand, VcuConfig, VcuCore

    logging.getLogger("vcu").setLevel(logging.ERROR)  # rejections are the point here, not news
    rng = random.Random(7)
    hostile = [math.nan, math.inf, -math.inf, 1e300, -1e300, 0.0, 40.0, -40.0]
    core = VcuCore(load_vehicle("baggage_carrier"), VcuConfig(startup_feedback_wait_s=0.0), start_t=0.0)
    checker = LimitChecker("baggage_carrier")
    t = 0.0
    t0 = time.perf_counter()
    for i in range(n):
        t += DEFAULT_PERIOD_S if rng.random() < 0.9 else rng.uniform(0.0, 0.05)
        if rng.random() < 0.2:
            vx, vy, wz = (rng.choice(hostile) for _ in range(3))
        else:
            vx, vy, wz = rng.uniform(-4, 4), rng.uniform(-4, 4), rng.uniform(-2, 2)
        twist = TwistCommand(vx, vy, wz, t, rng.random() < 0.1)
        out = core.step(CommandInput(twists=(twist,)), FeedbackInput(), t, cyclic=i % 7 != 3)
        for m in out.frames:
            checker.add(m)
    report = checker.report()
    print(f"fuzz: {n} twists (20 % non-finite/absurd, 10 % align, jittered steps) in {time.perf_counter() - t0:.1f} s, "
          f"{sum(report.frames.values())} wheel frames checked, violations: {len(report.violations)}")


# ---- real processes ------------------------------------------------------------------------------


def _stack(robot: str, state: Path, extra: tuple[str, ...] = ("--restart", "on-failure")):
    from sim.stack_probe import LaunchedStack

    st = LaunchedStack(free_port(), robot, state, extra=extra)
    st.wait_ready()
    return st


def _speeds(st, name: str = "WHEEL_CMD_FL", since: float = -1e18) -> list[tuple[float, float]]:
    return [(abs(float(s["WHEEL_SPEED"])), t) for s, t, _m in st.decoded(name, since)]


def bench_loss(state: Path) -> None:
    from sim.stack_probe import poll

    with _stack("bench_loss", state) as st:
        times, held = [], []
        for _ in range(3):
            st.twist = (1.0, 0.3, 0.1)
            poll(lambda: max((v for v, _ in _speeds(st, since=time.monotonic() - 0.3)), default=0) > 0.9, 60, "1 m/s")
            angle0 = float(st.decoded("WHEEL_CMD_FL")[-1][0]["STEER_ANGLE"])
            st.twist = None
            t_last = time.monotonic()  # the streamer sends at 10 Hz: the last twist left within 0.1 s before
            zero = poll(lambda t_last=t_last: next((t for v, t in _speeds(st, since=t_last) if v == 0.0), None),
                        10, "zero")
            times.append(zero - t_last)
            angles = [float(s["STEER_ANGLE"]) for s, _t, _m in st.decoded("WHEEL_CMD_FL", t_last)]
            held.append(max(abs(a - angle0) for a in angles))
            time.sleep(1.0)
        print(f"commander loss: wheels at zero {min(times):.2f}–{max(times):.2f} s after the last twist "
              f"(3 runs, from 1 m/s; watchdog 0.3 s + ramp at 2.5 m/s²), steering moved ≤ {max(held):.2f}°")


def bench_restart(state: Path) -> None:
    from bridge.can.codec import WHEEL_CMD, WHEEL_FB, WHEELS
    from sim.stack_probe import poll

    with _stack("bench_latch", state) as st:
        st.twist = (1.0, 0.0, 0.0)
        poll(lambda: max((v for v, _ in _speeds(st, since=time.monotonic() - 0.5)), default=0) > 0.9, 60, "1 m/s")
        st.publish_estop(True)
        poll(lambda: (st.status() or {}).get("mode") == "ESTOP", 20, "ESTOP")
        time.sleep(1.0)
        _new, t_kill = st.restart_vcu()
        poll(lambda: len(st.decoded("WHEEL_CMD_FL", t_kill + 0.1)) >= 150, 90, "3 s of frames")
        first = st.decoded("WHEEL_CMD_FL", t_kill + 0.1)[0][1]
        vmax = max(v for w in WHEELS for v, _ in _speeds(st, WHEEL_CMD[w], t_kill + 0.1))
        print(f"restart with the E-stop latched: first frame of the new VCU {first - t_kill:.2f} s after the kill, "
              f"max commanded speed over the next 3 s {vmax:.3f} m/s (twists at 1 m/s streamed throughout), "
              f"mode {(st.status() or {}).get('mode')}")
    with _stack("bench_crab", state) as st:
        st.twist = (1.0, 0.6, 0.25)
        time.sleep(4.0)
        _new, t_kill = st.restart_vcu()
        poll(lambda: all(st.decoded(WHEEL_CMD[w], t_kill + 0.1) for w in WHEELS), 90, "frames")
        errs = []
        for w in WHEELS:
            first, t_first, _m = st.decoded(WHEEL_CMD[w], t_kill + 0.1)[0]
            fb = [s for s, t, _m in st.decoded(WHEEL_FB[w], t_kill - 1.0) if t <= t_first]
            errs.append(abs(float(first["STEER_ANGLE"]) - float(fb[-1]["STEER_ANGLE"])))
        print(f"restart mid-crab: first frames of the new VCU within {max(errs):.2f}° of the measured angles "
              f"(4 wheels), at zero speed")


def _spoof_once(state: Path, k: int) -> float:
    """Seconds from the first synchronised spoofed WHEEL_CMD_FL to VCU_STATUS FAULT_FOREIGN_CMD."""
    from bridge.can.bus import open_bus
    from bridge.can.codec import WHEEL_CMD
    from sim.stack_probe import poll

    with _stack(f"bench_spoof{k}", state) as st:
        st.twist = (1.0, 0.3, 0.1)
        poll(lambda: max((v for v, _ in _speeds(st, since=time.monotonic() - 0.5)), default=0) > 0.5, 60, "drive")
        bus = open_bus("zenoh:vcan0", robot=st.robot, zenoh_port=st.port)
        fl = st.codec.message_id(WHEEL_CMD["FL"])
        first: list[float] = []
        stop = threading.Event()

        def spoof() -> None:
            while not stop.is_set():
                msg = bus.recv(0.1)
                if msg is None or msg.arbitration_id != fl:
                    continue
                fake = {"STEER_ANGLE": 75.0, "WHEEL_SPEED": 2.5, "ENABLE": 1}
                bus.send(st.codec.encode(WHEEL_CMD["FL"], fake, counter=((msg.data[6] & 15) + 1) & 15))
                if not first:
                    first.append(time.monotonic())

        def faulted() -> float | None:
            if not first:
                return None
            return next((t for s, t, _m in st.decoded("VCU_STATUS", first[0]) if s["FAULT_FOREIGN_CMD"] == 1), None)

        th = threading.Thread(target=spoof, daemon=True)
        th.start()
        try:
            return poll(faulted, 10, "fault") - first[0]
        finally:
            stop.set()
            th.join(2)
            bus.shutdown()


def bench_spoof(state: Path) -> None:
    results = [_spoof_once(state, k) for k in range(3)]
    print(f"synchronised spoofer on WHEEL_CMD_FL: VCU_STATUS FAULT_FOREIGN_CMD "
          f"{min(results) * 1000:.0f}–{max(results) * 1000:.0f} ms after the first spoofed frame (3 runs)")


def _periods(st, since: float) -> tuple[list[float], list[float], float]:
    got = st.decoded("WHEEL_CMD_FL", since)
    tx = [m.timestamp for _s, _t, m in got]
    rx = [t for _s, t, _m in got]
    status = [s for s, _t, _m in st.decoded("VCU_STATUS", since)]
    fault = sum(1 for s in status if s["MODE"] in ("FAULT", 4)) / max(1, len(status))
    return list(np.diff(tx) * 1000), list(np.diff(rx) * 1000), fault


def bench_stress(state: Path, seconds: float) -> None:
    def line(name: str, st, since: float) -> None:
        tx, rx, fault = _periods(st, since)
        print(f"  {name:<34} period (ms) send p50 {pct(tx, 50):5.1f} p99 {pct(tx, 99):6.1f} "
              f"max {max(tx, default=0):6.1f}"
              f" | receive p99 {pct(rx, 99):6.1f} max {max(rx, default=0):6.1f} | FAULT {fault * 100:.1f} % of "
              f"VCU_STATUS, {len(tx) + 1} frames")

    print(f"cycle under stress ({seconds:g} s each, streaming 1 m/s):")
    with _stack("bench_stress", state, extra=()) as st:
        st.twist = (1.0, 0.2, 0.1)
        time.sleep(3.0)
        t0 = time.monotonic()
        time.sleep(seconds)
        line("quiet", st, t0)
        flood = subprocess.Popen([sys.executable, "-c", FLOOD_SRC, st.robot, str(st.port), "10000", str(seconds)],
                                 stdout=subprocess.PIPE, text=True, cwd=ROOT)
        try:
            t0 = time.monotonic()
            out, _ = flood.communicate(timeout=seconds + 60)
            line(f"flood {float(out.strip() or 0):,.0f} frames/s of 0x7AB", st, t0)
        finally:
            if flood.poll() is None:
                flood.kill()
        hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
        try:
            t0 = time.monotonic()
            until = t0 + seconds
            while time.monotonic() < until:
                subprocess.run([sys.executable, "-c", "import numpy, can, zenoh"], check=False)
                time.sleep(0.5)
            line("2 busy loops + a process every 0.5 s", st, t0)
        finally:
            for h in hogs:
                h.kill()
                h.wait()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="length of each stress window (s)")
    parser.add_argument("--only", default="fuzz,loss,restart,spoof,stress")
    parser.add_argument("--all", action="store_true", help="then run planner_load_bench.py and payload_bench.py")
    args = parser.parse_args(argv)
    print(f"host: {os.uname().sysname} {os.uname().machine}, {os.cpu_count()} cores, Python {sys.version.split()[0]}")
    print(calibrate())
    parts = set(args.only.split(","))
    with tempfile.TemporaryDirectory(prefix="caws-faults-bench-") as tmp:
        state = Path(tmp)
        if "fuzz" in parts:
            bench_fuzz()
        if "loss" in parts:
            bench_loss(state)
        if "restart" in parts:
            bench_restart(state)
        if "spoof" in parts:
            bench_spoof(state)
        if "stress" in parts:
            bench_stress(state, args.seconds)
    if args.all:
        for script in ("planner_load_bench.py", "payload_bench.py"):
            print(f"== {script}", flush=True)
            subprocess.run([sys.executable, str(ROOT / "benchmarks" / script)], check=False)
    return 0


if __name__ == "__main__":
    sys.exit(main())
