"""Search benchmark on the paper's car park: 10 starts × 10 ends = 100 trials per configuration.

Every trial starts from its own recorded start pose (the authors ran them back to back, each from
where the previous one ended). For each method (C-AWS, OMNI, S-AWS) and heuristic (obstacle-aware,
paper) it reports the success rate, search wall time p50 / p95 / max, expansions, the trajectory
duration and the **clearance** of the path: for each path the smallest distance (m) between the
footprint polygon and any occupied cell or the map's outside, over the knots and samples at ≤ 5 cm
of point travel along every step (exact, shapely — independent of the planner's distance field),
reported as p5 / p50 over the paths; ``mid`` is the same with the samples whose control centre is
within ``--zone`` m of the start or the goal left out (the parking slots themselves can be tight).

The first search of a process builds the primitive table, the distance field and the heuristic
graph; it is done once before timing (``--cold`` to include it), and the per-goal Dijkstra is part
of every first trial of that goal, as in a real replanning service.

Only the search is timed (``planner.search.search`` for the method's vehicle variant), never an
optimizer after it. ``--closed-loop N`` also follows the first N (raw search) paths of each
configuration in the lockstep closed loop (:func:`sim.closed_loop.run_lockstep`, a few seconds
each) and counts the trials whose footprint touched an occupied cell (``record.collision.any()``).

    .venv/bin/python benchmarks/search_bench.py                     # all methods, both heuristics
    .venv/bin/python benchmarks/search_bench.py --methods c-aws --heuristics obstacle --json out.json
    .venv/bin/python benchmarks/search_bench.py --methods search --heuristics obstacle --closed-loop 10
    .venv/bin/python benchmarks/search_bench.py --methods c-aws --heuristics obstacle \\
        --clearance-weight 0 --clearance-min 0                      # the search without clearance terms
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from dataclasses import asdict, dataclass, fields

import numpy as np

from bridge.model.maps import OccupancyMap, load_parking_lot, parking_lot_pairs
from bridge.model.se2 import compose, se2_exp
from bridge.model.trajectory import Trajectory
from bridge.model.vehicle import Vehicle, load_vehicle
from planner.errors import SearchFailed
from planner.heuristics import load_compiled_dijkstra
from planner.methods import METHODS, vehicle_for_method
from planner.search import SearchParams, search
from sim.calibration import calibrate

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
    clearance_p5_m: float  #: over paths, of each path's smallest footprint clearance
    clearance_p50_m: float
    clearance_mid_p5_m: float  #: the same, start and goal zones left out
    clearance_mid_p50_m: float
    failures: list[str]
    cpu_p50_ms: float = math.nan  #: process CPU time per search (less sensitive to a shared machine's load)
    cpu_p95_ms: float = math.nan
    closed_loop_trials: int = 0
    closed_loop_collisions: int = 0
    closed_loop_collided: list[str] | None = None


class ClearanceMeter:
    """Exact footprint-to-obstacle distances (shapely) on one map."""

    def __init__(self, grid: OccupancyMap, vehicle: Vehicle) -> None:
        import shapely

        if grid.origin != (0.0, 0.0, 0.0):
            raise ValueError("the clearance meter assumes a map origin of (0, 0, 0)")
        res = grid.resolution
        rows, cols = np.nonzero(grid.occupied)
        self.tree = shapely.STRtree(shapely.box(cols * res, rows * res, (cols + 1) * res, (rows + 1) * res))
        self.width, self.height = grid.width, grid.height
        self.footprint = np.asarray(vehicle.footprint, dtype=float)
        self.far = float(np.max(np.hypot(*self.footprint.T)))

    def samples(self, traj: Trajectory, step: float = 0.05) -> np.ndarray:
        """(S, 3) poses: every knot and samples at ≤ ``step`` of any footprint point's travel."""
        out = [traj.pose[-1:]]
        dt = np.diff(traj.t)
        for k in range(traj.n_knots - 1):
            vx, vy, wz = traj.twist[k] * dt[k]
            travel = abs(wz) * self.far + math.hypot(vx, vy)
            n = max(1, math.ceil(travel / step))
            s = np.linspace(0.0, 1.0, n, endpoint=False)
            out.append(compose(traj.pose[k], se2_exp(np.outer(s, (vx, vy, wz)))))
        return np.concatenate(out[1:] + out[:1])

    def clearance(self, poses: np.ndarray) -> np.ndarray:
        """(S,) m, distance between the footprint at each pose and the blocked cells or the outside
        (0 when touching or overlapping)."""
        import shapely

        c, s = np.cos(poses[:, 2])[:, None], np.sin(poses[:, 2])[:, None]
        fx, fy = self.footprint[None, :, 0], self.footprint[None, :, 1]
        wx = poses[:, 0, None] + c * fx - s * fy
        wy = poses[:, 1, None] + s * fx + c * fy
        polys = shapely.polygons(np.stack([wx, wy], axis=-1))
        (src, _), dist = self.tree.query_nearest(polys, return_distance=True, all_matches=False)
        best = np.full(len(poses), np.inf)
        np.minimum.at(best, src, dist)
        border = np.minimum(np.minimum(wx.min(axis=1), self.width - wx.max(axis=1)),
                            np.minimum(wy.min(axis=1), self.height - wy.max(axis=1)))
        return np.maximum(np.minimum(best, border), 0.0)

    def path(self, traj: Trajectory, zone: float) -> tuple[float, float]:
        """(smallest clearance along the path, the same outside the start and goal zones) in m."""
        p = self.samples(traj)
        clr = self.clearance(p)
        far = ((np.hypot(p[:, 0] - traj.pose[0, 0], p[:, 1] - traj.pose[0, 1]) > zone)
               & (np.hypot(p[:, 0] - traj.pose[-1, 0], p[:, 1] - traj.pose[-1, 1]) > zone))
        return float(clr.min()), float(clr[far].min()) if far.any() else math.inf


