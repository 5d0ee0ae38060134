"""Figures of closed-loop runs (matplotlib, Agg backend: no screen needed).

* :func:`plot_run` — the paper's Fig. 9 style: map, reference path, driven path with footprints
  and wheel arrows at intervals.
* :func:`plot_slide` — Fig. 10 style: slide ratio over time.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bridge.maps import OccupancyMap
from bridge.vehicle import Vehicle


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def draw_map(ax: Any, grid: OccupancyMap) -> None:
    """Occupied cells in grey, world coordinates (axis-aligned maps)."""
    ox, oy, _ = grid.origin
    extent = (ox, ox + grid.cols * grid.resolution, oy, oy + grid.rows * grid.resolution)
    ax.imshow(grid.occupied, origin="lower", extent=extent, cmap="Greys", vmin=0, vmax=1.6, interpolation="nearest")


def draw_footprint(ax: Any, vehicle: Vehicle, pose: Sequence[float], wheels: Sequence[float] | None = None,
                   color: str = "tab:blue", alpha: float = 0.5) -> None:
    """The footprint polygon at ``pose`` and, optionally, wheel direction arrows (steer angles)."""
    x, y, th = (float(v) for v in pose)
    c, s = np.cos(th), np.sin(th)
    fp = np.array((*vehicle.footprint, vehicle.footprint[0]))
    ax.plot(x + c * fp[:, 0] - s * fp[:, 1], y + s * fp[:, 0] + c * fp[:, 1], color=color, lw=0.6, alpha=alpha)
    if wheels is not None:
        for (wx, wy), d in zip(vehicle.positions, wheels, strict=False):
            px, py = x + c * wx - s * wy, y + s * wx + c * wy
            ax.arrow(px, py, 0.6 * np.cos(th + d), 0.6 * np.sin(th + d), head_width=0.25, color="tab:red",
                     alpha=alpha, length_includes_head=True, lw=0.5)


def plot_run(path: str | Path, grid: OccupancyMap, vehicle: Vehicle, reference: np.ndarray, driven: np.ndarray,
             steer: np.ndarray | None = None, *, title: str = "", every_s: float = 1.0,
             t: np.ndarray | None = None) -> Path:
    """Reference (K, 3) and driven (M, 3) paths on the map, footprints every ``every_s`` seconds."""
    plt = _plt()
    pts = np.vstack([reference[:, :2], driven[:, :2]])
    pad = 5.0
    fig, ax = plt.subplots(figsize=(9, 6), dpi=120)
    draw_map(ax, grid)
    ax.plot(reference[:, 0], reference[:, 1], "--", color="tab:green", lw=1.2, label="planned")
    ax.plot(driven[:, 0], driven[:, 1], "-", color="tab:blue", lw=1.2, label="driven")
    if t is not None and len(t):
        marks = np.searchsorted(t, np.arange(t[0], t[-1] + 1e-9, every_s))
        for i in np.unique(np.clip(marks, 0, len(t) - 1)):
            draw_footprint(ax, vehicle, driven[i], None if steer is None else steer[i])
    draw_footprint(ax, vehicle, reference[-1], color="tab:green", alpha=0.9)
    ax.set_xlim(pts[:, 0].min() - pad, pts[:, 0].max() + pad)
    ax.set_ylim(pts[:, 1].min() - pad, pts[:, 1].max() + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title, fontsize=9)
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out


def plot_slide(path: str | Path, series: dict[str, tuple[np.ndarray, np.ndarray]], *, ylabel: str) -> Path:
    """One line per method: (t, value) — e.g. the max slide ratio among wheels over time."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8, 3.5), dpi=120)
    for name, (t, v) in series.items():
        ax.plot(t, v, lw=0.9, label=name)
    ax.set_xlabel("t (s)")
    ax.set_ylabel(ylabel)
    ax.legend(fontsize=8)
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out
