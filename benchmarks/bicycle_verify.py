"""How many car-park pairs the paper's bicycle layouts plan to a verified C-AWS trajectory.

The layouts of the paper's Fig. ``instance_0_half`` (front ±75°, rear wheels locked at ±0.001°),
built from ``baggage_carrier`` as ``benchmarks/paper_figures.py`` builds them:

* ``symmetric``: rear wheels symmetric to the front (x = −1.26 m);
* ``forward``: rear wheels moved forward beside the control centre (x = 0);
* ``preset``: the shipped ``bicycle`` vehicle (control centre on the rear axle, 2.52 m wheelbase).

Each pair is planned with ``plan(..., work_budget=True)``: the search ends on its expansion limit
and the solvers on their iteration limits, so the counts do not depend on the machine's speed or
load (the printed seconds do). One line per pair (``OK`` with the trajectory's duration, or the
error's first 300 characters), then ``SUMMARY <layout>: verified/pairs``.

Usage::

    .venv/bin/python benchmarks/bicycle_verify.py                       # every 5th pair, 20 per layout
    .venv/bin/python benchmarks/bicycle_verify.py --layouts forward --step 7 --pairs 14

Measured with it (issue 13, 2-core machine; before = commit 5998ead): every 5th pair, 20 per
layout — forward 4 → 20, preset 5 → 20, symmetric 0 (no primitive table) → 19; every 7th pair,
14 per layout — forward 3 → 14, preset 3 → 12, symmetric 0 → 14.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time

from bridge.errors import StackError
from bridge.model.maps import load_parking_lot
from bridge.model.vehicle import Vehicle, Wheel, load_vehicle

#: rad, the paper's locked rear wheels: ±0.001°.
REAR_LOCK = math.radians(0.001)
LAYOUTS = ("symmetric", "forward", "preset")


def rear_locked(base: Vehicle, name: str, rear_x: float | None = None) -> Vehicle:
    """``base`` with its rear wheels (names starting with R) locked at ±0.001°, optionally at ``rear_x``."""
    wheels = tuple(
        Wheel(w.name, w.x if rear_x is None else float(rear_x), w.y, -REAR_LOCK, REAR_LOCK)
        if w.name.upper().startswith("R") else w
        for w in base.wheels
    )
    return dataclasses.replace(base, wheels=wheels, name=name)


def layout(name: str) -> Vehicle:
    base = load_vehicle("baggage_carrier")
    if name == "symmetric":
        return rear_locked(base, "bicycle_symmetric")
    if name == "forward":
        return rear_locked(base, "bicycle_forward", rear_x=0.0)
    return load_vehicle("bicycle")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--layouts", default=",".join(LAYOUTS), help=f"comma-separated subset of {','.join(LAYOUTS)}")
    ap.add_argument("--step", type=int, default=5, help="every STEP-th of the car-park pairs (default 5)")
    ap.add_argument("--pairs", type=int, default=20, help="pairs per layout (default 20)")
    args = ap.parse_args(argv)
    names = [s.strip() for s in args.layouts.split(",") if s.strip()]
    unknown = sorted(set(names) - set(LAYOUTS))
    if unknown or args.step < 1 or args.pairs < 1:
        print(f"bicycle_verify: use --layouts from {','.join(LAYOUTS)} (got {','.join(unknown) or 'ok'}), "
              "--step ≥ 1, --pairs ≥ 1", file=sys.stderr)
        return 2
    from planner.methods import plan
    from planner.primitives import build_table

    lot = load_parking_lot()
    pairs = [(i, j) for i in range(len(lot.starts)) for j in range(len(lot.ends))][:: args.step][: args.pairs]
    for name in names:
        vehicle = layout(name)
        print(f"{name}: {build_table(vehicle).size} primitives", flush=True)
        ok = 0
        for i, j in pairs:
            t0 = time.perf_counter()
            try:
                traj = plan(lot.map, lot.starts[i], lot.ends[j], vehicle, "c-aws", work_budget=True)
            except StackError as exc:
                result = f"{type(exc).__name__}: {' '.join(str(exc).split())[:300]}"
            else:
                ok += 1
                result = f"OK duration {traj.duration:.2f} s"
            print(f"{name} s{i}-e{j} [{time.perf_counter() - t0:.1f} s] {result}", flush=True)
        print(f"SUMMARY {name}: {ok}/{len(pairs)} verified", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
