"""Figures of closed-loop runs (matplotlib, Agg backend: no screen needed).

* :func:`run_figure` / :func:`plot_run` — the paper's Fig. 9 style: map, reference path, driven
  path with footprints and wheel arrows at intervals.
* :func:`slide_figure` / :func:`plot_slide` — Fig. 10 style: slide ratio over time, log scale.

Layout rules every figure here follows, because a figure is read by someone who did not write it:
every axis is labelled with its unit; the legend sits *outside* the axes (below them), so it can
never hide data; the figure is sized from the data's aspect ratio and saved with a tight bounding
box, so there is no empty margin. The ``*_figure`` functions return the matplotlib figure (tests
inspect its layout); the ``plot_*`` functions write the PNG and return its path.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bridge.model.maps import OccupancyMap
from bridge.model.vehicle import Vehicle

#: Colours shared by every figure: the same meaning has the same colour everywhere.
PLANNED = "tab:green"
DRIVEN = "tab:blue"
WHEEL = "tab:red"
OBSTACLE = "0.45"


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save(fig: Any, path: str | Path, dpi: int = 120) -> Path:
    """Write ``fig`` as a PNG cropped to its artists (no empty margin) and close it."""
    plt = _plt()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        fig.savefig(out, dpi=dpi, bbox_inches="tight", pad_inches=0.05)
    finally:
        plt.close(fig)
    return out


def legend_below(fig: Any, handles: Sequence[Any], ncol: int | None = None, fontsize: float = 8) -> Any:
    """One figure legend under all axes (constrained layout makes room): it cannot cover data."""
    n = len(handles)
    return fig.legend(handles=list(handles), loc="outside lower center", ncol=ncol or min(n, 4), fontsize=fontsize,
                      frameon=False)


def map_view(points: np.ndarray, grid: OccupancyMap, pad: float) -> tuple[tuple[float, float], tuple[float, float]]:
    """x and y limits around ``points`` (N, 2) plus ``pad`` metres, clipped to the map."""
    corners = grid.world_corners()
    x0, x1 = float(corners[:, 0].min()), float(corners[:, 0].max())
    y0, y1 = float(corners[:, 1].min()), float(corners[:, 1].max())
    lo = points.min(axis=0) - pad
    hi = points.max(axis=0) + pad
    xl = (max(x0, float(lo[0])), min(x1, float(hi[0])))
    yl = (max(y0, float(lo[1])), min(y1, float(hi[1])))
    if xl[1] <= xl[0]:  # all points outside the map: show them anyway
        xl = (float(lo[0]), float(hi[0]))
    if yl[1] <= yl[0]:
        yl = (float(lo[1]), float(hi[1]))
    return xl, yl


def map_figsize(xlim: tuple[float, float], ylim: tuple[float, float], width_in: float = 9.0,
                extra_h_in: float = 1.3, min_h_in: float = 2.0) -> tuple[float, float]:
    """A figure size whose axes match the data's aspect ratio (equal axes waste nothing)."""
    aspect = (ylim[1] - ylim[0]) / max(xlim[1] - xlim[0], 1e-9)
    plot_w = width_in - 0.8  # the y tick labels and label
    return width_in, max(min_h_in, plot_w * aspect + extra_h_in)


def draw_map(ax: Any, grid: OccupancyMap) -> None:
    """Occupied cells in grey, world coordinates (a rotated map is drawn by its corners' extent)."""
    corners = grid.world_corners()
    extent = (corners[:, 0].min(), corners[:, 0].max(), corners[:, 1].min(), corners[:, 1].max())
    ax.imshow(grid.occupied, origin="lower", extent=extent, cmap="Greys", vmin=0, vmax=1.6, interpolation="nearest")


def draw_footprint(ax: Any, vehicle: Vehicle, pose: Sequence[float], wheels: Sequence[float] | None = None,
                   color: str = DRIVEN, alpha: float = 0.5, lw: float = 0.6) -> None:
    """The footprint polygon at ``pose`` and, optionally, wheel direction arrows (steer angles)."""
    x, y, th = (float(v) for v in pose)
    c, s = np.cos(th), np.sin(th)
    fp = np.array((*vehicle.footprint, vehicle.footprint[0]))
    ax.plot(x + c * fp[:, 0] - s * fp[:, 1], y + s * fp[:, 0] + c * fp[:, 1], color=color, lw=lw, alpha=alpha)
    if wheels is not None:
        for (wx, wy), d in zip(vehicle.positions, wheels, strict=False):
            px, py = x + c * wx - s * wy, y + s * wx + c * wy
            ax.arrow(px, py, 0.6 * np.cos(th + d), 0.6 * np.sin(th + d), head_width=0.25, color=WHEEL,
                     alpha=alpha, length_includes_head=True, lw=0.5)


