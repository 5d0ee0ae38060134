"""The benchmark's aggregation and report: Tables I and II from the trials' results, beside the paper's."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from bridge.model.methods import NAMES, REGISTRY

#: The methods, labels and the paper's rows come from the method registry (bridge.model.methods),
#: in its order (the paper's tables').
METHODS = NAMES
LABELS = {m.name: m.label for m in REGISTRY}
#: The paper's Table I: Δ|d|, Δθ, λ mean, λ std, v (x, y, yaw), a (x, y, yaw), jerk (x, y, yaw).
PAPER_TABLE_I = {m.name: m.paper_table_i for m in REGISTRY if m.paper_table_i is not None}
#: The paper's Table II: success, search, optimize, headless (s per 20 steps, mean ± std).
PAPER_TABLE_II = {m.name: m.paper_table_ii for m in REGISTRY if m.paper_table_ii is not None}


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