def _pct(values: list[float], q: float) -> float:
    v = np.array([x for x in values if math.isfinite(x)])
    return float(np.percentile(v, q)) if v.size else math.nan


def closed_loop(grid: OccupancyMap, vehicle: Vehicle, trials: list[tuple[str, np.ndarray, Trajectory]]) -> list[str]:
    """The trials (names) whose lockstep run recorded a collision."""
    from sim.closed_loop import run_lockstep

    hit = []
    for name, start, traj in trials:
        pose0 = (float(start[0]), float(start[1]), float(start[2]))
        rec = run_lockstep(vehicle, traj, start_pose=pose0, grid=grid).record
        if rec.collision.any():
            hit.append(f"{name} ({int(rec.collision.sum())} samples)")
        log.info("closed loop %s: %d collision samples", name, int(rec.collision.sum()))
    return hit


def run(method: str, heuristic: str, vehicle_name: str, params: SearchParams, *, zone: float = 4.0,
        n_closed_loop: int = 0) -> Summary:
    lot = load_parking_lot()
    vehicle = load_vehicle(vehicle_name)
    variant = vehicle_for_method(vehicle, method)  # the search alone: no optimizer after it
    meter = ClearanceMeter(lot.map, vehicle)
    params = params.replace(heuristic=heuristic)
    # A warm process, as the planner service's workers are: scipy's compiled Dijkstra loaded.
    load_compiled_dijkstra()
    # Warm-up on another map object's twin would not help: the caches live on this map.
    search(lot.map, variant, lot.starts[0], lot.starts[0] + [0.5, 0.0, 0.0], params, method=method)
    times, cpus, exps, durs, clear, clear_mid, failures = [], [], [], [], [], [], []
    paths: list[tuple[str, np.ndarray, Trajectory]] = []
    for i, j, start, goal in parking_lot_pairs(lot):
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            result = search(lot.map, variant, start, goal, params, method=method)
        except SearchFailed as exc:
            failures.append(f"s{i}->e{j}: {exc.code}")
            times.append(time.perf_counter() - t0)
            cpus.append(time.process_time() - c0)
            continue
        times.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
        exps.append(result.expansions)
        durs.append(result.trajectory.duration)
        c_all, c_mid = meter.path(result.trajectory, zone)
        clear.append(c_all)
        clear_mid.append(c_mid)
        paths.append((f"s{i}->e{j}", start, result.trajectory))
    t = np.array(times) * 1e3
    e = np.array(exps) if exps else np.array([math.nan])
    d = np.array(durs) if durs else np.array([math.nan])
    s = Summary(method, heuristic, len(times), len(exps), float(np.percentile(t, 50)),
                float(np.percentile(t, 95)), float(t.max()), float(np.percentile(e, 50)),
                float(np.percentile(e, 95)), float(d.mean()), float(np.percentile(d, 50)),
                _pct(clear, 5), _pct(clear, 50), _pct(clear_mid, 5), _pct(clear_mid, 50), failures,
                cpu_p50_ms=float(np.percentile(cpus, 50)) * 1e3, cpu_p95_ms=float(np.percentile(cpus, 95)) * 1e3)
    if n_closed_loop > 0:
        hit = closed_loop(lot.map, vehicle, paths[:n_closed_loop])
        s.closed_loop_trials, s.closed_loop_collisions, s.closed_loop_collided = (
            min(n_closed_loop, len(paths)), len(hit), hit)
    return s


