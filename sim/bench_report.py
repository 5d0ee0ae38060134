"""The benchmark's aggregation and report: Tables I and II from the trials' results, beside the paper's.

Two metric families stand side by side (:mod:`sim.metrics`): the project's definitions and the
paper's (as the authors' code computes them), each over its own successful trials:

* **project**: Table I over the trials that *succeeded* (reached the goal within 0.1 m and
  0.05 rad at rest, no collision, no limit violation on the bus);
* **paper**: Table I over the trials the paper would count: the planner returned a trajectory
  (the authors' "success" is the optimizer reporting success) and it was followed, whether the
  robot then arrived or not.

Table II gives both success definitions and the per-20-step times normalised both ways: the
paper's ``× 20 / N`` with N the optimizer's node count (the search path's knots, ``search_knots``
of a trial, else its ``knots``), and the project's ``× 20 / intervals`` of the refined output.

The paired comparison (:mod:`sim.paired_stats`) sets C-AWS against each baseline on the pairs both
succeeded on, in each family, and says per metric whether the paper's ordering (C-AWS better)
holds. :func:`report_from_results` re-reports a saved ``results.json`` (the trials are the source:
the table is recomputed with this code).
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bridge.errors import ConfigError
from bridge.model.methods import NAMES, REGISTRY
from sim.paired_stats import MIN_PAIRS, N_BOOT, SEED, MetricSpec, paired_table

#: The methods, labels and the paper's rows come from the method registry (bridge.model.methods),
#: in its order (the paper's tables').
METHODS = NAMES
LABELS = {m.name: m.label for m in REGISTRY}
#: methods with an optimizer stage: the paper's success definition applies to them
HAS_OPTIMIZER = {m.name: m.optimizer is not None for m in REGISTRY}
#: The paper's Table I: Δ|d|, Δθ, λ mean, λ std, v (x, y, yaw), a (x, y, yaw), jerk (x, y, yaw).
PAPER_TABLE_I = {m.name: m.paper_table_i for m in REGISTRY if m.paper_table_i is not None}
#: The paper's Table II: success, search, optimize, headless (s per 20 steps, mean ± std).
PAPER_TABLE_II = {m.name: m.paper_table_ii for m in REGISTRY if m.paper_table_ii is not None}
#: the paper's method, compared against every other
OURS = "c-aws"

#: Metrics of the paired comparison, project family, with the direction that is better.
PROJECT_SPECS: tuple[MetricSpec, ...] = (
    MetricSpec("tracking_error_m", "Δ|d| (m)", ("tracking_error_m",), "lower"),
    MetricSpec("heading_error_rad", "Δθ (rad)", ("heading_error_rad",), "lower"),
    MetricSpec("slide_ratio", "λ", ("slide_ratio",), "lower"),
    MetricSpec("slip_speed_max", "max slip (m/s)", ("slip_speed_max",), "lower"),
    MetricSpec("a_x", "a_x (m/s²)", ("mean_abs_a", 0), "lower"),
    MetricSpec("a_y", "a_y (m/s²)", ("mean_abs_a", 1), "lower"),
    MetricSpec("a_yaw", "a_yaw (rad/s²)", ("mean_abs_a", 2), "lower"),
    MetricSpec("jerk_x", "j_x (m/s³)", ("mean_abs_jerk", 0), "lower"),
    MetricSpec("jerk_y", "j_y (m/s³)", ("mean_abs_jerk", 1), "lower"),
    MetricSpec("jerk_yaw", "j_yaw (rad/s³)", ("mean_abs_jerk", 2), "lower"),
    MetricSpec("time_to_goal_s", "time to goal (s)", ("time_to_goal_s",), "lower"),
    MetricSpec("mean_vx", "mean v_x (m/s)", ("mean_abs_v", 0), "higher"),
)
#: The same, paper family (no physical slip there: the authors measured none).
PAPER_SPECS: tuple[MetricSpec, ...] = tuple(
    MetricSpec(s.key, s.label.replace("m/s³", "m/s² per sample").replace("rad/s³", "rad/s² per sample"),
               ("paper", *s.path), s.better)
    for s in PROJECT_SPECS if s.key != "slip_speed_max"
)
#: Where each metric is in a paper's Table I row (None: not tabulated), for "the paper's table says".
PAPER_INDEX: dict[str, tuple[int, ...] | None] = {
    "tracking_error_m": (0,), "heading_error_rad": (1,), "slide_ratio": (2,), "slip_speed_max": None,
    "a_x": (5, 0), "a_y": (5, 1), "a_yaw": (5, 2), "jerk_x": (6, 0), "jerk_y": (6, 1), "jerk_yaw": (6, 2),
    "time_to_goal_s": None, "mean_vx": (4, 0),
}


def project_success(r: Mapping[str, Any]) -> bool:
    """The project's success: reached the goal, no collision, no bus violation (``ok`` of a trial)."""
    return bool(r.get("ok"))


