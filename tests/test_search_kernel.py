"""The compiled footprint tests (planner/search_kernel.c) against the NumPy code they replace.

The promise is bit-identity: the same operations in the same order, so every clearance, every
free/blocked verdict and so every search result is the same bits with and without the kernel. The
NumPy code is the second implementation here (``planner.collision`` runs it when ``kernel_for``
gives None), on the car park and on random maps, footprints, origins and caps, with poses inside,
on the rim of and outside the map. Then the whole search on car-park pairs, and the fallbacks: no
compiler, a compile error, ``CAWS_NATIVE=0``.
"""

from __future__ import annotations

import logging
import math
import os
import subprocess
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from bridge.model.maps import OccupancyMap, load_parking_lot, parking_lot_pairs
from bridge.model.vehicle import load_vehicle
from bridge.shell import c_library
from planner import search_kernel
from planner.collision import FloorZones, FootprintChecker
from planner.errors import SearchFailed
from planner.methods import vehicle_for_method
from planner.search import SearchParams, search

ROOT = Path(__file__).resolve().parent.parent


@contextmanager
def numpy_only() -> Iterator[None]:
    """The checker's NumPy code (the reference) inside the block."""
    saved = search_kernel.kernel_for
    search_kernel.kernel_for = lambda checker: None  # type: ignore[assignment]
    try:
        yield
    finally:
        search_kernel.kernel_for = saved


def same_bits(a: object, b: object) -> bool:
    """Equal as bits: floats compared by their IEEE representation (so -0.0 ≠ 0.0, NaN = NaN)."""
    if a is None or b is None:
        return a is b
    x, y = np.asarray(a), np.asarray(b)
    if x.shape != y.shape or x.dtype != y.dtype:
        return False
    if x.dtype == np.float64:
        return bool(np.array_equal(x.view(np.int64), y.view(np.int64)))
    return bool(np.array_equal(x, y))


def both(fn: Callable[[], object]) -> tuple[object, object]:
    """(with the kernel, NumPy only) results of ``fn``."""
    fast = fn()
    with numpy_only():
        ref = fn()
    return fast, ref


def random_checker(rng: np.random.Generator) -> FootprintChecker:
    """A random map (blocks on a random origin and resolution) and a random footprint (a rectangle
    or an L) with random tile sizes."""
    res = float(rng.choice([0.1, 0.2, 0.25]))
    rows, cols = int(rng.integers(30, 90)), int(rng.integers(30, 90))
    occ = np.zeros((rows, cols), dtype=bool)
    for _ in range(int(rng.integers(3, 12))):
        r, c = int(rng.integers(0, rows)), int(rng.integers(0, cols))
        occ[r: r + int(rng.integers(1, 10)), c: c + int(rng.integers(1, 10))] = True
    origin = (float(rng.uniform(-50, 50)), float(rng.uniform(-50, 50)), 0.0)
    grid = OccupancyMap.from_array(occ, res, origin)
    length, width = float(rng.uniform(0.6, 4.0)), float(rng.uniform(0.4, 2.0))
    if rng.random() < 0.5:
        poly = [(-length / 2, -width / 2), (length / 2, -width / 2), (length / 2, width / 2), (-length / 2, width / 2)]
    else:
        poly = [(0, 0), (length, 0), (length, width / 2), (length / 2, width / 2), (length / 2, width), (0, width)]
    field = grid.distance_field(float(rng.choice([res, res / 2])))
    return FootprintChecker.build(field, poly, float(rng.uniform(0.2, 0.6)), float(rng.uniform(0.15, 0.4)))


def random_poses(rng: np.random.Generator, checker: FootprintChecker, n: int) -> np.ndarray:
    """Poses over the map and a margin around it (so the rim and the outside are read too); some on
    exact lattice half-points (the look-up's rounding ties)."""
    grid = checker.field.grid
    ox, oy, _ = grid.origin
    x = rng.uniform(ox - 2.0, ox + grid.width + 2.0, n)
    y = rng.uniform(oy - 2.0, oy + grid.height + 2.0, n)
    h = checker.field.spacing
    ties = rng.random(n) < 0.2
    x[ties] = ox + (np.round((x[ties] - ox) / h) + 0.5) * h
    return np.column_stack([x, y, rng.uniform(-math.pi, math.pi, n)])


