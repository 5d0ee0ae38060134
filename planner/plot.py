"""A picture of a trajectory: the map, the footprint along the path, wheel directions and the ICMs.

Left: the map (occupied cells black) with the footprint every few knots, coloured by phase, an
arrow per wheel along its rolling direction (steering angle, reversed where D_w = −1) and the ICM of
every turning edge that falls inside the view. Right: every edge's ICM in the paper's spherical
coordinates (ε = atan|r| radially, ψ = its direction), over the vehicle's feasible ICM region.
Rendered with matplotlib's Agg backend (no display needed).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from bridge.maps import OccupancyMap
from bridge.vehicle import Vehicle
from planner.path import Trajectory
from planner.primitives import icm_feasible


def _icms(traj: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    """Body-frame ICM (K, 2) of every moving knot with a yaw rate, and the mask of such knots."""
    vx, vy, wz = traj.twist[:, 0], traj.twist[:, 1], traj.twist[:, 2]
    turning = np.abs(wz) > 1e-6
    safe = np.where(turning, wz, 1.0)
    return np.column_stack([-vy / safe, vx / safe]), turning


def plot_trajectory(path: str | Path, grid: OccupancyMap, traj: Trajectory, vehicle: Vehicle, *,
                    title: str = "", every: int | None = None, initial: Trajectory | None = None) -> None:
    """Write a PNG of ``traj`` on ``grid`` to ``path``.

    :param every: draw the footprint every this many knots (default: about 40 footprints).
    :param initial: the search path the optimizer started from: drawn dashed, with its ICMs
        beside the refined ones (the paper's Fig. 7–8 comparison).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon as MplPolygon

    fig, (ax, ax_icm) = plt.subplots(1, 2, figsize=(15, 7), gridspec_kw={"width_ratios": [2.2, 1]})
    # 1. The map (world coordinates; a rotated map origin is drawn by its corners' extent only).
    corners = grid.world_corners()
    extent = (corners[:, 0].min(), corners[:, 0].max(), corners[:, 1].min(), corners[:, 1].max())
    ax.imshow(grid.occupied, origin="lower", extent=extent, cmap="Greys", vmin=0, vmax=1.4,
              interpolation="nearest")
    # 2. The path and footprints.
    pose = traj.pose
    ax.plot(pose[:, 0], pose[:, 1], "-", color="tab:cyan", lw=1.5, label="control centre")
    if initial is not None:
        ax.plot(initial.pose[:, 0], initial.pose[:, 1], "--", color="tab:orange", lw=1.2, label="search path (initial)")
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
        pts = fp @ rot.T + [x, y]
        colour = cmap(int(traj.phase[i]) % 10)
        ax.add_patch(MplPolygon(pts, closed=True, fill=False, ec=colour, lw=0.8, alpha=0.8))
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
    inview = turning & (wx >= extent[0]) & (wx <= extent[1]) & (wy >= extent[2]) & (wy <= extent[3])
    ax.scatter(wx[inview], wy[inview], s=8, c="tab:purple", marker="x", label="ICM", zorder=3)
    ax.plot(*pose[0, :2], "o", color="tab:green", label="start")
    ax.plot(*pose[-1, :2], "*", color="tab:red", ms=12, label="goal")
    margin = 4.0
    ax.set_xlim(max(extent[0], pose[:, 0].min() - margin - 3), min(extent[1], pose[:, 0].max() + margin + 3))
    ax.set_ylim(max(extent[2], pose[:, 1].min() - margin - 3), min(extent[3], pose[:, 1].max() + margin + 3))
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="upper right", fontsize=8)
    phases = int(traj.phase.max()) + 1
    ax.set_title(title or f"{traj.method} · {traj.vehicle} · {traj.duration:.2f} s · {k} knots · {phases} phase(s)")

    # 4. ICMs in spherical coordinates over the feasible region.
    ax_icm.remove()
    ax_icm = fig.add_subplot(1, 2, 2, projection="polar")
    eps = np.linspace(1e-3, math.pi / 2 - 1e-3, 60)
    psi = np.linspace(-math.pi, math.pi, 121)
    ee, pp = np.meshgrid(eps, psi, indexing="ij")
    r = np.tan(ee)
    ok = icm_feasible(vehicle, np.column_stack([(r * np.cos(pp)).ravel(), (r * np.sin(pp)).ravel()]))
    ax_icm.pcolormesh(pp, ee, ok.reshape(ee.shape).astype(float), cmap="Reds", vmin=0.0, vmax=2.5,
                      shading="auto")
    moving = np.any(np.abs(traj.twist) > 1e-9, axis=1)
    r_icm = np.hypot(icm[:, 0], icm[:, 1])
    e_icm = np.where(turning, np.arctan(r_icm), math.pi / 2)
    psi_icm = np.where(turning, np.arctan2(icm[:, 1], icm[:, 0]),
                       np.arctan2(traj.twist[:, 0], -traj.twist[:, 1]))  # translation: ICM at infinity
    sel = moving
    if initial is not None:
        icm0, turning0 = _icms(initial)
        moving0 = np.any(np.abs(initial.twist) > 1e-9, axis=1)
        e0 = np.where(turning0, np.arctan(np.hypot(icm0[:, 0], icm0[:, 1])), math.pi / 2)
        p0 = np.where(turning0, np.arctan2(icm0[:, 1], icm0[:, 0]),
                      np.arctan2(initial.twist[:, 0], -initial.twist[:, 1]))
        ax_icm.scatter(p0[moving0], e0[moving0], color="tab:orange", s=10, marker="o", label="before", alpha=0.7)
    ax_icm.scatter(psi_icm[sel], e_icm[sel], c=traj.t[sel], cmap="winter", s=14, marker="+",
                   label="after" if initial is not None else None)
    if initial is not None:
        ax_icm.legend(loc="lower right", fontsize=7)
    ax_icm.set_rmax(math.pi / 2)
    ax_icm.set_title("ICM (ψ, ε = atan r); red: feasible", fontsize=9)
    fig.tight_layout()
    fig.savefig(str(path), dpi=110)
    plt.close(fig)