def paper_success(r: Mapping[str, Any]) -> bool:
    """The paper's success, for Table I's paper family: a trajectory was planned and followed."""
    m = r.get("metrics")
    return r.get("stage") == "follow" and "timing" in r and isinstance(m, dict) and isinstance(m.get("paper"), dict)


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


def _stats(values: Iterable[float | None]) -> dict[str, float]:
    from sim.metrics import summarize

    return summarize([float(v) for v in values if v is not None and math.isfinite(v)])


def _p99(values: list[float]) -> float:
    return float(np.percentile(values, 99)) if values else math.nan


def _family(mets: list[dict[str, Any]]) -> dict[str, Any]:
    """Table I columns (mean, std, p50, p95, n over trials) of one family's metrics dicts."""

    def col(key: str, idx: int | None = None) -> dict[str, float]:
        return _stats((m.get(key) if idx is None else m[key][idx]) for m in mets if key in m)

    return {
        "tracking_error_m": col("tracking_error_m"),
        "heading_error_rad": col("heading_error_rad"),
        "slide_ratio": col("slide_ratio"),
        "slide_ratio_std": col("slide_ratio_std"),
        "v": [col("mean_abs_v", i) for i in range(3)],
        "a": [col("mean_abs_a", i) for i in range(3)],
        "jerk": [col("mean_abs_jerk", i) for i in range(3)],
        "time_to_goal_s": col("time_to_goal_s"),
        "mean_vx": col("mean_abs_v", 0),
    }


def _per20(planned: list[dict[str, Any]], key: str, scale: Callable[[dict[str, Any]], float]) -> dict[str, float]:
    return _stats(r["timing"][key] * scale(r) for r in planned)


def _per20_project(r: dict[str, Any]) -> float:
    """× 20 / intervals of the refined output (the project's normalisation)."""
    return 20.0 / max(r["knots"] - 1, 1)


def _per20_paper(r: dict[str, Any]) -> float:
    """× 20 / N, N the optimizer's node count (the authors' code's normalisation)."""
    return 20.0 / max(int(r.get("search_knots", r["knots"])), 1)


