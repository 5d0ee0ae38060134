"""ROS map_server maps, the distance field, and the shipped car park."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from shapely import Point, Polygon, box
from shapely.affinity import rotate, translate
from shapely.ops import unary_union

from bridge.errors import MapError
from bridge.model.maps import OccupancyMap, load_map, load_parking_lot, parking_lot_pairs, parse_map_yaml
from bridge.model.vehicle import load_vehicle


def _write(tmp: Path, pixels: np.ndarray, yaml: str, name: str = "m.png", mode: str | None = None) -> Path:
    Image.fromarray(pixels.astype(np.uint8), mode=mode).save(tmp / name)
    path = tmp / "m.yaml"
    path.write_text(yaml, encoding="utf-8")
    return path


BASE = "image: m.png\nresolution: 0.5\norigin: [0.0, 0.0, 0.0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n"


def test_image_row_zero_is_the_top_edge(tmp_path: Path) -> None:
    px = np.full((4, 6), 255)
    px[0, 0] = 0  # top-left pixel black
    grid = load_map(_write(tmp_path, px, BASE))
    assert grid.occupied.shape == (4, 6) and grid.resolution == 0.5
    assert grid.width == 3.0 and grid.height == 2.0
    assert bool(grid.occupied_at(0.25, 1.75)) and not bool(grid.occupied_at(0.25, 0.25))
    assert grid.occupied[3, 0] and grid.occupied.sum() == 1  # row 3 = the highest y


def test_trinary_thresholds_negate_and_unknown(tmp_path: Path) -> None:
    # white (free), black (occupied), mid grey 128 (p_occ 0.498: unknown → blocks), light 230 (free)
    px = np.array([[255, 0, 128, 230]])
    grid = load_map(_write(tmp_path, px, BASE))
    np.testing.assert_array_equal(grid.occupied[0], [False, True, True, False])
    neg = load_map(_write(tmp_path, px, BASE.replace("negate: 0", "negate: 1")))
    np.testing.assert_array_equal(neg.occupied[0], [True, False, True, True])
    # RGB and RGBA images: the mean of the colour channels, alpha ignored.
    rgba = np.zeros((1, 2, 4))
    rgba[0, 0] = (255, 255, 255, 0)
    rgba[0, 1] = (0, 0, 0, 255)
    grid = load_map(_write(tmp_path, rgba, BASE, mode="RGBA"))
    np.testing.assert_array_equal(grid.occupied[0], [False, True])


def test_raw_and_scale_modes(tmp_path: Path) -> None:
    px = np.array([[0, 10, 100, 255]])
    raw = load_map(_write(tmp_path, px, BASE + "mode: raw\n"))
    np.testing.assert_array_equal(raw.occupied[0], [False, False, True, True])  # percent; 255 unknown
    scale = load_map(_write(tmp_path, np.array([[255, 0, 128]]), BASE + "mode: scale\n"))
    np.testing.assert_array_equal(scale.occupied[0], [False, True, True])


def test_pgm_and_any_resolution(tmp_path: Path) -> None:
    px = np.full((10, 20), 254)
    px[5, 10] = 0
    yaml = BASE.replace("m.png", "m.pgm").replace("resolution: 0.5", "resolution: 0.05")
    grid = load_map(_write(tmp_path, px, yaml, name="m.pgm"))
    assert grid.resolution == 0.05 and grid.occupied.sum() == 1
    assert bool(grid.occupied_at(10.5 * 0.05, (9 - 5 + 0.5) * 0.05))


def test_origin_offset_and_yaw_conversions() -> None:
    grid = OccupancyMap.from_array(np.zeros((4, 8), bool), 0.5, (10.0, -2.0, math.pi / 2))
    # The map's x axis points along world +y: cell (row 0, col 3) centre is 1.75 m along it.
    x, y = grid.cell_to_world(0, 3)
    assert (float(x), float(y)) == pytest.approx((10.0 - 0.25, -2.0 + 1.75))
    r, c = grid.world_to_cell(x, y)
    assert (int(r), int(c)) == (0, 3)
    assert bool(grid.contains(9.0, 0.0)) and not bool(grid.contains(11.0, 0.0))
    assert bool(grid.occupied_at(11.0, 0.0))  # outside = occupied


def test_distance_field_bounds_the_true_distance() -> None:
    rng = np.random.default_rng(0)
    occ = rng.random((30, 40)) < 0.08
    grid = OccupancyMap.from_array(occ, 0.3, (1.0, 2.0, 0.0))
    field = grid.distance_field(0.1)
    cells = [box(1.0 + c * 0.3, 2.0 + r * 0.3, 1.0 + (c + 1) * 0.3, 2.0 + (r + 1) * 0.3)
             for r, c in zip(*np.nonzero(occ), strict=True)]
    outside = box(-100, -100, 100, 100).difference(box(1.0, 2.0, 13.0, 11.0))
    blocked = unary_union([*cells, outside])
    pts = np.column_stack([rng.uniform(0.5, 13.5, 800), rng.uniform(1.5, 11.5, 800)])
    exact = np.array([Point(p).distance(blocked) for p in pts])
    lower = field.clearance(pts[:, 0], pts[:, 1])
    upper = field.clearance_upper(pts[:, 0], pts[:, 1])
    assert np.all(lower <= exact + 1e-9) and np.all(upper >= exact - 1e-9)
    assert np.max(exact - lower) <= 2 * field.spacing / math.sqrt(2) + 1e-9
    assert np.all(lower[exact == 0.0] <= 0.0)
    assert grid.distance_field(0.1) is field  # cached


def test_shipped_car_park() -> None:
    lot = load_parking_lot()
    grid = lot.map
    assert grid.occupied.shape == (50, 80) and grid.resolution == 1.0 and grid.origin == (0.0, 0.0, 0.0)
    assert grid.occupied_fraction == pytest.approx(0.131, abs=0.002)
    assert lot.starts.shape == (10, 3) and lot.ends.shape == (10, 3)
    np.testing.assert_allclose(lot.starts[0], (12.407198, 5.285072, -0.010012))
    np.testing.assert_allclose(lot.ends[1], (43.289467, 22.285557, -3.051924))
    pairs = parking_lot_pairs(lot)
    assert len(pairs) == 100 and len({(i, j) for i, j, *_ in pairs}) == 100
    # Every pose is collision-free for the 3.62 m × 2.20 m box (exact polygons).
    blocked = unary_union([box(c, r, c + 1, r + 1) for r, c in zip(*np.nonzero(grid.occupied), strict=True)])
    fp = Polygon(load_vehicle("baggage_carrier").footprint)
    for x, y, yaw in np.vstack([lot.starts, lot.ends]):
        shape = translate(rotate(fp, yaw, origin=(0, 0), use_radians=True), x, y)
        assert not shape.intersects(blocked) and box(0, 0, 80, 50).contains(shape)


@pytest.mark.parametrize(("yaml", "image", "needle"), [
    (None, True, "does not exist"),
    (BASE.replace("m.png", "missing.png"), True, "missing.png"),
    (BASE, "garbage", "cannot read image"),
    (BASE.replace("resolution: 0.5", "resolution: 0"), True, "resolution must be > 0"),
    (BASE.replace("resolution: 0.5", "resolution: -1"), True, "resolution must be > 0"),
    (BASE.replace("resolution: 0.5\n", ""), True, "missing key 'resolution'"),
    (BASE.replace("origin: [0.0, 0.0, 0.0]", "origin: [0.0, 0.0]"), True, "origin"),
    (BASE.replace("origin: [0.0, 0.0, 0.0]", "origin: [0.0, nan, 0.0]"), True, "origin"),
    (BASE.replace("free_thresh: 0.196", "free_thresh: 0.9"), True, "must be below occupied_thresh"),
    (BASE.replace("occupied_thresh: 0.65", "occupied_thresh: 1.5"), True, "[0, 1]"),
    (BASE + "mode: fancy\n", True, "mode must be one of"),
    (BASE + "colour: red\n", True, "unknown key"),
    (BASE + "origin: [1, 2, 3]\n", True, "duplicate key"),
    ("image: m.png\n  nested: 1\n", True, "nested"),
    ("just text\n", True, "expected 'key: value'"),
])
def test_bad_map_files_name_the_file_and_the_problem(tmp_path: Path, yaml: str | None, image: object,
                                                     needle: str) -> None:
    if image == "garbage":
        (tmp_path / "m.png").write_bytes(b"this is not a png")
    elif image:
        Image.fromarray(np.full((3, 3), 255, np.uint8)).save(tmp_path / "m.png")
    path = tmp_path / "m.yaml"
    if yaml is not None:
        path.write_text(yaml, encoding="utf-8")
    with pytest.raises(MapError) as info:
        load_map(path)
    assert str(path) in str(info.value) and needle in str(info.value)


def test_yaml_subset_parser() -> None:
    data = parse_map_yaml("---\nimage: 'a b.png'  # comment\norigin:\n  - -1.5\n  - 2\n  - 0.0\nnegate: 1\n")
    assert data == {"image": "a b.png", "origin": [-1.5, 2, 0.0], "negate": 1}


# --------------------------------------------------------------------------- the on-disk cache


def _small_map(hole: int = 0) -> OccupancyMap:
    occ = np.zeros((12, 20), dtype=bool)
    occ[4:8, 6:9] = True
    occ[0, hole] = True
    return OccupancyMap.from_array(occ, 0.5)


def _no_compute(*_args: object) -> np.ndarray:
    raise AssertionError("the distance field was computed although the disk cache holds it")


def test_distance_field_disk_cache_hit_and_miss(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from bridge.model.maps import DistanceField

    monkeypatch.setenv("CAWS_CACHE_DIR", str(tmp_path))
    monkeypatch.delenv("CAWS_DISK_CACHE", raising=False)
    first = _small_map().distance_field(0.1)  # miss: computed and stored
    files = sorted((tmp_path / "maps").glob("field-*.npz"))
    assert len(files) == 1
    expected = DistanceField.compute(_small_map(), 5)
    np.testing.assert_array_equal(first.values, expected)
    # A new map object with the same occupancy (a second process) reads it and computes nothing.
    with monkeypatch.context() as m:
        m.setattr(DistanceField, "compute", staticmethod(_no_compute))
        again = _small_map().distance_field(0.1)
    np.testing.assert_array_equal(again.values, expected)
    assert again.spacing == first.spacing == 0.1
    assert not again.values.flags.writeable
    # One cell more, or another lattice spacing: other keys, computed and stored beside it.
    other = _small_map(hole=3).distance_field(0.1)
    assert not np.array_equal(other.values, expected)
    _small_map().distance_field(0.25)
    assert len(list((tmp_path / "maps").glob("field-*.npz"))) == 3


@pytest.mark.parametrize("damage", ["garbage", "truncated", "wrong_shape", "negative"])
def test_distance_field_disk_cache_ignores_a_corrupt_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                         caplog: pytest.LogCaptureFixture, damage: str) -> None:
    from bridge.model.maps import DistanceField

    monkeypatch.setenv("CAWS_CACHE_DIR", str(tmp_path))
    expected = _small_map().distance_field(0.1).values.copy()
    (path,) = (tmp_path / "maps").glob("field-*.npz")
    if damage == "garbage":
        path.write_bytes(b"not an npz file at all")
    elif damage == "truncated":
        path.write_bytes(path.read_bytes()[:200])
    elif damage == "wrong_shape":
        with path.open("wb") as fh:
            np.savez(fh, values=np.zeros((3, 3)))
    else:
        with path.open("wb") as fh:
            np.savez(fh, values=-np.ones_like(expected))
    with caplog.at_level("WARNING", logger="bridge.shell.disk_cache"):
        field = _small_map().distance_field(0.1)  # recomputed, never a crash
    np.testing.assert_array_equal(field.values, expected)
    assert any(str(path) in r.getMessage() and "recomputing" in r.getMessage() for r in caplog.records)
    # ... and a good copy stored again: the next process hits it.
    with monkeypatch.context() as m:
        m.setattr(DistanceField, "compute", staticmethod(_no_compute))
        np.testing.assert_array_equal(_small_map().distance_field(0.1).values, expected)


def test_disk_cache_is_bounded_and_survives_an_unwritable_dir(tmp_path: Path,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    import os

    from bridge.shell import disk_cache

    root = tmp_path / "c"
    keys = [disk_cache.content_key("t", i) for i in range(10)]

    def name(i: int) -> str:
        return f"t-{keys[i][:32]}.npz"

    for i in range(5):
        assert disk_cache.store("t", keys[i], {"a": np.full(1000, i)}, root=root, max_entries=3)
        os.utime(root / name(i), (1000.0 + i, 1000.0 + i))  # strictly increasing use times
    assert sorted(p.name for p in root.glob("*.npz")) == sorted(name(i) for i in (2, 3, 4))  # LRU went first
    # A hit refreshes an entry: it outlives newer but unused ones.
    hit = disk_cache.load("t", keys[2], root=root)
    assert hit is not None and (hit["a"] == 2).all()
    disk_cache.store("t", keys[9], {"a": np.zeros(1)}, root=root, max_entries=3)
    assert sorted(p.name for p in root.glob("*.npz")) == sorted(name(i) for i in (2, 4, 9))
    # Byte bound: entries of ~8 kB under a 20 kB budget.
    disk_cache.prune(root, max_entries=100, max_bytes=20_000)
    assert sum(p.stat().st_size for p in root.glob("*.npz")) <= 20_000
    # A cache "directory" that is a file: nothing stored, nothing crashes, the field is computed.
    blocker = tmp_path / "file"
    blocker.write_text("x")
    monkeypatch.setenv("CAWS_CACHE_DIR", str(blocker))
    assert _small_map().distance_field(0.1).values.shape == (61, 101)
    # Turned off: nothing written.
    monkeypatch.setenv("CAWS_CACHE_DIR", str(tmp_path / "off"))
    monkeypatch.setenv("CAWS_DISK_CACHE", "0")
    _small_map().distance_field(0.1)
    assert not (tmp_path / "off").exists()
