"""`caws bench` end to end on a few car-park pairs: every output is produced and consistent."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from PIL import Image

from bridge.errors import ConfigError
from sim.bench_report import LABELS, METHODS, aggregate, report_from_results, report_markdown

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
    t1 = {r[0]: r for r in _rows(_section(report, "Table I: dynamic performance, project's"))}
    p1 = {r[0]: r for r in _rows(_section(report, "Table I: dynamic performance, paper's"))}
    t2 = {r[0]: r for r in _rows(_section(report, "Table II: success"))}
    assert sorted(t1) == sorted(p1) == sorted(t2) == sorted(LABELS.values())
    for method in METHODS:
        label = LABELS[method]
        mine = [r for r in trials if r["method"] == method]
        ok = [r for r in mine if r.get("ok")]
        followed = [r for r in mine if r.get("stage") == "follow" and "timing" in r]
        for r in followed:  # every followed trial carries the paper family, front axle named
            assert r["metrics"]["paper"]["front_wheels"] == ["FL", "FR"], r["metrics"]["paper"]
        # Table II: both success rates, recomputed from the trials
        assert t2[label][1] == f"{100 * len(ok) / len(mine):.1f} %", t2[label]
        if method != "search":
            assert t2[label][2].startswith(f"{100 * len(followed) / len(mine):.1f} %"), t2[label]
        # Table I: the mean tracking error over each family's trials, recomputed
        if ok:
            mean = sum(r["metrics"]["tracking_error_m"] for r in ok) / len(ok)
            assert _cell_number(t1[label][2]) == pytest.approx(mean, abs=6e-4), t1[label]
        if followed:
            mean = sum(r["metrics"]["paper"]["tracking_error_m"] for r in followed) / len(followed)
            assert _cell_number(p1[label][2]) == pytest.approx(mean, abs=6e-4), p1[label]
    paired = _rows(_section(report, "Paired comparison, project's"))
    assert {r[2] for r in paired} <= {LABELS[m] for m in METHODS if m != "c-aws"}
    assert all(r[-1] in {"holds", "not shown", "reversed", "too few pairs"} for r in paired)
    assert "(0.154)" in report  # the paper's C-AWS Δ|d| beside ours


@pytest.mark.integration
@pytest.mark.faults
@pytest.mark.parametrize("sig", ["SIGTERM", "SIGKILL"])
def test_killing_the_bench_ends_its_workers(sig: str, tmp_path: Path) -> None:
    """kill (TERM or -9) of a running ``caws bench --jobs 2``: its two worker processes end too,
    instead of running the rest of their trials on both cores."""
    import signal

    from sim.stack_probe import descendants, poll, stop_process

    proc = subprocess.Popen(
        [sys.executable, "-m", "bridge.cli", "bench", "--pairs", "3", "--jobs", "2", "--out", str(tmp_path / "b")],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    workers: list[int] = []
    try:
        def spawned() -> list[int]:
            kids = [k for k in descendants(proc.pid) if "multiprocessing.spawn" in _cmdline(k)]
            return kids if len(kids) >= 2 else []

        workers = poll(spawned, 120.0, "the bench's two workers")
        proc.send_signal(getattr(signal, sig))
        proc.wait(timeout=30)
        poll(lambda: not any(_alive(w) for w in workers), 30.0, "the workers to end after the bench")
    finally:
        stop_process(proc, grace_s=5.0, pids=workers)


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def _alive(pid: int) -> bool:
    """True while ``pid`` exists and is not a zombie."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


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


