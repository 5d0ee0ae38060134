"""A user's first ``caws plan``: wall time of fresh processes, the trajectory's own timing fields, and
the import time of ``caws`` itself (issue 12).

Each run is a new ``caws plan --method M --json OUT`` process on one of 6 of the paper's car-park
pairs; the methods alternate pair by pair, so load from other users of the machine falls on both
alike. Printed per method: wall p50/p95 (process start to exit, measured here) and p50/p95 of
``timing.setup_s`` (imports and per-map set-up before the search), ``search_s``, ``optimize_s`` and
``headless_s`` from the trajectory document.

Two disk-cache states: ``warm`` (the user's ``$CAWS_CACHE_DIR`` as it is: a second ``caws plan``
process, the usual case) and, with ``--first``, ``first`` (every run with an empty cache directory
of its own: the very first process on a machine, which compiles the optimizer's stage functions
and builds the distance field).

Two bytecode states: ``pyc`` (Python's compiled-module cache in use, as on a user's machine after
their first run: the processes get a private ``PYTHONPYCACHEPREFIX``, filled by the untimed run, and
``PYTHONDONTWRITEBYTECODE`` unset) and, with ``--no-pyc`` too, ``no pyc`` (every process compiles the
project's modules from source: what these sandbox machines do, whose environment sets
``PYTHONDONTWRITEBYTECODE=1``; the site-packages are compiled at install either way).

Then ``python -X importtime`` of ``import bridge.cli`` and of a whole ``caws plan --method search``
run: total import time and the top importers by self and by cumulative time.

Usage: ``.venv/bin/python benchmarks/cold_plan_bench.py [--runs 1] [--first] [--no-pyc] [--methods search,c-aws]``
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bridge.model.maps import parking_lot_pairs
from sim.calibration import calibrate

#: 6 of the paper's 100 pairs (start i, end j), spread over the car park.
PAIRS = ((0, 0), (1, 7), (3, 4), (5, 1), (6, 8), (8, 5))
FIELDS = ("setup_s", "search_s", "optimize_s", "headless_s")


def _pose(p: np.ndarray) -> str:
    return ",".join(f"{v:.6f}" for v in p)


def caws_command() -> list[str]:
    """The installed ``caws`` next to this interpreter, else ``python -m`` of its entry point."""
    exe = Path(sys.executable).with_name("caws")
    return [str(exe)] if exe.exists() else [sys.executable, "-c", "import sys; from bridge.cli import main; "
                                            "sys.exit(main())"]


def run_once(method: str, start: np.ndarray, goal: np.ndarray, env: dict[str, str]) -> dict[str, float]:
    """One fresh ``caws plan`` process: its wall time and the trajectory's timing fields."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "plan.json"
        cmd = [*caws_command(), "plan", "--method", method, "--start", _pose(start), "--goal", _pose(goal),
               "--json", str(out)]
        t0 = time.perf_counter()
        done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
        wall = time.perf_counter() - t0
        if done.returncode != 0:
            return {"wall_s": wall, "failed": 1.0}
        doc = json.loads(out.read_text())
    timing = doc.get("timing", {})
    return {"wall_s": wall, **{k: float(timing.get(k, math.nan)) for k in FIELDS}, "failed": 0.0}


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else math.nan


def summary(label: str, rows: list[dict[str, float]]) -> str:
    ok = [r for r in rows if not r["failed"]]
    parts = [f"{label}: {len(ok)}/{len(rows)} ok, wall p50 {pct([r['wall_s'] for r in rows], 50):.3f} s "
             f"p95 {pct([r['wall_s'] for r in rows], 95):.3f} s"]
    for k in FIELDS:
        vals = [r[k] for r in ok]
        parts.append(f"{k} p50 {pct(vals, 50) * 1e3:.1f} ms p95 {pct(vals, 95) * 1e3:.1f} ms")
    return "; ".join(parts)


def child_env(pycache: str | None) -> dict[str, str]:
    """The environment of a timed process: with ``pycache`` a bytecode cache directory (Python's
    default behaviour, here in a private place), else no bytecode writes at all."""
    env = dict(os.environ)
    if pycache is None:
        env["PYTHONDONTWRITEBYTECODE"] = "1"
        env.pop("PYTHONPYCACHEPREFIX", None)
    else:
        env.pop("PYTHONDONTWRITEBYTECODE", None)
        env["PYTHONPYCACHEPREFIX"] = pycache
    return env


