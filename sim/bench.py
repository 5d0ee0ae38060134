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
import math
import os
import sys
import time
from collections.abc import Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from bridge.errors import ConfigError
from bridge.model.methods import DEFAULT_METHOD, NAMES, REGISTRY

if TYPE_CHECKING:
    from bridge.model.maps import OccupancyMap
    from bridge.model.vehicle import Vehicle


HELP = "the paper's benchmark in lockstep (Tables I and II): 100 car-park pairs x 4 methods"
log = logging.getLogger("sim.bench")

#: The methods, labels and the paper's rows come from the method registry (bridge.model.methods),
#: in its order (the paper's tables').
METHODS = NAMES
LABELS = {m.name: m.label for m in REGISTRY}
#: The paper's Table I: Δ|d|, Δθ, λ mean, λ std, v (x, y, yaw), a (x, y, yaw), jerk (x, y, yaw).
PAPER_TABLE_I = {m.name: m.paper_table_i for m in REGISTRY if m.paper_table_i is not None}
#: The paper's Table II: success, search, optimize, headless (s per 20 steps, mean ± std).
PAPER_TABLE_II = {m.name: m.paper_table_ii for m in REGISTRY if m.paper_table_ii is not None}


@dataclass(frozen=True)
class Trial:
    """One start/goal pair."""

    name: str
    start: tuple[float, float, float]
    goal: tuple[float, float, float]


def carpark_trials() -> list[Trial]:
    from bridge.model.maps import parking_lot_pairs

    return [
        Trial(f"s{i}-e{j}", tuple(map(float, s)), tuple(map(float, e)))  # type: ignore[arg-type]
        for i, j, s, e in parking_lot_pairs()
    ]


def random_trials(grid: OccupancyMap, vehicle: Vehicle, n: int, seed: int, min_dist: float = 8.0) -> list[Trial]:
    """``n`` seeded random pairs whose footprints are collision-free, at least ``min_dist`` apart."""
    from sim.collision import footprint_collision

    rng = np.random.default_rng(seed)
    ox, oy, _ = grid.origin
    w, h = grid.cols * grid.resolution, grid.rows * grid.resolution
    poses: list[tuple[float, float, float]] = []
    attempts = 0
    while len(poses) < 2 * n:
        attempts += 1
        if attempts > 200_000:
            raise ConfigError(f"could not sample {n} collision-free pairs on this map")
        p = (float(ox + rng.uniform(0, w)), float(oy + rng.uniform(0, h)), float(rng.uniform(-math.pi, math.pi)))
        if footprint_collision(grid, np.asarray(vehicle.footprint), *p).collision:
            continue
        if len(poses) % 2 == 1 and math.hypot(p[0] - poses[-1][0], p[1] - poses[-1][1]) < min_dist:
            continue
        poses.append(p)
    return [Trial(f"r{k}", poses[2 * k], poses[2 * k + 1]) for k in range(n)]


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


# ---------------------------------------------------------------------- aggregation and report


def failure_reason(r: dict[str, Any]) -> str:
    """Why a trial is not a success, in words (the first that applies)."""
    if r.get("error"):
        return str(r["error"])
    m = r.get("metrics") or {}
    viol = {k: v for k, v in (r.get("bus_violations") or {}).items() if v}
    if viol:
        return f"limit violations on the bus {viol}"
    if m.get("collided"):
        return f"collision (follower {r.get('follower', '?')})"
    if r.get("reason"):
        return str(r["reason"])
    dp = m.get("final_position_error_m", float("nan"))
    dh = m.get("final_heading_error_rad", float("nan"))
    return f"not at the goal at rest (follower {r.get('follower', '?')}, {dp:.3f} m, {dh:.3f} rad off)"


def _stats(values: Iterable[float]) -> dict[str, float]:
    from sim.metrics import summarize

    return summarize([float(v) for v in values if v is not None and math.isfinite(v)])


def _p99(values: list[float]) -> float:
    return float(np.percentile(values, 99)) if values else math.nan


