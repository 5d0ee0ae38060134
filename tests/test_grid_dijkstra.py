"""The NumPy grid Dijkstra and the C one (planner.search_kernel) equal scipy's on the same graph, bit for
bit (planner.grid_dijkstra)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from planner.grid_dijkstra import DIRECTIONS, GridWeights, compiled_distances, shortest_distances


def _csr(trav: np.ndarray, resolution: float, phi: np.ndarray | None) -> object:
    """The CSR graph the heuristic hands scipy's Dijkstra for the same cells and penalty."""
    from planner.heuristics import _GridGraph

    rows, cols = trav.shape
    return _GridGraph(rows, cols, resolution, trav, phi).csr(phi is not None)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("weighted", [False, True])
def test_equals_scipy_dijkstra_bit_for_bit(seed: int, weighted: bool) -> None:
    from scipy.sparse.csgraph import dijkstra

    rng = np.random.default_rng(seed)
    rows, cols = rng.integers(5, 40, size=2)
    trav = rng.random((rows, cols)) > 0.3
    trav[0, 0] = True
    phi = rng.random((rows, cols)) * 3.0 if weighted else None
    res = float(rng.choice([0.25, 0.5, 1.0]))
    source = (0, 0)
    expected = dijkstra(_csr(trav, res, phi), directed=False, indices=0).reshape(rows, cols)
    weights = GridWeights.build(trav, res, phi)
    got = shortest_distances(weights, source)
    assert np.array_equal(np.isinf(got), np.isinf(expected))
    assert np.array_equal(got, expected)  # the same values, not merely close
    compiled = compiled_distances(weights, source)
    assert compiled is not None, "the C Dijkstra must be compiled on the test machines"
    assert np.array_equal(compiled, expected)
    inner = (int(rows) // 2, int(cols) // 3)
    if trav[inner]:
        assert np.array_equal(compiled_distances(weights, inner), shortest_distances(weights, inner))


def test_hand_checked_distances_and_walls() -> None:
    trav = np.ones((3, 4), dtype=bool)
    trav[:, 2] = False  # a wall: the right column cannot be reached
    got = shortest_distances(GridWeights.build(trav, 0.5), (0, 0))
    d = 0.5 * math.sqrt(2.0)
    assert got[0, 0] == 0.0 and got[0, 1] == 0.5 and got[1, 1] == d and got[2, 0] == 1.0
    assert got[2, 1] == 0.5 + d or got[2, 1] == d + 0.5
    assert np.isinf(got[:, 2:]).all()
    assert len(DIRECTIONS) == 8 and len(set(DIRECTIONS)) == 8


def test_source_outside_the_grid_is_refused() -> None:
    with pytest.raises(ValueError, match="outside"):
        shortest_distances(GridWeights.build(np.ones((2, 2), dtype=bool), 1.0), (2, 0))


def test_the_heuristic_is_the_same_with_either_dijkstra(monkeypatch: pytest.MonkeyPatch) -> None:
    """The car park's obstacle heuristic (plain and clearance-weighted distances) from three goals:
    the NumPy solver a one-shot process uses and scipy's that a service loads agree bit for bit."""
    from bridge.model.maps import load_parking_lot
    from bridge.model.vehicle import load_vehicle
    from planner import heuristics
    from planner.search import SearchParams

    lot, vehicle, p = load_parking_lot(), load_vehicle(None), SearchParams()
    heuristics.load_compiled_dijkstra()
    gg = heuristics._grid_graph(lot.map, p.heuristic_resolution, heuristics.centre_inscribed_radius(vehicle),
                                p.field_spacing, p.clearance_desired, p.clearance_weight)
    assert gg.weighted
    for goal in lot.ends[::4]:
        u, v = lot.map.world_to_map(goal[0], goal[1])
        cell = (int(v // gg.resolution), int(u // gg.resolution))
        for weighted in (False, True):
            monkeypatch.setattr(heuristics, "compiled_dijkstra_loaded", lambda: True)
            fast = gg.distances_from(cell, weighted)
            monkeypatch.setattr(heuristics, "compiled_dijkstra_loaded", lambda: False)
            slow = gg.distances_from(cell, weighted)
            assert np.isfinite(fast).sum() > 1000 and np.array_equal(fast, slow)


def test_a_one_shot_plan_does_not_import_scipy_csgraph() -> None:
    """``caws plan --method search`` in a new process plans without ``scipy.sparse.csgraph``
    (~170 ms of imports), a planner service's worker loads it (``prepare(..., repeated=True)``)."""
    import subprocess
    import sys

    code = (
        "import sys; from bridge.model.maps import load_parking_lot; from bridge.model.vehicle import load_vehicle;"
        "from planner.methods import plan; lot = load_parking_lot();"
        "plan(lot.map, lot.starts[0], lot.ends[3], load_vehicle(None), 'search');"
        "print('one-shot', 'scipy.sparse.csgraph' in sys.modules);"
        "from planner.core import PlannerCore; PlannerCore(lot.map, load_vehicle(None));"
        "print('service', 'scipy.sparse.csgraph' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.split() == ["one-shot", "False", "service", "True"], out.stdout + out.stderr
