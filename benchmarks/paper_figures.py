"""The paper's explanatory figures, drawn from this project's own code: feasible-ICM regions,
sampled manoeuvres, ±90° against ±75° optimized trajectories, and the bicycle cases.

Files written to ``--out`` (default ``benchmarks/results/figures``):

* ``feasible_icm_regions.png`` (paper Fig. "Feasible ICM regions", ±90°/±75°/±60° on the baggage
  carrier): the body-frame points that can be an instantaneous centre of motion (ICM) with every
  wheel inside its steering limits (:func:`planner.primitives.icm_feasible`, the cross-product test
  with the 180° flip), shaded; the search's 81-point spherical ICM grid on top (filled: kept). Lower
  row: the same in the paper's compactified coordinates ``ε·(cos ψ, sin ψ)`` with
  ``ε = atan(|ICM| / 1 m)``, so the ICMs at infinity (translations) are the rim ε = π/2.
* ``sampled_manoeuvres.png`` (paper Fig. "sampled maneuvers"): the primitive table of the search
  (:func:`planner.primitives.build_table`) for ±90°, ±75°, ±60° and three front-±75°/rear-±0.001°
  layouts: ends of the velocity vectors (the integrated twist's linear part, red), ends of the
  control centre's arcs (blue) and the ICMs (black).
* ``instance_90_vs_75.png`` (paper Fig. ``fig:instance_90``): C-AWS on one car-park pair with
  ``baggage_carrier_90`` and ``baggage_carrier``. Upper: the search path (initial, cyan) and the
  optimized trajectory (blue), wheel-speed arrows at the footprints. Lower: every moving knot's ICM
  before (+) and after (•) optimization in the compactified coordinates over the feasible zone
  (red), coloured blue → green over time.
* ``instance_bicycle.png`` (paper Fig. ``fig:instance_0_half``): the same, on its own pair
  (``--bicycle-pair``), for front ±75°, rear ±0.001°: rear wheels symmetric to the front
  (x = −1.26 m) and rear wheels moved forward beside the control centre (x = 0, front unchanged at
  +1.26 m), both built here from ``baggage_carrier`` with :func:`dataclasses.replace`; and, third,
  the shipped ``bicycle`` preset (wheelbase 2.52 m, the control centre on the rear axle).

A case that cannot be planned is drawn with what exists and says why in its panel (no primitive
on the grid, search failed, optimizer failed verification), never silently left out.

Usage::

    .venv/bin/python benchmarks/paper_figures.py                    # all four figures
    .venv/bin/python benchmarks/paper_figures.py --settings both    # + the authors' search settings
    .venv/bin/python benchmarks/paper_figures.py --pair s3-e1 --bicycle-pair s0-e0 --out /tmp/figs

The paper's manoeuvre caption samples the yaw change ω in [−π/2, π/2]; the authors' code and both
settings here use ±π/4 (``SearchParams.yaw_max``, authors-code.md §2), and the figure says so.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import logging
import math
import re
import sys
import textwrap
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bridge.errors import StackError
from bridge.model.kinematics import wheel_states
from bridge.model.maps import OccupancyMap, load_parking_lot
from bridge.model.se2 import se2_exp
from bridge.model.trajectory import Trajectory
from bridge.model.vehicle import Vehicle, Wheel, load_vehicle
from planner.primitives import build_table, icm_feasible, icm_samples
from planner.search import SearchParams
from sim.calibration import calibrate

log = logging.getLogger("paper_figures")

#: The car-park pair of the ±90°/±75° figure: both change between forward and backward on it
#: (2 phases each) and their paths differ (on s5-e7, for one, the two plans coincide).
DEFAULT_PAIR = "s3-e6"
#: The pair of the bicycle figure. Chosen when only it, of 24 tried, verified for the rear-locked
#: layouts; since f808cff (per-wheel slip cones, locked-axle ICMs) all three layouts verify on
#: 19–20 of 20 car-park pairs (``benchmarks/bicycle_verify.py``), and it stays for continuity.
DEFAULT_BICYCLE_PAIR = "s5-e7"
#: rad, the paper's locked rear wheels: ±0.001°.
REAR_LOCK = math.radians(0.001)
#: rad, a knot whose worst wheel is further than this outside its limits counts as "outside the
#: feasible zone" (the optimizer's solutions sit on the boundary, within solver tolerance of it).
OUTSIDE_TOL = 1e-3
#: s, the search's wall-clock budget here: large enough never to decide (its ``max_iterations``
#: does), so the figures do not depend on the machine's speed or load. (A 10 s budget timed the
#: bicycle_forward search out once on a loaded machine.) The optimizer runs with the bench's
#: work-counted budget too (``plan_detailed(..., work_budget=True)``: iteration limits only; its
#: IPOPT fallback's 3 s wall cap made the ±75° authors'-settings instance differ between runs).
SEARCH_WALL_S = 1e6
#: rad, a wheel with a steering range narrower than this is "locked": its feasible ICMs are a line.
LOCKED_RANGE = 1e-3
#: m, half-width of the body-frame region view and its pixel size.
REGION_HALF = 8.0
REGION_STEP = 0.05
#: pixels across the compactified disk.
COMPACT_PIXELS = 401
#: m, half-width of the manoeuvre view (the arcs are ≤ 1 m, the footprint 3.62 m × 2.20 m).
MANOEUVRE_HALF = 3.2
#: s, a wheel-speed arrow is the contact velocity times this (a 2.5 m/s wheel: a 1.25 m arrow).
ARROW_S = 0.5
#: Colours: the paper's (cyan initial, blue refined, red feasible zone in the instance figures,
#: green feasible region in the region figure).
INITIAL = "tab:cyan"
REFINED = "blue"
WHEEL = "tab:red"
TIME_CMAP = "winter"  # blue → green

# --------------------------------------------------------------------------- vehicles


def limit_cases(base: Vehicle) -> list[tuple[str, Vehicle]]:
    """The paper's three steering limits on the baggage carrier: (label, vehicle)."""
    return [
        ("±90°", load_vehicle("baggage_carrier_90")),
        ("±75°", base),
        ("±60°", base.with_steer_limits(-math.radians(60.0), math.radians(60.0), name=f"{base.name}_60")),
    ]


