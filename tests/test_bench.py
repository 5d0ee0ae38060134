"""`caws bench` end to end on a few car-park pairs: every output is produced and consistent."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from sim.bench import METHODS, aggregate, report_markdown


@pytest.mark.integration
def test_bench_on_three_pairs_produces_all_outputs(tmp_path: Path) -> None:
    out = tmp_path / "bench"
    proc = subprocess.run(
        [sys.executable, "-m", "bridge.cli", "bench", "--pairs", "3", "--jobs", "2", "--out", str(out)],
        capture_output=True, text=True, timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    for name in ("results.json", "report.md", "paths.png", "slide.png", "icm.png"):
        assert (out / name).stat().st_size > 0, name
    doc = json.loads((out / "results.json").read_text())
    assert len(doc["trials"]) == 3 * len(METHODS)
    assert {r["method"] for r in doc["trials"]} == set(METHODS)
    report = (out / "report.md").read_text()
    assert "Table I" in report and "Table II" in report and "(0.154)" in report  # the paper's C-AWS Δ|d|
    for r in doc["trials"]:
        if r.get("ok"):
            m = r["metrics"]
            assert m["reached"] and m["final_position_error_m"] <= 0.1 and m["final_heading_error_rad"] <= 0.05
            assert not r["bus_violations"]
    assert (out / "paths.png").read_bytes()[:4] == b"\x89PNG"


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
    from sim.bench import failure_reason

    assert failure_reason({"error": "SolverError: x"}) == "SolverError: x"
    assert "limit violations" in failure_reason({"bus_violations": {"angle": 2, "rate": 0}, "metrics": {}})
    assert failure_reason({"bus_violations": {}, "metrics": {"collided": True}, "follower": "arrived"}) == (
        "collision (follower arrived)")
    assert failure_reason({"reason": "left the tolerance tube", "metrics": {}}) == "left the tolerance tube"
    assert "0.200 m" in failure_reason({"metrics": {"final_position_error_m": 0.2, "final_heading_error_rad": 0.0}})
