"""benchmarks/paper_figures.py: the paper's explanatory figures show what the project's code computes.

The shaded feasible-ICM regions are checked pixel by pixel against an independent computation
(the steering angles of :func:`bridge.model.kinematics.wheel_states` against the limits, not the
primitives' cross-product test the figure uses); the regions nest (±90° ⊇ ±75° ⊇ ±60°); the
manoeuvre figure draws the primitive table; the instance figures count ICMs outside the feasible
zone. No test plans more than nothing: the instance figures get hand-made trajectories.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import math
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest

from bridge.model.kinematics import wheel_states
from bridge.model.maps import load_parking_lot
from bridge.model.trajectory import Trajectory
from bridge.model.vehicle import load_vehicle

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def pf() -> ModuleType:
    """The script as a module (it is not in a package; loaded by path, no sys.path edit)."""
    spec = importlib.util.spec_from_file_location("paper_figures", ROOT / "benchmarks" / "paper_figures.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["paper_figures"] = mod  # dataclasses resolve their module by name
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def base() -> Any:
    return load_vehicle("baggage_carrier")


def _feasible_independent(vehicle: Any, icm: np.ndarray) -> np.ndarray:
    """Every wheel has a steering angle within its limits for the rotation about each ICM: the
    angle the kinematics picks (flip included) is inside [min, max] — an angle test, not the
    cross-product product the figure's code uses."""
    lim = vehicle.steer_limits
    out = np.empty(len(icm), dtype=bool)
    for k, (cx, cy) in enumerate(icm):
        ws = wheel_states(vehicle, cy, -cx, 1.0, guard=False)  # unit rotation about (cx, cy)
        rolling = np.hypot(*(np.asarray(vehicle.positions) - (cx, cy)).T) > 1e-9
        inside = (ws.steer >= lim[:, 0] - 1e-9) & (ws.steer <= lim[:, 1] + 1e-9) & (ws.angle_error <= 1e-9)
        out[k] = bool(np.all(inside | ~rolling))
    return out


def _images(ax: Any, gid: str) -> list[Any]:
    return [im for im in ax.get_images() if im.get_gid() == gid]


def _centres(im: Any) -> tuple[np.ndarray, np.ndarray]:
    """Pixel centres of an image from its extent and shape (origin lower)."""
    x0, x1, y0, y1 = im.get_extent()
    ny, nx = im.get_array().shape
    return x0 + (x1 - x0) * (np.arange(nx) + 0.5) / nx, y0 + (y1 - y0) * (np.arange(ny) + 0.5) / ny


def _scatter(ax: Any, gid: str) -> np.ndarray:
    found = [c for c in ax.collections if c.get_gid() == gid]
    assert len(found) == 1, gid
    return np.asarray(found[0].get_offsets())


def _labels_have_units(fig: Any) -> None:
    for ax in fig.get_axes():
        if ax.get_visible() and ax.get_label() != "<colorbar>" and ax.get_xlabel():
            for label in (ax.get_xlabel(), ax.get_ylabel()):
                assert "(" in label and ")" in label, label