def rear_locked(base: Vehicle, name: str, rear_x: float | None = None) -> Vehicle:
    """``base`` with its rear wheels (names starting with R) locked at ±0.001°, optionally moved to
    ``rear_x`` (m, body frame); the front wheels, the footprint and every other limit unchanged."""
    wheels = tuple(
        Wheel(w.name, w.x if rear_x is None else float(rear_x), w.y, -REAR_LOCK, REAR_LOCK)
        if w.name.upper().startswith("R") else w
        for w in base.wheels
    )
    description = (f"{base.name} with front ±75° and rear ±0.001° steering, rear wheels at "
                   f"x = {wheels[-1].x:+.2f} m")
    return dataclasses.replace(base, wheels=wheels, name=name, description=description)


def bicycle_cases(base: Vehicle) -> list[tuple[str, Vehicle]]:
    """The paper's two bicycle layouts (``fig:instance_0_half``), built from ``base``: rear wheels
    symmetric to the front, rear wheels moved forward beside the control centre; then the shipped
    ``bicycle`` preset (same wheelbase as ``base``, control centre on the rear axle)."""
    return [
        ("rear wheels symmetric to the front (x = −1.26 m)", rear_locked(base, "bicycle_symmetric")),
        ("rear wheels beside the control centre (x = 0 m)", rear_locked(base, "bicycle_forward", rear_x=0.0)),
        ("shipped preset: control centre on the rear axle", load_vehicle("bicycle")),
    ]


def limits_text(vehicle: Vehicle) -> str:
    """``±75° all wheels`` or ``front ±75°, rear ±0.001°`` (degrees, as the paper states them)."""
    lim = np.degrees(vehicle.steer_limits)

    def one(lo: float, hi: float) -> str:
        if abs(lo + hi) < 1e-9:
            return f"±{hi:.3g}°"
        return f"{lo:.3g}°…{hi:.3g}°"

    texts = [one(*row) for row in lim]
    if len(set(texts)) == 1:
        return f"{texts[0]} all wheels"
    front = {t for w, t in zip(vehicle.wheels, texts, strict=True) if w.name.upper().startswith("F")}
    rear = {t for w, t in zip(vehicle.wheels, texts, strict=True) if w.name.upper().startswith("R")}
    if len(front) == 1 and len(rear) == 1:
        return f"front {front.pop()}, rear {rear.pop()}"
    return ", ".join(f"{w.name} {t}" for w, t in zip(vehicle.wheels, texts, strict=True))


# --------------------------------------------------------------------------- geometry (pure)


def compactify(points: np.ndarray) -> np.ndarray:
    """(K, 2) body-frame points (m) → the paper's compactified coordinates ``ε·(cos ψ, sin ψ)`` (rad),
    ε = atan(|p| / 1 m), ψ = the point's direction: the whole plane inside the disk of radius π/2."""
    p = np.atleast_2d(np.asarray(points, dtype=float))
    r = np.hypot(p[:, 0], p[:, 1])
    eps = np.arctan(r)
    scale = np.where(r > 0.0, eps / np.where(r > 0.0, r, 1.0), 1.0)
    return p * scale[:, None]


