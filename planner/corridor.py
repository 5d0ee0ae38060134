"""Safe corridors: one convex, obstacle-free box per NLP interval, grown around the search path.

Why boxes and not distance-field constraints. Obstacle avoidance is the one part of the problem the
paper leaves open. The two usual smooth formulations are (a) footprint-covering circles whose
centres must keep their radius of clearance in an interpolated distance field, and (b) a safe
corridor: per interval, a convex free region the footprint must stay in. We use (b) with *oriented
boxes* and the footprint's exact convex hull because

- the rows are linear in the footprint vertex positions with constant data: convex per interval,
  no gradients of a grid-interpolated field (an EDT is only Lipschitz; a B-spline of it has ripples
  at cell scale and a kink on every medial axis), so the solver's convergence does not degrade
  near obstacles;
- the box contains the whole polygon, not circles that overhang a 3.62 m × 2.20 m box by decimetres
  and so reject the narrow passages the search found (the search certifies the *box* footprint);
- a box is certified free by sampling the distance field on a grid: a sample with clearance d
  certifies the disc of radius d around it, so ``d ≥`` half the sample-cell diagonal at every cell
  centre proves the whole box free, for any distance field that is a lower bound of the true
  clearance (the only thing we ask of it);
- the box data are constraint *bounds* and two parameters, so one NLP serves every map.

Between samples (the NLP keeps the hull vertices at the start, middle and end of each interval in
that interval's box) a vertex can bulge out of the chord by at most ``|P̈|·(dt/2)²/8``; the box is
shrunk by :attr:`planner.optimizer.OptimizerParams.corridor_margin` for that, and the verifier checks
the footprint densely against the distance field itself.

The distance field is any :class:`bridge.model.maps.ClearanceField`: a callable
``f(xy: (M, 2) array) → (M,) array`` of metres of clearance in world coordinates (≤ 0 inside
obstacles), e.g. a map's :class:`bridge.model.maps.DistanceField`.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from bridge.errors import PlannerError
from bridge.model.maps import ClearanceField
from bridge.model.vehicle import Vehicle
from planner.ocp_stage import footprint_hull
from planner.problem import OptimizerParams, Problem, arc_poses

log = logging.getLogger(__name__)


class CorridorError(PlannerError):
    """No certified obstacle-free box contains the reference sweep of some intervals."""

    def __init__(self, message: str, intervals: np.ndarray) -> None:
        super().__init__(message)
        self.intervals = np.asarray(intervals, dtype=int)  #: the grid intervals without a box


@dataclass(frozen=True)
class Corridor:
    """One oriented box per interval: ``u = cos φ·x + sin φ·y ∈ [u_lo, u_hi]``,
    ``v = −sin φ·x + cos φ·y ∈ [v_lo, v_hi]`` (all arrays (H,), metres / radians)."""

    phi: np.ndarray
    u_lo: np.ndarray
    u_hi: np.ndarray
    v_lo: np.ndarray
    v_hi: np.ndarray
    #: intervals whose reference sweep does not fit the box shrunk by the NLP's corridor margin
    tight: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))

    def head(self, n: int) -> Corridor:
        """The boxes of the first n intervals."""
        return Corridor(self.phi[:n], self.u_lo[:n], self.u_hi[:n], self.v_lo[:n], self.v_hi[:n],
                        self.tight[self.tight < n])

    def corners(self, k: int) -> np.ndarray:
        """The 4 world-frame corners of box k (for plots), (4, 2)."""
        c, s = math.cos(self.phi[k]), math.sin(self.phi[k])
        uv = np.array(
            [[self.u_lo[k], self.v_lo[k]], [self.u_hi[k], self.v_lo[k]], [self.u_hi[k], self.v_hi[k]],
             [self.u_lo[k], self.v_hi[k]]]
        )
        return np.column_stack([c * uv[:, 0] - s * uv[:, 1], s * uv[:, 0] + c * uv[:, 1]])


def _to_uv(pts: np.ndarray, phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points (H, P, 2) → box-frame coordinates (H, P) for per-box angles phi (H,)."""
    c, s = np.cos(phi)[:, None], np.sin(phi)[:, None]
    return c * pts[..., 0] + s * pts[..., 1], -s * pts[..., 0] + c * pts[..., 1]


