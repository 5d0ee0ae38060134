"""A picture of a trajectory: the map, the footprint along the path, wheel directions and the ICMs.

Top: the map (occupied cells black) with the footprint every few knots, coloured by phase, an
arrow per wheel along its rolling direction (steering angle, reversed where D_w = −1) and the ICM of
every turning edge that falls inside the view. Below: every knot's ICM in the paper's spherical
coordinates (ε = atan|r| radially, ψ = its direction; a translation sits on the rim, its ICM at
infinity), over the vehicle's feasible ICM region. Every marker is named in a legend outside the
axes. Rendered with matplotlib's Agg backend (no display needed).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from bridge.model.maps import OccupancyMap
from bridge.model.trajectory import Trajectory
from bridge.model.vehicle import Vehicle
from planner.primitives import icm_feasible


def _icms(traj: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    """Body-frame ICM (K, 2) of every moving knot with a yaw rate, and the mask of such knots."""
    vx, vy, wz = traj.twist[:, 0], traj.twist[:, 1], traj.twist[:, 2]
    turning = np.abs(wz) > 1e-6
    safe = np.where(turning, wz, 1.0)
    return np.column_stack([-vy / safe, vx / safe]), turning


def _spherical(traj: Trajectory) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ψ, ε, moving) of every knot's ICM; a translation has its ICM at infinity (ε = π/2),
    in the direction perpendicular to the motion."""
    icm, turning = _icms(traj)
    moving = np.any(np.abs(traj.twist) > 1e-9, axis=1)
    eps = np.where(turning, np.arctan(np.hypot(icm[:, 0], icm[:, 1])), math.pi / 2)
    psi = np.where(turning, np.arctan2(icm[:, 1], icm[:, 0]), np.arctan2(traj.twist[:, 0], -traj.twist[:, 1]))
    return psi, eps, moving


Limits = tuple[float, float]


def _view(grid: OccupancyMap, traj: Trajectory, vehicle: Vehicle,
          initial: Trajectory | None) -> tuple[tuple[float, float, float, float], Limits, Limits]:
    """(the map's extent, x limits, y limits): the path (and the search path) plus the footprint's
    reach, clipped to the map."""
    corners = grid.world_corners()
    extent = (corners[:, 0].min(), corners[:, 0].max(), corners[:, 1].min(), corners[:, 1].max())
    pose = traj.pose
    pts = pose[:, :2] if initial is None else np.vstack([pose[:, :2], initial.pose[:, :2]])
    reach = float(np.max(np.hypot(*np.asarray(vehicle.footprint).T))) + 1.0
    xlim = (max(extent[0], pts[:, 0].min() - reach), min(extent[1], pts[:, 0].max() + reach))
    ylim = (max(extent[2], pts[:, 1].min() - reach), min(extent[3], pts[:, 1].max() + reach))
    if xlim[1] <= xlim[0] or ylim[1] <= ylim[0]:  # the path lies off the map: show it anyway
        xlim = (pts[:, 0].min() - reach, pts[:, 0].max() + reach)
        ylim = (pts[:, 1].min() - reach, pts[:, 1].max() + reach)
    return extent, xlim, ylim