def test_shaded_region_at_75_matches_an_independent_count(pf: ModuleType, base: Any) -> None:
    fig = pf.region_figure([("±75°", base)])
    _labels_have_units(fig)
    top, bottom = fig.get_axes()[:2]
    (im,) = _images(top, "feasible-region")
    xs, ys = _centres(im)
    shaded = np.asarray(im.get_array().filled(np.nan)) == 1.0
    # every 7th pixel both ways (~2 000 of 102 400): the independent test is pure Python
    sub = np.s_[::7, ::7]
    xx, yy = np.meshgrid(xs, ys)
    expect = _feasible_independent(base, np.column_stack([xx[sub].ravel(), yy[sub].ravel()]))
    assert int(shaded[sub].sum()) == int(expect.sum())
    assert np.array_equal(shaded[sub].ravel(), expect)
    assert 0.3 < shaded.mean() < 0.95  # a region, not everything or nothing
    # The search's 81-point grid: 46 feasible at ±75° (primitives' docstring), counted independently.
    eps = (math.pi / 16 - 1e-5) * np.arange(9) + 1e-5
    psi = -math.pi + 2.0 * math.pi * np.arange(9) / 8
    e, p = np.meshgrid(eps, psi, indexing="ij")
    grid = np.column_stack([np.tan(e).ravel() * np.cos(p).ravel(), np.tan(e).ravel() * np.sin(p).ravel()])
    n_ok = int(_feasible_independent(base, grid).sum())
    assert n_ok == 46
    kept = np.vstack([_scatter(bottom, "grid-feasible-compact")])
    assert len(kept) == n_ok and len(_scatter(bottom, "grid-infeasible-compact")) == 81 - n_ok
    assert f"{n_ok} of 81 ICMs kept" in top.get_title()
    # the compactified view, checked the same way on its own pixels
    (cim,) = _images(bottom, "feasible-region-compact")
    us, vs = _centres(cim)
    arr = np.asarray(cim.get_array().filled(np.nan))
    uu, vv = np.meshgrid(us, vs)
    pick = np.s_[::9, ::9]
    rho = np.hypot(uu[pick], vv[pick]).ravel()
    inside = rho < math.pi / 2
    assert np.all(np.isnan(arr[pick].ravel()[~inside]))  # nothing drawn outside the disk
    r = np.tan(rho[inside]) / np.maximum(rho[inside], 1e-12)
    pts = np.column_stack([uu[pick].ravel()[inside] * r, vv[pick].ravel()[inside] * r])
    assert np.array_equal(arr[pick].ravel()[inside] == 1.0, _feasible_independent(base, pts))


def test_regions_nest_90_75_60(pf: ModuleType, base: Any) -> None:
    cases = dict(pf.limit_cases(base))
    masks = {k: pf.cartesian_region(v, half=6.0, step=0.1)[2] for k, v in cases.items()}
    assert masks["±90°"].all()  # with the 180° flip a ±90° wheel rolls in every direction
    assert np.all(masks["±75°"] <= masks["±90°"]) and np.all(masks["±60°"] <= masks["±75°"])
    assert masks["±90°"].sum() > masks["±75°"].sum() > masks["±60°"].sum() > 0
    grid = {k: pf.grid_icms(v, pf.SearchParams())[1] for k, v in cases.items()}
    assert [int(g.sum()) for g in grid.values()] == [81, 46, 16]
    assert np.all(grid["±60°"] <= grid["±75°"]) and np.all(grid["±75°"] <= grid["±90°"])


def test_compactified_coordinates(pf: ModuleType) -> None:
    got = pf.compactify(np.array([[0.0, 0.0], [1.0, 0.0], [0.0, -3.0], [1e9, 1e9]]))
    assert got[0] == pytest.approx([0.0, 0.0])
    assert got[1] == pytest.approx([math.pi / 4, 0.0])  # |ICM| = 1 m → ε = π/4
    assert got[2] == pytest.approx([0.0, -math.atan(3.0)])
    assert np.hypot(*got[3]) == pytest.approx(math.pi / 2, abs=1e-8)  # far away → the rim
    uv, moving = pf.twist_icm_compact(np.array([[1.0, 0.0, 0.0], [2.0, 0.0, 1.0], [0.0, 0.0, 0.0],
                                                [0.0, 0.5, 0.0]]))
    assert moving.tolist() == [True, True, False, True]
    assert uv[0] == pytest.approx([0.0, math.pi / 2])  # forward translation: ICM at infinity on the left
    assert uv[1] == pytest.approx([0.0, math.atan(2.0)])  # ICM (0, 2 m)
    assert uv[3] == pytest.approx([-math.pi / 2, 0.0])  # crab left: ICM at infinity behind