def twist_icm_compact(twist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Compactified ICM (K, 2) of each body twist (vx, vy, wz) and the mask of moving knots.

    A turning knot's ICM is ``(−vy/wz, vx/wz)``; a translation's is at infinity to the left of its
    velocity, ``(−vy, vx)`` direction, i.e. on the rim ε = π/2 (the convention of :mod:`planner.plot`).
    """
    tw = np.atleast_2d(np.asarray(twist, dtype=float))
    vx, vy, wz = tw[:, 0], tw[:, 1], tw[:, 2]
    moving = np.any(np.abs(tw) > 1e-9, axis=1)
    turning = np.abs(wz) > 1e-6
    safe = np.where(turning, wz, 1.0)
    out = compactify(np.column_stack([-vy / safe, vx / safe]))
    psi = np.arctan2(vx, -vy)
    rim = np.column_stack([np.cos(psi), np.sin(psi)]) * (0.5 * math.pi)
    return np.where(turning[:, None], out, rim), moving


def knot_outside(vehicle: Vehicle, twist: np.ndarray, tol: float = OUTSIDE_TOL) -> np.ndarray:
    """(K,) True where some wheel would have to steer more than ``tol`` rad beyond its limits to
    realise the knot's twist (:func:`bridge.model.kinematics.wheel_states`, the 180° flip included)."""
    tw = np.atleast_2d(np.asarray(twist, dtype=float))
    return np.array([float(np.max(wheel_states(vehicle, *row, guard=False).angle_error)) > tol for row in tw])


def cartesian_region(vehicle: Vehicle, half: float = REGION_HALF,
                     step: float = REGION_STEP) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixel centres ``xs`` (nx,), ``ys`` (ny,) in m and the mask (ny, nx): an ICM there is feasible."""
    n = round(2.0 * half / step)
    xs = -half + step * (np.arange(n) + 0.5)
    xx, yy = np.meshgrid(xs, xs)
    ok = icm_feasible(vehicle, np.column_stack([xx.ravel(), yy.ravel()]))
    return xs, xs.copy(), ok.reshape(xx.shape)


def compact_region(vehicle: Vehicle, n: int = COMPACT_PIXELS) -> tuple[np.ndarray, np.ndarray]:
    """Pixel centres ``us`` (n,) in rad over [−π/2, π/2] and a float mask (n, n): 1 feasible, 0 not,
    NaN outside the disk (no point of the plane maps there)."""
    half = 0.5 * math.pi
    step = 2.0 * half / n
    us = -half + step * (np.arange(n) + 0.5)
    uu, vv = np.meshgrid(us, us)
    rho = np.hypot(uu, vv)
    inside = rho < half
    safe = np.where(rho > 0.0, rho, 1.0)
    r = np.tan(np.where(inside, rho, 0.0))
    px = np.where(inside, r * uu / safe, 0.0)
    py = np.where(inside, r * vv / safe, 0.0)
    ok = icm_feasible(vehicle, np.column_stack([px.ravel(), py.ravel()])).reshape(uu.shape)
    return us, np.where(inside, ok.astype(float), np.nan)


def locked_axle_icms(vehicle: Vehicle, n: int = 4001) -> np.ndarray:
    """(K, 2) feasible ICMs (m) on the axle line of each (nearly) locked wheel, or (0, 2).

    A wheel whose steering range is a fraction of a degree admits ICMs only on (a hair's width
    around) its axle line: a feasible region of zero area, invisible as shaded pixels. Sampling the
    line itself (with a compactified spacing, out to ~1e3 m) shows where it is.
    """
    out = []
    t = np.tan(np.linspace(-0.5 * math.pi + 1e-3, 0.5 * math.pi - 1e-3, n))
    for w in vehicle.wheels:
        if w.steer_range > LOCKED_RANGE:
            continue
        mid = 0.5 * (w.steer_min + w.steer_max)
        normal = np.array([-math.sin(mid), math.cos(mid)])
        pts = np.array([w.x, w.y]) + t[:, None] * normal
        out.append(pts[icm_feasible(vehicle, pts)])
    return np.vstack(out) if out else np.zeros((0, 2))


def grid_icms(vehicle: Vehicle, params: SearchParams) -> tuple[np.ndarray, np.ndarray]:
    """The search's spherical ICM grid (M, 2) in m and which of its points are feasible."""
    _, _, icm = icm_samples(params.n_eps, params.n_psi)
    return icm, icm_feasible(vehicle, icm)


def table_kwargs(params: SearchParams) -> dict[str, Any]:
    """The :func:`planner.primitives.build_table` settings the search uses for ``params``."""
    return {"n_eps": params.n_eps, "n_psi": params.n_psi, "yaw_max": params.yaw_max, "n_yaw": params.n_yaw,
            "max_arc": params.max_arc, "dedup_tol": params.dedup_tol}


# --------------------------------------------------------------------------- plans (the shell's part)


@dataclass(frozen=True)
class Case:
    """One vehicle's plan for the instance figures: what exists of it and why the rest does not."""

    label: str
    vehicle: Vehicle
    initial: Trajectory | None  #: the search path (None: no search path)
    refined: Trajectory | None  #: the optimized trajectory (None: optimizer failed or not reached)
    note: str  #: "" or why something is missing
    primitives: int  #: size of the search's primitive table


def plan_case(label: str, vehicle: Vehicle, grid: OccupancyMap, start: Sequence[float], goal: Sequence[float],
              params: SearchParams | None = None) -> Case:
    """Plan ``start`` → ``goal`` with C-AWS for ``vehicle``; a failure becomes the case's note."""
    from planner.methods import plan_detailed

    settings = params or SearchParams()
    size = build_table(vehicle, **table_kwargs(settings)).size
    if size == 0:
        return Case(label, vehicle, None, None, "no ICM of the search's grid is feasible: no primitives, no search",
                    0)
    try:
        initial = plan_detailed(grid, start, goal, vehicle, "c-aws", params=settings, optimize=False,
                                work_budget=True).trajectory
    except StackError as exc:
        return Case(label, vehicle, None, None, f"search failed: {type(exc).__name__}: {_short(exc)}", size)
    try:
        refined = plan_detailed(grid, start, goal, vehicle, "c-aws", params=settings, work_budget=True).trajectory
    except StackError as exc:
        return Case(label, vehicle, initial, None, f"optimizer failed: {type(exc).__name__}: {_short(exc)}", size)
    return Case(label, vehicle, initial, refined, "", size)


def _short(exc: BaseException, n: int = 300) -> str:
    text = " ".join(str(exc).split())
    return text if len(text) <= n else text[: n - 1] + "…"


# --------------------------------------------------------------------------- drawing helpers


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _footprint_xy(vehicle: Vehicle, pose: Sequence[float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    x, y, th = (float(v) for v in pose)
    c, s = math.cos(th), math.sin(th)
    fp = np.array((*vehicle.footprint, vehicle.footprint[0]), dtype=float)
    return np.column_stack([x + c * fp[:, 0] - s * fp[:, 1], y + s * fp[:, 0] + c * fp[:, 1]])


def _densify(poly: np.ndarray, per_edge: int = 60) -> np.ndarray:
    """Points along a closed polygon's edges (a straight edge is curved once compactified)."""
    s = np.linspace(0.0, 1.0, per_edge, endpoint=False)[:, None]
    parts = [a + s * (b - a) for a, b in itertools.pairwise(poly)]
    return np.vstack([*parts, poly[-1:]])


def _draw_body(ax: Any, vehicle: Vehicle, compact: bool = False) -> None:
    """The footprint (black) and the wheel contact points (red squares) in the body frame."""
    fp = _densify(_footprint_xy(vehicle))
    wp = np.asarray(vehicle.positions)
    if compact:
        fp, wp = compactify(fp), compactify(wp)
    ax.plot(fp[:, 0], fp[:, 1], "-", color="k", lw=1.0)
    ax.plot(wp[:, 0], wp[:, 1], "s", color=WHEEL, ms=4)


def _draw_locked(ax: Any, vehicle: Vehicle, colour: str, compact: bool = False) -> None:
    """The feasible ICMs on locked wheels' axle lines (:func:`locked_axle_icms`) as thick dots."""
    pts = locked_axle_icms(vehicle)
    if len(pts):
        pts = compactify(pts) if compact else pts
        ax.scatter(pts[:, 0], pts[:, 1], s=2.5, color=colour, zorder=2, gid="feasible-line")


def _draw_rim(ax: Any) -> None:
    a = np.linspace(0.0, 2.0 * math.pi, 361)
    for eps, style in ((math.pi / 4, ":"), (math.pi / 2, "-")):
        ax.plot(eps * np.cos(a), eps * np.sin(a), style, color="0.35", lw=0.8)
    ax.set_xlim(-1.65, 1.65)
    ax.set_ylim(-1.65, 1.65)
    ax.set_aspect("equal")
    ax.set_xlabel("ε·cos ψ (rad); ε = atan(|ICM| / 1 m), ψ = ICM direction", fontsize=7)
    ax.set_ylabel("ε·sin ψ (rad); rim ε = π/2: ICM at ∞", fontsize=7)
    ax.tick_params(labelsize=7)


def _imshow_mask(ax: Any, xs: np.ndarray, ys: np.ndarray, mask: np.ndarray, cmap: str, gid: str) -> Any:
    """``mask`` (ny, nx) drawn with pixel centres ``xs``, ``ys``; 0 → white, 1 → the colour, NaN → none."""
    dx = float(xs[1] - xs[0])
    dy = float(ys[1] - ys[0])
    extent = (xs[0] - dx / 2, xs[-1] + dx / 2, ys[0] - dy / 2, ys[-1] + dy / 2)
    data = np.ma.masked_invalid(np.asarray(mask, dtype=float))
    im = ax.imshow(data, origin="lower", extent=extent, cmap=cmap, vmin=0.0, vmax=2.2, interpolation="nearest")
    im.set_gid(gid)
    return im


def _legend_below(fig: Any, handles: Sequence[Any], ncol: int) -> None:
    fig.legend(handles=list(handles), loc="outside lower center", ncol=ncol, fontsize=8, frameon=False)


# --------------------------------------------------------------------------- figure 1: regions


def region_figure(cases: Sequence[tuple[str, Vehicle]], params: SearchParams | None = None) -> Any:
    """Feasible-ICM regions, a column per vehicle: body frame (top) and compactified (bottom)."""
    plt = _plt()
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    settings = params or SearchParams()
    fig, axes = plt.subplots(2, len(cases), figsize=(4.6 * len(cases), 9.6), dpi=100, squeeze=False,
                             layout="constrained")
    green = plt.get_cmap("Greens")(1.0 / 2.2)
    for col, (_label, v) in enumerate(cases):
        xs, ys, mask = cartesian_region(v)
        icm, ok = grid_icms(v, settings)
        top, bottom = axes[0, col], axes[1, col]
        _imshow_mask(top, xs, ys, mask.astype(float), "Greens", "feasible-region")
        _draw_body(top, v)
        _draw_locked(top, v, "darkgreen")
        in_view = (np.abs(icm) <= REGION_HALF).all(axis=1)
        top.scatter(icm[ok & in_view, 0], icm[ok & in_view, 1], s=14, color="darkgreen", gid="grid-feasible")
        top.scatter(icm[~ok & in_view, 0], icm[~ok & in_view, 1], s=14, facecolors="none", edgecolors="0.4",
                    gid="grid-infeasible")
        top.set_xlim(-REGION_HALF, REGION_HALF)
        top.set_ylim(-REGION_HALF, REGION_HALF)
        top.set_aspect("equal")
        top.set_xlabel("ICM x, body frame (m), forward +", fontsize=8)
        top.set_ylabel("ICM y, body frame (m), left +", fontsize=8)
        top.tick_params(labelsize=7)
        share = 100.0 * float(mask.mean())
        top.set_title(f"{v.name}, {limits_text(v)}\n{share:.0f} % of this 16 m × 16 m view feasible\n"
                      f"search grid: {int(ok.sum())} of {len(ok)} ICMs kept ({int((~in_view).sum())} beyond the view)",
                      fontsize=8)
        us, cmask = compact_region(v)
        _imshow_mask(bottom, us, us, cmask, "Greens", "feasible-region-compact")
        _draw_rim(bottom)
        _draw_body(bottom, v, compact=True)
        _draw_locked(bottom, v, "darkgreen", compact=True)
        cg = compactify(icm)
        bottom.scatter(cg[ok, 0], cg[ok, 1], s=14, color="darkgreen", gid="grid-feasible-compact")
        bottom.scatter(cg[~ok, 0], cg[~ok, 1], s=14, facecolors="none", edgecolors="0.4",
                       gid="grid-infeasible-compact")
        bottom.set_title(f"{v.name}, {limits_text(v)}:\nthe whole plane, compactified", fontsize=8)
    handles = [Patch(facecolor=green, label="feasible ICM: every wheel can roll about it within its limits"),
               Patch(facecolor="white", edgecolor="0.6", label="infeasible ICM"),
               Line2D([], [], color="k", lw=1.0, label="footprint (body frame)"),
               Line2D([], [], color=WHEEL, lw=0, marker="s", ms=4, label="wheel contact point"),
               Line2D([], [], color="darkgreen", lw=0, marker="o", ms=4,
                      label=f"search grid ICM kept ({settings.n_eps + 1} ε × {settings.n_psi + 1} ψ)"),
               Line2D([], [], color="0.4", lw=0, marker="o", ms=4, markerfacecolor="none",
                      label="search grid ICM dropped"),
               Line2D([], [], color="0.35", lw=0.8, ls=":", label="ε = π/4: |ICM| = 1 m")]
    if any(len(locked_axle_icms(v)) for _, v in cases):
        handles.append(Line2D([], [], color="darkgreen", lw=2.5, label="feasible ICMs on a locked wheel's axle line"))
    fig.suptitle("Feasible ICM regions of the baggage carrier (paper Fig. \"Feasible ICM regions\")", fontsize=10)
    _legend_below(fig, handles, ncol=4)
    return fig


# --------------------------------------------------------------------------- figure 2: manoeuvres


def manoeuvre_figure(cases: Sequence[tuple[str, Vehicle]], params: SearchParams | None = None,
                     settings_name: str = "") -> Any:
    """The search's primitive table per vehicle: velocity-vector ends, arc ends and ICMs."""
    plt = _plt()
    from matplotlib.lines import Line2D

    settings = params or SearchParams()
    ncols = 3
    nrows = math.ceil(len(cases) / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.6 * ncols, 4.7 * nrows + 0.8), dpi=100, squeeze=False,
                             layout="constrained")
    s = np.linspace(0.0, 1.0, 16)
    for ax, (label, v) in zip(axes.flat, cases, strict=False):
        table = build_table(v, **table_kwargs(settings))
        icm, ok = grid_icms(v, settings)
        _draw_body(ax, v)
        for z in table.zeta:
            arc = se2_exp(s[:, None] * z[None, :])
            ax.plot(arc[:, 0], arc[:, 1], "-", color="0.6", lw=0.5, zorder=1)
        ax.scatter(table.zeta[:, 0], table.zeta[:, 1], s=9, color="tab:red", zorder=3, gid="velocity-ends")
        ax.scatter(table.end[:, 0], table.end[:, 1], s=9, color="tab:blue", zorder=4, gid="trajectory-ends")
        kept = icm[ok]
        in_view = (np.abs(kept) <= MANOEUVRE_HALF).all(axis=1)
        ax.scatter(kept[in_view, 0], kept[in_view, 1], s=12, color="k", zorder=5, gid="icms")
        forward = int(np.sum(table.zeta[:, 0] > 1e-9))
        ax.set_xlim(-MANOEUVRE_HALF, MANOEUVRE_HALF)
        ax.set_ylim(-MANOEUVRE_HALF, MANOEUVRE_HALF)
        ax.set_aspect("equal")
        ax.set_xlabel("x, body frame (m)", fontsize=8)
        ax.set_ylabel("y, body frame (m)", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.set_title(f"{label}\n{v.name}, {limits_text(v)}\n{table.size} primitives ({forward} forward) from "
                     f"{int(ok.sum())} of {len(ok)} grid ICMs;\n{int((~in_view).sum())} kept ICMs beyond the view",
                     fontsize=8)
        if table.size == 0:
            ax.text(0.5, 0.12, "no feasible ICM on the grid:\nthe search has no manoeuvre", transform=ax.transAxes,
                    ha="center", fontsize=8, color="tab:red")
    for ax in list(axes.flat)[len(cases):]:
        ax.set_visible(False)
    handles = [Line2D([], [], color="tab:red", lw=0, marker="o", ms=4, label="end of the velocity vector (ζx, ζy)"),
               Line2D([], [], color="tab:blue", lw=0, marker="o", ms=4, label="end of the trajectory (dx, dy)"),
               Line2D([], [], color="k", lw=0, marker="o", ms=4, label="instantaneous centre (kept grid ICM)"),
               Line2D([], [], color="0.6", lw=0.5, label="control-centre arc of a primitive"),
               Line2D([], [], color="k", lw=1.0, label="footprint"),
               Line2D([], [], color=WHEEL, lw=0, marker="s", ms=4, label="wheel contact point")]
    yaw = math.degrees(settings.yaw_max)
    fig.suptitle(f"Sampled manoeuvres of the search ({settings_name + ' ' if settings_name else ''}settings: "
                 f"N_ε = {settings.n_eps}, N_ψ = {settings.n_psi}, {settings.n_yaw} yaw changes in ±{yaw:.0f}°, "
                 f"arc ≤ {settings.max_arc:.3g} m)", fontsize=10)
    _legend_below(fig, handles, ncol=3)
    return fig


# --------------------------------------------------------------------------- figures 3, 4: instances


def _draw_plan(ax: Any, vehicle: Vehicle, traj: Trajectory, colour: str, every: int, lw: float) -> None:
    """A trajectory's centre path, its footprint every ``every`` knots and wheel-speed arrows there."""
    pose = traj.pose
    ax.plot(pose[:, 0], pose[:, 1], "-", color=colour, lw=lw)
    wp = np.asarray(vehicle.positions)
    for i in sorted({*range(0, traj.n_knots, every), traj.n_knots - 1}):
        fp = _footprint_xy(vehicle, pose[i])
        ax.plot(fp[:, 0], fp[:, 1], "-", color=colour, lw=0.6, alpha=0.55)
        c, s = math.cos(pose[i, 2]), math.sin(pose[i, 2])
        px = pose[i, 0] + c * wp[:, 0] - s * wp[:, 1]
        py = pose[i, 1] + s * wp[:, 0] + c * wp[:, 1]
        ang = pose[i, 2] + traj.steer[i]
        u = ARROW_S * traj.speed[i] * np.cos(ang)
        w = ARROW_S * traj.speed[i] * np.sin(ang)
        ax.quiver(px, py, u, w, color=colour, angles="xy", scale_units="xy", scale=1.0, width=0.003, alpha=0.9)


def _view(cases: Sequence[Case], start: Sequence[float], goal: Sequence[float]) -> tuple[tuple[float, float],
                                                                                         tuple[float, float]]:
    pts = [np.array([start[:2], goal[:2]], dtype=float)]
    for c in cases:
        pts += [t.pose[:, :2] for t in (c.initial, c.refined) if t is not None]
    p = np.vstack(pts)
    pad = 3.5
    return (float(p[:, 0].min() - pad), float(p[:, 0].max() + pad)), (float(p[:, 1].min() - pad),
                                                                       float(p[:, 1].max() + pad))


def icm_counts(case: Case) -> dict[str, int]:
    """Moving knots and knots outside the feasible zone, before and after optimization."""
    out: dict[str, int] = {}
    for key, traj in (("before", case.initial), ("after", case.refined)):
        if traj is None:
            continue
        _, moving = twist_icm_compact(traj.twist)
        out[f"{key}_knots"] = int(moving.sum())
        out[f"{key}_outside"] = int(np.sum(knot_outside(case.vehicle, traj.twist[moving])))
    return out


def instance_figure(cases: Sequence[Case], grid: OccupancyMap, start: Sequence[float], goal: Sequence[float],
                    pair: str, title: str) -> Any:
    """The paper's instance figures: per case, the plans on the map (top) and their ICMs (bottom)."""
    plt = _plt()
    from matplotlib.colors import Normalize
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    from sim.plots import draw_map

    xl, yl = _view(cases, start, goal)
    aspect = (yl[1] - yl[0]) / (xl[1] - xl[0])
    width = 6.4
    map_h = max(2.5, (width - 0.8) * aspect + 1.0)
    fig, axes = plt.subplots(2, len(cases), figsize=(width * len(cases), map_h + 6.2), dpi=100, squeeze=False,
                             layout="constrained", height_ratios=[map_h, 6.2])
    norm = Normalize(0.0, 1.0)
    cmap = plt.get_cmap(TIME_CMAP)
    mappable = None
    for col, case in enumerate(cases):
        top, bottom = axes[0, col], axes[1, col]
        draw_map(top, grid)
        for traj, colour, lw in ((case.initial, INITIAL, 1.6), (case.refined, REFINED, 1.1)):
            if traj is not None:
                _draw_plan(top, case.vehicle, traj, colour, max(1, traj.n_knots // 14), lw)
        top.plot(*start[:2], "o", color="k", ms=6, zorder=5)
        top.plot(*goal[:2], "*", color="tab:green", ms=12, zorder=5)
        top.set_xlim(*xl)
        top.set_ylim(*yl)
        top.set_aspect("equal")
        top.set_xlabel("x (m)", fontsize=8)
        top.set_ylabel("y (m)", fontsize=8)
        top.tick_params(labelsize=7)
        durations = " → ".join(f"{t.duration:.1f} s" for t in (case.initial, case.refined) if t is not None)
        phases = "" if case.refined is None else f", {int(case.refined.phase.max()) + 1} phase(s)"
        top.set_title(f"{case.vehicle.name}, {limits_text(case.vehicle)}, C-AWS, pair {pair}\n{case.label}: "
                      f"{durations or 'no plan'}{phases}", fontsize=8)
        if case.note:
            text = "\n".join(textwrap.wrap(case.note, 64)[:5])
            top.text(0.5, 0.02, text, transform=top.transAxes, ha="center", va="bottom", fontsize=7,
                     color="tab:red", bbox={"facecolor": "white", "alpha": 0.85, "edgecolor": "none"})
        us, cmask = compact_region(case.vehicle, 241)
        _imshow_mask(bottom, us, us, cmask, "Reds", "feasible-region-compact")
        _draw_rim(bottom)
        _draw_body(bottom, case.vehicle, compact=True)
        _draw_locked(bottom, case.vehicle, "tab:red", compact=True)
        counts = icm_counts(case)
        for traj, marker, size in ((case.initial, "+", 40), (case.refined, "o", 12)):
            if traj is None:
                continue
            uv, moving = twist_icm_compact(traj.twist)
            frac = traj.t / max(float(traj.t[-1]), 1e-9)
            mappable = bottom.scatter(uv[moving, 0], uv[moving, 1], c=frac[moving], cmap=cmap, norm=norm, s=size,
                                      marker=marker, linewidths=1.0, zorder=4,
                                      gid="icm-before" if marker == "+" else "icm-after")
        parts = []
        if "before_knots" in counts:
            parts.append(f"before: {counts['before_outside']} of {counts['before_knots']} outside")
        if "after_knots" in counts:
            parts.append(f"after: {counts['after_outside']} of {counts['after_knots']} outside")
        bottom.set_title("ICMs of the moving knots, compactified; " + ("; ".join(parts) or "no knots"), fontsize=8)
    if mappable is not None:
        fig.colorbar(mappable, ax=axes[1, :].tolist(), label="t / duration of its trajectory (1)", shrink=0.7)
    handles: list[Any] = [Patch(facecolor=plt.get_cmap("Reds")(1 / 2.2), label="feasible ICM zone")]
    if any(len(locked_axle_icms(c.vehicle)) for c in cases):
        handles.append(Line2D([], [], color="tab:red", lw=2.5, label="feasible ICMs on a locked axle line"))
    handles += [Line2D([], [], color=INITIAL, lw=1.6, label="search path (initial)"),
               Line2D([], [], color=REFINED, lw=1.1, label="optimized trajectory (refined)"),
               Line2D([], [], color="0.3", lw=0, marker=r"$\rightarrow$", ms=10,
                      label=f"wheel velocity × {ARROW_S:g} s (m), at the footprints"),
               Line2D([], [], color="k", lw=0, marker="o", ms=5, label="start"),
               Line2D([], [], color="tab:green", lw=0, marker="*", ms=10, label="goal"),
               Line2D([], [], color=cmap(0.5), lw=0, marker="+", ms=8, label="ICM before optimization (+)"),
               Line2D([], [], color=cmap(0.5), lw=0, marker="o", ms=4, label="ICM after optimization (•)"),
               Patch(facecolor="0.45", label="occupied cell")]
    fig.suptitle(title, fontsize=10)
    _legend_below(fig, handles, ncol=5)
    return fig


# --------------------------------------------------------------------------- command


def _pair(name: str) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Start and goal of car-park pair ``sI-eJ``."""
    lot = load_parking_lot()
    m = re.fullmatch(r"s(\d+)-e(\d+)", name)
    if m is None or int(m.group(1)) >= len(lot.starts) or int(m.group(2)) >= len(lot.ends):
        raise ValueError(f"pair {name!r}: use sI-eJ with I < {len(lot.starts)} and J < {len(lot.ends)}, "
                         "e.g. s0-e1")
    return (tuple(float(v) for v in lot.starts[int(m.group(1))]),
            tuple(float(v) for v in lot.ends[int(m.group(2))]))


def _save(fig: Any, path: Path) -> Path:
    plt = _plt()
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fig.savefig(path, dpi=100, bbox_inches="tight", pad_inches=0.05)
    finally:
        plt.close(fig)
    return path


def _instance_line(path: Path, cases: Sequence[Case]) -> str:
    parts = []
    for c in cases:
        k = icm_counts(c)
        state = "optimized" if c.refined is not None else ("search path only" if c.initial is not None else "no plan")
        icms = ", ".join(f"{key} {k[f'{key}_outside']} of {k[f'{key}_knots']} ICMs outside"
                         for key in ("before", "after") if f"{key}_knots" in k)
        note = f" ({c.note})" if c.note else ""
        parts.append(f"{c.vehicle.name} ({limits_text(c.vehicle)}): {state}, {c.primitives} primitives"
                     f"{'; ' + icms if icms else ''}{note}")
        if c.initial is not None:
            parts[-1] += f", search {c.initial.duration:.1f} s"
        if c.refined is not None:
            parts[-1] += f" → optimized {c.refined.duration:.1f} s"
    return f"wrote {path}: " + " | ".join(parts)


FIGURES = ("regions", "manoeuvres", "instance90", "bicycle")


def _settings(name: str) -> SearchParams:
    """The named search settings with a wall-clock budget that never decides (:data:`SEARCH_WALL_S`)."""
    params = SearchParams.authors() if name == "authors" else SearchParams()
    return params.replace(max_time_s=SEARCH_WALL_S)


def _write_settings_figures(out: Path, only: set[str], name: str, suffix: str, pairs: dict[str, str]) -> None:
    """The figures that depend on the search settings (manoeuvres, instances), for settings ``name``;
    ``pairs`` maps an instance figure's key to its car-park pair."""
    params = _settings(name)
    base = load_vehicle("baggage_carrier")
    limits = limit_cases(base)
    if "manoeuvres" in only:
        cases = [*limits, *bicycle_cases(base)]
        named = [(f"({'abcdef'[k]}) {lab}", v) for k, (lab, v) in enumerate(cases)]
        path = _save(manoeuvre_figure(named, params, name), out / f"sampled_manoeuvres{suffix}.png")
        sizes = ", ".join(f"{v.name} {build_table(v, **table_kwargs(params)).size}" for _, v in cases)
        print(f"wrote {path}: primitives ({name} settings): {sizes}")
    grid = load_parking_lot().map
    figures = (("instance90", limits[:2], "±90° against ±75°", "instance_90", "instance_90_vs_75"),
               ("bicycle", bicycle_cases(base), "Bicycle layouts, front ±75°, rear ±0.001°", "instance_0_half",
                "instance_bicycle"))
    for key, vehicles, what, paper, stem in figures:
        if key not in only:
            continue
        t0 = time.perf_counter()
        pair = pairs[key]
        start, goal = _pair(pair)
        cases_i = [plan_case(lab, v, grid, start, goal, params) for lab, v in vehicles]
        title = f"{what}: C-AWS on car-park pair {pair} (paper Fig. {paper}; {name} search settings)"
        path = _save(instance_figure(cases_i, grid, start, goal, pair, title), out / f"{stem}{suffix}.png")
        print(_instance_line(path, cases_i) + f" [{time.perf_counter() - t0:.1f} s]")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="benchmarks/results/figures", help="output directory")
    ap.add_argument("--pair", default=DEFAULT_PAIR,
                    help=f"car-park pair of the ±90°/±75° figure (default {DEFAULT_PAIR})")
    ap.add_argument("--bicycle-pair", default=DEFAULT_BICYCLE_PAIR,
                    help=f"car-park pair of the bicycle figure (default {DEFAULT_BICYCLE_PAIR})")
    ap.add_argument("--settings", choices=("default", "authors", "both"), default="default",
                    help="search settings: the project's defaults, SearchParams.authors(), or both (the authors' "
                         "files get an _authors suffix) (default: default)")
    ap.add_argument("--only", default=",".join(FIGURES), help=f"comma-separated subset of {','.join(FIGURES)}")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    print(calibrate())
    t_all = time.perf_counter()
    try:
        pairs = {"instance90": args.pair, "bicycle": args.bicycle_pair}
        for pair in pairs.values():
            _pair(pair)  # a bad pair is reported before any figure is drawn
        only = {s.strip() for s in args.only.split(",") if s.strip()}
        unknown = only - set(FIGURES)
        if unknown:
            raise ValueError(f"--only: unknown {', '.join(sorted(unknown))}; use {','.join(FIGURES)}")
        out = Path(args.out)
        if "regions" in only:
            params = _settings("default")  # the regions use only the ICM grid, the same in both settings
            limits = limit_cases(load_vehicle("baggage_carrier"))
            path = _save(region_figure(limits, params), out / "feasible_icm_regions.png")
            counts = ", ".join(f"{lab} {int(grid_icms(v, params)[1].sum())}" for lab, v in limits)
            shares = ", ".join(f"{lab} {100.0 * float(cartesian_region(v)[2].mean()):.0f} %" for lab, v in limits)
            print(f"wrote {path}: feasible ICMs of the search's 81-point grid: {counts}; "
                  f"feasible share of the ±{REGION_HALF:g} m body-frame view: {shares}")
        names = ("default", "authors") if args.settings == "both" else (args.settings,)
        for name in names:
            suffix = "_authors" if args.settings == "both" and name == "authors" else ""
            _write_settings_figures(out, only, name, suffix, pairs)
    except (ValueError, StackError, OSError) as exc:
        print(f"paper_figures: {exc}", file=sys.stderr)
        return 2
    print(f"paper_figures: done in {time.perf_counter() - t_all:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