def _metrics(err: float, lam: float = 1e-4, reached: bool = True, **paper: float) -> dict[str, Any]:
    """A trial's metrics dict (project family, with a paper family nested as run_trial's to_json gives)."""
    pm = {"tracking_error_m": err / 2, "heading_error_rad": 0.01, "max_tracking_error_m": err, "slide_ratio": lam / 2,
          "slide_ratio_std": lam, "mean_abs_v": [0.8, 0.1, 0.05], "mean_abs_a": [0.2, 0.1, 0.05],
          "mean_abs_jerk": [0.01, 0.01, 0.01], "time_to_goal_s": 12.0, "sample_period_s": 0.02,
          "front_wheels": ["FL", "FR"]}
    pm.update(paper)
    return {"tracking_error_m": err, "heading_error_rad": 0.01, "max_tracking_error_m": 2 * err, "slide_ratio": lam,
            "slide_ratio_std": lam, "slip_speed_mean": 0.0, "slip_speed_max": 0.0, "mean_abs_v": [1, 0, 0],
            "mean_abs_a": [0, 0, 0], "mean_abs_jerk": [0, 0, 0], "time_to_goal_s": 10.0 if reached else None,
            "final_position_error_m": 0.01 if reached else 1.0, "final_heading_error_rad": 0.0, "collided": False,
            "reached": reached, "paper": pm}


def _trial(name: str, method: str, metrics: dict[str, Any] | None, ok: bool = True, knots: int = 21,
           search_knots: int | None = None) -> dict[str, Any]:
    r: dict[str, Any] = {"trial": name, "method": method, "ok": ok, "stage": "follow", "knots": knots,
                         "duration_s": 9.0, "follower": "arrived" if ok else "failed", "bus_violations": {},
                         "timing": {"search_s": 0.1, "optimize_s": 0.2, "headless_s": 0.1}, "metrics": metrics}
    if search_knots is not None:
        r["search_knots"] = search_knots
    return r


def _synthetic(n: int = 12) -> list[dict[str, Any]]:
    """C-AWS tracks 0.05 m better than OMNI on every pair, the same as S-AWS give or take ±0.01 m
    alternating, and 0.05 m worse than W/O Smooth."""
    results = []
    for i in range(n):
        name = f"s{i}-e0"
        base = 0.1 + 0.01 * i
        wiggle = 0.01 if i % 2 else -0.01
        results += [
            _trial(name, "c-aws", _metrics(base)),
            _trial(name, "omni", _metrics(base + 0.05)),
            _trial(name, "s-aws", _metrics(base + wiggle)),
            _trial(name, "search", _metrics(base - 0.05)),
        ]
    return results


META = {"trials": 2, "machine": "m", "wall_s": 1.0, "jobs": 1, "vehicle": "v", "map": "m"}


def _section(md: str, title: str) -> str:
    """The text of the report section whose heading starts with ``title`` (up to the next heading)."""
    part = md.split("\n## " + title, 1)[1] if ("\n## " + title) in md else md.split("\n### " + title, 1)[1]
    return re.split(r"\n#{2,3} ", part, maxsplit=1)[0]


def _rows(section: str) -> list[list[str]]:
    """The body rows of the markdown tables in ``section``, as cells (an escaped ``\\|`` stays in its cell)."""
    return [[c.strip() for c in re.split(r"(?<!\\)\|", line)[1:-1]] for line in section.splitlines()
            if line.startswith("| ") and not line.startswith("| Method") and not line.startswith("| Metric")]


def test_aggregate_counts_success_only_for_reached_runs() -> None:
    rs = [_trial("a", "c-aws", _metrics(0.1)),
          _trial("b", "c-aws", dict(_metrics(0.3, reached=False), collided=True), ok=False)]
    table = aggregate(rs)
    assert table["c-aws"]["success"] == 0.5 and table["c-aws"]["collisions"] == 1
    assert table["c-aws"]["optimize_s_per20"]["mean"] == pytest.approx(0.2)  # 20 intervals
    md = report_markdown(table, META)
    assert "50.0 %" in md