def _grid_points(
    u0: np.ndarray, u1: np.ndarray, v0: np.ndarray, v1: np.ndarray, phi: np.ndarray, spacing: float
) -> tuple[np.ndarray, np.ndarray, float]:
    """Cell centres covering each rectangle (padded with NaN), world frame (H, M, 2), validity mask
    and the certification radius (half the largest cell diagonal)."""
    nu, nv, radius = _cell_counts(u0, u1, v0, v1, spacing)
    mu, mv = int(nu.max()), int(nv.max())
    iu = (np.arange(mu)[None, :] + 0.5) / nu[:, None]  # (H, mu) fractions
    iv = (np.arange(mv)[None, :] + 0.5) / nv[:, None]
    uu = u0[:, None] + iu * (u1 - u0)[:, None]
    vv = v0[:, None] + iv * (v1 - v0)[:, None]
    ok = (np.arange(mu)[None, :] < nu[:, None])[:, :, None] & (np.arange(mv)[None, :] < nv[:, None])[:, None, :]
    U = np.broadcast_to(uu[:, :, None], ok.shape)
    V = np.broadcast_to(vv[:, None, :], ok.shape)
    c, s = np.cos(phi)[:, None, None], np.sin(phi)[:, None, None]
    pts = np.stack([c * U - s * V, s * U + c * V], axis=-1).reshape(len(phi), -1, 2)
    return pts, ok.reshape(len(phi), -1), radius


def _cell_counts(
    u0: np.ndarray, u1: np.ndarray, v0: np.ndarray, v1: np.ndarray, spacing: float
) -> tuple[np.ndarray, np.ndarray, float]:
    """Covering cells per rectangle along u and v (at most ``spacing`` wide, at least one) and the
    certification radius (half the largest cell diagonal)."""
    nu = np.maximum(1, np.ceil((u1 - u0) / spacing - 1e-9)).astype(int)
    nv = np.maximum(1, np.ceil((v1 - v0) / spacing - 1e-9)).astype(int)
    du = (u1 - u0) / nu
    dv = (v1 - v0) / nv
    return nu, nv, float(np.max(0.5 * np.hypot(du, dv)))


def _free(
    field: ClearanceField, u0: np.ndarray, u1: np.ndarray, v0: np.ndarray, v1: np.ndarray, phi: np.ndarray,
    spacing: float, clearance: float,
) -> np.ndarray:
    """Per rectangle: certified obstacle-free (every covering disc inside the free space)."""
    if len(phi) == 0:
        return np.zeros(0, dtype=bool)
    compiled = getattr(field, "boxes_free", None)
    if compiled is not None:
        # the same cells and verdicts in C, without building the centres (~5 ms of a car-park plan)
        nu, nv, radius = _cell_counts(u0, u1, v0, v1, spacing)
        return np.asarray(compiled(u0, u1, v0, v1, phi, nu, nv, radius + clearance), dtype=bool)
    pts, ok, radius = _grid_points(u0, u1, v0, v1, phi, spacing)
    d = np.asarray(field(pts.reshape(-1, 2)), dtype=float).reshape(ok.shape)
    d = np.where(ok, d, np.inf)
    return np.all(d >= radius + clearance, axis=1)