@pytest.fixture(scope="module")
def carpark_checker() -> FootprintChecker:
    lot = load_parking_lot()
    params = SearchParams()
    footprint = load_vehicle("baggage_carrier").footprint
    return FootprintChecker.build(lot.map.distance_field(params.field_spacing), footprint, params.footprint_spacing)


def test_the_kernel_is_compiled_and_used_here(carpark_checker: FootprintChecker) -> None:
    """Else every comparison below would compare NumPy with itself (the CI machines have gcc)."""
    assert search_kernel.library() is not None
    assert search_kernel.kernel_for(carpark_checker) is not None


def check_checker(checker: FootprintChecker, rng: np.random.Generator, n: int = 400) -> None:
    p = random_poses(rng, checker, n)
    margin = rng.uniform(0.0, 0.3, n)
    compiled_field = search_kernel.field_clearance(checker.field)
    assert compiled_field is not None
    assert same_bits(compiled_field(p[:, :2]), checker.field(p[:, :2])), "DistanceField clearance"
    for cap in (0.2, 1.0, math.inf):
        fast, ref = both(lambda cap=cap: checker.clearance(p, cap))
        assert same_bits(fast, ref), f"clearance, cap {cap}"
    for m in (0.0, margin):
        fast, ref = both(lambda m=m: checker.poses_free(p, m))
        assert same_bits(fast, ref), "poses_free"
        fast, ref = both(lambda m=m: checker.failing(p, m))
        assert same_bits(fast, ref), "failing"
    for k in range(0, n, 40):
        fast, ref = both(lambda k=k: checker.all_free(p[k: k + 3], 0.1))
        assert fast == ref, "all_free"
    # Relative poses from one parent: the search's successor clearances.
    rel = np.column_stack([rng.uniform(-1.0, 1.0, 60), rng.uniform(-1.0, 1.0, 60), rng.uniform(-0.8, 0.8, 60)])
    offsets = checker.body_offsets(rel)
    rows = rng.permutation(60)[:45]
    for k in range(0, n, 25):
        for cap in (0.2, 1.0, math.inf):
            fast, ref = both(lambda k=k, cap=cap: checker.clearance_offsets(p[k], offsets, rows, cap))
            assert same_bits(fast, ref), "clearance_offsets"
    # Swept manoeuvres, with and without a floor: a floor as data (FloorZones: the compiled test
    # applies it) and the same floor as a plain callable (the NumPy test applies it).
    zones = FloorZones(0.2, 1.5, (float(p[0, 0]), float(p[0, 1])), (float(p[1, 0]), float(p[1, 1])))

    def floor(poses: np.ndarray) -> np.ndarray:
        return np.where(poses[:, 0] < poses[0, 0], -np.inf, 0.2)

    for k in range(0, n, 10):
        zeta = np.array([rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-1.5, 1.5)])
        fast, ref = both(lambda k=k, zeta=zeta: checker.sweep_free(p[k], zeta, 0.3))
        assert fast == ref, "sweep_free"
        for cap, fl, verified in ((0.2, floor, False), (1.0, None, False), (1.0, floor, True), (0.05, None, False),
                                  (0.2, zones, False), (1.0, zones, True), (1.0, zones, False)):
            fast, ref = both(lambda k=k, zeta=zeta, cap=cap, fl=fl, v=verified: checker.sweep_clearance(
                p[k], zeta, 0.3, cap=cap, floor=fl, verified=v))
            assert same_bits(fast, ref), "sweep_clearance"


def test_bit_identical_on_the_car_park(carpark_checker: FootprintChecker) -> None:
    check_checker(carpark_checker, np.random.default_rng(1), n=1500)


@pytest.mark.parametrize("seed", range(12))
def test_bit_identical_on_random_maps_and_footprints(seed: int) -> None:
    check_checker(random_checker(np.random.default_rng(100 + seed)), np.random.default_rng(seed))