def test_the_paper_family_counts_every_followed_plan_and_the_project_family_only_successes() -> None:
    rs = [_trial("a", "c-aws", _metrics(0.1)), _trial("b", "c-aws", _metrics(0.3, reached=False), ok=False),
          {"trial": "c", "method": "c-aws", "ok": False, "stage": "plan", "error": "PlannerTimedOut: x"}]
    row = aggregate(rs)["c-aws"]
    assert row["success"] == pytest.approx(1 / 3) and row["success_paper"] == pytest.approx(2 / 3)
    assert row["tracking_error_m"]["n"] == 1 and row["tracking_error_m"]["mean"] == pytest.approx(0.1)
    # the paper family: both followed trials, arrived or not; its own values (half the project's here)
    assert row["paper"]["trials"] == 2 and row["paper"]["tracking_error_m"]["mean"] == pytest.approx(0.1)
    assert row["paper"]["time_to_goal_s"]["mean"] == 12.0 and row["paper"]["mean_vx"]["mean"] == 0.8
    assert row["time_to_goal_s"]["mean"] == 10.0 and row["mean_vx"]["mean"] == 1.0
    md = report_markdown(aggregate(rs), META)
    t2 = {r[0]: r for r in _rows(_section(md, "Table II: success"))}
    assert t2["C-AWS"][1] == "33.3 %" and t2["C-AWS"][2].startswith("66.7 %") and "(98 %)" in t2["C-AWS"][2]
    p1 = {r[0]: r for r in _rows(_section(md, "Table I: dynamic performance, paper's"))}
    j1 = {r[0]: r for r in _rows(_section(md, "Table I: dynamic performance, project's"))}
    assert p1["C-AWS"][1] == "2" and p1["C-AWS"][2] == "0.100 (0.154)"
    assert j1["C-AWS"][1] == "1" and j1["C-AWS"][2] == "0.100 (0.154)"
    assert p1["C-AWS"][-1] == "12.0" and j1["C-AWS"][-1] == "10.0"  # time to goal in both


def test_per_20_steps_the_paper_way_divides_by_the_optimizer_nodes() -> None:
    # 21 output knots (20 intervals) but 11 search nodes: the paper's ×20/11, the project's ×20/20
    rs = [_trial("a", "c-aws", _metrics(0.1), knots=21, search_knots=11)]
    row = aggregate(rs)["c-aws"]
    assert row["optimize_s_per20"]["mean"] == pytest.approx(0.2)
    assert row["optimize_s_per20_paper"]["mean"] == pytest.approx(0.2 * 20 / 11)
    # without search_knots (results of before the lead recorded it), N = knots
    row = aggregate([_trial("a", "c-aws", _metrics(0.1), knots=21)])["c-aws"]
    assert row["optimize_s_per20_paper"]["mean"] == pytest.approx(0.2 * 20 / 21)
    md = report_markdown(aggregate(rs), META)
    t2 = {r[0]: r for r in _rows(_section(md, "Table II: success"))}
    assert t2["C-AWS"][4].startswith(f"{0.2 * 20 / 11:.3f}±") and "(1.568±1.2595)" in t2["C-AWS"][4]


def test_paired_comparison_says_holds_not_shown_and_reversed() -> None:
    table = aggregate(_synthetic())
    paired = table["c-aws"]["paired"]
    omni, saws, search = (paired["project"][b]["tracking_error_m"] for b in ("omni", "s-aws", "search"))
    assert (omni["n"], omni["wins"], omni["verdict"]) == (12, 12, "holds")
    assert omni["mean_diff"] == pytest.approx(-0.05) and omni["ci_high"] < 0
    assert (saws["wins"], saws["losses"], saws["verdict"]) == (6, 6, "not shown")
    assert saws["ci_low"] < 0 < saws["ci_high"]
    assert (search["losses"], search["verdict"]) == (12, "reversed")
    # the paper family pairs its own values (tracking error halved here): same verdicts, half the difference
    assert paired["paper"]["omni"]["tracking_error_m"]["mean_diff"] == pytest.approx(-0.025)
    assert paired["paper"]["omni"]["tracking_error_m"]["verdict"] == "holds"
    md = report_markdown(table, META)
    for title in ("Paired comparison, project's", "Paired comparison, paper's"):
        rows = {(r[0], r[2]): r for r in _rows(_section(md, title))}
        assert rows[("Δ\\|d\\| (m)", "OMNI")][-1] == "holds"
        assert rows[("Δ\\|d\\| (m)", "OMNI")][4] == "12/0/0"
        assert rows[("Δ\\|d\\| (m)", "OMNI")][-2] == "C-AWS better"  # the paper: 0.154 against 0.236
        assert rows[("Δ\\|d\\| (m)", "S-AWS")][-1] == "not shown"
        assert rows[("Δ\\|d\\| (m)", "W/O Smooth")][-1] == "reversed"
        # every other metric is equal on every pair here: all ties, a zero interval, not shown
        assert rows[("Δθ (rad)", "OMNI")][4] == "0/0/12" and rows[("Δθ (rad)", "OMNI")][-1] == "not shown"
    # 12 metrics × 3 baselines; only Δ|d| differs: one each way, the rest not shown
    assert "All 36 comparisons: 1 holds, 34 not shown, 1 reversed, 0 too few pairs." in md


