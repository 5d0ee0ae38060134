"""A one-line machine calibration printed by every benchmark, so figures from two machines compare.

Machines of one kind differ in speed (the same benchmark took 431 s on one and 1,231 s on another);
a fixed pure-Python workload and a fixed NumPy workload, timed best of 3, say how fast this one is
for the two kinds of work the stack does. Absolute figures travel only together with this line.
"""

from __future__ import annotations

import time

import numpy as np


def _python_loop() -> float:
    t0 = time.perf_counter()
    sum(i * i for i in range(2_000_000))
    return time.perf_counter() - t0


def _numpy_loop() -> float:
    a = np.random.default_rng(0).random((400, 400))
    t0 = time.perf_counter()
    for _ in range(20):
        a = a @ a
        a /= a.max()
    return time.perf_counter() - t0


def calibrate(repeats: int = 3) -> str:
    """``calibration: python loop X s, numpy loop Y s`` (best of ``repeats``; ~0.5 s in all here)."""
    best_py = min(_python_loop() for _ in range(repeats))
    best_np = min(_numpy_loop() for _ in range(repeats))
    return f"calibration: python loop {best_py:.3f} s, numpy loop {best_np:.3f} s"