def test_non_contiguous_inputs_give_the_same_bits(carpark_checker: FootprintChecker) -> None:
    """Poses in column-major order and strided views (the kernel copies them; the copies must live
    through the C call)."""
    rng = np.random.default_rng(5)
    p = random_poses(rng, carpark_checker, 2000)
    fortran = np.asfortranarray(p)
    strided = np.repeat(p, 2, axis=0)[::2]
    for q in (fortran, strided):
        assert not q.flags.c_contiguous
        for fn in (lambda q: carpark_checker.poses_free(q, 0.05), lambda q: carpark_checker.failing(q, 0.05),
                   lambda q: carpark_checker.clearance(q, 1.0)):
            fast, ref = both(lambda fn=fn, q=q: fn(q))
            assert same_bits(fast, ref)
            assert same_bits(fast, fn(p))


def test_undefined_and_far_points(carpark_checker: FootprintChecker) -> None:
    """A NaN point reads as occupied (fail safe: the NumPy look-up would raise), and the rounding of
    far points (up to 2^52 lattice steps, where doubles can still be half-integers) matches NumPy's."""
    field = carpark_checker.field
    compiled = search_kernel.field_clearance(field)
    assert compiled is not None
    assert compiled(np.array([[np.nan, 10.0], [10.0, np.nan]])).tolist() == [0.0, 0.0]
    assert not carpark_checker.pose_free(np.array([np.nan, 10.0, 0.0]))
    h = field.spacing
    ox, oy, _ = field.grid.origin
    steps = np.array([2.0**51 + 0.5, 2.0**51 + 1.5, 2.0**52 - 0.5, 2.0**52 + 1, 2.0**53, 1e6 + 0.5, -(2.0**51) - 0.5,
                      -0.3, -2.5, 3.5, 1e300])
    far = np.column_stack([ox + steps * h, np.full(steps.size, oy + 5.0)])
    assert same_bits(compiled(far), field(far))
    assert same_bits(compiled(far[:, ::-1].copy()), field(far[:, ::-1].copy()))


def test_the_tests_agree_with_the_free_space_distance() -> None:
    """An independent expectation, not only NumPy's: a 1 m × 2 m footprint in the middle of a map
    whose only obstacle is its outside has the distance to the nearest map edge as its clearance,
    within the field's lattice error (√2·h)."""
    grid = OccupancyMap.from_array(np.zeros((100, 100), dtype=bool), 0.1)  # 10 m × 10 m
    checker = FootprintChecker.build(grid.distance_field(0.05), [(-1, -0.5), (1, -0.5), (1, 0.5), (-1, 0.5)], 0.3)
    assert search_kernel.kernel_for(checker) is not None
    for x, y in ((5.0, 5.0), (3.0, 4.0), (6.5, 2.0)):
        got = float(checker.clearance(np.array([[x, y, 0.0]]))[0])
        exact = min(x - 1.0, 10.0 - x - 1.0, y - 0.5, 10.0 - y - 0.5)
        assert exact - math.sqrt(2) * 0.05 - 1e-9 <= got <= exact + 0.02, (x, y, got, exact)
    assert not checker.pose_free(np.array([0.5, 5.0, 0.0]))  # over the edge
    assert checker.pose_free(np.array([5.0, 5.0, 1.0]))


#: Every branch of the compiled expansion: clearance-aware with floor and penalty (default), penalty
#: only, floor only, neither (the plain time-cost search, no clearance estimates at all), and the
#: authors' settings (paper heuristic, coarse lattice).
SETTINGS = {
    "default": SearchParams(),
    "penalty-only": SearchParams(clearance_min=0.0),
    "floor-only": SearchParams(clearance_weight=0.0),
    "plain": SearchParams(clearance_weight=0.0, clearance_min=0.0),
    "authors": SearchParams.authors(max_iterations=3000),
}


