"""Built NLP solvers saved to and loaded from disk behave exactly as built ones (planner.nlp_disk_cache)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bridge.model.vehicle import load_vehicle
from planner import nlp_disk_cache as nd
from planner import ocp
from planner.problem import OptimizerParams

H = 12
Built = tuple[Any, ocp.Ocp, str]


@pytest.fixture(scope="module")
def built() -> Built:
    vehicle = load_vehicle("baggage_carrier")
    params = OptimizerParams()
    built_ocp, _ = ocp.get_ocp(vehicle, H, params.model, params.solver)
    return vehicle, built_ocp, nd.solver_key(vehicle, H, params.model, params.solver)


def _args(o: ocp.Ocp) -> dict[str, np.ndarray]:
    lay = o.layout
    rng = np.random.default_rng(3)
    return {"x0": rng.normal(size=lay.nx) * 0.1, "p": np.zeros(lay.np_), "lbx": -5.0 * np.ones(lay.nx),
            "ubx": 5.0 * np.ones(lay.nx), "lbg": -np.ones(lay.ng), "ubg": np.ones(lay.ng)}


def test_a_loaded_solver_iterates_and_answers_exactly_like_the_built_one(built: Built, tmp_path: Path) -> None:
    _, o, key = built
    assert nd.load(key, root=tmp_path) is None  # miss
    assert nd.store(key, o.solver, o.stage_counts, root=tmp_path)
    hit = nd.load(key, root=tmp_path)
    assert hit is not None
    solver, counts = hit
    assert counts == o.stage_counts
    args = _args(o)
    want = o.solver(**args)
    want_stats = o.solver.stats()
    got = solver(**args)
    got_stats = solver.stats()
    assert got_stats["iter_count"] == want_stats["iter_count"] > 0
    for name, value in want.items():
        assert np.array_equal(np.array(got[name]), np.array(value), equal_nan=True), name


def test_other_inputs_make_other_keys(built: Built) -> None:
    vehicle, _, key = built
    params = OptimizerParams()
    assert nd.solver_key(vehicle, H + 1, params.model, params.solver) != key
    assert nd.solver_key(load_vehicle("bicycle"), H, params.model, params.solver) != key


@pytest.mark.parametrize("damage", ["garbage", "truncated", "no_sidecar", "bad_sidecar"])
def test_a_corrupt_entry_is_ignored_and_removed(built: Built, tmp_path: Path, caplog: pytest.LogCaptureFixture,
                                                damage: str) -> None:
    _, o, key = built
    assert nd.store(key, o.solver, o.stage_counts, root=tmp_path)
    (fn,) = tmp_path.glob("*.casadi")
    meta = fn.with_suffix(".json")
    if damage == "garbage":
        fn.write_bytes(b"\x00not casadi")
    elif damage == "truncated":
        fn.write_bytes(fn.read_bytes()[:1000])
    elif damage == "no_sidecar":
        meta.unlink()
    else:
        meta.write_text('{"counts": {"speed": "eight"}}')
    with caplog.at_level("WARNING", logger="bridge.shell.disk_cache"):
        assert nd.load(key, root=tmp_path) is None
    assert any("recomputing" in r.getMessage() for r in caplog.records)
    assert not fn.exists()  # removed: the next process rebuilds and stores a good copy