def aggregate(results: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Per method: Table I means over successful trials, Table II timings over planned ones."""
    table: dict[str, Any] = {}
    for method in METHODS:
        rs = [r for r in results if r["method"] == method]
        if not rs:
            continue
        good = [r for r in rs if r.get("ok")]
        followed = [r for r in rs if r.get("stage") == "follow"]
        planned = [r for r in rs if "timing" in r]
        mets = [r["metrics"] for r in good]

        def col(key: str, idx: int | None = None, _m: list[dict[str, Any]] = mets) -> dict[str, float]:
            return _stats(m[key] if idx is None else m[key][idx] for m in _m)

        per20 = [20.0 / max(r["knots"] - 1, 1) for r in planned]
        table[method] = {
            "trials": len(rs),
            "success": len(good) / len(rs),
            "planned": len(planned) / len(rs),
            "arrived": sum(r.get("follower") == "arrived" for r in followed) / len(rs),
            "violating_runs": sum(bool(r.get("bus_violations")) for r in followed),
            "collisions": sum(bool(r["metrics"]["collided"]) for r in followed),
            "tracking_error_m": col("tracking_error_m"),
            "heading_error_rad": col("heading_error_rad"),
            "slide_ratio": col("slide_ratio"),
            "slide_ratio_std": col("slide_ratio_std"),
            "slip_speed_max": col("slip_speed_max"),
            "v": [col("mean_abs_v", i) for i in range(3)],
            "a": [col("mean_abs_a", i) for i in range(3)],
            "jerk": [col("mean_abs_jerk", i) for i in range(3)],
            "time_to_goal_s": col("time_to_goal_s"),
            "duration_s": _stats(r["duration_s"] for r in planned),
            "search_s": _stats(r["timing"]["search_s"] for r in planned),
            "optimize_s": _stats(r["timing"]["optimize_s"] for r in planned),
            "headless_s": _stats(r["timing"]["headless_s"] for r in planned),
            "search_s_per20": _stats(r["timing"]["search_s"] * k for r, k in zip(planned, per20, strict=True)),
            "optimize_s_per20": _stats(r["timing"]["optimize_s"] * k for r, k in zip(planned, per20, strict=True)),
            "headless_s_per20": _stats(r["timing"]["headless_s"] * k for r, k in zip(planned, per20, strict=True)),
            "solve_ms": _stats(s for r in followed for s in r.get("solve_ms", [])),
            "solve_ms_p99": _p99([s for r in followed for s in r.get("solve_ms", [])]),
            "failures": [f"{r['trial']}: {failure_reason(r)}" for r in rs if not r.get("ok")][:20],
        }
    return table


def _f(x: float, nd: int = 3) -> str:
    return "–" if x is None or not math.isfinite(x) else f"{x:.{nd}f}"


def _g(x: float) -> str:
    """Three significant digits: slide ratios span 1e-5 (C-AWS, S-AWS) to 1e-2 (OMNI)."""
    return "–" if x is None or not math.isfinite(x) else f"{x:.3g}"


def _jobs(n: int) -> str:
    return "1 job" if n == 1 else f"{n} jobs"


def report_markdown(table: dict[str, Any], meta: dict[str, Any]) -> str:
    """Both tables, ours beside the paper's."""
    lines = [f"# C-AWS benchmark ({meta['trials']} trials × {len(table)} methods, lockstep)", ""]
    lines.append(f"Machine: {meta['machine']}. Wall time {meta['wall_s']:.0f} s with {_jobs(meta['jobs'])}. "
                 f"Vehicle {meta['vehicle']}; map {meta['map']}.")
    lines += ["", "## Table I: dynamic performance (successful trials; paper's value in brackets)", ""]
    lines.append("| Method | Δ\\|d\\| (m) | Δθ (rad) | λ | max slip (m/s) | v_x | v_y | v_yaw | a_x | a_y | a_yaw "
                 "| j_x | j_y | j_yaw |")
    lines.append("|---" * 14 + "|")
    for method, row in table.items():
        p = PAPER_TABLE_I.get(method)
        def pv(i: int, j: int | None = None, _p: Any = p) -> str:
            if _p is None:
                return ""
            v = _p[i] if j is None else _p[i][j]
            return f" ({v})"
        cells = [
            LABELS[method],
            _f(row["tracking_error_m"]["mean"]) + pv(0),
            _f(row["heading_error_rad"]["mean"]) + pv(1),
            f"{_g(row['slide_ratio']['mean'])}±{_g(row['slide_ratio_std']['mean'])}"
            + (f" ({p[2]}±{p[3]})" if p else ""),
            _f(row["slip_speed_max"]["mean"]),
        ]
        for k, key in enumerate(("v", "a", "jerk")):
            cells += [_f(row[key][i]["mean"]) + pv(4 + k, i) for i in range(3)]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "λ: the paper's slide ratio, max over wheels of ‖v_w‖(1 − cos 2Δδ) (see sim/metrics.py); "
              "max slip: the largest lateral slip speed over all wheels, mean over trials. Jerk is divided by dt.",
              "", "## Table II: success and operation time (s; per 20 steps = × 20 / intervals)", ""]
    lines.append("| Method | Success | Search /20 (mean±std) | Optimize /20 | Headless /20 | Search p50/p95 (whole) "
                 "| Optimize p50/p95 (whole) | Follower solve p50/p99 (ms) |")
    lines.append("|---" * 8 + "|")
    for method, row in table.items():
        p2 = PAPER_TABLE_II.get(method)

        def ms(key: str, _row: dict[str, Any] = row) -> str:
            s = _row[key]
            return f"{_f(s['mean'])}±{_f(s['std'])}"
        def paper(i: int, _p: Any = p2) -> str:
            return f" ({_p[i][0]}±{_p[i][1]})" if _p else ""
        lines.append("| " + " | ".join([
            LABELS[method],
            f"{100 * row['success']:.1f} %" + (f" ({100 * p2[0]:.0f} %)" if p2 else ""),
            ms("search_s_per20") + paper(1),
            ms("optimize_s_per20") + paper(2),
            ms("headless_s_per20") + paper(3),
            f"{_f(row['search_s']['p50'])}/{_f(row['search_s']['p95'])}",
            f"{_f(row['optimize_s']['p50'])}/{_f(row['optimize_s']['p95'])}",
            f"{_f(row['solve_ms']['p50'], 1)}/{_f(row['solve_ms_p99'], 1)}",
        ]) + " |")
    lines += ["", "Success: reached the goal within 0.1 m and 0.05 rad, at rest, no collision, no limit violation "
              "on the bus (independent checker over every VCU frame).", ""]
    for method, row in table.items():
        if row["failures"]:
            lines.append(f"- {LABELS[method]} failures: " + "; ".join(row["failures"]))
    return "\n".join(lines) + "\n"