@pytest.mark.parametrize(("method", "settings"), [("c-aws", "default"), ("omni", "default"), ("s-aws", "default"),
                                                  ("c-aws", "penalty-only"), ("c-aws", "floor-only"),
                                                  ("c-aws", "plain"), ("c-aws", "authors")])
def test_searches_are_bit_identical_with_and_without_the_kernel(method: str, settings: str) -> None:
    lot = load_parking_lot()
    vehicle = vehicle_for_method(load_vehicle("baggage_carrier"), method)
    params = SETTINGS[settings]
    pairs = [p for k, p in enumerate(parking_lot_pairs(lot)) if k % 23 == 0]
    for _, _, start, goal in pairs:
        try:
            fast, ref = both(lambda s=start, g=goal: search(lot.map, vehicle, s, g, params, method=method))
        except SearchFailed as exc:  # the same failure both ways (an iteration budget, say)
            with numpy_only(), pytest.raises(type(exc)):
                search(lot.map, vehicle, start, goal, params, method=method)
            continue
        a, b = fast.trajectory, ref.trajectory  # type: ignore[attr-defined]
        assert fast.expansions == ref.expansions  # type: ignore[attr-defined]
        for name in ("t", "pose", "twist", "steer", "speed", "direction", "phase"):
            assert same_bits(getattr(a, name), getattr(b, name)), name


def test_a_rotated_map_frame_uses_numpy() -> None:
    grid = OccupancyMap.from_array(np.zeros((20, 20), dtype=bool), 0.1, (1.0, 2.0, 0.3))
    square = [(-0.2, -0.2), (0.2, -0.2), (0.2, 0.2), (-0.2, 0.2)]
    checker = FootprintChecker.build(grid.distance_field(0.1), square, 0.2)
    assert search_kernel.kernel_for(checker) is None


# --------------------------------------------------------------------------- fallbacks

_PLAN_SNIPPET = """
import hashlib, logging, sys
logging.basicConfig(level=logging.WARNING, stream=sys.stdout, format="%(levelname)s %(message)s")
from bridge.model.maps import load_parking_lot
from bridge.model.vehicle import load_vehicle
from planner import search_kernel
from planner.search import SearchParams, prepare, search
lot = load_parking_lot()
prepare(lot.map, load_vehicle("baggage_carrier"), SearchParams())  # (what `caws plan` runs first)
r = search(lot.map, load_vehicle("baggage_carrier"), lot.starts[1], lot.ends[7], SearchParams(), method="c-aws")
h = hashlib.sha256(r.trajectory.pose.tobytes() + r.trajectory.t.tobytes()).hexdigest()
print("kernel", bool(search_kernel._LIB and search_kernel._LIB[0]), "digest", h)
"""


def _plan(env: dict[str, str]) -> str:
    res = subprocess.run([sys.executable, "-c", _PLAN_SNIPPET], cwd=ROOT, env={**os.environ, **env},
                         capture_output=True, text=True, timeout=300, check=False)
    assert res.returncode == 0, res.stderr[-2000:]
    return res.stdout


def test_without_a_compiler_or_with_caws_native_0_the_numpy_code_plans_the_same(tmp_path: Path) -> None:
    with_kernel = _plan({"CAWS_CACHE_DIR": str(tmp_path / "a")})
    assert "kernel True" in with_kernel
    digest = with_kernel.split("digest ")[1].strip()
    no_cc = _plan({"CAWS_CACHE_DIR": str(tmp_path / "b"), "CC": str(tmp_path / "no-such-compiler")})
    assert "kernel False" in no_cc and "runs slower" in no_cc, no_cc
    assert no_cc.split("digest ")[1].strip() == digest
    off = _plan({"CAWS_CACHE_DIR": str(tmp_path / "c"), "CAWS_NATIVE": "0"})
    assert off.split("digest ")[1].strip() == digest
    assert not list((tmp_path / "c").glob("native/*.so")), "CAWS_NATIVE=0 must not even compile"


