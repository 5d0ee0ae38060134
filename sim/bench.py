"""``caws bench``: the paper's experiment in lockstep — Tables I and II, and figures.

Trials: the paper's 100 car-park pairs (10 starts × 10 ends, each trial from its own start pose),
optionally ``--random N`` seeded collision-free pairs and ``--map`` for another map. Methods:
OMNI, S-AWS, W/O Smooth (the raw search path handed straight to the follower) and C-AWS. Each
trial plans (search, then the optimizer except for W/O Smooth), then follows the trajectory in
lockstep (follower core + VCU core + sim core on one simulated clock) on the *real* vehicle — the
VCU enforces its limits whatever was planned, so a plan that ignores them (OMNI) pays in slip.

Success (Table II) means the robot reached the goal within 0.1 m and 0.05 rad, with no collision
and no limit violation on the bus — not merely "the solver converged".

Outputs in ``--out``: ``results.json`` (every trial), ``report.md`` (both tables beside the
paper's), ``paths.png`` (Fig. 9 style: a panel per pair, the first ``--plot-pairs``, every method on
it), ``slide.png`` (Fig. 10 style, the first pair, log scale), ``icm.png`` (ICM positions of the
plans drawn, body frame).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path
from typing import TYPE_CHECKING, Any

from bridge.errors import ConfigError
from sim.bench_figures import PLOT_PAIRS, figures
from sim.bench_report import LABELS, METHODS, aggregate, report_markdown
from sim.bench_trials import Trial, carpark_trials, random_trials

if TYPE_CHECKING:
    pass


HELP = "the paper's benchmark in lockstep (Tables I and II): 100 car-park pairs x 4 methods"
log = logging.getLogger("sim.bench")

# ---------------------------------------------------------------------- one trial (worker process)

_CACHE: dict[str, Any] = {}


def _setup(map_path: str | None, vehicle_name: str | None) -> tuple[Any, Any]:
    key = f"{map_path}|{vehicle_name}"
    if key not in _CACHE:
        from bridge.model.maps import load_map, parking_lot_map_path
        from bridge.model.vehicle import load_vehicle

        _CACHE[key] = (load_map(map_path or parking_lot_map_path()), load_vehicle(vehicle_name))
    return _CACHE[key]


def run_trial(trial: Trial, method: str, map_path: str | None, vehicle_name: str | None,
              keep_series: bool = False) -> dict[str, Any]:
    """Plan and follow one pair with one method; a JSON-able result (never raises for a bad trial)."""
    from bridge.errors import StackError
    from sim.closed_loop import core_module, run_lockstep
    from sim.metrics import evaluate, slide_ratio_paper

    grid, vehicle = _setup(map_path, vehicle_name)
    planner = core_module("planner")
    out: dict[str, Any] = {"trial": trial.name, "method": method, "start": trial.start, "goal": trial.goal}
    t0 = time.perf_counter()
    try:
        traj = planner.plan(grid, trial.start, trial.goal, vehicle, method)
    except StackError as exc:
        out.update(ok=False, stage="plan", error=f"{type(exc).__name__}: {exc}", plan_wall_s=time.perf_counter() - t0)
        return out
    out["plan_wall_s"] = time.perf_counter() - t0
    out["knots"] = traj.n_knots
    out["timing"] = {"search_s": traj.timing.search_s, "optimize_s": traj.timing.optimize_s,
                     "headless_s": traj.timing.headless_s}
    out["duration_s"] = traj.duration
    run = run_lockstep(vehicle, traj, start_pose=trial.start, grid=grid)
    m = evaluate(vehicle, run.record, traj.t, traj.pose, trial.goal)
    out.update(
        ok=bool(m.reached and run.limit_violations == 0),
        stage="follow",
        follower=run.follower_state,
        reason=run.follower_reason,
        metrics=m.to_json(),
        bus_violations=run.bus_violations,
        peak_steer_fraction=run.peak_steer_fraction,
        solve_ms=[1000.0 * s for s in run.solve_times],
        late_steps=run.late_steps,
        sim_s=run.sim_time_s,
        follow_wall_s=run.wall_time_s,
    )
    if keep_series:
        lam = slide_ratio_paper(vehicle, run.record.twist, run.record.steer)
        out["series"] = {
            "t": run.record.t.tolist(), "pose": run.record.pose.tolist(), "steer": run.record.steer.tolist(),
            "slide": lam.tolist(), "ref_pose": traj.pose.tolist(), "ref_twist": traj.twist.tolist(),
        }
    return out


# ---------------------------------------------------------------------- command


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--methods", default=",".join(METHODS), help=f"comma-separated subset of {','.join(METHODS)}")
    parser.add_argument("--pairs", type=int, default=None, help="only the first N car-park pairs (default: all 100)")
    parser.add_argument("--random", type=int, default=0, metavar="N", help="add N seeded random collision-free pairs")
    parser.add_argument("--seed", type=int, default=33, help="seed of --random (default 33)")
    parser.add_argument("--map", default=None, help="map YAML (default: the car park; with another map "
                        "only --random pairs are run)")
    parser.add_argument("--vehicle", default=None, help="vehicle preset or .toml (default baggage_carrier)")
    parser.add_argument("--only", default=None, metavar="NAMES",
                        help="only these trials, comma-separated names as in the report (e.g. s0-e6,s2-e7)")
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1,
                        help=f"parallel worker processes (default: the CPU count, {os.cpu_count() or 1} here)")
    parser.add_argument("--plot-pairs", type=int, default=PLOT_PAIRS, metavar="N",
                        help=f"pairs drawn in paths.png, a panel each (default {PLOT_PAIRS}; 0 = every pair)")
    parser.add_argument("--out", default="caws-bench", help="output directory (default ./caws-bench)")


def run(args: argparse.Namespace) -> int:
    import platform

    from tqdm import tqdm

    from bridge.model.maps import load_map
    from bridge.model.vehicle import load_vehicle

    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    bad = [m for m in methods if m not in METHODS]
    if bad or not methods:
        raise ConfigError(f"--methods: unknown {', '.join(bad) or '(none given)'}; use {','.join(METHODS)}")
    if args.jobs < 1:
        raise ConfigError("--jobs must be >= 1")
    vehicle = load_vehicle(args.vehicle)
    trials: list[Trial] = []
    if args.map is None:
        trials = carpark_trials()
        if args.pairs is not None:
            if args.pairs < 0:
                raise ConfigError("--pairs must be >= 0")
            trials = trials[: args.pairs]
        grid = None
    else:
        grid = load_map(args.map)
    if args.random:
        from bridge.model.maps import parking_lot_map_path

        trials += random_trials(grid or load_map(parking_lot_map_path()), vehicle, args.random, args.seed)
    if args.only:
        wanted = [n.strip() for n in args.only.split(",") if n.strip()]
        known = {t.name for t in trials}
        missing = [n for n in wanted if n not in known]
        if missing:
            sample = ", ".join(sorted(known)[:3]) or "none"
            raise ConfigError(f"--only: no trial named {', '.join(missing)} (names look like {sample}, ...)")
        trials = [t for t in trials if t.name in set(wanted)]
    if args.plot_pairs < 0:
        raise ConfigError("--plot-pairs must be >= 0 (0 = every pair)")
    if not trials:
        raise ConfigError("no trials: give --random N with --map, or --pairs > 0")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = [(t, m) for t in trials for m in methods]
    plotted = trials if args.plot_pairs == 0 else trials[: args.plot_pairs]
    keep = {t.name for t in plotted}
    t0 = time.monotonic()
    results: list[dict[str, Any]] = []
    series: dict[str, dict[str, dict[str, Any]]] = {}
    bar = tqdm(total=len(jobs), desc="caws bench", unit="run", file=sys.stderr, dynamic_ncols=True)
    ctx = get_context("spawn")  # never fork a process that may hold zenoh/CasADi state
    with ProcessPoolExecutor(max_workers=args.jobs, mp_context=ctx) as pool:
        futs = {pool.submit(run_trial, t, m, args.map, args.vehicle, t.name in keep): (t, m) for t, m in jobs}
        for fut in as_completed(futs):
            t, m = futs[fut]
            try:
                r = fut.result()
            except Exception as exc:  # a crashed worker is a failed trial, not a failed benchmark
                r = {"trial": t.name, "method": m, "ok": False, "stage": "crash", "error": repr(exc)}
            if "series" in r:
                series.setdefault(t.name, {})[m] = r.pop("series")
            results.append(r)
            bar.update(1)
            bar.set_postfix_str(f"{LABELS[m]} {t.name} {'ok' if r.get('ok') else 'FAIL'}")
    bar.close()
    wall = time.monotonic() - t0
    results.sort(key=lambda r: (r["method"], r["trial"]))
    table = aggregate(results)
    meta = {"trials": len(trials), "methods": methods, "jobs": args.jobs, "wall_s": wall,
            "machine": f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}",
            "vehicle": vehicle.name, "map": args.map or "car park (shipped)"}
    (out / "results.json").write_text(json.dumps({"meta": meta, "table": table, "trials": results}, indent=1))
    (out / "report.md").write_text(report_markdown(table, meta))
    grid_used, vehicle_used = _setup(args.map, args.vehicle)
    figs = figures(out, series, plotted, grid_used, vehicle_used, total_pairs=len(trials))
    print(report_markdown(table, meta))
    print(f"wrote {out / 'results.json'}, {out / 'report.md'}, " + ", ".join(str(f) for f in figs))
    return 0