def aggregate(results: Sequence[dict[str, Any]], *, n_boot: int = N_BOOT, seed: int = SEED) -> dict[str, Any]:
    """Per method: Table I in both families, Table II (both success definitions, both normalisations);
    in C-AWS's row, ``paired``: the paired comparison against every baseline, per family."""
    table: dict[str, Any] = {}
    for method in METHODS:
        rs = [r for r in results if r["method"] == method]
        if not rs:
            continue
        good = [r for r in rs if project_success(r)]
        followed = [r for r in rs if r.get("stage") == "follow"]
        planned = [r for r in rs if "timing" in r]
        paper_runs = [r for r in rs if paper_success(r)]
        mets = [r["metrics"] for r in good]
        row: dict[str, Any] = {
            "trials": len(rs),
            "success": len(good) / len(rs),
            "success_paper": len(planned) / len(rs),
            "has_optimizer": HAS_OPTIMIZER.get(method, True),
            "planned": len(planned) / len(rs),
            "arrived": sum(r.get("follower") == "arrived" for r in followed) / len(rs),
            "violating_runs": sum(bool(r.get("bus_violations")) for r in followed),
            "collisions": sum(bool((r.get("metrics") or {}).get("collided")) for r in followed),
        }
        row.update(_family(mets))
        row["slip_speed_max"] = _stats(m.get("slip_speed_max") for m in mets)
        paper_mets = [r["metrics"]["paper"] for r in paper_runs]
        paper = _family(paper_mets)
        paper["trials"] = len(paper_runs)
        paper["max_tracking_error_m"] = _stats(m.get("max_tracking_error_m") for m in paper_mets)
        paper["sample_period_s"] = _stats(m.get("sample_period_s") for m in paper_mets)
        paper["front_wheels"] = list(paper_mets[0].get("front_wheels", [])) if paper_mets else []
        row["paper"] = paper
        row.update({
            "duration_s": _stats(r.get("duration_s") for r in planned),
            "search_s": _stats(r["timing"]["search_s"] for r in planned),
            "optimize_s": _stats(r["timing"]["optimize_s"] for r in planned),
            "headless_s": _stats(r["timing"]["headless_s"] for r in planned),
        })
        for key in ("search_s", "optimize_s", "headless_s"):
            row[f"{key}_per20"] = _per20(planned, key, _per20_project)
            row[f"{key}_per20_paper"] = _per20(planned, key, _per20_paper)
        solves = [s for r in followed for s in r.get("solve_ms", [])]
        row.update({
            "solve_ms": _stats(solves),
            "solve_ms_p99": _p99(solves),
            "failures": [f"{r['trial']}: {failure_reason(r)}" for r in rs if not r.get("ok")][:20],
        })
        table[method] = row
    if OURS in table:
        baselines = [m for m in METHODS if m != OURS and m in table]
        table[OURS]["paired"] = {
            "project": paired_table(results, PROJECT_SPECS, ours=OURS, baselines=baselines,
                                    eligible=project_success, n_boot=n_boot, seed=seed),
            "paper": paired_table(results, PAPER_SPECS, ours=OURS, baselines=baselines,
                                  eligible=paper_success, n_boot=n_boot, seed=seed),
            "n_boot": n_boot, "seed": seed, "min_pairs": MIN_PAIRS, "level": 0.95,
        }
    return table


# ---------------------------------------------------------------------- the report


def _f(x: float | None, nd: int = 3) -> str:
    return "–" if x is None or not math.isfinite(x) else f"{x:.{nd}f}"


def _g(x: float | None) -> str:
    """Three significant digits: slide ratios span 1e-7 (C-AWS, S-AWS) to 1e-2 (OMNI)."""
    return "–" if x is None or not math.isfinite(x) else f"{x:.3g}"


def _jobs(n: int) -> str:
    return "1 job" if n == 1 else f"{n} jobs"


def _paper_value(method: str, index: tuple[int, ...] | None) -> float | None:
    row: Any = PAPER_TABLE_I.get(method)
    if row is None or index is None:
        return None
    for i in index:
        row = row[i]
    return float(row)


def paper_table_says(key: str, better: str, base: str) -> str:
    """What the paper's Table I says of C-AWS against ``base`` for metric ``key``."""
    ours, theirs = _paper_value(OURS, PAPER_INDEX.get(key)), _paper_value(base, PAPER_INDEX.get(key))
    if ours is None or theirs is None:
        return "not tabulated"
    if ours == theirs:
        return "equal"
    return "C-AWS better" if (ours < theirs) == (better == "lower") else "C-AWS worse"


