"""`caws bench` end to end on a few car-park pairs: every output is produced and consistent."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from PIL import Image

from sim.bench_report import LABELS, METHODS, aggregate, report_markdown

#: Two short car-park pairs every method solves in a few seconds (3.8 m straight on, 10.4 m with a
#: small heading change): the whole pipeline at a fraction of the cost of the first three pairs.
PAIRS = ("s2-e7", "s5-e0")


def _cell_number(cell: str) -> float:
    """The first number of a report cell ("0.018 (0.154)" → 0.018)."""
    return float(re.match(r"\s*([-\d.]+)", cell)[1])  # type: ignore[index]


@pytest.mark.integration
def test_bench_on_two_short_pairs_produces_all_outputs(tmp_path: Path) -> None:
    out = tmp_path / "bench"
    proc = subprocess.run(
        [sys.executable, "-m", "bridge.cli", "bench", "--only", ",".join(PAIRS), "--jobs", "1", "--out", str(out)],
        capture_output=True, text=True, timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    for name in ("results.json", "report.md", "paths.png", "slide.png", "icm.png"):
        assert (out / name).stat().st_size > 0, name
        assert name in proc.stdout  # it says what it wrote
    for name in ("paths.png", "slide.png", "icm.png"):
        with Image.open(out / name) as img:
            assert img.format == "PNG" and min(img.size) > 200, (name, img.size)
    doc = json.loads((out / "results.json").read_text())
    trials = doc["trials"]
    assert sorted((r["trial"], r["method"]) for r in trials) == sorted((p, m) for p in PAIRS for m in METHODS)
    assert doc["meta"]["jobs"] == 1 and doc["meta"]["trials"] == len(PAIRS)
    for r in trials:
        if r.get("ok"):
            m = r["metrics"]
            assert m["reached"] and m["final_position_error_m"] <= 0.1 and m["final_heading_error_rad"] <= 0.05
            assert not r["bus_violations"] and not m["collided"]
    report = (out / "report.md").read_text()
    assert "with 1 job." in report and "Table I" in report and "Table II" in report
    part_i, part_ii = report.split("## Table II", 1)
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:-1]]
            for line in part_i.splitlines() if line.startswith("| ") and not line.startswith("| Method")}
    table_ii = [line for line in part_ii.splitlines() if line.startswith("| ") and not line.startswith("| Method")]
    assert sorted(rows) == sorted(LABELS.values()) and len(table_ii) == len(METHODS)
    for method in METHODS:
        label = LABELS[method]
        mine = [r for r in trials if r["method"] == method]
        ok = [r for r in mine if r.get("ok")]
        # Table II: the success rate, recomputed from the trials
        line = next(ln for ln in table_ii if ln.split("|")[1].strip() == label)
        assert f"{100 * len(ok) / len(mine):.1f} %" in line.split("|")[2], line
        # Table I: the mean tracking error over the successful trials, recomputed
        if ok:
            mean = sum(r["metrics"]["tracking_error_m"] for r in ok) / len(ok)
            assert _cell_number(rows[label][0]) == pytest.approx(mean, abs=6e-4), rows[label]
    assert "(0.154)" in report  # the paper's C-AWS Δ|d| beside ours


def test_report_says_1_job_not_1_jobs() -> None:
    md = report_markdown({}, {"trials": 1, "machine": "m", "wall_s": 1.0, "jobs": 1, "vehicle": "v", "map": "m"})
    assert "with 1 job." in md
    md = report_markdown({}, {"trials": 1, "machine": "m", "wall_s": 1.0, "jobs": 3, "vehicle": "v", "map": "m"})
    assert "with 3 jobs." in md


def test_help_states_the_jobs_default() -> None:
    proc = subprocess.run([sys.executable, "-m", "bridge.cli", "bench", "--help"], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0
    text = " ".join(proc.stdout.split())
    assert f"default: the CPU count, {os.cpu_count() or 1} here" in text
    assert "--plot-pairs" in text and "--only" in text


@pytest.mark.parametrize(("args", "needle"), [
    (["--only", "s2-e7,s99-e0"], "no trial named s99-e0"),
    (["--plot-pairs", "-1"], "--plot-pairs must be >= 0"),
])
def test_bad_selection_is_a_one_line_error(args: list[str], needle: str, tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, "-m", "bridge.cli", "bench", *args, "--out", str(tmp_path / "b")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and needle in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_bad_method_is_a_one_line_error() -> None:
    proc = subprocess.run([sys.executable, "-m", "bridge.cli", "bench", "--methods", "teleport"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "teleport" in proc.stderr and "Traceback" not in proc.stderr


def test_aggregate_counts_success_only_for_reached_runs() -> None:
    metrics = {"tracking_error_m": 0.1, "heading_error_rad": 0.01, "slide_ratio": 0.0, "slide_ratio_std": 0.0,
               "slip_speed_max": 0.0, "mean_abs_v": [1, 0, 0], "mean_abs_a": [0, 0, 0], "mean_abs_jerk": [0, 0, 0],
               "time_to_goal_s": 10.0, "collided": False}
    base = {"method": "c-aws", "stage": "follow", "knots": 21, "duration_s": 9.0, "follower": "arrived",
            "timing": {"search_s": 0.1, "optimize_s": 0.2, "headless_s": 0.1}, "bus_violations": {}}
    rs = [dict(base, trial="a", ok=True, metrics=metrics),
          dict(base, trial="b", ok=False, metrics=dict(metrics, collided=True))]
    table = aggregate(rs)
    assert table["c-aws"]["success"] == 0.5 and table["c-aws"]["collisions"] == 1
    assert table["c-aws"]["optimize_s_per20"]["mean"] == pytest.approx(0.2)  # 20 intervals
    md = report_markdown(table, {"trials": 2, "machine": "m", "wall_s": 1.0, "jobs": 1, "vehicle": "v", "map": "m"})
    assert "50.0 %" in md


def test_failure_reasons_say_what_went_wrong() -> None:
    from sim.bench_report import failure_reason

    assert failure_reason({"error": "SolverError: x"}) == "SolverError: x"
    assert "limit violations" in failure_reason({"bus_violations": {"angle": 2, "rate": 0}, "metrics": {}})
    assert failure_reason({"bus_violations": {}, "metrics": {"collided": True}, "follower": "arrived"}) == (
        "collision (follower arrived)")
    assert failure_reason({"reason": "left the tolerance tube", "metrics": {}}) == "left the tolerance tube"
    assert "0.200 m" in failure_reason({"metrics": {"final_position_error_m": 0.2, "final_heading_error_rad": 0.0}})