def map_legend_handles(*, planned: bool = True, driven: bool = True, footprints: str | None = None,
                       wheels: bool = False, goal: bool = True) -> list[Any]:
    """Legend entries for what :func:`draw_map` / :func:`draw_footprint` draw (proxy artists)."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    h: list[Any] = [Patch(facecolor=OBSTACLE, label="occupied cell")]
    if planned:
        h.append(Line2D([], [], ls="--", color=PLANNED, lw=1.2, label="planned path"))
    if driven:
        h.append(Line2D([], [], color=DRIVEN, lw=1.2, label="driven path"))
    if footprints:
        h.append(Line2D([], [], color=DRIVEN, lw=0.8, alpha=0.6, label=footprints))
    if wheels:
        h.append(Line2D([], [], color=WHEEL, lw=0, marker=r"$\rightarrow$", ms=10, label="wheel heading (steer angle)"))
    if goal:
        h.append(Line2D([], [], color=PLANNED, lw=1.2, label="goal footprint"))
    return h


def run_figure(grid: OccupancyMap, vehicle: Vehicle, reference: np.ndarray, driven: np.ndarray,
               steer: np.ndarray | None = None, *, title: str = "", every_s: float = 1.0,
               t: np.ndarray | None = None) -> Any:
    """Reference (K, 3) and driven (M, 3) paths on the map, footprints every ``every_s`` seconds."""
    plt = _plt()
    pts = np.vstack([reference[:, :2], driven[:, :2]])
    pad = 2.5  # metres: a footprint's half-length plus a little of the surroundings
    xlim, ylim = map_view(pts, grid, pad)
    fig, ax = plt.subplots(figsize=map_figsize(xlim, ylim), dpi=120, layout="constrained")
    draw_map(ax, grid)
    ax.plot(reference[:, 0], reference[:, 1], "--", color=PLANNED, lw=1.2)
    ax.plot(driven[:, 0], driven[:, 1], "-", color=DRIVEN, lw=1.2)
    marked = False
    if t is not None and len(t):
        marks = np.searchsorted(t, np.arange(t[0], t[-1] + 1e-9, every_s))
        for i in np.unique(np.clip(marks, 0, len(t) - 1)):
            draw_footprint(ax, vehicle, driven[i], None if steer is None else steer[i])
            marked = True
    draw_footprint(ax, vehicle, reference[-1], color=PLANNED, alpha=0.9, lw=1.0)
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title, fontsize=9)
    legend_below(fig, map_legend_handles(footprints=f"footprint every {every_s:g} s" if marked else None,
                                         wheels=marked and steer is not None), ncol=3)
    return fig


def plot_run(path: str | Path, grid: OccupancyMap, vehicle: Vehicle, reference: np.ndarray, driven: np.ndarray,
             steer: np.ndarray | None = None, *, title: str = "", every_s: float = 1.0,
             t: np.ndarray | None = None) -> Path:
    """Write :func:`run_figure` as a PNG at ``path``; returns the path."""
    return save(run_figure(grid, vehicle, reference, driven, steer, title=title, every_s=every_s, t=t), path)


def log_floor(values: Sequence[np.ndarray], decades: float = 1.0, smallest: float = 1e-12) -> float:
    """The floor of a log-scale plot of non-negative ``values``: a decade under the smallest
    positive value (never below ``smallest``; 1e-3 when nothing is positive).

    Zeros cannot be drawn on a log axis; drawing them *at* an explicit, labelled floor line keeps
    them visible without pretending they have a magnitude.
    """
    pos = [float(np.min(v[v > 0])) for v in (np.asarray(a, float) for a in values) if np.any(v > 0)]
    if not pos:
        return 1e-3
    return max(smallest, 10.0 ** (np.floor(np.log10(min(pos))) - decades))


def slide_figure(series: dict[str, tuple[np.ndarray, np.ndarray]], *, ylabel: str, title: str = "") -> Any:
    """One line per method: (t, value ≥ 0) on a log y axis; values under the floor (zeros
    included) are drawn on the floor line and each legend entry says how many there were."""
    plt = _plt()
    floor = log_floor([np.asarray(v, float) for _, v in series.values()])
    fig, ax = plt.subplots(figsize=(9, 3.8), dpi=120, layout="constrained")
    for name, (t, v) in series.items():
        v = np.asarray(v, float)
        under = v < floor
        share = 100.0 * float(np.mean(under)) if len(v) else 0.0
        pct = "< 1" if share < 1.0 else f"{share:.0f}"
        label = name if not under.any() else f"{name} ({pct} % of samples 0 or under the floor)"
        ax.plot(t, np.maximum(v, floor), lw=0.9, label=label)
    ax.axhline(floor, color="0.3", lw=0.8, ls=":", label=f"floor {floor:.0e}: 0 and smaller values drawn here")
    ax.set_yscale("log")
    ax.set_ylim(bottom=floor / 2)
    ax.set_xlabel("t (s)")
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title, fontsize=9)
    handles, _ = ax.get_legend_handles_labels()
    legend_below(fig, handles, ncol=2)
    return fig


def plot_slide(path: str | Path, series: dict[str, tuple[np.ndarray, np.ndarray]], *, ylabel: str,
               title: str = "") -> Path:
    """Write :func:`slide_figure` as a PNG at ``path``; returns the path."""
    return save(slide_figure(series, ylabel=ylabel, title=title), path)