def _header(table: dict[str, Any], meta: dict[str, Any]) -> list[str]:
    lines = [f"# C-AWS benchmark ({meta.get('trials', '?')} trials × {len(table)} methods, lockstep)", ""]
    wall = meta.get("wall_s")
    run = [f"Machine: {meta.get('machine', 'unknown')}."]
    if isinstance(wall, (int, float)):
        run.append(f"Wall time {wall:.0f} s with {_jobs(int(meta.get('jobs', 1)))}.")
    run.append(f"Vehicle {meta.get('vehicle', '?')}; map {meta.get('map', '?')}.")
    lines.append(" ".join(run))
    setup = []
    if meta.get("plant"):
        setup.append(f"Plant: {meta['plant']}.")
    if meta.get("search"):
        s = meta["search"]
        text = ", ".join(f"{k}={v}" for k, v in s.items()) if isinstance(s, dict) else str(s)
        setup.append(f"Search settings: {text}.")
    for key, name in (("commit", "Commit"), ("command", "Command")):
        if meta.get(key):
            setup.append(f"{name}: `{meta[key]}`.")
    if setup:
        lines += ["", " ".join(setup)]
    return lines


def _table_i(table: dict[str, Any], family: str) -> list[str]:
    """One Table I (``family`` "project" or "paper"), the paper's value in brackets."""
    project = family == "project"
    lam = "λ (all wheels, moving)" if project else "λ (front wheels)"
    jerk = "j (m/s³)" if project else "\\|Δa\\| (per sample)"
    head = ["Method", "n", "Δ\\|d\\| (m)", "Δθ (rad)", lam]
    if project:
        head.append("max slip (m/s)")
    head += ["v_x", "v_y", "v_yaw", "a_x", "a_y", "a_yaw", f"{jerk} x", "y", "yaw", "time to goal (s)"]
    lines = ["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    for method, row in table.items():
        fam = row if project else row.get("paper", {})
        p = PAPER_TABLE_I.get(method)

        def pv(i: int, j: int | None = None, _p: Any = p) -> str:
            if _p is None:
                return ""
            return f" ({_p[i] if j is None else _p[i][j]})"

        def mean(key: str, idx: int | None = None, _fam: dict[str, Any] = fam) -> float | None:
            s = _fam.get(key)
            if s is None:
                return None
            return (s if idx is None else s[idx]).get("mean")

        n = (fam.get("tracking_error_m") or {}).get("n", 0)
        cells = [
            LABELS.get(method, method), str(n),
            _f(mean("tracking_error_m")) + pv(0),
            _f(mean("heading_error_rad")) + pv(1),
            f"{_g(mean('slide_ratio'))}±{_g(mean('slide_ratio_std'))}" + (f" ({p[2]}±{p[3]})" if p else ""),
        ]
        if project:
            cells.append(_f(mean("slip_speed_max")))
        for k, key in enumerate(("v", "a", "jerk")):
            cells += [_f(mean(key, i)) + pv(4 + k, i) for i in range(3)]
        cells.append(_f(mean("time_to_goal_s"), 1))
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _table_ii(table: dict[str, Any]) -> list[str]:
    head = ["Method", "Success (project)", "Success (paper's definition)", "Search /20", "Optimize /20",
            "Headless /20"]
    lines = ["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    for method, row in table.items():
        p2 = PAPER_TABLE_II.get(method)

        def ms(key: str, _row: dict[str, Any] = row) -> str:
            s = _row.get(key) or {}
            return f"{_f(s.get('mean'))}±{_f(s.get('std'))}"

        def paper(i: int, _p: Any = p2) -> str:
            return f" ({_p[i][0]}±{_p[i][1]})" if _p else ""

        has_opt = row.get("has_optimizer", True)
        success_paper = (f"{100 * row.get('success_paper', math.nan):.1f} %" if has_opt else "– (no optimizer)")
        lines.append("| " + " | ".join([
            LABELS.get(method, method),
            f"{100 * row['success']:.1f} %",
            success_paper + (f" ({100 * p2[0]:.0f} %)" if p2 else ""),
            ms("search_s_per20_paper") + paper(1),
            ms("optimize_s_per20_paper") + paper(2),
            ms("headless_s_per20_paper") + paper(3),
        ]) + " |")
    return lines


def _table_ii_project(table: dict[str, Any]) -> list[str]:
    head = ["Method", "Search /20", "Optimize /20", "Headless /20", "Search p50/p95 (whole)",
            "Optimize p50/p95 (whole)", "Follower solve p50/p99 (ms)"]
    lines = ["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    for method, row in table.items():
        def ms(key: str, _row: dict[str, Any] = row) -> str:
            s = _row.get(key) or {}
            return f"{_f(s.get('mean'))}±{_f(s.get('std'))}"

        def pq(key: str, _row: dict[str, Any] = row) -> str:
            s = _row.get(key) or {}
            return f"{_f(s.get('p50'))}/{_f(s.get('p95'))}"

        lines.append("| " + " | ".join([
            LABELS.get(method, method), ms("search_s_per20"), ms("optimize_s_per20"), ms("headless_s_per20"),
            pq("search_s"), pq("optimize_s"),
            f"{_f((row.get('solve_ms') or {}).get('p50'), 1)}/{_f(row.get('solve_ms_p99'), 1)}",
        ]) + " |")
    return lines


def _paired(table: dict[str, Any]) -> list[str]:
    paired = (table.get(OURS) or {}).get("paired")
    if not paired:
        return ["No paired comparison: C-AWS and at least one baseline must both have run.", ""]
    lines = [
        f"Per metric and baseline, over the pairs both methods succeeded on (each family's own success): "
        f"C-AWS's wins / losses / ties, the mean of C-AWS − baseline and its {100 * paired.get('level', 0.95):.0f} % "
        f"percentile-bootstrap interval ({paired.get('n_boot')} resamples, seed {paired.get('seed')}). "
        "Verdict on the paper's ordering (C-AWS better): **holds** when the interval excludes 0 on C-AWS's side, "
        "**not shown** when it contains 0, **reversed** when it excludes 0 on the baseline's side, "
        f"**too few pairs** below {paired.get('min_pairs', MIN_PAIRS)}. \"Paper's table\": what the paper's "
        "Table I itself says for that pair of methods.", "",
    ]
    for family, specs, title in (("project", PROJECT_SPECS, "project's definitions"),
                                 ("paper", PAPER_SPECS, "paper's definitions")):
        fam = paired.get(family) or {}
        lines += [f"### Paired comparison, {title}", ""]
        if not fam:
            lines += ["No baseline to compare with.", ""]
            continue
        head = ["Metric", "Better", "Baseline", "n", "Wins/losses/ties", "Mean diff (C-AWS − base)", "95 % CI",
                "Paper's table", "Verdict (C-AWS better)"]
        lines += ["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
        counts: dict[str, int] = {}
        claimed: dict[str, int] = {}
        for base, row in fam.items():
            for spec in specs:
                s = row.get(spec.key)
                if s is None:
                    continue
                says = paper_table_says(spec.key, spec.better, base)
                counts[s["verdict"]] = counts.get(s["verdict"], 0) + 1
                if says == "C-AWS better":
                    claimed[s["verdict"]] = claimed.get(s["verdict"], 0) + 1
                lines.append("| " + " | ".join([
                    spec.label.replace("|", "\\|"), spec.better, LABELS.get(base, base), str(s["n"]),
                    f"{s['wins']}/{s['losses']}/{s['ties']}", _g(s["mean_diff"]),
                    f"[{_g(s['ci_low'])}, {_g(s['ci_high'])}]", says, s["verdict"],
                ]) + " |")
        total = sum(claimed.values())
        lines += ["", (f"Of the {total} comparisons where the paper's Table I has C-AWS better: "
                       + ", ".join(f"{claimed.get(v, 0)} {v}" for v in ("holds", "not shown", "reversed",
                                                                          "too few pairs"))
                       + f". All {sum(counts.values())} comparisons: "
                       + ", ".join(f"{counts.get(v, 0)} {v}" for v in ("holds", "not shown", "reversed",
                                                                         "too few pairs")) + "."), ""]
    return lines


def report_markdown(table: dict[str, Any], meta: dict[str, Any]) -> str:
    """Both tables in both families beside the paper's, and the paired comparison."""
    lines = _header(table, meta)
    lines += ["", "## Table I: dynamic performance, project's definitions (successful trials; paper's value in "
              "brackets)", ""]
    lines += _table_i(table, "project")
    lines += ["", "n: successful trials (reached the goal at rest, no collision, no bus violation). Δ|d|, Δθ: "
              "the pose at time t against the reference at t. λ: max over all wheels of ‖v_w‖(1 − cos 2Δδ), "
              "while moving; max slip: the largest lateral slip speed over all wheels. v, a, jerk: mean |·| per "
              "axis while moving, jerk divided by dt. Time to goal: until the robot stays at the goal at rest.",
              "", "## Table I: dynamic performance, paper's definitions (as the authors' code computes them; "
              "paper's value in brackets)", ""]
    lines += _table_i(table, "paper")
    periods = [row.get("paper", {}).get("sample_period_s", {}).get("p50") for row in table.values()]
    periods = [p for p in periods if p is not None and math.isfinite(p)]
    fronts: list[str] = next((row["paper"]["front_wheels"] for row in table.values()
                   if row.get("paper", {}).get("front_wheels")), [])
    lines += ["", "n: trials with a planned trajectory that was followed (the paper's success: the optimizer "
              "returned one), arrived or not. Δ|d|, Δθ: per reference point, the nearest recorded pose by xy. "
              f"λ: max over the front wheels ({', '.join(fronts) or 'the largest x'}) of ‖v_w‖(1 − cos 2Δδ) "
              "(the printed max v·cos Δδ is a typo: a perfect wheel would score λ = v). v, a: mean |twist|, "
              "|Δv/Δt| over every sample, standstill included; |Δa|: the authors' \"jerk\", not divided by dt"
              + (f" (record sampled every {periods[0]:.3g} s: × {1 / periods[0]:.0f} gives m/s³)" if periods else "")
              + ". Time to goal: until the robot last moved, arrived or not. See sim/metrics.py.",
              "", "## Table II: success and operation time (paper's definitions; paper's value in brackets)", ""]
    lines += _table_ii(table)
    lines += ["", "Success (project): reached the goal within 0.1 m and 0.05 rad, at rest, no collision, no limit "
              "violation on the bus (independent checker over every VCU frame). Success (paper's definition): the "
              "optimizer returned a trajectory (the authors': IPOPT reported success); W/O Smooth has no optimizer. "
              "Times in s per 20 steps the paper's way: × 20 / N, N the optimizer's node count (the search path's "
              "knots).", "", "## Table II, project's normalisation (s per 20 intervals of the refined output)", ""]
    lines += _table_ii_project(table)
    lines += ["", "## Paired comparison: C-AWS against each baseline on the same pairs", ""]
    lines += _paired(table)
    for method, row in table.items():
        if row.get("failures"):
            lines.append(f"- {LABELS.get(method, method)} failures: " + "; ".join(row["failures"]))
    return "\n".join(lines) + "\n"


def report_from_results(path: str | Path) -> str:
    """The report of a saved ``results.json`` (``caws bench`` writes it), recomputed from its trials.

    :raises ConfigError: the file is missing, not JSON, or not a bench results file.
    """
    p = Path(path)
    try:
        doc = json.loads(p.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such file (caws bench --out DIR writes DIR/results.json)") from None
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise ConfigError(f"{p}: not a readable JSON results file ({exc})") from None
    trials = doc.get("trials") if isinstance(doc, dict) else None
    if not isinstance(trials, list) or not all(isinstance(r, dict) and "method" in r for r in trials):
        raise ConfigError(f"{p}: no 'trials' list of trial results: not a caws bench results.json")
    meta = doc.get("meta") if isinstance(doc.get("meta"), dict) else {}
    return report_markdown(aggregate(trials), meta)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m sim.bench_report RESULTS.json``: print the report of saved results."""
    from bridge.errors import start_up

    args = list(sys.argv[1:] if argv is None else argv)
    if len(args) != 1:
        sys.stderr.write("usage: python -m sim.bench_report RESULTS.json\n")
        return 2
    with start_up("sim.bench_report"):
        sys.stdout.write(report_from_results(args[0]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