def test_bicycle_variants_and_their_locked_axle_lines(pf: ModuleType, base: Any) -> None:
    (_, sym), (_, fwd), (_, shipped) = pf.bicycle_cases(base)
    lock = math.radians(0.001)
    for v in (sym, fwd):
        assert [w.x for w in v.wheels[:2]] == [w.x for w in base.wheels[:2]]  # front unchanged
        assert np.allclose(v.steer_limits[2:], [[-lock, lock]] * 2)
        assert np.allclose(v.steer_limits[:2], base.steer_limits[:2])
        assert v.footprint == base.footprint
    assert [w.x for w in sym.wheels[2:]] == [w.x for w in base.wheels[2:]]
    assert [w.x for w in fwd.wheels[2:]] == [0.0, 0.0]
    assert shipped.name == "bicycle"
    # the symmetric layout: its feasible ICMs are the rear axle line x = −1.26 m with |y| ≥ the
    # front wheels' 75° reach (|y ∓ 0.55| ≥ 2.52·tan 15°), none of them on the search's grid
    line = pf.locked_axle_icms(sym)
    assert len(line) > 100 and np.allclose(line[:, 0], -1.26)
    reach = 0.55 + 2.52 * math.tan(math.radians(15.0))
    assert np.min(np.abs(line[:, 1])) == pytest.approx(reach, rel=0.02)
    assert np.all(_feasible_independent(sym, line[::50]))
    assert not pf.grid_icms(sym, pf.SearchParams())[1].any()
    assert len(pf.locked_axle_icms(base)) == 0  # no locked wheel, no line


def test_manoeuvre_figure_draws_the_primitive_table(pf: ModuleType, base: Any) -> None:
    from planner.primitives import build_table

    authors = pf.SearchParams.authors()
    sym = pf.bicycle_cases(base)[0][1]
    fig = pf.manoeuvre_figure([("(b) ±75°", base), ("(d)", sym)], authors, "authors")
    _labels_have_units(fig)
    ax75, axsym = [ax for ax in fig.get_axes() if ax.get_visible()]
    table = build_table(base, **pf.table_kwargs(authors))
    assert table.size == 122  # the authors' settings at ±75° (primitives' regression figure)
    assert len(_scatter(ax75, "velocity-ends")) == 122 and len(_scatter(ax75, "trajectory-ends")) == 122
    assert np.allclose(_scatter(ax75, "trajectory-ends"), table.end[:, :2])
    icms = _scatter(ax75, "icms")
    assert 0 < len(icms) <= 46 and "122 primitives" in ax75.get_title() and "46 of 81" in ax75.get_title()
    # the symmetric bicycle: no grid ICM, but the translations and its rear axle line's ICMs
    sym_table = build_table(sym, **pf.table_kwargs(authors))
    assert sym_table.size > 2 and len(_scatter(axsym, "velocity-ends")) == sym_table.size
    assert f"{sym_table.size} primitives" in axsym.get_title()


def _traj(twists: np.ndarray, dt: float = 0.5) -> Trajectory:
    """A hand-made trajectory: constant twist knot to knot, integrated in the world frame."""
    k = len(twists)
    pose = np.zeros((k, 3))
    for i in range(1, k):
        vx, vy, wz = twists[i - 1]
        th = pose[i - 1, 2]
        pose[i] = pose[i - 1] + dt * np.array([vx * math.cos(th) - vy * math.sin(th),
                                                vx * math.sin(th) + vy * math.cos(th), wz])
    pose[:, :2] += (30.0, 20.0)
    n = 4
    return Trajectory(t=dt * np.arange(k), pose=pose, twist=twists, steer=np.zeros((k, n)), speed=np.ones((k, n)),
                      direction=np.ones((k, n)), phase=np.zeros(k, dtype=int), wheel_names=("FL", "FR", "RL", "RR"))