#: One colour per method in every bench figure (the registry's).
COLOURS = {m.name: m.colour for m in REGISTRY}
#: Line widths, widest first: paths that coincide (often, on easy pairs) stay visible as nested lines.
WIDTHS = {m.name: m.width for m in REGISTRY}
#: The order methods are drawn in: widest line first.
DRAW_ORDER = tuple(sorted(METHODS, key=lambda m: -WIDTHS[m]))
#: Pairs drawn in paths.png unless --plot-pairs says otherwise (a panel each: 12 stay readable).
PLOT_PAIRS = 12


def _pose_text(p: Sequence[float]) -> str:
    return f"({p[0]:.1f} m, {p[1]:.1f} m, {p[2]:.2f} rad)"


def paths_figure(series: dict[str, dict[str, dict[str, Any]]], trials: Sequence[Trial], grid: OccupancyMap,
                 vehicle: Vehicle, total_pairs: int | None = None) -> Any:
    """Fig. 9 style, one panel per pair (in ``trials`` order), every method's driven path on it.

    :param series: ``{trial name: {method: series}}`` as :func:`run_trial` keeps them.
    :param total_pairs: how many pairs the run had (the title says when only some are drawn).
    """
    from sim.plots import _plt, draw_footprint, draw_map, legend_below, map_legend_handles, map_view

    plt = _plt()
    from matplotlib.lines import Line2D

    drawn = [t for t in trials if series.get(t.name)]
    ncols = 1 if len(drawn) == 1 else 2
    nrows = math.ceil(len(drawn) / ncols)
    views = []
    for t in drawn:
        pts = np.vstack([np.array(s["pose"])[:, :2] for s in series[t.name].values()]
                        + [np.array(s["ref_pose"])[:, :2] for s in series[t.name].values()])
        views.append(map_view(pts, grid, 3.0))
    aspect = max((yl[1] - yl[0]) / max(xl[1] - xl[0], 1e-9) for xl, yl in views)
    panel_w = 9.0 if ncols == 1 else 6.0
    fig, axes = plt.subplots(nrows, ncols, figsize=(panel_w * ncols, nrows * (panel_w * min(aspect, 1.2) + 0.9) + 0.8),
                             dpi=110, squeeze=False, layout="constrained")
    methods_seen: list[str] = []
    for ax, t, (xl, yl) in zip(axes.flat, drawn, views, strict=False):
        draw_map(ax, grid)
        per = series[t.name]
        for m in DRAW_ORDER:
            if m not in per:
                continue
            s = per[m]
            ref, pose = np.array(s["ref_pose"]), np.array(s["pose"])
            ax.plot(ref[:, 0], ref[:, 1], ":", color=COLOURS[m], lw=0.9)
            ax.plot(pose[:, 0], pose[:, 1], "-", color=COLOURS[m], lw=WIDTHS[m], alpha=0.8)
            if m not in methods_seen:
                methods_seen.append(m)
        fm = DEFAULT_METHOD if DEFAULT_METHOD in per else next(iter(per))
        s = per[fm]
        tt, pose, steer = np.array(s["t"]), np.array(s["pose"]), np.array(s["steer"])
        for i in np.unique(np.clip(np.searchsorted(tt, np.arange(0.0, tt[-1], 2.0)), 0, len(tt) - 1)):
            draw_footprint(ax, vehicle, pose[i], steer[i], color=COLOURS[fm], alpha=0.35)
        draw_footprint(ax, vehicle, t.start, color="k", alpha=0.9, lw=1.0)
        draw_footprint(ax, vehicle, t.goal, color="tab:green", alpha=0.9, lw=1.0)
        ax.set_xlim(*xl)
        ax.set_ylim(*yl)
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title(f"pair {t.name}: {_pose_text(t.start)} → {_pose_text(t.goal)}", fontsize=8)
    for ax in list(axes.flat)[len(drawn):]:
        ax.set_visible(False)
    fm_label = LABELS[DEFAULT_METHOD] if DEFAULT_METHOD in methods_seen else "first method"
    handles = [Line2D([], [], color=COLOURS[m], lw=WIDTHS[m], alpha=0.8, label=f"{LABELS[m]} driven")
               for m in methods_seen]
    handles += [Line2D([], [], color="0.3", ls=":", lw=0.9, label="planned (dotted, method's colour)"),
                Line2D([], [], color="k", lw=1.0, label="start footprint"),
                Line2D([], [], color="tab:green", lw=1.0, label="goal footprint")]
    handles += map_legend_handles(planned=False, driven=False, goal=False, wheels=True,
                                  footprints=f"{fm_label} footprint every 2 s")
    shown = f"{len(drawn)} of {total_pairs} pairs" if total_pairs and total_pairs > len(drawn) else \
        f"{len(drawn)} pair(s)"
    fig.suptitle(f"Driven paths in lockstep, {shown}", fontsize=10)
    legend_below(fig, handles, ncol=4)
    return fig


