"""The benchmark's figures: driven paths (the paper's Fig. 9), slide ratio (Fig. 10), plan ICMs."""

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


def figures(out: Path, series: dict[str, dict[str, dict[str, Any]]], trials: Sequence[Trial],
            grid: OccupancyMap, vehicle: Vehicle, total_pairs: int | None = None) -> list[Path]:
    """paths.png (Fig. 9, a panel per pair), slide.png (Fig. 10, first pair, log scale), icm.png."""
    from sim.plots import save, slide_figure

    drawn = [t for t in trials if series.get(t.name)]
    if not drawn:
        return []
    files = [save(paths_figure(series, drawn, grid, vehicle, total_pairs), out / "paths.png", dpi=110)]
    first = series[drawn[0].name]
    slide = {LABELS[m]: (np.array(first[m]["t"]), np.array(first[m]["slide"])) for m in METHODS if m in first}
    files.append(save(slide_figure(slide, ylabel="slide ratio λ, max over wheels (1)",
                                   title=f"Slide ratio over time, pair {drawn[0].name}"), out / "slide.png", dpi=110))
    files.append(save(icm_figure({t.name: series[t.name] for t in drawn}, vehicle), out / "icm.png", dpi=110))
    return files


