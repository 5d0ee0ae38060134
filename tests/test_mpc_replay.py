"""benchmarks/mpc_replay_bench.py: a recording of the follower's MPC problems replays the closed loop.

The bench compares IPOPT variants on the problems one closed-loop run posed. That comparison means
something only if the recording holds each problem whole (measured state, reference window, wheel
angles and the warm start the follower had): then the shipped MPC, replayed, gives every solution
the closed loop got, bit for bit, and a variant that changes the solver gives other ones.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
#: a short W/O Smooth trial (33 follower steps in the committed bench)
TRIAL = "s0-e6"


@pytest.fixture(scope="module")
def bench() -> ModuleType:
    """The script as a module (not in a package; loaded by path)."""
    spec = importlib.util.spec_from_file_location("mpc_replay_bench", ROOT / "benchmarks" / "mpc_replay_bench.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["mpc_replay_bench"] = mod
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def recording(bench: ModuleType) -> dict[str, Any]:
    return bench.record("search", [TRIAL])  # type: ignore[no-any-return]


def test_the_shipped_mpc_replays_every_closed_loop_solution_exactly(bench: ModuleType, recording: dict[str, Any],
                                                                     tmp_path: Path) -> None:
    path = tmp_path / "rec.npz"
    bench.save(recording, path)
    loaded = bench.load(path)
    assert loaded["vehicle"] == recording["vehicle"] and loaded["params"] == recording["params"]
    n = len(recording["arrays"]["s0"])
    assert n > 10 and recording["arrays"]["warm"].sum() >= n - 2  # warm starts after the first solves
    # a variant that stops IPOPT after one iteration must give other solutions: the options reach it
    lines, deviation = bench.replay(loaded, [("base", {}), ("one", {"ipopt.max_iter": 1})])
    assert len(lines) == 2 and lines[0].lstrip().startswith("base")
    assert np.all(deviation[0] == 0.0), "the replay is not the closed loop's problem"
    assert deviation[1].max() > 1e-6


def test_a_variant_on_the_warm_instance_only_leaves_the_first_cold_solve_alone(
        bench: ModuleType, recording: dict[str, Any]) -> None:
    _, deviation = bench.replay(recording, [("base", {}), ("w", {"w.ipopt.max_iter": 1})])
    cold = ~recording["arrays"]["warm"]
    assert cold.any() and np.all(deviation[1][cold] == 0.0)
    assert deviation[1][~cold].max() > 1e-6


@pytest.mark.parametrize("spec", ["noname", "x:", "x:key", ":a=1"])
def test_a_malformed_variant_is_refused_with_the_expected_form(bench: ModuleType, spec: str) -> None:
    with pytest.raises(SystemExit, match="KEY=VALUE"):
        bench.parse_variant(spec)


def test_a_variant_value_keeps_its_type(bench: ModuleType) -> None:
    assert bench.parse_variant("v:a=3,b=1e-4,c=adaptive") == ("v", {"a": 3, "b": 1e-4, "c": "adaptive"})


def test_the_fatrop_variant_solves_the_same_problem(bench: ModuleType, recording: dict[str, Any]) -> None:
    """The stage-ordered NLP fatrop solves is the shipped one re-arranged: the same optimum (to the
    solvers' tolerances) on every recorded problem, from a cold start each time. At fatrop's tol
    1e-4, IPOPT's acceptable level here: at 1e-6 fatrop crawls on the dual infeasibility once it
    has the optimum (7 of these 33 problems ran to 1,001 iterations)."""
    lines, deviation = bench.replay(recording, [("base", {}), ("fatrop", {"tol": 1e-4, "mu_init": 1e-2})])
    assert "0 failed" in lines[1], lines[1]
    assert float(np.median(deviation[1])) < 1e-2 and float(deviation[1].max()) < 0.2, deviation[1]


def test_a_failed_fatrop_solve_is_redone_by_ipopt(bench: ModuleType, recording: dict[str, Any]) -> None:
    """The closed-loop experiment's fallback: fatrop stopped after one iteration fails, the shipped
    IPOPT MPC gives the command."""
    a = recording["arrays"]
    cls = bench._FatropWithFallback
    cls.options, cls.fallbacks = {"max_iter": 1}, 0
    m = cls(recording["vehicle"], recording["params"])
    wa = None if np.isnan(a["wa"][0]).all() else a["wa"][0]
    sol = m.solve(a["s0"][0], a["ref"][0], wa)
    assert cls.fallbacks == 1 and sol.ok
    assert np.array_equal(np.concatenate([sol.states.ravel(), sol.controls.ravel()]), a["solution"][0])