def icm_figure(series: dict[str, dict[str, dict[str, Any]]], vehicle: Vehicle, lim: float = 12.0) -> Any:
    """Per method: the body-frame ICM of every turning knot of the plans drawn (all pairs kept)."""
    from sim.plots import _plt, draw_footprint, legend_below

    plt = _plt()
    from matplotlib.lines import Line2D

    methods = [m for m in METHODS if any(m in per for per in series.values())]
    fig, axes = plt.subplots(1, len(methods), figsize=(3.6 * len(methods), 4.4), dpi=110, squeeze=False,
                             layout="constrained")
    for ax, m in zip(axes[0], methods, strict=True):
        tws = [np.array(per[m]["ref_twist"]) for per in series.values() if m in per]
        tw = np.vstack(tws) if tws else np.zeros((0, 3))
        turning = np.abs(tw[:, 2]) > 1e-3
        icm = np.column_stack([-tw[turning, 1] / tw[turning, 2], tw[turning, 0] / tw[turning, 2]])
        inside = (np.abs(icm) <= lim).all(axis=1)
        draw_footprint(ax, vehicle, (0.0, 0.0, 0.0), color="k", alpha=0.9, lw=1.0)
        wp = np.asarray(vehicle.positions)
        ax.plot(wp[:, 0], wp[:, 1], "s", color="tab:red", ms=4)
        ax.scatter(icm[inside, 0], icm[inside, 1], s=6, color=COLOURS[m])
        ax.set_xlim(-lim, lim)
        ax.set_ylim(-lim, lim)
        ax.set_aspect("equal")
        ax.set_xlabel("x, body frame (m)")
        ax.set_ylabel("y, body frame (m)")
        ax.set_title(f"{LABELS[m]}: {int(inside.sum())} ICMs in view, {int((~inside).sum())} beyond ±{lim:g} m",
                     fontsize=8)
    handles = [Line2D([], [], color="k", lw=1.0, label="footprint (body frame, forward = +x)"),
               Line2D([], [], color="tab:red", lw=0, marker="s", ms=4, label="wheel contact point"),
               *[Line2D([], [], color=COLOURS[m], lw=0, marker="o", ms=3, label=f"{LABELS[m]}: ICM of a turning knot")
                 for m in methods]]
    fig.suptitle(f"Instantaneous centres of motion of the plans ({len(series)} pair(s); "
                 "translations have theirs at infinity)", fontsize=9)
    legend_below(fig, handles, ncol=3)
    return fig


