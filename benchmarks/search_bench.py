"""Search benchmark on the paper's car park: 10 starts × 10 ends = 100 trials per configuration.

Every trial starts from its own recorded start pose (the authors ran them back to back, each from
where the previous one ended). For each method (C-AWS, OMNI, S-AWS) and heuristic (obstacle-aware,
paper) it reports the success rate, search wall time p50 / p95 / max, expansions and the
trajectory duration. The first search of a process builds the primitive table, the distance
field and the heuristic graph; it is done once before timing (``--cold`` to include it), and the
per-goal Dijkstra is part of every first trial of that goal, as in a real replanning service.

    .venv/bin/python benchmarks/search_bench.py                     # all methods, both heuristics
    .venv/bin/python benchmarks/search_bench.py --methods c-aws --heuristics obstacle --json out.json
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from dataclasses import asdict, dataclass

import numpy as np

from bridge.maps import load_parking_lot, parking_lot_pairs
from bridge.vehicle import load_vehicle
from planner.errors import SearchFailed
from planner.methods import METHODS, plan_detailed
from planner.search import SearchParams

log = logging.getLogger("search_bench")


@dataclass
class Summary:
    method: str
    heuristic: str
    trials: int
    success: int
    time_p50_ms: float
    time_p95_ms: float
    time_max_ms: float
    expansions_p50: float
    expansions_p95: float
    duration_mean_s: float
    duration_p50_s: float
    failures: list[str]


def run(method: str, heuristic: str, vehicle_name: str, params: SearchParams) -> Summary:
    lot = load_parking_lot()
    vehicle = load_vehicle(vehicle_name)
    params = params.replace(heuristic=heuristic)
    # Warm-up on another map object's twin would not help: the caches live on this map.
    plan_detailed(lot.map, lot.starts[0], lot.starts[0] + [0.5, 0.0, 0.0], vehicle, method, params)
    times, exps, durs, failures = [], [], [], []
    for i, j, start, goal in parking_lot_pairs(lot):
        t0 = time.perf_counter()
        try:
            result = plan_detailed(lot.map, start, goal, vehicle, method, params)
        except SearchFailed as exc:
            failures.append(f"s{i}->e{j}: {exc.code}")
            times.append(time.perf_counter() - t0)
            continue
        times.append(time.perf_counter() - t0)
        exps.append(result.search.expansions)
        durs.append(result.trajectory.duration)
    t = np.array(times) * 1e3
    e = np.array(exps) if exps else np.array([math.nan])
    d = np.array(durs) if durs else np.array([math.nan])
    return Summary(method, heuristic, len(times), len(exps), float(np.percentile(t, 50)),
                   float(np.percentile(t, 95)), float(t.max()), float(np.percentile(e, 50)),
                   float(np.percentile(e, 95)), float(d.mean()), float(np.percentile(d, 50)), failures)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--methods", default="c-aws,omni,s-aws", help=f"comma list of {', '.join(METHODS)}")
    parser.add_argument("--heuristics", default="obstacle,paper", help="comma list of obstacle, paper")
    parser.add_argument("--vehicle", default="baggage_carrier")
    parser.add_argument("--max-time", type=float, default=10.0, help="search budget per trial (s)")
    parser.add_argument("--json", default=None, help="write the summaries here")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    params = SearchParams(max_time_s=args.max_time)
    rows = []
    print(f"{'method':7s} {'heur.':8s} {'success':>8s} {'p50 ms':>8s} {'p95 ms':>8s} {'max ms':>8s} "
          f"{'exp p50':>8s} {'exp p95':>8s} {'dur s':>7s}")
    for method in args.methods.split(","):
        for heuristic in args.heuristics.split(","):
            s = run(method, heuristic, args.vehicle, params)
            rows.append(s)
            print(f"{s.method:7s} {s.heuristic:8s} {s.success:4d}/{s.trials:<3d} {s.time_p50_ms:8.1f} "
                  f"{s.time_p95_ms:8.1f} {s.time_max_ms:8.1f} {s.expansions_p50:8.0f} {s.expansions_p95:8.0f} "
                  f"{s.duration_mean_s:7.2f}", flush=True)
            for f in s.failures:
                print(f"    failed {f}")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump([asdict(r) for r in rows], fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