def build_corridor(
    prob: Problem, vehicle: Vehicle, distance_field: ClearanceField, prm: OptimizerParams
) -> Corridor:
    """Grow one certified-free oriented box per interval around the reference footprints.

    1. Seed: the bounding box, in the frame of the interval's mid-pose heading, of the footprint
       hull at the reference poses of knot k, the interval middle and knot k+1, inflated by the
       NLP's corridor margin (so the shrunk box still contains the reference). If the seed is not
       certified free, retry without inflation, with 4× finer certification samples, and then in
       the headings of both ends.
    2. Grow each side outward by ``corridor_step`` while the new strip is certified free (where a
       step is refused, by half and a quarter of it), up to ``corridor_max_grow`` (all boxes at
       once, vectorised over intervals).
    3. Mark as ``tight`` the intervals whose reference sweep does not fit its box once the NLP
       shrinks it by ``corridor_margin`` (the optimizer splits those).

    :raises PlannerError: if the reference footprint itself cannot be certified free somewhere.
    """
    H = prob.H
    verts = footprint_hull(vehicle)
    poses = np.zeros((H, 3, 3))
    poses[:, 0] = prob.ref_pose[:H]
    poses[:, 1] = arc_poses(prob.ref_pose[:H], prob.ref_twist, 0.5 * prob.ref_dt)
    poses[:, 2] = prob.ref_pose[1 : H + 1]
    c, s = np.cos(poses[..., 2])[..., None], np.sin(poses[..., 2])[..., None]
    wx = poses[..., 0:1] + c * verts[None, None, :, 0] - s * verts[None, None, :, 1]
    wy = poses[..., 1:2] + s * verts[None, None, :, 0] + c * verts[None, None, :, 1]
    world = np.stack([wx, wy], axis=-1).reshape(H, -1, 2)  # (H, 3·V, 2)
    spacing = prm.corridor_sample
    clear = prm.obstacle_margin
    phi = poses[:, 1, 2].copy()
    lo_u = np.zeros(H)
    hi_u = np.zeros(H)
    lo_v = np.zeros(H)
    hi_v = np.zeros(H)
    done = np.zeros(H, dtype=bool)
    # Seeds, most room first: inflated by the NLP's corridor margin, then tight, then in the end
    # headings; each certified with finer sampling before giving up (the certification radius is
    # half a sample cell's diagonal, so close passes need fine samples).
    attempts = [
        (poses[:, 1, 2], prm.corridor_margin, spacing),
        (poses[:, 1, 2], 0.0, spacing),
        (poses[:, 1, 2], 0.0, spacing / 4),
        (poses[:, 0, 2], 0.0, spacing / 4),
        (poses[:, 2, 2], 0.0, spacing / 4),
    ]
    for ang, infl, samp in attempts:
        todo = np.flatnonzero(~done)
        if todo.size == 0:
            break
        u, v = _to_uv(world[todo], ang[todo])
        u0, u1 = u.min(axis=1) - infl, u.max(axis=1) + infl
        v0, v1 = v.min(axis=1) - infl, v.max(axis=1) + infl
        ok = _free(distance_field, u0, u1, v0, v1, ang[todo], samp, clear)
        idx = todo[ok]
        phi[idx], lo_u[idx], hi_u[idx], lo_v[idx], hi_v[idx] = ang[idx], u0[ok], u1[ok], v0[ok], v1[ok]
        done[idx] = True
    if not done.all():
        failed = np.flatnonzero(~done)
        bad = int(failed[0])
        raise CorridorError(
            f"the reference footprint is not certified collision-free near reference knot "
            f"{int(prob.source_knot[bad])} (interval {bad}): no obstacle-free corridor can be grown",
            intervals=failed,
        )
    # Grow every side by corridor_step while the new strip is certified free; where a step is
    # refused, try half and a quarter of it before stopping (a coarse step alone leaves up to
    # 0.25 m of free aisle unused, and the NLP shrinks every box by its corridor margin).
    full = prm.corridor_step
    step = np.full((H, 4), full)
    grown = np.zeros((H, 4))
    active = np.ones((H, 4), dtype=bool)
    while active.any():
        for side in range(4):
            idx = np.flatnonzero(active[:, side])
            if idx.size == 0:
                continue
            st = step[idx, side]
            if side == 0:  # +u
                a0, a1, b0, b1 = hi_u[idx], hi_u[idx] + st, lo_v[idx], hi_v[idx]
            elif side == 1:  # −u
                a0, a1, b0, b1 = lo_u[idx] - st, lo_u[idx], lo_v[idx], hi_v[idx]
            elif side == 2:  # +v
                a0, a1, b0, b1 = lo_u[idx], hi_u[idx], hi_v[idx], hi_v[idx] + st
            else:  # −v
                a0, a1, b0, b1 = lo_u[idx], hi_u[idx], lo_v[idx] - st, lo_v[idx]
            ok = _free(distance_field, a0, a1, b0, b1, phi[idx], min(spacing, full) / 2, clear)
            g, gs = idx[ok], st[ok]
            if side == 0:
                hi_u[g] += gs
            elif side == 1:
                lo_u[g] -= gs
            elif side == 2:
                hi_v[g] += gs
            else:
                lo_v[g] -= gs
            grown[g, side] += gs
            refused = idx[~ok]
            step[refused, side] *= 0.5
            active[refused, side] = step[refused, side] >= full / 4 - 1e-12
            active[g, side] = grown[g, side] + step[g, side] <= prm.corridor_max_grow + 1e-9
    # Intervals whose reference sweep does not fit the box once the NLP shrinks it by its
    # corridor margin: feasible only if the optimizer moves off the reference there (it may not
    # be able to: an aisle exactly as wide as a turning footprint). The caller can split them.
    u, v = _to_uv(world, phi)
    cm = prm.corridor_margin
    slack = np.minimum.reduce([
        u.min(axis=1) - lo_u, hi_u - u.max(axis=1), v.min(axis=1) - lo_v, hi_v - v.max(axis=1),
    ]) - cm
    tight = np.flatnonzero(slack < -1e-9)
    return Corridor(phi=phi, u_lo=lo_u, u_hi=hi_u, v_lo=lo_v, v_hi=hi_v, tight=tight)