def trajectory_figure(grid: OccupancyMap, traj: Trajectory, vehicle: Vehicle, *, title: str = "",
                      every: int | None = None, initial: Trajectory | None = None) -> Any:
    """The figure :func:`plot_trajectory` writes (tests inspect its layout).

    Layout: the map panel on top, cropped to the path plus a footprint's reach; the ICM panel
    below it. Both legends sit outside their axes (the map's under it, the ICM panel's to its
    right), so neither can hide the goal or the last manoeuvre.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # 1. The view.
    extent, xlim, ylim = _view(grid, traj, vehicle, initial)
    width = 11.0
    map_h = max(2.0, (width - 1.0) * (ylim[1] - ylim[0]) / (xlim[1] - xlim[0]) + 1.6)
    icm_h = 4.6
    fig = plt.figure(figsize=(width, map_h + icm_h), dpi=110, layout="constrained")
    # an array of two here; matplotlib's stub types the result as one subfigure or an array
    panels: Any = fig.subfigures(2, 1, height_ratios=[map_h, icm_h])
    top, bottom = panels
    # 2.–3. The map panel; 4. the ICM panel.
    _map_panel(top, grid, traj, vehicle, extent, xlim, ylim, title=title, every=every, initial=initial)
    _icm_panel(bottom, traj, vehicle, initial)
    return fig


def _map_panel(top: Any, grid: OccupancyMap, traj: Trajectory, vehicle: Vehicle,
               extent: tuple[float, float, float, float], xlim: Limits, ylim: Limits, *, title: str,
               every: int | None, initial: Trajectory | None) -> None:
    """The map, the path and footprints coloured by manoeuvre phase, wheel arrows and the ICMs in view."""
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    from matplotlib.patches import Polygon as MplPolygon

    pose = traj.pose
    ax = top.subplots()
    ax.imshow(grid.occupied, origin="lower", extent=extent, cmap="Greys", vmin=0, vmax=1.4,
              interpolation="nearest")
    # 2. The path and footprints, coloured by manoeuvre phase.
    ax.plot(pose[:, 0], pose[:, 1], "-", color="tab:cyan", lw=1.5)
    if initial is not None:
        ax.plot(initial.pose[:, 0], initial.pose[:, 1], "--", color="tab:orange", lw=1.2)
    k = traj.n_knots
    step = every or max(1, k // 40)
    cmap = plt.get_cmap("tab10")
    fp = np.asarray(vehicle.footprint)
    wheels = vehicle.positions
    arrow = 0.6
    for i in [*range(0, k, step), k - 1]:
        x, y, th = pose[i]
        c, s = math.cos(th), math.sin(th)
        rot = np.array([[c, -s], [s, c]])
        corners_i = fp @ rot.T + [x, y]
        colour = cmap(int(traj.phase[i]) % 10)
        ax.add_patch(MplPolygon(corners_i, closed=True, fill=False, ec=colour, lw=0.8, alpha=0.8))
        wpos = wheels @ rot.T + [x, y]
        ang = th + traj.steer[i] + np.where(traj.direction[i] < 0, math.pi, 0.0)
        moving = np.abs(traj.speed[i]) > 1e-9
        ax.quiver(wpos[:, 0], wpos[:, 1], np.cos(ang) * arrow, np.sin(ang) * arrow,
                  color=np.where(moving[:, None], np.array([[0.8, 0.1, 0.1, 1.0]]), np.array([[0.5, 0.5, 0.5, 1.0]])),
                  angles="xy", scale_units="xy", scale=1.0, width=0.002)
    # 3. World-frame ICMs of turning edges (only those in view: near-translations are far away).
    icm, turning = _icms(traj)
    c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
    wx = pose[:, 0] + c * icm[:, 0] - s * icm[:, 1]
    wy = pose[:, 1] + s * icm[:, 0] + c * icm[:, 1]
    inview = turning & (wx >= xlim[0]) & (wx <= xlim[1]) & (wy >= ylim[0]) & (wy <= ylim[1])
    ax.scatter(wx[inview], wy[inview], s=8, c="tab:purple", marker="x", zorder=3)
    ax.plot(*pose[0, :2], "o", color="tab:green", zorder=4)
    ax.plot(*pose[-1, :2], "*", color="tab:red", ms=12, zorder=4)
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    phases = int(traj.phase.max()) + 1
    ax.set_title(title or f"{traj.method} · {traj.vehicle} · {traj.duration:.2f} s · {k} knots · {phases} phase(s)")
    handles: list[Any] = [
        Patch(facecolor="0.15", label="occupied cell"),
        Line2D([], [], color="tab:cyan", lw=1.5, label="control centre (optimized)" if initial else "control centre"),
    ]
    if initial is not None:
        handles.append(Line2D([], [], ls="--", color="tab:orange", lw=1.2, label="search path (initial)"))
    handles += [Line2D([], [], color=cmap(p % 10), lw=0.8, label=f"footprint, phase {p}") for p in range(phases)]
    handles += [
        Line2D([], [], color=(0.8, 0.1, 0.1), lw=0, marker=r"$\rightarrow$", ms=10, label="wheel rolling direction"),
        Line2D([], [], color="0.5", lw=0, marker=r"$\rightarrow$", ms=10, label="wheel at rest"),
        Line2D([], [], color="tab:purple", lw=0, marker="x", ms=5, label=f"ICM in view ({int(inview.sum())})"),
        Line2D([], [], color="tab:green", lw=0, marker="o", label="start"),
        Line2D([], [], color="tab:red", lw=0, marker="*", ms=12, label="goal"),
    ]
    top.legend(handles=handles, loc="outside lower center", ncol=min(len(handles), 5), fontsize=8, frameon=False)


def _icm_panel(bottom: Any, traj: Trajectory, vehicle: Vehicle, initial: Trajectory | None) -> None:
    """4. ICMs in spherical coordinates over the feasible region."""
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    ax_icm = bottom.add_subplot(1, 1, 1, projection="polar")
    eps = np.linspace(1e-3, math.pi / 2 - 1e-3, 60)
    psi = np.linspace(-math.pi, math.pi, 121)
    ee, pp = np.meshgrid(eps, psi, indexing="ij")
    r = np.tan(ee)
    ok = icm_feasible(vehicle, np.column_stack([(r * np.cos(pp)).ravel(), (r * np.sin(pp)).ravel()]))
    ax_icm.pcolormesh(pp, ee, ok.reshape(ee.shape).astype(float), cmap="Reds", vmin=0.0, vmax=2.5,
                      shading="auto")
    psi_k, eps_k, moving_k = _spherical(traj)
    icm_handles: list[Any] = [
        Patch(facecolor=plt.get_cmap("Reds")(1 / 2.5), label="feasible ICM (every wheel within its limits)"),
        Patch(facecolor=plt.get_cmap("Reds")(0.0), edgecolor="0.7", label="infeasible ICM"),
    ]
    if initial is not None:
        p0, e0, m0 = _spherical(initial)
        ax_icm.scatter(p0[m0], e0[m0], color="tab:orange", s=10, marker="o", alpha=0.7)
        icm_handles.append(Line2D([], [], color="tab:orange", lw=0, marker="o", ms=4, alpha=0.7,
                                  label="ICM of a search-path knot (before)"))
    sc = ax_icm.scatter(psi_k[moving_k], eps_k[moving_k], c=traj.t[moving_k], cmap="winter", s=14, marker="+",
                        vmin=float(traj.t[0]), vmax=float(traj.t[-1]))
    icm_handles.append(Line2D([], [], color=plt.get_cmap("winter")(0.5), lw=0, marker="+", ms=7,
                              label="ICM of a trajectory knot" + (" (after)" if initial is not None else "")
                              + ", coloured by t"))
    icm_handles.append(Line2D([], [], color="none", label="on the rim (ε = π/2): translation, ICM at infinity"))
    ax_icm.set_rmax(math.pi / 2)
    ax_icm.set_rticks([0.0, math.pi / 8, math.pi / 4, 3 * math.pi / 8, math.pi / 2],
                      ["0", "π/8", "π/4", "3π/8", "π/2"])
    ax_icm.set_xlabel("ψ: direction of the ICM in the body frame (deg)", fontsize=8)
    ax_icm.set_ylabel("ε = atan(|ICM| / 1 m) (rad)", fontsize=8, labelpad=34)
    ax_icm.set_title("ICMs in spherical coordinates", fontsize=9)
    bottom.colorbar(sc, ax=ax_icm, label="t (s)", shrink=0.8, location="left", pad=0.12)
    ax_icm.legend(handles=icm_handles, loc="center left", bbox_to_anchor=(1.08, 0.5), fontsize=8, frameon=False)


def plot_trajectory(path: str | Path, grid: OccupancyMap, traj: Trajectory, vehicle: Vehicle, *,
                    title: str = "", every: int | None = None, initial: Trajectory | None = None) -> Path:
    """Write a PNG of ``traj`` on ``grid`` to ``path`` (cropped to its content); returns the path.

    :param every: draw the footprint every this many knots (default: about 40 footprints).
    :param initial: the search path the optimizer started from: drawn dashed, with its ICMs
        beside the refined ones (the paper's Fig. 7–8 comparison).
    """
    import matplotlib.pyplot as plt

    fig = trajectory_figure(grid, traj, vehicle, title=title, every=every, initial=initial)
    out = Path(path)
    try:
        fig.savefig(str(out), dpi=110, bbox_inches="tight", pad_inches=0.05)
    finally:
        plt.close(fig)
    return out