def bench(methods: list[str], runs: int, first: bool, no_pyc: bool) -> None:
    pairs = {(i, j): (s, g) for i, j, s, g in parking_lot_pairs()}
    states = [("warm", True)] + ([("warm", False)] if no_pyc else []) + ([("first", True)] if first else [])
    with tempfile.TemporaryDirectory(prefix="caws-pyc-") as pycache_dir:
        for state, pyc in states:
            rows: dict[str, list[dict[str, float]]] = {m: [] for m in methods}
            if state == "warm":  # one untimed run per method fills the caches like any earlier process
                s, g = pairs[PAIRS[0]]
                for m in methods:
                    run_once(m, s, g, child_env(pycache_dir if pyc else None))
            for _ in range(runs):
                for ij in PAIRS:
                    s, g = pairs[ij]
                    for m in methods:
                        tmp = None
                        if state == "first":  # a fresh machine: empty disk cache and bytecode cache
                            tmp = tempfile.mkdtemp(prefix="caws-cold-")
                            env = child_env(os.path.join(tmp, "pyc"))
                            env["CAWS_CACHE_DIR"] = tmp
                        else:
                            env = child_env(pycache_dir if pyc else None)
                        try:
                            rows[m].append(run_once(m, s, g, env))
                        finally:
                            if tmp:
                                shutil.rmtree(tmp, ignore_errors=True)
            label = f"{state} disk cache, {'pyc' if pyc else 'no pyc'}"
            for m in methods:
                print(summary(f"cold caws plan --method {m} [{label}]", rows[m]), flush=True)


def import_times(args: list[str], pycache: str, top: int = 8) -> str:
    """``python -X importtime`` of ``args`` with the bytecode cache ``pycache`` (filled by an untimed run
    first): total, and the top importers by self and cumulative µs."""
    env = child_env(pycache)
    subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=600, env=env)
    done = subprocess.run([sys.executable, "-X", "importtime", *args], capture_output=True, text=True, timeout=600,
                          env=env)
    rows = []
    for line in done.stderr.splitlines():
        if not line.startswith("import time:") or "self [us]" in line:
            continue
        self_us, cum_us, name = line[len("import time:"):].split("|")
        rows.append((int(self_us), int(cum_us), name.rstrip(), len(name) - len(name.lstrip())))
    total = sum(r[0] for r in rows)
    by_self = sorted(rows, key=lambda r: -r[0])[:top]
    top_level = sorted((r for r in rows if r[3] == 1), key=lambda r: -r[1])[:top]
    return (f"total {total / 1e3:.0f} ms in {len(rows)} modules\n"
            "  top-level packages by cumulative: "
            + ", ".join(f"{n.strip()} {c / 1e3:.0f} ms" for _, c, n, _ in top_level)
            + "\n  modules by self time: " + ", ".join(f"{n.strip()} {s / 1e3:.0f} ms" for s, _, n, _ in by_self))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=1, help="passes over the 6 pairs (default 1)")
    ap.add_argument("--methods", default="search,c-aws", help="comma-separated methods (default search,c-aws)")
    ap.add_argument("--first", action="store_true", help="also run every process with an empty disk cache")
    ap.add_argument("--no-pyc", action="store_true",
                    help="also run with no bytecode cache (every process compiles the project's modules)")
    args = ap.parse_args()
    print(calibrate(), flush=True)
    print(f"load average {os.getloadavg()[0]:.2f}, {os.cpu_count()} CPUs", flush=True)
    print(f"this environment: PYTHONDONTWRITEBYTECODE={os.environ.get('PYTHONDONTWRITEBYTECODE', '(unset)')}",
          flush=True)
    bench([m.strip() for m in args.methods.split(",") if m.strip()], max(1, args.runs), args.first, args.no_pyc)
    s, g = parking_lot_pairs()[0][2:]
    plan = ["-c", "import sys; from bridge.cli import main; sys.exit(main())", "plan", "--method", "search",
            "--start", _pose(s), "--goal", _pose(g)]
    with tempfile.TemporaryDirectory(prefix="caws-pyc-") as pycache:
        print("import bridge.cli (pyc): " + import_times(["-c", "import bridge.cli"], pycache))
        print("caws plan --method search (all imports of the run, pyc): " + import_times(plan, pycache))
    return 0


if __name__ == "__main__":
    sys.exit(main())