def test_a_corrupt_or_unwritable_cache_falls_back_to_numpy(tmp_path: Path) -> None:
    """Fault injection: the cached library replaced by garbage (a crash, a disk error, another
    machine's file on a shared home), or a cache directory that cannot be written: a warning, the
    NumPy code, the same plan."""
    ref = _plan({"CAWS_CACHE_DIR": str(tmp_path / "ok")})
    digest = ref.split("digest ")[1].strip()
    libs = list((tmp_path / "ok" / "native").glob("search_kernel_*.so"))
    assert len(libs) == 1
    libs[0].write_bytes(b"\x7fELF but not really a library")
    broken = _plan({"CAWS_CACHE_DIR": str(tmp_path / "ok")})
    assert "kernel False" in broken and "does not load" in broken, broken
    assert broken.split("digest ")[1].strip() == digest
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    unwritable = _plan({"CAWS_CACHE_DIR": str(blocker)})
    assert "kernel False" in unwritable and "CAWS_CACHE_DIR" in unwritable, unwritable
    assert unwritable.split("digest ")[1].strip() == digest


def test_shared_library_compiles_once_and_reports_failures(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                           caplog: pytest.LogCaptureFixture) -> None:
    monkeypatch.setenv("CAWS_CACHE_DIR", str(tmp_path))
    src = b"int caws_answer(void) { return 42; }\n"
    first = c_library.shared_library("t", src, ("-O1",), subdir="native")
    assert first is not None and first.is_file() and first.parent == tmp_path / "native"
    import ctypes
    assert ctypes.CDLL(str(first)).caws_answer() == 42
    stamp = first.stat().st_mtime_ns
    monkeypatch.setattr(c_library.subprocess, "run", None)  # a hit runs no compiler
    assert c_library.shared_library("t", src, ("-O1",), subdir="native") == first
    assert first.stat().st_mtime_ns == stamp
    monkeypatch.undo()
    monkeypatch.setenv("CAWS_CACHE_DIR", str(tmp_path))
    assert c_library.shared_library("t", src, ("-O2",), subdir="native") != first  # other flags: another library
    with caplog.at_level(logging.WARNING, logger="bridge.shell.c_library"):
        assert c_library.shared_library("bad", b"this is not C\n", ("-O1",), subdir="native", what="a test") is None
    assert "compiling a test" in caplog.text and "failed" in caplog.text
    assert not list((tmp_path / "native").glob("bad_*"))


@pytest.mark.parametrize("vehicle_name", ["bicycle", "six-wheeler"])
def test_other_vehicles_search_the_same_with_and_without_the_kernel(vehicle_name: str, tmp_path: Path) -> None:
    """Other wheel counts (the node store's per-wheel columns) and a rear-locked layout."""
    from tests.helpers.six_wheels import write_six_wheeler

    lot = load_parking_lot()
    vehicle = load_vehicle(str(write_six_wheeler(tmp_path)[1]) if vehicle_name == "six-wheeler" else vehicle_name)
    pairs = [p for k, p in enumerate(parking_lot_pairs(lot)) if k % 31 == 0]
    for _, _, start, goal in pairs:
        try:
            fast, ref = both(lambda s=start, g=goal: search(lot.map, vehicle, s, g, SearchParams(), method="c-aws"))
        except SearchFailed as exc:
            with numpy_only(), pytest.raises(type(exc)):
                search(lot.map, vehicle, start, goal, SearchParams(), method="c-aws")
            continue
        assert fast.expansions == ref.expansions  # type: ignore[attr-defined]
        for name in ("t", "pose", "twist", "steer", "speed", "direction", "phase"):
            assert same_bits(getattr(fast.trajectory, name), getattr(ref.trajectory, name)), name  # type: ignore[attr-defined]


