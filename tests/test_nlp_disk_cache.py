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


@pytest.mark.parametrize("damage", ["garbage", "truncated", "bad_sidecar"])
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
    else:
        meta.write_text('{"counts": {"speed": "eight"}}')
    with caplog.at_level("WARNING", logger="bridge.shell.disk_cache"):
        assert nd.load(key, root=tmp_path) is None
    assert any("recomputing" in r.getMessage() for r in caplog.records)
    assert not fn.exists()  # removed: the next process rebuilds and stores a good copy


def test_a_solver_without_its_sidecar_is_absent_not_corrupt(built: Built, tmp_path: Path,
                                                            caplog: pytest.LogCaptureFixture) -> None:
    """The sidecar is written after the solver: a solver without one may be another process's
    entry being written, so it is a miss (no warning, not removed); a new store completes it."""
    _, o, key = built
    assert nd.store(key, o.solver, o.stage_counts, root=tmp_path)
    (fn,) = tmp_path.glob("*.casadi")
    fn.with_suffix(".json").unlink()
    with caplog.at_level("WARNING", logger="bridge.shell.disk_cache"):
        assert nd.load(key, root=tmp_path) is None
    assert not caplog.records and fn.exists()
    assert nd.store(key, o.solver, o.stage_counts, root=tmp_path)
    assert nd.load(key, root=tmp_path) is not None


def test_pruning_keeps_each_solver_with_its_sidecar(built: Built, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                    caplog: pytest.LogCaptureFixture) -> None:
    """Two entries allowed; A stored, B stored, A used, C stored: B (least recently used) goes, whole.
    Before, a hit touched only the solver and the sidecars were pruned on their own: A lost its
    sidecar, was then discarded as unloadable, and B's sidecar stayed behind."""
    _, o, _ = built
    monkeypatch.setattr(nd, "MAX_ENTRIES", 2)
    a, b, c = (d + "0" * 63 for d in "abc")
    for k in (a, b):
        assert nd.store(k, o.solver, o.stage_counts, root=tmp_path)
    assert nd.load(a, root=tmp_path) is not None
    assert nd.store(c, o.solver, o.stage_counts, root=tmp_path)
    solvers = {p.stem for p in tmp_path.glob("*.casadi")}
    sidecars = {p.stem for p in tmp_path.glob("*.json")}
    assert solvers == sidecars and len(solvers) == 2
    with caplog.at_level("WARNING", logger="bridge.shell.disk_cache"):
        assert nd.load(a, root=tmp_path) is not None
        assert nd.load(c, root=tmp_path) is not None
        assert nd.load(b, root=tmp_path) is None
    assert not caplog.records


def test_a_repeated_planner_process_loads_solvers_but_does_not_save_them(
        built: Built, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``prepare(repeated=True)`` (service workers, the bench) turns the saves off; solvers another
    process saved are still loaded instead of built; a one-shot process saves."""
    from bridge.model.maps import load_parking_lot
    from planner import cache, methods

    vehicle, _, _ = built
    params = OptimizerParams()
    monkeypatch.setattr(cache, "_DISK_SAVES", True)
    methods.prepare(load_parking_lot().map, vehicle, repeated=True)
    assert not cache.disk_saves()
    monkeypatch.setenv("CAWS_CACHE_DIR", str(tmp_path))
    ocp.clear_cache()
    ocp.get_ocp(vehicle, H + 2, params.model, params.solver)
    assert not list(tmp_path.rglob("*.casadi"))  # built, not saved
    cache.set_disk_saves(True)  # a one-shot process
    ocp.clear_cache()
    ocp.get_ocp(vehicle, H + 2, params.model, params.solver)
    assert len(list(tmp_path.rglob("*.casadi"))) == 1
    cache.set_disk_saves(False)
    ocp.clear_cache()

    def no_build(*_: object) -> None:
        raise AssertionError("built although a saved solver was on disk")

    monkeypatch.setattr(ocp, "build_ocp", no_build)
    loaded, _ = ocp.get_ocp(vehicle, H + 2, params.model, params.solver)
    assert loaded.layout.horizon == H + 2
    ocp.clear_cache()
