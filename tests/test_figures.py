"""The figures a user looks at: labelled axes with units, legends that cover no data, no empty margin.

Each figure builder returns its matplotlib figure, so the layout is checked on the real artists
(legend boxes against axes boxes, in display pixels) and the written PNG on its pixels.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image

from bridge.model.maps import load_parking_lot
from bridge.model.vehicle import load_vehicle
from sim import plots
from sim.bench_figures import icm_figure, paths_figure
from sim.bench_report import METHODS
from sim.bench_trials import Trial


def _boxes_overlap(a: Any, b: Any) -> bool:
    return a.x0 < b.x1 and b.x0 < a.x1 and a.y0 < b.y1 and b.y0 < a.y1


def assert_readable(fig: Any) -> None:
    """Every visible data axes has unit-labelled axes; no legend box overlaps any data axes."""
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    axes = [ax for ax in fig.get_axes() if ax.get_visible() and ax.get_label() != "<colorbar>"]
    assert axes
    for ax in axes:
        if ax.name == "rectilinear":
            for label in (ax.get_xlabel(), ax.get_ylabel()):
                assert "(" in label and ")" in label, f"axis label without a unit: {label!r}"
    legends = list(fig.legends)
    for sub in getattr(fig, "subfigs", []):
        legends += list(sub.legends)
    legends += [ax.get_legend() for ax in fig.get_axes() if ax.get_legend() is not None]
    assert legends, "no legend"
    for lg in legends:
        box = lg.get_window_extent(renderer)
        for ax in axes:
            assert not _boxes_overlap(box, ax.get_window_extent(renderer)), (
                f"legend {[t.get_text() for t in lg.get_texts()][:3]} overlaps axes {ax.get_title()!r}")


def white_margin(png: Path) -> float:
    """Share of the image outside the bounding box of its non-white pixels."""
    with Image.open(png) as img:
        px = np.asarray(img.convert("RGB"))
    ink = np.argwhere((px < 245).any(axis=2))
    (r0, c0), (r1, c1) = ink.min(axis=0), ink.max(axis=0)
    return 1.0 - (r1 - r0 + 1) * (c1 - c0 + 1) / (px.shape[0] * px.shape[1])


@pytest.fixture(scope="module")
def lot() -> Any:
    return load_parking_lot()


@pytest.fixture(scope="module")
def vehicle() -> Any:
    return load_vehicle(None)


def _arc(x0: float, y0: float, n: int = 200) -> np.ndarray:
    """A pose path: 15 m east, then a quarter turn north (radius 3 m)."""
    s = np.linspace(0.0, 1.0, n)
    straight = np.column_stack([x0 + 15.0 * s, np.full(n, y0), np.zeros(n)])
    a = np.linspace(0.0, math.pi / 2, n)
    turn = np.column_stack([x0 + 15.0 + 3.0 * np.sin(a), y0 + 3.0 * (1 - np.cos(a)), a])
    return np.vstack([straight, turn])


def test_run_figure_is_readable_and_tight(tmp_path: Path, lot: Any, vehicle: Any) -> None:
    ref = _arc(24.0, 20.0)
    t = np.linspace(0.0, 20.0, len(ref))
    fig = plots.run_figure(lot.map, vehicle, ref, ref + 0.05, np.zeros((len(ref), 4)), t=t, title="demo")
    assert_readable(fig)
    ax = fig.get_axes()[0]
    x0, x1 = ax.get_xlim()
    y0, y1 = ax.get_ylim()
    assert x0 <= ref[:, 0].min() - 2.0 and x1 >= ref[:, 0].max() + 2.0  # the footprints fit
    assert x1 - x0 < (ref[:, 0].max() - ref[:, 0].min()) + 8.0  # ... and no more than a margin
    assert y1 - y0 < (ref[:, 1].max() - ref[:, 1].min()) + 8.0
    out = plots.save(fig, tmp_path / "demo.png")
    assert white_margin(out) < 0.05  # was about 40 % (issue 16)


def test_slide_figure_is_log_scale_and_draws_zeros_on_a_labelled_floor(tmp_path: Path) -> None:
    t = np.linspace(0.0, 10.0, 101)
    series = {"OMNI": (t, 0.3 * np.sin(t) ** 2), "C-AWS": (t, np.where(t < 5, 0.0, 1e-6)), "S-AWS": (t, 0 * t)}
    fig = plots.slide_figure(series, ylabel="slide ratio λ (1)")
    assert_readable(fig)
    ax = fig.get_axes()[0]
    assert ax.get_yscale() == "log"
    floor = plots.log_floor([v for _, v in series.values()])
    assert floor == pytest.approx(1e-7)  # a decade under the smallest positive value (1e-6)
    lines = {ln.get_label(): ln for ln in ax.get_lines()}
    zero = next(ln for label, ln in lines.items() if label.startswith("S-AWS"))
    assert "100 % of samples 0" in zero.get_label() and np.all(zero.get_ydata() == floor)
    half = next(ln for label, ln in lines.items() if label.startswith("C-AWS"))
    assert "50 %" in half.get_label() and half.get_ydata()[-1] == pytest.approx(1e-6)
    assert any(label.startswith("floor") for label in lines)
    assert ax.get_ylim()[0] < floor  # the floor line is inside the view
    assert white_margin(plots.save(fig, tmp_path / "slide.png")) < 0.05


def test_log_floor_edge_cases() -> None:
    assert plots.log_floor([np.zeros(3)]) == 1e-3
    assert plots.log_floor([np.array([0.0, 3e-20])]) == 1e-12  # never below the smallest floor
    assert plots.log_floor([np.array([0.02]), np.array([0.5])]) == pytest.approx(1e-3)


def _series(pose: np.ndarray) -> dict[str, Any]:
    n = len(pose)
    twist = np.column_stack([np.ones(n), np.zeros(n), np.linspace(0.0, 0.3, n)])
    return {"t": np.linspace(0, 10, n).tolist(), "pose": pose.tolist(), "steer": np.zeros((n, 4)).tolist(),
            "slide": np.zeros(n).tolist(), "ref_pose": pose.tolist(), "ref_twist": twist.tolist()}


def test_bench_paths_figure_has_a_labelled_panel_per_pair(tmp_path: Path, lot: Any, vehicle: Any) -> None:
    trials = [Trial("s0-e1", (24.0, 20.0, 0.0), (42.0, 23.0, 1.57)),
              Trial("s1-e2", (24.0, 30.0, 0.0), (42.0, 33.0, 1.57)),
              Trial("s2-e3", (50.0, 20.0, 0.0), (68.0, 23.0, 1.57))]
    series = {t.name: {m: _series(_arc(t.start[0], t.start[1])) for m in METHODS} for t in trials}
    fig = paths_figure(series, trials, lot.map, vehicle, total_pairs=100)
    assert_readable(fig)
    visible = [ax for ax in fig.get_axes() if ax.get_visible()]
    assert len(visible) == 3
    for ax, t in zip(visible, trials, strict=True):
        assert t.name in ax.get_title() and "m" in ax.get_title()
    assert "3 of 100 pairs" in fig.get_suptitle()
    labels = [tx.get_text() for tx in fig.legends[0].get_texts()]
    assert {"OMNI driven", "S-AWS driven", "W/O Smooth driven", "C-AWS driven"} <= set(labels)
    assert white_margin(plots.save(fig, tmp_path / "paths.png")) < 0.05


def test_bench_icm_figure_labels_axes_and_counts_icms_out_of_view(vehicle: Any) -> None:
    s = _series(_arc(0.0, 0.0, 25))  # 50 knots
    # wz from 0 to 0.3 at vx = 1: ICM at (0, 1/wz); turning (|wz| > 1e-3) knots whose |y| <= 12 m are in view
    wz = np.linspace(0.0, 0.3, 50)
    turning = wz > 1e-3
    in_view = int(np.sum(turning & (1.0 / np.where(turning, wz, 1.0) <= 12.0)))
    fig = icm_figure({"p": {"c-aws": s}}, vehicle)
    assert_readable(fig)
    title = fig.get_axes()[0].get_title()
    assert f"{in_view} ICMs in view, {int(turning.sum()) - in_view} beyond" in title


def test_plan_figure_legends_hide_nothing(lot: Any, vehicle: Any, tmp_path: Path) -> None:
    from planner.methods import plan_detailed
    from planner.plot import plot_trajectory, trajectory_figure

    start, goal = tuple(float(v) for v in lot.starts[1]), tuple(float(v) for v in lot.ends[1])
    result = plan_detailed(lot.map, start, goal, vehicle, "c-aws")
    traj = result.trajectory
    fig = trajectory_figure(lot.map, traj, vehicle, initial=result.search.trajectory)
    assert_readable(fig)
    names = [tx.get_text() for sub in fig.subfigs for lg in sub.legends for tx in lg.get_texts()]
    names += [tx.get_text() for ax in fig.get_axes() if ax.get_legend() for tx in ax.get_legend().get_texts()]
    for needed in ("goal", "start", "feasible ICM (every wheel within its limits)", "infeasible ICM"):
        assert needed in names, names
    assert any("rim" in n and "translation" in n for n in names)  # the markers on the rim, explained
    mapax = fig.get_axes()[0]
    gx, gy = traj.pose[-1, :2]
    x0, x1 = mapax.get_xlim()
    y0, y1 = mapax.get_ylim()
    assert x0 < gx < x1 and y0 < gy < y1  # the goal is in the view, and no legend is on the axes
    out = plot_trajectory(tmp_path / "plan.png", lot.map, traj, vehicle, initial=result.search.trajectory)
    assert white_margin(out) < 0.05


def _sheet_series(trials: list[Trial], seed: int = 0) -> dict[str, dict[str, Any]]:
    """Every method per trial; slide ratios of very different magnitudes (and zeros) per method."""
    rng = np.random.default_rng(seed)
    out: dict[str, dict[str, Any]] = {}
    for t in trials:
        per = {}
        for k, m in enumerate(METHODS):
            s = _series(_arc(t.start[0], t.start[1], 20))
            lam = np.abs(rng.normal(0.0, 10.0 ** (-1 - 2 * k), len(s["t"])))
            lam[:5] = 0.0
            s["slide"] = lam.tolist()
            per[m] = s
        out[t.name] = per
    return out


def test_contact_sheets_cover_every_trial_with_a_series_split_into_pages(tmp_path: Path, lot: Any,
                                                                         vehicle: Any) -> None:
    from sim.bench_figures import contact_sheets, sheet_trials

    trials = [Trial(f"s{i}-e{j}", (24.0 + i, 20.0, 0.0), (42.0, 23.0 + j, 1.57)) for i in range(2) for j in range(6)]
    series = _sheet_series(trials)
    del series["s0-e2"]["s-aws"]  # a method without a run for this pair
    series["s1-e5"] = {}  # a pair with no run at all: on no sheet
    # The caller passes only 2 trials (the bench draws few pairs large): the sheets still show all 11.
    shown = sheet_trials(series, trials[:2])
    assert [t.name for t in shown[:2]] == ["s0-e0", "s0-e1"]
    assert {t.name for t in shown} == {t.name for t in trials} - {"s1-e5"}
    # ... the others in pair-number order, with the poses of their planned path's ends
    assert [t.name for t in shown[2:]] == [f"s0-e{j}" for j in range(2, 6)] + [f"s1-e{j}" for j in range(5)]
    ref = np.asarray(series["s1-e3"]["c-aws"]["ref_pose"])
    assert next(t for t in shown if t.name == "s1-e3").goal == pytest.approx(tuple(ref[-1]))
    files = contact_sheets(tmp_path, series, trials[:2], lot.map, vehicle, per_page=4)
    names = [f.name for f in files]
    assert names == [f"{kind}_sheet_{k:02d}.png" for k in (1, 2, 3) for kind in ("paths", "slide")]
    for f in files:
        assert f.stat().st_size < 2_000_000
        with Image.open(f) as img:
            assert min(img.size) > 200
    with pytest.raises(ValueError, match="per_page"):
        contact_sheets(tmp_path, series, trials, lot.map, vehicle, per_page=0)


def test_paths_sheet_panels_name_their_pair_and_missing_methods(lot: Any, vehicle: Any) -> None:
    from sim.bench_figures import paths_sheet

    trials = [Trial("s0-e0", (24.0, 20.0, 0.0), (42.0, 23.0, 1.57)), Trial("s3-e4", (24.0, 30.0, 0.0),
                                                                         (42.0, 33.0, 1.57))]
    series = _sheet_series(trials)
    del series["s3-e4"]["omni"]
    fig = paths_sheet(series, trials, lot.map, vehicle, page=2, pages=3)
    assert_readable(fig)
    visible = [ax for ax in fig.get_axes() if ax.get_visible()]
    assert [ax.get_title().split("\n")[0] for ax in visible] == ["s0-e0", "s3-e4"]
    assert "no run: OMNI" in visible[1].get_title() and "no run" not in visible[0].get_title()
    # one driven line per method with a run, plus the two footprints: 4 + 2 and 3 + 2 lines
    assert [len(ax.get_lines()) for ax in visible] == [6, 5]
    assert "page 2 of 3" in fig.get_suptitle()


def test_slide_sheet_is_log_scale_with_a_floor_that_keeps_zeros_visible(vehicle: Any) -> None:
    from sim.bench_figures import SLIDE_FLOOR, slide_sheet

    trials = [Trial("s0-e0", (24.0, 20.0, 0.0), (42.0, 23.0, 1.57))]
    series = _sheet_series(trials)
    series["s0-e0"]["c-aws"]["slide"] = [0.0] * len(series["s0-e0"]["c-aws"]["t"])  # never slides
    fig = slide_sheet(series, trials)
    assert_readable(fig)
    ax = fig.get_axes()[0]
    assert ax.get_yscale() == "log"
    assert ax.get_ylim()[0] < SLIDE_FLOOR  # the floor line is inside the view
    lines = ax.get_lines()
    floor_lines = [ln for ln in lines if ln.get_linestyle() == ":"]
    assert len(floor_lines) == 1 and np.all(np.asarray(floor_lines[0].get_ydata()) == SLIDE_FLOOR)
    data = [np.asarray(ln.get_ydata(), float) for ln in lines if ln.get_linestyle() != ":"]
    assert len(data) == len(METHODS)
    assert all(np.all(d >= SLIDE_FLOOR) for d in data)  # zeros sit on the floor, nothing under it
    assert sum(bool(np.all(d == SLIDE_FLOOR)) for d in data) == 1  # C-AWS's zeros, drawn
    assert "on the floor: C-AWS" in ax.get_title()
    # OMNI's 1e-1 and the floor's 1e-6 both in view: five decades on one axis
    top = max(float(d.max()) for d in data)
    assert ax.get_ylim()[1] >= top and top / SLIDE_FLOOR > 1e4


def test_bench_figures_keep_the_large_figures_and_add_the_sheets(tmp_path: Path, lot: Any, vehicle: Any) -> None:
    from sim.bench_figures import figures

    trials = [Trial("s0-e1", (24.0, 20.0, 0.0), (42.0, 23.0, 1.57)), Trial("s1-e2", (24.0, 30.0, 0.0),
                                                                         (42.0, 33.0, 1.57))]
    series = _sheet_series(trials)
    files = figures(tmp_path, series, trials[:1], lot.map, vehicle, total_pairs=2)  # positional call as bench's
    assert [f.name for f in files] == ["paths.png", "slide.png", "icm.png", "paths_sheet_01.png",
                                       "slide_sheet_01.png"]
    assert all(f.exists() for f in files)
    assert figures(tmp_path / "none", {}, trials, lot.map, vehicle) == []