def test_the_load_time_self_test_rejects_a_library_with_other_bits(tmp_path: Path,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    """A library whose look-up is off by one rounding (as a fused multiply-add would make it) is
    refused when it loads; the real one passes."""
    import ctypes

    monkeypatch.setenv("CAWS_CACHE_DIR", str(tmp_path))
    lib = search_kernel.library()
    assert lib is not None and search_kernel._same_bits_as_numpy(lib)
    source = (search_kernel.SOURCE.read_bytes()
              + b"\nvoid caws_field_clearance_off(const caws_footprint *f, const double *xy, int64_t n, double *out) {"
              b" caws_field_clearance(f, xy, n, out); for (int64_t i = 0; i < n; ++i) out[i] = nextafter(out[i], 9.0);"
              b" }\n")
    path = c_library.shared_library("off_by_one", source, search_kernel.FLAGS, subdir="native")
    assert path is not None
    off = ctypes.CDLL(str(path))
    off.caws_field_clearance = off.caws_field_clearance_off
    off.caws_field_clearance.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int64, ctypes.c_void_p]
    off.caws_field_clearance.restype = None
    assert not search_kernel._same_bits_as_numpy(off)


@pytest.mark.parametrize("seed", range(6))
def test_the_verifier_and_corridor_tests_are_bit_identical_in_c(seed: int, carpark_checker: FootprintChecker) -> None:
    """``FieldClearance.pose_min`` against the verifier's NumPy transform and minimum, and
    ``FieldClearance.boxes_free`` against the corridor's NumPy cell centres and test, on the car park
    (seed 0) and random maps: poses on and off the map, lattice ties, boxes from one cell to many,
    a clearance need at the boxes' median smallest centre clearance (both verdicts, the ≥ boundary)."""
    from planner import corridor, verify

    rng = np.random.default_rng(700 + seed)
    checker = carpark_checker if seed == 0 else random_checker(rng)
    field = checker.field
    compiled = search_kernel.field_clearance(field)
    assert compiled is not None
    poses = random_poses(rng, checker, 300)
    body = np.vstack([checker.points, rng.uniform(-1.5, 1.5, (17, 2))])
    ref = np.asarray(field(verify._transform(body, poses).reshape(-1, 2))).reshape(len(poses), -1).min(axis=1)
    assert same_bits(compiled.pose_min(body, poses), ref)
    assert same_bits(verify._pose_min(compiled, body, poses), verify._pose_min(field, body, poses))
    # strided (non-contiguous) inputs read the same
    assert same_bits(compiled.pose_min(np.asfortranarray(body), np.asfortranarray(poses)), ref)
    m = 200
    u0, v0 = rng.uniform(-3.0, 0.0, m), rng.uniform(-2.0, 0.0, m)
    u1, v1 = u0 + rng.uniform(0.01, 4.0, m), v0 + rng.uniform(0.01, 3.0, m)
    shift = random_poses(rng, checker, m)
    u0, u1 = u0 + shift[:, 0], u1 + shift[:, 0]
    v0, v1 = v0 + shift[:, 1], v1 + shift[:, 1]
    phi = rng.uniform(-math.pi, math.pi, m)
    spacing = float(rng.uniform(0.05, 0.5))
    pts, ok, radius = corridor._grid_points(u0, u1, v0, v1, phi, spacing)
    d = np.where(ok, np.asarray(field(pts.reshape(-1, 2))).reshape(ok.shape), np.inf)
    lowest = d.min(axis=1)
    split = float(np.median(lowest)) - radius
    for clearance in (0.0, float(rng.uniform(0.0, 0.8)), split):
        want = corridor._free(field, u0, u1, v0, v1, phi, spacing, clearance)
        assert np.array_equal(want, np.all(d >= radius + clearance, axis=1))
        got = corridor._free(compiled, u0, u1, v0, v1, phi, spacing, clearance)
        assert got.dtype == bool and np.array_equal(got, want), f"clearance {clearance}"
    # the median need splits the boxes: both verdicts are compared there
    assert 0 < corridor._free(field, u0, u1, v0, v1, phi, spacing, split).sum() < m


def test_the_c_box_test_refuses_mismatched_arrays(carpark_checker: FootprintChecker) -> None:
    compiled = search_kernel.field_clearance(carpark_checker.field)
    assert compiled is not None
    one, two = np.zeros(1), np.zeros(2)
    with pytest.raises(ValueError, match="one entry per box"):
        compiled.boxes_free(one, two, one, one, one, np.ones(1, int), np.ones(1, int), 0.0)
