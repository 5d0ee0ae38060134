"""benchmarks/mpc_replay_bench.py: a recording of the follower's MPC problems replays the closed loop.

The bench compares solver variants on the problems one closed-loop run posed. That comparison means
something only if the recording holds each problem whole (measured state, reference window, wheel
angles and the warm start the follower had): then the shipped MPC, replayed, gives every solution
the closed loop got, bit for bit, and a variant that changes the solver gives other ones.
"""

from __future__ import annotations

import importlib.util
import re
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
    assert n > 10 and recording["arrays"]["has_last"].sum() >= n - 2  # warm starts after the first solves
    # a variant that stops fatrop after one iteration must give other solutions (IPOPT's): the
    # options reach it
    lines, deviation, _ = bench.replay(loaded, [("base", {}), ("one", {"fatrop.max_iter": 1})])
    assert len(lines) == 2 and lines[0].lstrip().startswith("base")
    assert np.all(deviation[0] == 0.0), "the replay is not the closed loop's problem"
    assert deviation[1].max() > 1e-6
    assert "0 failed, 0 IPOPT fallbacks" in lines[0], lines[0]
    # one fatrop iteration from the shifted previous solution rarely converges: IPOPT redoes the rest
    fallbacks = int(re.search(r"(\d+) IPOPT fallbacks", lines[1]).group(1))  # type: ignore[union-attr]
    assert n - 5 <= fallbacks <= n and "0 failed" in lines[1], lines[1]


def test_a_variant_on_the_warm_instance_only_leaves_the_first_cold_solve_alone(
        bench: ModuleType, recording: dict[str, Any]) -> None:
    ipopt = {"solver": "ipopt"}
    _, _, deviation = bench.replay(recording, [("ip", ipopt), ("w", {**ipopt, "w.ipopt.max_iter": 1})])
    cold = ~recording["arrays"]["has_last"]
    assert cold.any() and np.all(deviation[1][cold] == 0.0)
    assert deviation[1][~cold].max() > 1e-6


@pytest.mark.parametrize("spec", ["noname", "x:", "x:key", ":a=1"])
def test_a_malformed_variant_is_refused_with_the_expected_form(bench: ModuleType, spec: str) -> None:
    with pytest.raises(SystemExit, match="KEY=VALUE"):
        bench.parse_variant(spec)


def test_an_unknown_variant_key_is_refused_naming_the_accepted_ones(bench: ModuleType,
                                                                    recording: dict[str, Any]) -> None:
    with pytest.raises(SystemExit, match=r"horizn.*fatrop_tol"):
        bench.replay(recording, [("base", {}), ("bad", {"horizn": 5})])


def test_a_variant_value_keeps_its_type(bench: ModuleType) -> None:
    assert bench.parse_variant("v:a=3,b=1e-4,c=adaptive,d=False,e=true") == (
        "v", {"a": 3, "b": 1e-4, "c": "adaptive", "d": False, "e": True})


def test_ipopt_alone_solves_the_same_problem(bench: ModuleType, recording: dict[str, Any]) -> None:
    """The shipped MPC (fatrop) and IPOPT alone (multiplier warm starts) on the one NLP: the same
    optimum, to the solvers' tolerances (fatrop's 1e-4 is IPOPT's acceptable level here), on every
    recorded problem."""
    lines, deviation, _ = bench.replay(recording, [("base", {}), ("ipopt", {"solver": "ipopt"})])
    assert "0 failed" in lines[1], lines[1]
    assert float(np.median(deviation[1])) < 1e-2 and float(deviation[1].max()) < 0.2, deviation[1]


def test_the_compiled_mpc_gives_the_vm_s_solutions_bit_for_bit(bench: ModuleType, recording: dict[str, Any]) -> None:
    """The NLP's functions as compiled C (the shipped MPC) and in CasADi's VM: the same IEEE
    operations, so the same iterates and solutions."""
    lines, _, from_first = bench.replay(recording, [("base", {}), ("vm", {"compile": False})])
    assert np.all(from_first[1] == 0.0), lines[1]


def test_without_a_compiler_the_mpc_runs_in_the_vm(recording: dict[str, Any], monkeypatch: pytest.MonkeyPatch,
                                                     caplog: pytest.LogCaptureFixture) -> None:
    from bridge.shell import c_library
    from planner import mpc

    a = recording["arrays"]
    monkeypatch.setattr(c_library, "compiler", lambda: None)
    monkeypatch.setattr(mpc, "_BUILT", mpc.BoundedLru(4, 64 * mpc.MB, name="test MPC cache"))
    with caplog.at_level("WARNING", logger="bridge.shell.c_library"):
        m = mpc.Mpc(recording["vehicle"], recording["params"])
    assert "no C compiler" in caplog.text
    assert m._built.fatrop is not None and m._built.fatrop.get_function("nlp_hess_l").class_name() == "SXFunction"
    wa = None if np.isnan(a["wa"][0]).all() else a["wa"][0]
    sol = m.solve(a["s0"][0], a["ref"][0], wa)
    assert sol.ok and not sol.fallback
    assert np.array_equal(np.concatenate([sol.states.ravel(), sol.controls.ravel()]), a["solution"][0])


@pytest.mark.parametrize("solver", ["fatrop", "ipopt"])
@pytest.mark.parametrize("bad", ["s0", "ref", "wheel_angles"])
def test_a_non_finite_input_fails_the_solve_without_a_hang_or_an_exception(
        recording: dict[str, Any], solver: str, bad: str) -> None:
    """fatrop spins forever on a NaN in its parameters and a NaN bound of s_0 is refused with an
    exception: the MPC refuses such an input itself, and the next good input solves as before."""
    import dataclasses

    from planner import mpc

    a = recording["arrays"]
    m = mpc.Mpc(recording["vehicle"], dataclasses.replace(recording["params"], solver=solver))
    inputs = {"s0": a["s0"][0].copy(), "ref": a["ref"][0].copy(),
              "wheel_angles": np.zeros(recording["vehicle"].n_wheels)}
    inputs[bad].flat[1] = np.nan if bad != "ref" else np.inf
    sol = m.solve(inputs["s0"], inputs["ref"], inputs["wheel_angles"])
    assert not sol.ok and bad in sol.status and sol.iterations == 0
    assert sol.states.shape == (m.n + 1, 6) and sol.controls.shape == (m.n, 3)
    good = m.solve(a["s0"][0], a["ref"][0], None if np.isnan(a["wa"][0]).all() else a["wa"][0])
    assert good.ok