def main(argv: list[str] | None = None) -> int:
    print(calibrate(), flush=True)  # one line: how fast this machine is (sim.calibration)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--methods", default="c-aws,omni,s-aws", help=f"comma list of {', '.join(METHODS)}")
    parser.add_argument("--heuristics", default="obstacle,paper", help="comma list of obstacle, paper")
    parser.add_argument("--vehicle", default="baggage_carrier")
    parser.add_argument("--max-time", type=float, default=10.0, help="search budget per trial (s)")
    parser.add_argument("--zone", type=float, default=4.0,
                        help="m, start/goal zone left out of the 'mid' clearance column")
    parser.add_argument("--closed-loop", type=int, default=0, metavar="N",
                        help="follow the first N paths of each configuration in the lockstep closed loop")
    names = {f.name for f in fields(SearchParams)}
    for name, kind in (("clearance_desired", float), ("clearance_weight", float), ("clearance_min", float),
                       ("clearance_zone", float), ("clearance_heuristic", lambda v: bool(int(v)))):
        if name in names:  # (absent in older versions of the search: the same script measures both)
            parser.add_argument("--" + name.replace("_", "-"), type=kind, default=None,
                                help=f"SearchParams.{name}")
    parser.add_argument("--json", default=None, help="write the summaries here")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    changes = {n: getattr(args, n) for n in names if getattr(args, n, None) is not None}
    params = SearchParams(max_time_s=args.max_time).replace(**changes)
    rows = []
    print(f"{'method':7s} {'heur.':8s} {'success':>8s} {'p50 ms':>8s} {'p95 ms':>8s} {'max ms':>8s} "
          f"{'exp p50':>8s} {'exp p95':>8s} {'dur s':>7s} {'clr p5':>7s} {'clr p50':>7s} {'mid p5':>7s} "
          f"{'mid p50':>7s}")
    for method in args.methods.split(","):
        for heuristic in args.heuristics.split(","):
            s = run(method, heuristic, args.vehicle, params, zone=args.zone, n_closed_loop=args.closed_loop)
            rows.append(s)
            print(f"{s.method:7s} {s.heuristic:8s} {s.success:4d}/{s.trials:<3d} {s.time_p50_ms:8.1f} "
                  f"{s.time_p95_ms:8.1f} {s.time_max_ms:8.1f} {s.expansions_p50:8.0f} {s.expansions_p95:8.0f} "
                  f"{s.duration_mean_s:7.2f} {s.clearance_p5_m:7.3f} {s.clearance_p50_m:7.3f} "
                  f"{s.clearance_mid_p5_m:7.3f} {s.clearance_mid_p50_m:7.3f}", flush=True)
            print(f"    cpu time per search: p50 {s.cpu_p50_ms:.1f} ms, p95 {s.cpu_p95_ms:.1f} ms")
            for f in s.failures:
                print(f"    failed {f}")
            if s.closed_loop_trials:
                print(f"    closed loop: {s.closed_loop_collisions}/{s.closed_loop_trials} trials collided "
                      f"{s.closed_loop_collided}")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump([asdict(r) for r in rows], fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