def test_instance_figure_counts_icms_outside_the_feasible_zone(pf: ModuleType, base: Any) -> None:
    lot = load_parking_lot()
    fwd = np.tile([1.0, 0.0, 0.1], (12, 1))
    before = fwd.copy()
    before[-1] = 0.0  # at rest: no ICM
    after = fwd.copy()
    after[4] = (0.0, 1.0, 0.0)  # a pure crab: every wheel at 90°, outside ±75°
    after[5] = (0.0, 0.0, 0.0)
    ok = pf.Case("±75°", base, _traj(before), _traj(after), "", 138)
    assert pf.icm_counts(ok) == {"before_knots": 11, "before_outside": 0, "after_knots": 11, "after_outside": 1}
    failed = pf.Case("sym", pf.bicycle_cases(base)[0][1], None, None, "no primitives, no search", 0)
    start, goal = tuple(ok.initial.pose[0]), tuple(ok.initial.pose[-1])
    fig = pf.instance_figure([ok, failed], lot.map, start, goal, "s9-e9", "test")
    _labels_have_units(fig)
    axes = fig.get_axes()
    top_ok, top_failed, bottom_ok, bottom_failed = axes[:4]
    assert "s9-e9" in top_ok.get_title() and "±75° all wheels" in top_ok.get_title()
    assert "before: 0 of 11 outside; after: 1 of 11 outside" in bottom_ok.get_title()
    assert len(_scatter(bottom_ok, "icm-before")) == 11 and len(_scatter(bottom_ok, "icm-after")) == 11
    assert any("no primitives" in t.get_text() for t in top_failed.texts)
    assert "no knots" in bottom_failed.get_title()
    assert _images(bottom_ok, "feasible-region-compact") and _images(bottom_failed, "feasible-region-compact")
    assert len(_scatter(bottom_failed, "feasible-line")) > 100  # the locked rear axle's ICMs, drawn
    assert fig.legends


def test_plan_case_without_primitives_plans_nothing(pf: ModuleType, base: Any) -> None:
    # front wheels locked at 10°, rear at 0°: no common ICM, no translation, no primitive
    sym = pf.rear_locked(base, "stuck")
    ten = math.radians(10.0)
    sym = dataclasses.replace(sym, wheels=tuple(
        dataclasses.replace(w, steer_min=ten - pf.REAR_LOCK, steer_max=ten + pf.REAR_LOCK)
        if w.name.startswith("F") else w for w in sym.wheels))
    lot = load_parking_lot()
    case = pf.plan_case("sym", sym, lot.map, lot.starts[0], lot.ends[0])
    assert case.initial is None and case.refined is None and case.primitives == 0
    assert "no primitives" in case.note


def test_main_prints_the_calibration_first_and_one_line_per_file(pf: ModuleType, tmp_path: Path,
                                                                 capsys: Any) -> None:
    assert pf.main(["--out", str(tmp_path), "--only", "regions,manoeuvres", "--settings", "both"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("calibration: python loop")
    wrote = [ln for ln in lines if ln.startswith("wrote ")]
    assert len(wrote) == 3
    assert "±75° 46" in wrote[0] and "±60° 16" in wrote[0]
    # each settings' own primitive table: the authors' 122 at ±75°, the project's defaults more
    assert "(default settings)" in wrote[1] and "baggage_carrier 122" not in wrote[1]
    assert "(authors settings)" in wrote[2] and "baggage_carrier 122," in wrote[2]
    for name in ("feasible_icm_regions.png", "sampled_manoeuvres.png", "sampled_manoeuvres_authors.png"):
        png = tmp_path / name
        assert png.exists() and 20_000 < png.stat().st_size < 2_000_000, name
        assert str(png) in " ".join(wrote)
    assert pf.main(["--out", str(tmp_path), "--pair", "s12-e0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pair 's12-e0'" in err[0] and "sI-eJ" in err[0]
    assert pf.main(["--out", str(tmp_path), "--bicycle-pair", "e1"]) == 2
    assert "pair 'e1'" in capsys.readouterr().err
    assert pf.main(["--out", str(tmp_path), "--only", "maps"]) == 2
    assert "--only: unknown maps" in capsys.readouterr().err
