"""What NLP caching costs a process that plans again and again (a planner worker, a bench worker).

Each variant is a new process that plans the first ``--pairs`` car-park pairs with C-AWS (search and
optimizer, work-counted budgets, as ``caws bench`` does) one after the other, after
:func:`planner.methods.prepare` with ``repeated=True``. It starts from a copy of the user's cache
directory *without* its saved NLPs (the compiled stage functions and the distance field are kept,
so nothing is compiled), as a worker that meets new horizons does:

- ``saves-off``: what ``prepare(repeated=True)`` now sets (:func:`planner.cache.set_disk_saves`):
  NLPs built here are not saved to disk;
- ``saves-on``: the same with every newly built NLP saved to the on-disk cache (as before).

Printed per variant: ``timing.optimize_s`` p50 / mean (the whole optimizer call: NLP build or load,
save, solve, verification), wall time of the loop, NLP cache misses, and a digest of every planned
trajectory's poses — equal digests mean the same trajectories bit for bit.

Usage: ``.venv/bin/python benchmarks/nlp_cache_bench.py [--pairs 40]``
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from bridge.shell import disk_cache
from sim.calibration import calibrate

VARIANTS = ("saves-off", "saves-on")

_CHILD = r"""
import hashlib, json, sys, time
import numpy as np
from bridge.model.maps import load_parking_lot, parking_lot_pairs
from bridge.model.vehicle import load_vehicle
from planner import cache, methods, ocp

variant, n = sys.argv[1], int(sys.argv[2])
lot, vehicle = load_parking_lot(), load_vehicle("baggage_carrier")
methods.prepare(lot.map, vehicle, repeated=True)
cache.set_disk_saves(variant == "saves-on")
opt, digest = [], hashlib.sha256()
t0 = time.perf_counter()
for _, _, start, goal in list(parking_lot_pairs(lot))[:n]:
    traj = methods.plan_detailed(lot.map, start, goal, vehicle, "c-aws", work_budget=True).trajectory
    opt.append(traj.timing.optimize_s)
    digest.update(traj.pose.tobytes())
print(json.dumps({"optimize_p50_ms": 1e3 * float(np.median(opt)), "optimize_mean_ms": 1e3 * float(np.mean(opt)),
                  "loop_s": time.perf_counter() - t0, "misses": ocp.cache_stats()["nlp"]["misses"],
                  "digest": digest.hexdigest()[:16]}))
"""


def run_variant(variant: str, pairs: int) -> dict[str, object]:
    """One variant in a new process on a copy of the cache directory without saved NLPs."""
    with tempfile.TemporaryDirectory(prefix="caws-nlp-bench-") as tmp:
        src = disk_cache.cache_dir("")  # the user's cache root (its maps/ and ocp/ are copied)
        for sub in ("maps", "ocp"):
            if (src / sub).is_dir():
                shutil.copytree(src / sub, Path(tmp) / sub)
        env = {**os.environ, "CAWS_CACHE_DIR": tmp}
        proc = subprocess.run([sys.executable, "-c", _CHILD, variant, str(pairs)], env=env, capture_output=True,
                              text=True, check=False)
        if proc.returncode != 0:
            raise SystemExit(f"{variant}: the planning process failed:\n{proc.stderr[-2000:]}")
        return dict(json.loads(proc.stdout.strip().splitlines()[-1]))


def main(argv: list[str] | None = None) -> int:
    print(calibrate(), flush=True)  # one line: how fast this machine is (sim.calibration)
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pairs", type=int, default=40, help="car-park pairs planned per variant (default 40)")
    args = ap.parse_args(argv)
    if not 1 <= args.pairs <= 100:
        ap.error(f"--pairs must be 1..100, got {args.pairs}")
    digests = set()
    for variant in VARIANTS:
        r = run_variant(variant, args.pairs)
        digests.add(r["digest"])
        print(f"{variant:9s}: optimize_s p50 {r['optimize_p50_ms']:.0f} ms, mean {r['optimize_mean_ms']:.0f} ms; "
              f"{args.pairs} plans in {r['loop_s']:.1f} s; NLP misses {r['misses']}; trajectories {r['digest']}",
              flush=True)
    print("same trajectories in every variant" if len(digests) == 1 else "TRAJECTORIES DIFFER between variants")
    return 0 if len(digests) == 1 else 1


if __name__ == "__main__":
    raise SystemExit(main())