def test_paired_comparison_is_deterministic() -> None:
    a, b = aggregate(_synthetic())["c-aws"]["paired"], aggregate(_synthetic())["c-aws"]["paired"]
    assert json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


def test_paired_comparison_with_one_pair_gives_no_verdict() -> None:
    table = aggregate(_synthetic(1))
    s = table["c-aws"]["paired"]["project"]["omni"]["tracking_error_m"]
    assert s["n"] == 1 and s["verdict"] == "too few pairs"
    assert "too few pairs" in report_markdown(table, META)
    # C-AWS alone: no comparison, and the report says so
    alone = aggregate([r for r in _synthetic(2) if r["method"] == "c-aws"])
    assert alone["c-aws"]["paired"] == {"project": {}, "paper": {}, "n_boot": 10000, "seed": 13, "min_pairs": 6,
                                        "level": 0.95}
    assert "No baseline to compare with." in report_markdown(alone, META)


def test_header_states_plant_and_search_settings_when_known() -> None:
    md = report_markdown({}, dict(META, plant="dynamic", search="authors()"))
    assert "Plant: dynamic." in md and "Search settings: authors()." in md
    md = report_markdown({}, dict(META, search={"max_expansions": 200000, "preset": "defaults"}))
    assert "Search settings: max_expansions=200000, preset=defaults." in md and "Plant:" not in md


def test_report_from_saved_results_equals_the_report_of_the_trials(tmp_path: Path) -> None:
    trials = _synthetic(4)
    meta = dict(META, trials=4, plant="kinematic")
    path = tmp_path / "results.json"
    path.write_text(json.dumps({"meta": meta, "table": {"stale": True}, "trials": trials}))
    md = report_from_results(path)
    assert md == report_markdown(aggregate(trials), meta)
    assert "Plant: kinematic." in md and "(4 trials × 4 methods, lockstep)" in md


@pytest.mark.parametrize(("content", "needle"), [
    (None, "no such file"),
    ("{not json", "not a readable JSON results file"),
    ('{"meta": {}}', "not a caws bench results.json"),
    ('[1, 2]', "not a caws bench results.json"),
])
def test_report_from_a_bad_results_file_is_a_one_line_error(tmp_path: Path, content: str | None,
                                                           needle: str) -> None:
    path = tmp_path / "results.json"
    if content is not None:
        path.write_text(content)
    with pytest.raises(ConfigError, match=needle):
        report_from_results(path)
    proc = subprocess.run([sys.executable, "-m", "sim.bench_report", str(path)], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 2 and needle in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_failure_reasons_say_what_went_wrong() -> None:
    from sim.bench_report import failure_reason

    assert failure_reason({"error": "SolverError: x"}) == "SolverError: x"
    assert "limit violations" in failure_reason({"bus_violations": {"angle": 2, "rate": 0}, "metrics": {}})
    assert failure_reason({"bus_violations": {}, "metrics": {"collided": True}, "follower": "arrived"}) == (
        "collision (follower arrived)")
    assert failure_reason({"reason": "left the tolerance tube", "metrics": {}}) == "left the tolerance tube"
    assert "0.200 m" in failure_reason({"metrics": {"final_position_error_m": 0.2, "final_heading_error_rad": 0.0}})