def figures(out: Path, series: dict[str, dict[str, dict[str, Any]]], trials: Sequence[Trial],
            map_path: str | None, vehicle_name: str | None, total_pairs: int | None = None) -> list[Path]:
    """paths.png (Fig. 9, a panel per pair), slide.png (Fig. 10, first pair, log scale), icm.png."""
    from sim.plots import save, slide_figure

    grid, vehicle = _setup(map_path, vehicle_name)
    drawn = [t for t in trials if series.get(t.name)]
    if not drawn:
        return []
    files = [save(paths_figure(series, drawn, grid, vehicle, total_pairs), out / "paths.png", dpi=110)]
    first = series[drawn[0].name]
    slide = {LABELS[m]: (np.array(first[m]["t"]), np.array(first[m]["slide"])) for m in METHODS if m in first}
    files.append(save(slide_figure(slide, ylabel="slide ratio λ, max over wheels (1)",
                                   title=f"Slide ratio over time, pair {drawn[0].name}"), out / "slide.png", dpi=110))
    files.append(save(icm_figure({t.name: series[t.name] for t in drawn}, vehicle), out / "icm.png", dpi=110))
    return files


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
    figs = figures(out, series, plotted, args.map, args.vehicle, total_pairs=len(trials))
    print(report_markdown(table, meta))
    print(f"wrote {out / 'results.json'}, {out / 'report.md'}, " + ", ".join(str(f) for f in figs))
    return 0
