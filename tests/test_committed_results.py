"""The committed benchmark results (benchmarks/results/) are reproducible and the README quotes them.

Lockstep is deterministic and the bench's budgets count work (expansions, solver iterations), not
wall time, so a rerun of any committed trial on this machine kind must give the very same metrics:
the test reruns three of them (three methods, three pairs) and compares every metric exactly. A
change to the planner, the follower, the VCU or the plant that moves a number fails here until the
results are regenerated (``caws bench`` with the command recorded in ``results.json``).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest

from sim.bench import BenchConfig, run_trial
from sim.bench_trials import Trial

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "carpark"
#: (committed run, method, trial): three methods on three pairs of the main run, each a success there
#: (checked below), and on the ±90° vehicle a pair that failed before its wheels were planned as
#: servos that stop at ±90° (s3-e4: a 155° rest turn given 1.6 s, 0.74 rad off the reference), and
#: one bicycle pair (locked rear wheels through the VCU and the plant).
RERUN = (("default", "c-aws", "s0-e1"), ("default", "omni", "s1-e4"), ("default", "s-aws", "s6-e8"),
         ("c-aws-90deg", "c-aws", "s3-e4"), ("c-aws-bicycle", "c-aws", "s2-e5"))


def _committed(settings: str) -> dict[str, Any]:
    """The results.json of one committed run (a directory of benchmarks/results/carpark)."""
    path = RESULTS / settings / "results.json"
    if not path.exists():
        pytest.fail(f"{path.relative_to(ROOT)} is not committed (run `caws bench --search both --out "
                    f"{RESULTS.relative_to(ROOT)}`)")
    return json.loads(path.read_text())


def _same(a: Any, b: Any, where: str) -> list[str]:
    """Every difference between two JSON values (floats compared exactly, NaN equal to NaN)."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = [f"{where}.{k}: missing in the rerun" for k in a if k not in b]
        return out + [d for k in a if k in b for d in _same(a[k], b[k], f"{where}.{k}")]
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return [f"{where}: length {len(a)} committed, {len(b)} rerun"]
        return [d for i, (x, y) in enumerate(zip(a, b, strict=True)) for d in _same(x, y, f"{where}[{i}]")]
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return []
    return [] if a == b else [f"{where}: {a!r} committed, {b!r} rerun"]


@pytest.mark.parametrize(("settings", "method", "trial"), RERUN)
def test_a_committed_trial_reruns_to_the_same_metrics(settings: str, method: str, trial: str) -> None:
    doc = _committed(settings)
    meta = doc["meta"]
    committed = next((r for r in doc["trials"] if r["trial"] == trial and r["method"] == method), None)
    assert committed is not None, f"{trial}/{method} is not in the committed {settings} results"
    assert committed.get("ok"), f"pick a successful committed trial, {trial}/{method} failed: {committed.get('error')}"
    config = BenchConfig(None, meta.get("vehicle"), meta["plant"], meta["search"])
    rerun = run_trial(Trial(trial, tuple(committed["start"]), tuple(committed["goal"])), method, config)
    rerun = json.loads(json.dumps(rerun))  # as committed: tuples become lists, floats round-trip exactly
    keys = ("ok", "stage", "follower", "knots", "search_knots", "followed_by", "bus_violations", "metrics")
    diffs = [d for k in keys for d in _same(committed.get(k), rerun.get(k), k)]
    from sim.bench import numerics_packages

    installed, recorded = numerics_packages(), meta.get("packages")
    versions = ("" if recorded in (None, installed) else
                f"\n(the run used {recorded}, this environment has {installed}: other versions change the "
                "last bits, regenerate the results with the command in results.json)")
    assert not diffs, "rerun differs from the committed results:\n" + "\n".join(diffs[:20]) + versions


def test_the_committed_tables_are_the_committed_trials() -> None:
    """results.json's table is the aggregate of its own trials (nobody edited one without the other)."""
    from sim.bench_report import aggregate

    for settings in ("default", "authors", "c-aws-90deg", "c-aws-bicycle"):
        doc = _committed(settings)
        assert json.loads(json.dumps(aggregate(doc["trials"]))) == doc["table"]


def test_the_readme_tables_are_the_committed_reports() -> None:
    """Every table row in the README's benchmark block is a row of a committed report.md, so the
    README cannot quote a figure the committed results do not hold."""
    readme = (ROOT / "README.md").read_text()
    start, end = "<!-- bench-tables: start -->", "<!-- bench-tables: end -->"
    assert start in readme and end in readme, "README lost its benchmark block markers"
    block = readme[readme.index(start):readme.index(end)]
    rows = [line for line in block.splitlines() if line.startswith("| ") and not line.startswith("| Method")]
    assert len(rows) >= 8, "the block should quote Tables I and II"
    reports = "\n".join((p / "report.md").read_text() for p in sorted(RESULTS.iterdir()) if (p / "report.md").exists())
    missing = [r for r in rows if r not in reports.splitlines()]
    assert not missing, "README rows not in any committed report.md:\n" + "\n".join(missing)
