"""Large payloads on ``cmd/body_twist`` against a real ``caws launch --only vcu,sim`` (issue 10, item 7).

Runs the launch on its own loopback port (zenoh virtual CAN bus), records the receive times of
``WHEEL_CMD_FL`` frames from the zenoh bus, and prints the largest frame gap and the frame period
percentiles in three phases: quiet, one 10 MB JSON array, 1 MB arrays at 8 Hz. Figures are this
machine's, under whatever load it has: a benchmark prints, it does not assert.

    .venv/bin/python benchmarks/payload_bench.py [--seconds 10]
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import threading
import time
from typing import Any

import numpy as np

from sim.calibration import calibrate


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _stats(times: list[float]) -> str:
    if len(times) < 3:
        return f"{len(times)} frames (too few)"
    periods = np.diff(np.asarray(times)) * 1000.0
    return (f"{len(times)} frames, period p50 {np.percentile(periods, 50):.1f} ms, "
            f"p99 {np.percentile(periods, 99):.1f} ms, largest gap {periods.max():.1f} ms")


def run(seconds: float) -> dict[str, list[float]]:
    from bridge.can.bus import open_bus
    from bridge.can.codec import CanCodec
    from bridge.net.session import open_session
    from bridge.net.topics import Keys

    port = _free_port()
    env = dict(os.environ)
    env.pop("ZENOH_CONFIG", None)
    launch = subprocess.Popen(
        [sys.executable, "-m", "bridge.cli", "launch", "--can", "zenoh:vcan0", "--zenoh-port", str(port),
         "--only", "vcu,sim"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True, env=env,
    )
    phases: dict[str, list[float]] = {"quiet": [], "10MB once": [], "1MB at 8 Hz": []}
    try:
        assert launch.stdout is not None
        deadline = time.monotonic() + 120
        for line in launch.stdout:
            if "caws launch: ready" in line or time.monotonic() > deadline:
                break
        threading.Thread(target=lambda: [None for _ in launch.stdout], daemon=True).start()  # type: ignore[union-attr]
        keys = Keys("robot0")
        fl = CanCodec().message_id("WHEEL_CMD_FL")
        current: list[Any] = [phases["quiet"]]
        stop = threading.Event()
        with open_session(port) as session:
            bus = open_bus("zenoh:vcan0", zenoh_port=port, robot="robot0")

            def recv() -> None:
                while not stop.is_set():
                    msg = bus.recv(timeout=0.2)
                    if msg is not None and msg.arbitration_id == fl:
                        current[0].append(time.monotonic())

            t = threading.Thread(target=recv, daemon=True)
            t.start()
            time.sleep(seconds)
            big = b"[" + b"0," * (5 * 1024 * 1024) + b"0]"
            current[0] = phases["10MB once"]
            session.put(keys.body_twist, big)
            time.sleep(seconds)
            mb = b"[" + b"0," * (512 * 1024) + b"0]"
            current[0] = phases["1MB at 8 Hz"]
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                session.put(keys.body_twist, mb)
                time.sleep(1.0 / 8)
            time.sleep(0.5)
            stop.set()
            t.join(timeout=5)
            bus.shutdown()
    finally:
        os.killpg(launch.pid, signal.SIGINT)
        try:
            launch.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(launch.pid, signal.SIGKILL)
            launch.wait()
    return phases


def main() -> None:
    print(calibrate(), flush=True)  # one line: how fast this machine is (sim.calibration)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="length of each phase")
    args = parser.parse_args()
    for name, times in run(args.seconds).items():
        print(f"{name:>12}: {_stats(times)}")


if __name__ == "__main__":
    main()
