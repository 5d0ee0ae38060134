"""The benchmark's figures: driven paths (the paper's Fig. 9), slide ratio (Fig. 10), plan ICMs,
and contact sheets of every trial.

``paths.png`` and ``slide.png`` show a few pairs large; the contact sheets
(``paths_sheet_NN.png``, ``slide_sheet_NN.png``) show *every* trial that has a series, a small
panel per pair, :data:`SHEET_PAIRS` pairs per page so each PNG stays readable and small. Slide
ratios span many decades (OMNI's 1e-1 beside C-AWS's 1e-6), so every slide axis is logarithmic
with a fixed, labelled floor on which zeros (and anything smaller) are drawn.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from bridge.model.methods import DEFAULT_METHOD, REGISTRY
from sim.bench_report import LABELS, METHODS
from sim.bench_trials import Trial

if TYPE_CHECKING:
    from bridge.model.maps import OccupancyMap
    from bridge.model.vehicle import Vehicle

#: One colour per method in every bench figure (the registry's).
COLOURS = {m.name: m.colour for m in REGISTRY}
#: Line widths, widest first: paths that coincide (often, on easy pairs) stay visible as nested lines.
WIDTHS = {m.name: m.width for m in REGISTRY}
#: The order methods are drawn in: widest line first.
DRAW_ORDER = tuple(sorted(METHODS, key=lambda m: -WIDTHS[m]))
#: Pairs drawn in paths.png unless --plot-pairs says otherwise (a panel each: 12 stay readable).
PLOT_PAIRS = 12
#: Pairs per contact-sheet page (5 × 5 panels: each panel readable, each PNG well under 2 MB).
SHEET_PAIRS = 25
#: The slide sheets' log-axis floor (1): zeros and smaller values are drawn on it. Fixed rather than
#: data-derived so that every page and every panel has the same scale.
SLIDE_FLOOR = 1e-6


def _pose_text(p: Sequence[float]) -> str:
    return f"({p[0]:.1f} m, {p[1]:.1f} m, {p[2]:.2f} rad)"


def paths_figure(series: dict[str, dict[str, dict[str, Any]]], trials: Sequence[Trial], grid: OccupancyMap,
                 vehicle: Vehicle, total_pairs: int | None = None) -> Any:
    """Fig. 9 style, one panel per pair (in ``trials`` order), every method's driven path on it.

    :param series: ``{trial name: {method: series}}`` as :func:`run_trial` keeps them.
    :param total_pairs: how many pairs the run had (the title says when only some are drawn).
    """
    from sim.plots import _plt, draw_footprint, draw_map, legend_below, map_legend_handles, map_view

    plt = _plt()
    from matplotlib.lines import Line2D

    drawn = [t for t in trials if series.get(t.name)]
    ncols = 1 if len(drawn) == 1 else 2
    nrows = math.ceil(len(drawn) / ncols)
    views = []
    for t in drawn:
        pts = np.vstack([np.array(s["pose"])[:, :2] for s in series[t.name].values()]
                        + [np.array(s["ref_pose"])[:, :2] for s in series[t.name].values()])
        views.append(map_view(pts, grid, 3.0))
    aspect = max((yl[1] - yl[0]) / max(xl[1] - xl[0], 1e-9) for xl, yl in views)
    panel_w = 9.0 if ncols == 1 else 6.0
    fig, axes = plt.subplots(nrows, ncols, figsize=(panel_w * ncols, nrows * (panel_w * min(aspect, 1.2) + 0.9) + 0.8),
                             dpi=110, squeeze=False, layout="constrained")
    methods_seen: list[str] = []
    for ax, t, (xl, yl) in zip(axes.flat, drawn, views, strict=False):
        draw_map(ax, grid)
        per = series[t.name]
        for m in DRAW_ORDER:
            if m not in per:
                continue
            s = per[m]
            ref, pose = np.array(s["ref_pose"]), np.array(s["pose"])
            ax.plot(ref[:, 0], ref[:, 1], ":", color=COLOURS[m], lw=0.9)
            ax.plot(pose[:, 0], pose[:, 1], "-", color=COLOURS[m], lw=WIDTHS[m], alpha=0.8)
            if m not in methods_seen:
                methods_seen.append(m)
        fm = DEFAULT_METHOD if DEFAULT_METHOD in per else next(iter(per))
        s = per[fm]
        tt, pose, steer = np.array(s["t"]), np.array(s["pose"]), np.array(s["steer"])
        for i in np.unique(np.clip(np.searchsorted(tt, np.arange(0.0, tt[-1], 2.0)), 0, len(tt) - 1)):
            draw_footprint(ax, vehicle, pose[i], steer[i], color=COLOURS[fm], alpha=0.35)
        draw_footprint(ax, vehicle, t.start, color="k", alpha=0.9, lw=1.0)
        draw_footprint(ax, vehicle, t.goal, color="tab:green", alpha=0.9, lw=1.0)
        ax.set_xlim(*xl)
        ax.set_ylim(*yl)
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title(f"pair {t.name}: {_pose_text(t.start)} → {_pose_text(t.goal)}", fontsize=8)
    for ax in list(axes.flat)[len(drawn):]:
        ax.set_visible(False)
    fm_label = LABELS[DEFAULT_METHOD] if DEFAULT_METHOD in methods_seen else "first method"
    handles = [Line2D([], [], color=COLOURS[m], lw=WIDTHS[m], alpha=0.8, label=f"{LABELS[m]} driven")
               for m in methods_seen]
    handles += [Line2D([], [], color="0.3", ls=":", lw=0.9, label="planned (dotted, method's colour)"),
                Line2D([], [], color="k", lw=1.0, label="start footprint"),
                Line2D([], [], color="tab:green", lw=1.0, label="goal footprint")]
    handles += map_legend_handles(planned=False, driven=False, goal=False, wheels=True,
                                  footprints=f"{fm_label} footprint every 2 s")
    shown = f"{len(drawn)} of {total_pairs} pairs" if total_pairs and total_pairs > len(drawn) else \
        f"{len(drawn)} pair(s)"
    fig.suptitle(f"Driven paths in lockstep, {shown}", fontsize=10)
    legend_below(fig, handles, ncol=4)
    return fig


def icm_figure(series: dict[str, dict[str, dict[str, Any]]], vehicle: Vehicle, lim: float = 12.0) -> Any:
    """Per method: the body-frame ICM of every turning knot of the plans drawn (all pairs kept)."""
    from sim.plots import _plt, draw_footprint, legend_below

    plt = _plt()
    from matplotlib.lines import Line2D

    methods = [m for m in METHODS if any(m in per for per in series.values())]
    fig, axes = plt.subplots(1, len(methods), figsize=(3.6 * len(methods), 4.4), dpi=110, squeeze=False,
                             layout="constrained")
    for ax, m in zip(axes[0], methods, strict=True):
        tws = [np.array(per[m]["ref_twist"]) for per in series.values() if m in per]
        tw = np.vstack(tws) if tws else np.zeros((0, 3))
        turning = np.abs(tw[:, 2]) > 1e-3
        icm = np.column_stack([-tw[turning, 1] / tw[turning, 2], tw[turning, 0] / tw[turning, 2]])
        inside = (np.abs(icm) <= lim).all(axis=1)
        draw_footprint(ax, vehicle, (0.0, 0.0, 0.0), color="k", alpha=0.9, lw=1.0)
        wp = np.asarray(vehicle.positions)
        ax.plot(wp[:, 0], wp[:, 1], "s", color="tab:red", ms=4)
        ax.scatter(icm[inside, 0], icm[inside, 1], s=6, color=COLOURS[m])
        ax.set_xlim(-lim, lim)
        ax.set_ylim(-lim, lim)
        ax.set_aspect("equal")
        ax.set_xlabel("x, body frame (m)")
        ax.set_ylabel("y, body frame (m)")
        ax.set_title(f"{LABELS[m]}: {int(inside.sum())} ICMs in view, {int((~inside).sum())} beyond ±{lim:g} m",
                     fontsize=8)
    handles = [Line2D([], [], color="k", lw=1.0, label="footprint (body frame, forward = +x)"),
               Line2D([], [], color="tab:red", lw=0, marker="s", ms=4, label="wheel contact point"),
               *[Line2D([], [], color=COLOURS[m], lw=0, marker="o", ms=3, label=f"{LABELS[m]}: ICM of a turning knot")
                 for m in methods]]
    fig.suptitle(f"Instantaneous centres of motion of the plans ({len(series)} pair(s); "
                 "translations have theirs at infinity)", fontsize=9)
    legend_below(fig, handles, ncol=3)
    return fig


def _pair_key(name: str) -> tuple[int, ...]:
    """Sort key of a trial name: its numbers in order (``s2-e10`` after ``s2-e9``), names without any last."""
    import re

    nums = tuple(int(n) for n in re.findall(r"\d+", name))
    return nums if nums else (1 << 30,)


def sheet_trials(series: dict[str, dict[str, dict[str, Any]]], trials: Sequence[Trial] = ()) -> list[Trial]:
    """Every trial that has a series: those in ``trials`` in their order, then the others by pair number.

    A trial missing from ``trials`` (the bench may pass only the pairs it draws large) gets its
    start and goal from the ends of its planned path (the optimizer's start and goal are hard
    constraints, so they are the pair's poses).
    """
    out = [t for t in trials if series.get(t.name)]
    known = {t.name for t in out}
    for name in sorted((n for n, per in series.items() if per and n not in known), key=_pair_key):
        ref = np.asarray(next(iter(series[name].values()))["ref_pose"], float)
        out.append(Trial(name, tuple(map(float, ref[0])), tuple(map(float, ref[-1]))))  # type: ignore[arg-type]
    return out


def _sheet_grid(n: int) -> tuple[int, int]:
    """(rows, cols) of a page of ``n`` panels: at most 5 columns, as square as possible."""
    cols = min(5, max(1, math.ceil(math.sqrt(n))))
    return math.ceil(n / cols), cols


def _missing(per: dict[str, Any], methods: Sequence[str]) -> str:
    gone = [LABELS[m] for m in methods if m not in per]
    return f"\nno run: {', '.join(gone)}" if gone else ""


def paths_sheet(series: dict[str, dict[str, dict[str, Any]]], trials: Sequence[Trial], grid: OccupancyMap,
                vehicle: Vehicle, *, page: int = 1, pages: int = 1, total_pairs: int | None = None) -> Any:
    """One page of the paths contact sheet: a small map panel per pair with every method's driven
    path, the start (black) and goal (green) footprints; the panel title names the pair and any
    method that has no driven path for it."""
    from sim.plots import _plt, draw_footprint, draw_map, legend_below

    plt = _plt()
    from matplotlib.lines import Line2D

    methods = [m for m in METHODS if any(m in series[t.name] for t in trials)]
    rows, cols = _sheet_grid(len(trials))
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.9 * rows + 0.9), dpi=90, squeeze=False,
                             layout="constrained")
    for ax, t in zip(axes.flat, trials, strict=False):
        per = series[t.name]
        draw_map(ax, grid)
        pts = [np.asarray(s["pose"], float)[:, :2] for s in per.values()] + [np.array([t.start[:2], t.goal[:2]])]
        xl, yl = _square_view(np.vstack(pts), pad=3.0)
        for m in DRAW_ORDER:
            if m in per:
                pose = np.asarray(per[m]["pose"], float)
                ax.plot(pose[:, 0], pose[:, 1], "-", color=COLOURS[m], lw=0.5 + 0.5 * WIDTHS[m], alpha=0.8)
        draw_footprint(ax, vehicle, t.start, color="k", alpha=0.9, lw=0.7)
        draw_footprint(ax, vehicle, t.goal, color="tab:green", alpha=0.9, lw=0.7)
        ax.set_xlim(*xl)
        ax.set_ylim(*yl)
        ax.set_aspect("equal")
        ax.tick_params(labelsize=6)
        ax.set_xlabel("x (m)", fontsize=7, labelpad=1)
        ax.set_ylabel("y (m)", fontsize=7, labelpad=1)
        ax.set_title(f"{t.name}{_missing(per, methods)}", fontsize=8)
    for ax in list(axes.flat)[len(trials):]:
        ax.set_visible(False)
    handles = [Line2D([], [], color=COLOURS[m], lw=0.5 + 0.5 * WIDTHS[m], alpha=0.8, label=f"{LABELS[m]} driven")
               for m in methods]
    handles += [Line2D([], [], color="k", lw=0.7, label="start footprint"),
                Line2D([], [], color="tab:green", lw=0.7, label="goal footprint")]
    of = f" of {total_pairs}" if total_pairs else ""
    fig.suptitle(f"Driven paths in lockstep, every pair with a run: page {page} of {pages} "
                 f"({len(trials)} pairs on this page{of}; {vehicle.name})", fontsize=10)
    legend_below(fig, handles, ncol=min(len(handles), 6))
    return fig


def _square_view(points: np.ndarray, pad: float) -> tuple[tuple[float, float], tuple[float, float]]:
    """Square x and y limits around ``points`` plus ``pad`` metres (small panels read best square)."""
    lo = points.min(axis=0) - pad
    hi = points.max(axis=0) + pad
    half = 0.5 * float(np.max(hi - lo))
    cx, cy = 0.5 * (lo + hi)
    return (float(cx - half), float(cx + half)), (float(cy - half), float(cy + half))


def slide_sheet(series: dict[str, dict[str, dict[str, Any]]], trials: Sequence[Trial], *,
                floor: float = SLIDE_FLOOR, page: int = 1, pages: int = 1, total_pairs: int | None = None) -> Any:
    """One page of the slide-ratio contact sheet: per pair, each method's max-over-wheels slide ratio
    over time on one shared log y axis; values at or under ``floor`` (zeros included) are drawn on
    the dotted floor line, and the panel says which methods never rise above it."""
    from sim.plots import _plt, legend_below

    plt = _plt()
    from matplotlib.lines import Line2D

    methods = [m for m in METHODS if any(m in series[t.name] for t in trials)]
    top = max([float(np.max(np.asarray(s["slide"], float), initial=0.0))
               for t in trials for s in series[t.name].values()] + [floor])
    rows, cols = _sheet_grid(len(trials))
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.3 * rows + 0.9), dpi=90, squeeze=False,
                             layout="constrained")
    for ax, t in zip(axes.flat, trials, strict=False):
        per = series[t.name]
        flat = []
        for m in DRAW_ORDER:
            if m not in per:
                continue
            tt, lam = np.asarray(per[m]["t"], float), np.asarray(per[m]["slide"], float)
            ax.plot(tt, np.maximum(lam, floor), "-", color=COLOURS[m], lw=0.4 + 0.4 * WIDTHS[m], alpha=0.85)
            if not np.any(lam > floor):
                flat.append(LABELS[m])
        ax.axhline(floor, color="0.3", lw=0.6, ls=":")
        ax.set_yscale("log")
        ax.set_ylim(floor / 3.0, top * 3.0)
        ax.tick_params(labelsize=6)
        ax.set_xlabel("t (s)", fontsize=7, labelpad=1)
        ax.set_ylabel("λ max over wheels (1)", fontsize=7, labelpad=1)
        note = f"\non the floor: {', '.join(flat)}" if flat else ""
        ax.set_title(f"{t.name}{_missing(per, methods)}{note}", fontsize=7)
    for ax in list(axes.flat)[len(trials):]:
        ax.set_visible(False)
    handles = [Line2D([], [], color=COLOURS[m], lw=0.4 + 0.4 * WIDTHS[m], label=LABELS[m]) for m in methods]
    handles.append(Line2D([], [], color="0.3", lw=0.6, ls=":", label=f"floor {floor:.0e}: 0 and smaller drawn here"))
    of = f" of {total_pairs}" if total_pairs else ""
    fig.suptitle(f"Slide ratio over time (log scale), every pair with a run: page {page} of {pages} "
                 f"({len(trials)} pairs on this page{of})", fontsize=10)
    legend_below(fig, handles, ncol=min(len(handles), 6))
    return fig


def contact_sheets(out: Path, series: dict[str, dict[str, dict[str, Any]]], trials: Sequence[Trial],
                   grid: OccupancyMap, vehicle: Vehicle, *, per_page: int = SHEET_PAIRS,
                   floor: float = SLIDE_FLOOR, total_pairs: int | None = None) -> list[Path]:
    """``paths_sheet_NN.png`` and ``slide_sheet_NN.png`` for every trial with a series
    (:func:`sheet_trials`), ``per_page`` pairs a page; returns the files in page order."""
    from sim.plots import save

    if per_page < 1:
        raise ValueError(f"per_page must be >= 1, got {per_page}")
    every = sheet_trials(series, trials)
    pages = math.ceil(len(every) / per_page)
    files: list[Path] = []
    for k in range(pages):
        chunk = every[k * per_page:(k + 1) * per_page]
        files.append(save(paths_sheet(series, chunk, grid, vehicle, page=k + 1, pages=pages, total_pairs=total_pairs),
                          out / f"paths_sheet_{k + 1:02d}.png", dpi=90))
        files.append(save(slide_sheet(series, chunk, floor=floor, page=k + 1, pages=pages, total_pairs=total_pairs),
                          out / f"slide_sheet_{k + 1:02d}.png", dpi=90))
    return files


def figures(out: Path, series: dict[str, dict[str, dict[str, Any]]], trials: Sequence[Trial],
            grid: OccupancyMap, vehicle: Vehicle, total_pairs: int | None = None, *,
            sheet_pairs: int = SHEET_PAIRS, all_trials: Sequence[Trial] | None = None) -> list[Path]:
    """paths.png (Fig. 9, a panel per pair of ``trials``), slide.png (Fig. 10, first pair, log scale),
    icm.png, and the contact sheets of *every* trial in ``series`` (not only ``trials``).

    :param all_trials: the run's trials, to order the contact sheets and give their poses (default:
        ``trials``, then the other series in pair order with poses from their planned paths).
    :param sheet_pairs: pairs per contact-sheet page.
    """
    from sim.plots import save, slide_figure

    drawn = [t for t in trials if series.get(t.name)]
    if not drawn and not any(series.values()):
        return []
    files: list[Path] = []
    if drawn:
        files.append(save(paths_figure(series, drawn, grid, vehicle, total_pairs), out / "paths.png", dpi=110))
        first = series[drawn[0].name]
        slide = {LABELS[m]: (np.array(first[m]["t"]), np.array(first[m]["slide"])) for m in METHODS if m in first}
        files.append(save(slide_figure(slide, ylabel="slide ratio λ, max over wheels (1)",
                                       title=f"Slide ratio over time, pair {drawn[0].name}"), out / "slide.png",
                          dpi=110))
    files.append(save(icm_figure({n: per for n, per in series.items() if per}, vehicle), out / "icm.png", dpi=110))
    files += contact_sheets(out, series, list(all_trials) if all_trials is not None else drawn, grid, vehicle,
                            per_page=sheet_pairs, total_pairs=total_pairs)
    return files
