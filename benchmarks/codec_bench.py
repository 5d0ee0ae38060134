"""Codec throughput: encode, decode and receive-check per frame (µs) on this machine.

Run: ``python benchmarks/codec_bench.py``
"""

from __future__ import annotations

import time

from bridge.can.codec import WHEEL_FB, WHEELS, CanCodec, FrameReceiver
from sim.calibration import calibrate

FB = {"STEER_ANGLE": 12.34, "WHEEL_SPEED": -1.234, "FAULT": 0}


def main(n: int = 20_000) -> None:
    print(calibrate(), flush=True)  # one line: how fast this machine is (sim.calibration)
    codec = CanCodec()
    t0 = time.perf_counter()
    msgs = [codec.encode(WHEEL_FB[WHEELS[i % 4]], FB) for i in range(n)]
    t_enc = time.perf_counter() - t0
    t0 = time.perf_counter()
    for m in msgs:
        codec.decode(m)
    t_dec = time.perf_counter() - t0
    rx = FrameReceiver(codec)
    t0 = time.perf_counter()
    for i, m in enumerate(msgs):
        rx.receive(m, i * 0.005)
    t_rx = time.perf_counter() - t0
    print(f"frames: {n}")
    print(f"encode : {1e6 * t_enc / n:6.1f} us/frame ({n / t_enc:,.0f} frames/s)")
    print(f"decode : {1e6 * t_dec / n:6.1f} us/frame ({n / t_dec:,.0f} frames/s)")
    print(f"receive: {1e6 * t_rx / n:6.1f} us/frame ({n / t_rx:,.0f} frames/s), accepted {rx.stats.accepted}")


if __name__ == "__main__":
    main()
