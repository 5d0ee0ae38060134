"""Warm whole plans: search + optimize in one long-running process, first pass and second pass (issue 12).

A planner service's worker plans request after request in one process. This runs the paper's car-park
pairs (every ``--stride``-th of the 100) through :func:`planner.methods.plan_detailed` twice in one
process, as ``prepare(repeated=True)`` sets a service worker up, and prints per pass the whole-plan
wall time p50/p95 (search + optimize, measured here), the trajectory's ``search_s`` and ``optimize_s``
p50, and the NLP cache's hits and evictions. The second pass is the issue's "warm c-aws plan": whether
its NLPs are still in memory depends on the in-memory cache's bound (``--nlp-cache-mb``; default the
shipped one), since one built and solved car-park NLP holds ~32 MB.

Usage: ``.venv/bin/python benchmarks/warm_plan_bench.py [--methods c-aws] [--stride 5] [--nlp-cache-mb MB]``
"""

from __future__ import annotations

import argparse
import logging
import sys
import time

import numpy as np

from bridge.model.maps import load_parking_lot, parking_lot_pairs
from bridge.model.vehicle import load_vehicle
from planner import ocp
from planner.cache import MB
from planner.errors import PlannerError
from planner.methods import plan_detailed, prepare, search_params
from planner.search import SearchParams
from sim.calibration import calibrate


def one_pass(lot: object, vehicle: object, method: str, pairs: list) -> dict[str, list[float]]:
    out: dict[str, list[float]] = {"wall": [], "search": [], "optimize": [], "failed": []}
    for _, _, start, goal in pairs:
        t0 = time.perf_counter()
        try:
            tr = plan_detailed(lot.map, start, goal, vehicle, method).trajectory  # type: ignore[attr-defined]
        except PlannerError:
            out["failed"].append(1.0)
            continue
        out["wall"].append(time.perf_counter() - t0)
        out["search"].append(tr.timing.search_s)
        out["optimize"].append(tr.timing.optimize_s)
    return out


def main(argv: list[str] | None = None) -> int:
    print(calibrate(), flush=True)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--methods", default="c-aws", help="comma-separated methods (default c-aws)")
    ap.add_argument("--stride", type=int, default=5, help="every N-th of the 100 pairs (default 5: 20 pairs)")
    ap.add_argument("--nlp-cache-mb", type=float, default=None,
                    help=f"in-memory NLP cache bound (default the shipped {ocp.NLP_CACHE_BYTES // MB} MB)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    if args.nlp_cache_mb is not None:
        ocp.configure_cache(max_entries=10_000, max_bytes=int(args.nlp_cache_mb * MB))
    lot = load_parking_lot()
    vehicle = load_vehicle("baggage_carrier")
    pairs = list(parking_lot_pairs(lot))[:: max(1, args.stride)]
    for method in (m.strip() for m in args.methods.split(",") if m.strip()):
        prepare(lot.map, vehicle, search_params(method, SearchParams()), repeated=True)  # a service worker
        for name in ("first", "second"):
            before = ocp.cache_stats()["nlp"]
            r = one_pass(lot, vehicle, method, pairs)
            after = ocp.cache_stats()["nlp"]
            w, s, o = (np.array(r[k]) * 1e3 for k in ("wall", "search", "optimize"))
            hits = after.get("hits", 0) - before.get("hits", 0)
            evictions = after.get("evictions", 0) - before.get("evictions", 0)
            print(f"{method:6s} {name:6s} pass: {len(w)}/{len(pairs)} planned, whole plan p50 {np.median(w):.0f} ms "
                  f"p95 {np.percentile(w, 95):.0f} ms; search_s p50 {np.median(s):.1f} ms; optimize_s p50 "
                  f"{np.median(o):.0f} ms; NLP cache hits {hits}, evictions {evictions}, "
                  f"{after.get('entries', '?')} entries", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
