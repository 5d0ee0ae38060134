"""``caws bench``: the paper's experiment in lockstep — Tables I and II, and figures.

Trials: the paper's 100 car-park pairs (10 starts × 10 ends, each trial from its own start pose),
optionally ``--random N`` seeded collision-free pairs and ``--map`` for another map. Methods:
OMNI, S-AWS, W/O Smooth (the raw search path handed straight to the follower) and C-AWS. Each
trial plans (search, then the optimizer except for W/O Smooth), then follows the trajectory in
lockstep (follower core + VCU core + sim core on one simulated clock). The robot is the described
vehicle — its VCU enforces its limits whatever was planned, so a plan that ignores them (OMNI) pays
in slip — except that S-AWS is followed by a symmetric VCU and follower, a robot of its own kind
(:func:`bridge.model.methods.followed_vehicle`). The plant is the MuJoCo rigid body by default
(``--plant dynamic``: mass, inertia, tyre friction), or the kinematic one.

Budgets count work, not time: searches end on their expansion limit, solvers on their iteration
limits, and the follower has no wall-clock deadline in lockstep, so a slower machine gets the same
table (only the timing columns change). ``--search`` picks the project's search settings, the
authors' (``SearchParams.authors()``) or both.

Success (Table II) means the robot reached the goal within 0.1 m and 0.05 rad, with no collision
and no limit violation on the bus; the paper's definition ("the optimizer returned a trajectory")
is reported beside it, and each Table I quantity in both the project's and the paper's definitions
(:mod:`sim.metrics`), with paired C-AWS-vs-baseline statistics (:mod:`sim.paired_stats`).

Outputs in ``--out`` (one sub-directory per search setting with ``--search both``):
``results.json`` (every trial, with the command, commit, machine and its calibration),
``report.md`` (both tables, both metric families, beside the paper's), ``paths.png`` (Fig. 9 style:
a panel per pair, the first ``--plot-pairs``), ``slide.png`` (Fig. 10 style, log scale),
``icm.png`` (ICM positions of the plans, body frame) and contact sheets of every pair.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import TYPE_CHECKING, Any

from bridge.errors import ConfigError
from sim.bench_figures import PLOT_PAIRS, figures
from sim.bench_report import LABELS, METHODS, aggregate, report_markdown
from sim.bench_trials import Trial, carpark_trials, random_trials

if TYPE_CHECKING:
    from bridge.model.vehicle import Vehicle


HELP = "the paper's benchmark in lockstep (Tables I and II): 100 car-park pairs x 4 methods"
log = logging.getLogger("sim.bench")

# ---------------------------------------------------------------------- one trial (worker process)

_CACHE: dict[str, Any] = {}


def _setup(map_path: str | None, vehicle_name: str | None) -> tuple[Any, Any]:
    key = f"{map_path}|{vehicle_name}"
    if key not in _CACHE:
        from bridge.model.maps import load_map, parking_lot_map_path
        from bridge.model.vehicle import load_vehicle
        from sim.closed_loop import core_module

        grid, vehicle = load_map(map_path or parking_lot_map_path()), load_vehicle(vehicle_name)
        # a bench process plans many times: the planner's set-up for that (the same plans, faster)
        core_module("planner").prepare(grid, vehicle, repeated=True)
        _CACHE[key] = (grid, vehicle)
    return _CACHE[key]


@dataclass(frozen=True)
class BenchConfig:
    """What every trial of one bench run shares (picklable: it crosses to the worker processes).

    :ivar plant: ``"dynamic"`` (MuJoCo rigid body with tyre friction: the bench's default, what the
        paper's Isaac Sim experiment had) or ``"kinematic"`` (least-squares wheel fit, fast).
    :ivar search: named search settings (``planner.methods.SEARCH_SETTINGS``): the project's
        ``"default"`` or the authors' ``"authors"``.
    """

    map_path: str | None = None
    vehicle_name: str | None = None
    plant: str = "dynamic"
    search: str = "default"


def run_trial(trial: Trial, method: str, config: BenchConfig, keep_series: bool = False) -> dict[str, Any]:
    """Plan and follow one pair with one method; a JSON-able result (never raises for a bad trial).

    Budgets count work, not time (``work_budget``: expansions and solver iterations, no wall-clock
    limit; the follower likewise in lockstep), so a slower machine gets the same table. Each method
    is followed by a vehicle of its own kind (:func:`bridge.model.methods.followed_vehicle`: S-AWS
    by a symmetric VCU and follower); the plant's wheels are the same for all.
    """
    from bridge.errors import StackError
    from bridge.model.methods import followed_vehicle
    from sim.closed_loop import LockstepParams, core_module, run_lockstep
    from sim.metrics import evaluate, slide_ratio_paper
    from sim.params import SimParams

    grid, vehicle = _setup(config.map_path, config.vehicle_name)
    planner = core_module("planner")
    out: dict[str, Any] = {"trial": trial.name, "method": method, "start": trial.start, "goal": trial.goal,
                           "search_settings": config.search, "plant": config.plant}
    t0 = time.perf_counter()
    try:
        planned = planner.plan_detailed(grid, trial.start, trial.goal, vehicle, method, settings=config.search,
                                        work_budget=True)
    except StackError as exc:
        out.update(ok=False, stage="plan", error=f"{type(exc).__name__}: {exc}", plan_wall_s=time.perf_counter() - t0)
        return out
    traj = planned.trajectory
    out["plan_wall_s"] = time.perf_counter() - t0
    out["knots"] = traj.n_knots
    # the search path's knots: the authors' optimizer node count, what the paper's "per 20 steps" divides by
    out["search_knots"] = planned.search_knots
    out["timing"] = {"search_s": traj.timing.search_s, "optimize_s": traj.timing.optimize_s,
                     "headless_s": traj.timing.headless_s}
    out["duration_s"] = traj.duration
    driven = followed_vehicle(method, vehicle)
    out["followed_by"] = driven.name
    run = run_lockstep(driven, traj, start_pose=trial.start, grid=grid,
                       params=LockstepParams(sim=SimParams(plant=config.plant)))
    m = evaluate(driven, run.record, traj.t, traj.pose, trial.goal)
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
        lam = slide_ratio_paper(driven, run.record.twist, run.record.steer)
        out["series"] = {
            "t": run.record.t.tolist(), "pose": run.record.pose.tolist(), "steer": run.record.steer.tolist(),
            "slide": lam.tolist(), "ref_pose": traj.pose.tolist(), "ref_twist": traj.twist.tolist(),
        }
    return out


# ---------------------------------------------------------------------- command


#: The plants ``--plant`` chooses between (sim.params.SimParams.plant).
PLANTS = ("dynamic", "kinematic")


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
    parser.add_argument("--plant", default="dynamic", choices=PLANTS,
                        help="the simulated robot: dynamic (MuJoCo rigid body with tyre friction, default) or "
                        "kinematic (wheel least-squares fit, no mass: fast)")
    parser.add_argument("--search", default="default", choices=("default", "authors", "both"),
                        help="search settings: the project's (default), the authors' (their arcs, cells, "
                        "headings, heuristic and 15,000-expansion limit) or both (one sub-directory each)")
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1,
                        help=f"parallel worker processes (default: the CPU count, {os.cpu_count() or 1} here)")
    parser.add_argument("--plot-pairs", type=int, default=PLOT_PAIRS, metavar="N",
                        help=f"pairs drawn in paths.png, a panel each (default {PLOT_PAIRS}; 0 = every pair); "
                        "the contact sheets show every pair")
    parser.add_argument("--out", default="caws-bench", help="output directory (default ./caws-bench)")
    parser.add_argument("--report", default=None, metavar="RESULTS_JSON",
                        help="run nothing: print the report of a saved results.json (e.g. the committed "
                        "benchmarks/results/carpark/default/results.json), recomputed from its trials")


def select_trials(args: argparse.Namespace, vehicle: Vehicle) -> list[Trial]:
    """The trials the arguments ask for, in report order.

    :raises ConfigError: a bad count, an unknown ``--only`` name, or no trial at all.
    """
    from bridge.model.maps import load_map, parking_lot_map_path

    trials: list[Trial] = []
    grid = None
    if args.map is None:
        trials = carpark_trials()
        if args.pairs is not None:
            if args.pairs < 0:
                raise ConfigError("--pairs must be >= 0")
            trials = trials[: args.pairs]
    else:
        grid = load_map(args.map)
    if args.random:
        trials += random_trials(grid or load_map(parking_lot_map_path()), vehicle, args.random, args.seed)
    if args.only:
        wanted = [n.strip() for n in args.only.split(",") if n.strip()]
        known = {t.name for t in trials}
        missing = [n for n in wanted if n not in known]
        if missing:
            sample = ", ".join(sorted(known)[:3]) or "none"
            raise ConfigError(f"--only: no trial named {', '.join(missing)} (names look like {sample}, ...)")
        trials = [t for t in trials if t.name in set(wanted)]
    if not trials:
        raise ConfigError("no trials: give --random N with --map, or --pairs > 0")
    return trials


Series = dict[str, dict[str, dict[str, Any]]]


def _worker_init(parent_pid: int) -> None:
    """A bench worker ends with the bench: SIGTERM from the kernel when its parent dies (a killed
    ``caws bench`` left two workers burning both cores for the rest of the run), and at once if the
    parent is gone already (it died before the request took effect)."""
    from bridge.shell.node import die_with_parent

    if not die_with_parent(parent_pid):
        os._exit(1)


def run_jobs(trials: Sequence[Trial], methods: Sequence[str], config: BenchConfig, n_jobs: int,
             ) -> tuple[list[dict[str, Any]], Series]:
    """Every (trial, method) in ``n_jobs`` spawned worker processes; results in report order, series by trial."""
    from tqdm import tqdm

    jobs = [(t, m) for t in trials for m in methods]
    results: list[dict[str, Any]] = []
    series: Series = {}
    bar = tqdm(total=len(jobs), desc=f"caws bench ({config.search} search, {config.plant} plant)", unit="run",
               file=sys.stderr, dynamic_ncols=True)
    ctx = get_context("spawn")  # never fork a process that may hold zenoh/CasADi state
    with ProcessPoolExecutor(max_workers=n_jobs, mp_context=ctx, initializer=_worker_init,
                             initargs=(os.getpid(),)) as pool:
        futs = {pool.submit(run_trial, t, m, config, True): (t, m) for t, m in jobs}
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
    order = {t.name: i for i, t in enumerate(trials)}
    results.sort(key=lambda r: (METHODS.index(r["method"]), order.get(r["trial"], 0)))
    return results, series


def run_meta(args: argparse.Namespace, config: BenchConfig, vehicle: Vehicle, trials: Sequence[Trial],
             methods: Sequence[str]) -> dict[str, Any]:
    """What a reader needs to reproduce a run: the command, commit, machine (with its calibration)."""
    import platform
    import subprocess

    from sim.calibration import calibrate

    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                timeout=10, cwd=Path(__file__).resolve().parent, check=False).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = ""
    return {"trials": len(trials), "methods": list(methods), "jobs": args.jobs, "plant": config.plant,
            "search": config.search, "commit": commit or "unknown",
            "command": "caws bench " + " ".join(sys.argv[2:] if sys.argv[1:2] == ["bench"] else sys.argv[1:]),
            "machine": f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}",
            "calibration": calibrate(), "vehicle": vehicle.name, "map": args.map or "car park (shipped)",
            "packages": numerics_packages()}


#: The installed packages whose versions decide a lockstep run's floating-point results: the same
#: code on another MuJoCo, NumPy, CasADi or SciPy gives the same outcomes but not the same last bits
#: (and a trial that amplifies round-off, e.g. a raw search path followed, can end elsewhere).
NUMERICS_PACKAGES = ("numpy", "scipy", "casadi", "mujoco", "shapely")


def numerics_packages() -> dict[str, str]:
    """``{package: version}`` of :data:`NUMERICS_PACKAGES` as installed ("missing" if not)."""
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for name in NUMERICS_PACKAGES:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "missing"
    return out


def run(args: argparse.Namespace) -> int:
    from bridge.model.vehicle import load_vehicle

    if args.report is not None:
        from sim.bench_report import report_from_results

        print(report_from_results(args.report), end="")
        return 0

    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    bad = [m for m in methods if m not in METHODS]
    if bad or not methods:
        raise ConfigError(f"--methods: unknown {', '.join(bad) or '(none given)'}; use {','.join(METHODS)}")
    if args.jobs < 1:
        raise ConfigError("--jobs must be >= 1")
    if args.plot_pairs < 0:
        raise ConfigError("--plot-pairs must be >= 0 (0 = every pair)")
    vehicle = load_vehicle(args.vehicle)
    trials = select_trials(args, vehicle)
    settings = ("default", "authors") if args.search == "both" else (args.search,)
    root = Path(args.out)
    for name in settings:
        config = BenchConfig(args.map, args.vehicle, args.plant, name)
        out = root / name if len(settings) > 1 else root
        out.mkdir(parents=True, exist_ok=True)
        meta = run_meta(args, config, vehicle, trials, methods)
        t0 = time.monotonic()
        results, series = run_jobs(trials, methods, config, args.jobs)
        meta["wall_s"] = time.monotonic() - t0
        table = aggregate(results)
        (out / "results.json").write_text(json.dumps({"meta": meta, "table": table, "trials": results}, indent=1))
        (out / "report.md").write_text(report_markdown(table, meta))
        grid, _ = _setup(args.map, args.vehicle)
        plotted = trials if args.plot_pairs == 0 else trials[: args.plot_pairs]
        figs = figures(out, series, plotted, grid, vehicle, total_pairs=len(trials), all_trials=trials)
        print(report_markdown(table, meta))
        print(f"wrote {out / 'results.json'}, {out / 'report.md'}, " + ", ".join(str(f) for f in figs))
    return 0
