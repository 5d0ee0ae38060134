"""Footprint collision checks against a distance field, for poses and for swept manoeuvres.

The test is conservative and rigorous (it never passes a pose that touches an occupied cell):

* the footprint is tiled with squares of side ≤ ``sample_spacing``; the disc around each tile's
  centre with the tile's half-diagonal covers it, so the footprint is free when every sample point's
  clearance (a lower bound, :meth:`bridge.model.maps.DistanceField.clearance`) exceeds its radius;
* two pre-checks decide most poses with one look-up at the footprint's centre: free when the centre's
  clearance exceeds the circumscribed radius, colliding when an *upper* bound of it is below the
  inscribed radius (Nav2 Smac's inscribed/circumscribed idea); a middle tier of a few large tiles
  (three 1.26 m discs for the baggage carrier) decides most of the rest, e.g. a robot in a lane;
* a swept manoeuvre is sampled so that no footprint point moves more than ``sweep_step`` between
  samples, and every test is tightened by half that travel: any intermediate position of a point is
  within half a step of a sampled one, so the continuous sweep is covered, not only its samples.

The conservatism is about ``spacing·(√2−1)/2 + field_spacing/√2 + sweep_step/2`` (≈ 0.2 m with the
defaults): an inflation, never a miss.

Clearance (the cost-aware search): :meth:`FootprintChecker.clearance` estimates the distance (m) from
the footprint at a pose to the nearest obstacle, up to a cap. The same two pre-checks settle most
poses (their lower bounds already reach the cap); the rest take the smallest distance-field lower
bound over points on the footprint's *outline* (vertices and every ``edge_spacing`` along the edges):
for a free footprint that is its distance to the obstacles, under-estimated by at most
``field_spacing·√2`` (the field's lower bound) and over-estimated by at most
``√(d² + edge_spacing²/4) − d`` between two outline points (2 cm at d = 0.5 m with the 0.3 m
default). :meth:`FootprintChecker.sweep_clearance` combines it with the rigorous swept test: one
pass over the sweep samples decides both.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from bridge.model.maps import DistanceField
from bridge.model.se2 import compose, se2_exp
from planner import search_kernel


@dataclass(frozen=True, eq=False)
class BodyOffsets:
    """The checker's points in the frames of P relative poses (:meth:`FootprintChecker.body_offsets`)."""

    centre_x: np.ndarray  #: (P,) m
    centre_y: np.ndarray  #: (P,)
    coarse_x: np.ndarray  #: (P, C)
    coarse_y: np.ndarray  #: (P, C)
    outline_x: np.ndarray  #: (P, B)
    outline_y: np.ndarray  #: (P, B)


@dataclass(frozen=True)
class FloorZones:
    """A clearance floor: ``minimum`` (m) at every pose, except within ``zone`` (m) of the points ``a``
    and ``b`` (the search's start and goal positions, whose slots may be tighter). Callable as the
    ``floor`` of :meth:`FootprintChecker.sweep_clearance`; its fields let the compiled test apply it."""

    minimum: float
    zone: float
    a: tuple[float, float]
    b: tuple[float, float]

    @property
    def zone2(self) -> float:
        return self.zone ** 2

    def exempt(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """True where the floor does not apply (within ``zone`` of ``a`` or ``b``)."""
        zone2 = self.zone2
        ax, ay = self.a
        bx, by = self.b
        return ((x - ax) ** 2 + (y - ay) ** 2 <= zone2) | ((x - bx) ** 2 + (y - by) ** 2 <= zone2)

    def __call__(self, poses: np.ndarray) -> np.ndarray:
        """(S,) m, the smallest clearance allowed at each pose (S, 3): −inf in the exempt zones."""
        return np.where(self.exempt(poses[:, 0], poses[:, 1]), -np.inf, self.minimum)


@dataclass(frozen=True, eq=False)
class FootprintChecker:
    """Collision checks of one footprint polygon against one distance field."""

    field: DistanceField
    polygon: np.ndarray  #: (V, 2) body frame, m
    centre: np.ndarray  #: (2,) body frame, centre of the pre-check discs
    r_circ: float  #: m, circumscribed radius about ``centre``
    r_in: float  #: m, inscribed radius about ``centre`` (0 if the centre lies outside)
    points: np.ndarray  #: (K, 2) body-frame sample points
    radii: np.ndarray  #: (K,) m, radius each sample point must clear
    coarse_points: np.ndarray  #: (C, 2) body-frame centres of the middle tier's tiles
    coarse_radii: np.ndarray  #: (C,) m
    outline: np.ndarray  #: (B, 2) body-frame points on the polygon's boundary (clearance estimates)

    @classmethod
    def build(cls, field: DistanceField, polygon: np.ndarray | Sequence[tuple[float, float]],
              sample_spacing: float, edge_spacing: float = 0.3) -> FootprintChecker:
        """Tile ``polygon`` (body frame) with squares of side ≤ ``sample_spacing`` (m); sample its
        outline every ≤ ``edge_spacing`` (m) for clearance estimates."""
        from shapely.geometry import Point, Polygon, box

        poly = np.asarray(polygon, dtype=float)
        shape = Polygon(poly)
        x0, y0, x1, y1 = shape.bounds
        centre = np.array([(x0 + x1) / 2.0, (y0 + y1) / 2.0])
        r_circ = float(np.max(np.hypot(*(poly - centre).T)))
        c_pt = Point(centre)
        r_in = float(shape.exterior.distance(c_pt)) if shape.contains(c_pt) else 0.0
        def tiles(nx: int, ny: int) -> tuple[np.ndarray, np.ndarray]:
            sx, sy = (x1 - x0) / nx, (y1 - y0) / ny
            pts, radii = [], []
            for i in range(nx):
                for j in range(ny):
                    tile = box(x0 + i * sx, y0 + j * sy, x0 + (i + 1) * sx, y0 + (j + 1) * sy)
                    part = tile.intersection(shape)
                    if part.is_empty or part.area <= 0.0:
                        continue
                    bx0, by0, bx1, by1 = part.bounds
                    c = np.array([(bx0 + bx1) / 2.0, (by0 + by1) / 2.0])
                    verts = np.array(part.convex_hull.exterior.coords)
                    pts.append(c)
                    radii.append(float(np.max(np.hypot(*(verts - c).T))))
            return np.array(pts), np.array(radii)

        nx = max(1, math.ceil((x1 - x0) / sample_spacing - 1e-9))
        ny = max(1, math.ceil((y1 - y0) / sample_spacing - 1e-9))
        pts, radii = tiles(nx, ny)
        # Middle tier: one row of tiles across the short side, about 1.5 per short-side length along
        # the long one (radius ≈ 1.14 × half the short side).
        length, width = x1 - x0, y1 - y0
        if length >= width:
            c_pts, c_radii = tiles(max(1, math.ceil(1.5 * length / width - 1e-9)), 1)
        else:
            c_pts, c_radii = tiles(1, max(1, math.ceil(1.5 * width / length - 1e-9)))
        outline = []
        for a, b in zip(poly, np.roll(poly, -1, axis=0), strict=True):
            k = max(1, math.ceil(float(np.hypot(*(b - a))) / edge_spacing - 1e-9))
            outline.append(a + (b - a) * (np.arange(k) / k)[:, None])
        return cls(field, poly, centre, r_circ, r_in, pts, radii, c_pts, c_radii, np.concatenate(outline))

    # ------------------------------------------------------------------ geometry helpers

    def travel(self, zeta: np.ndarray) -> np.ndarray:
        """(P,) m, the longest path any footprint point takes during each manoeuvre ``zeta`` (P, 3).

        A rotation by θ about c moves a point p along an arc of length |θ|·|p − c|; the farthest
        point of a polygon from any c is a vertex. A translation moves every point by |(ζx, ζy)|.
        """
        z = np.atleast_2d(np.asarray(zeta, dtype=float))
        th = z[:, 2]
        rot = np.abs(th) > 1e-12
        safe = np.where(rot, th, 1.0)
        cx = -z[:, 1] / safe
        cy = z[:, 0] / safe
        far = np.max(np.hypot(self.polygon[None, :, 0] - cx[:, None], self.polygon[None, :, 1] - cy[:, None]), axis=1)
        return np.where(rot, np.abs(th) * far, np.hypot(z[:, 0], z[:, 1]))

    def sweep_radius(self, zeta: np.ndarray) -> np.ndarray:
        """(P,) m: every footprint point stays within this distance of the *start* pose's footprint
        centre during each manoeuvre. A node whose centre clearance exceeds it needs no other test."""
        z = np.atleast_2d(np.asarray(zeta, dtype=float))
        # Bound: the centre's own excursion plus the circumscribed radius; the centre's path is an arc,
        # whose farthest point from the start is at most its chord to any sample, bounded here by
        # sampling the arc finely (it is short).
        s = np.linspace(0.0, 1.0, 9)
        rel = se2_exp(z[:, None, :] * s[None, :, None])  # (P, 9, 3)
        c, sn = np.cos(rel[..., 2]), np.sin(rel[..., 2])
        px = rel[..., 0] + c * self.centre[0] - sn * self.centre[1] - self.centre[0]
        py = rel[..., 1] + sn * self.centre[0] + c * self.centre[1] - self.centre[1]
        excursion = np.max(np.hypot(px, py), axis=1)
        # Between the 9 samples the centre moves at most travel/8; add it so the bound is rigorous.
        centre_travel = self._point_travel(z, self.centre) / 8.0
        return excursion + centre_travel + self.r_circ

    def _point_travel(self, z: np.ndarray, p: np.ndarray) -> np.ndarray:
        th = z[:, 2]
        rot = np.abs(th) > 1e-12
        safe = np.where(rot, th, 1.0)
        cx = -z[:, 1] / safe
        cy = z[:, 0] / safe
        return np.where(rot, np.abs(th) * np.hypot(p[0] - cx, p[1] - cy), np.hypot(z[:, 0], z[:, 1]))

    def sweep_samples(self, zeta: np.ndarray, sweep_step: float) -> tuple[np.ndarray, float]:
        """Relative sample poses (S, 3) along one manoeuvre (both ends included) and the margin (m)
        that makes point checks at them cover the continuous motion."""
        z = np.asarray(zeta, dtype=float).reshape(3)
        t = float(self.travel(z[None])[0])
        n = max(1, math.ceil(t / sweep_step - 1e-9))
        s = np.linspace(0.0, 1.0, n + 1)
        return se2_exp(z[None, :] * s[:, None]), t / (2.0 * n)

    # ------------------------------------------------------------------ the tests

    def poses_free(self, poses: np.ndarray, margin: float | np.ndarray = 0.0) -> np.ndarray:
        """(M,) True where the footprint at each world pose (M, 3), grown by ``margin`` (m), is free."""
        p = np.atleast_2d(np.asarray(poses, dtype=float))
        m = np.broadcast_to(np.asarray(margin, dtype=float), (len(p),))
        c, s, val, off = self._centre(p)
        free = (val - off) >= self.r_circ + m
        hit = (val + off) < self.r_in
        todo = ~(free | hit)
        if todo.any():
            idx = np.flatnonzero(todo)
            ok = self._points_clear(p, c, s, False, m[idx], idx)
            free[idx[ok]] = True
            idx = idx[~ok]
            if idx.size:
                free[idx] = self._points_clear(p, c, s, True, m[idx], idx)
        return free

    def _points_clear(self, p: np.ndarray, c: np.ndarray, s: np.ndarray, fine: bool, m: np.ndarray,
                      idx: np.ndarray | None = None) -> np.ndarray:
        """(k,) True where every point of the fine (else the coarse) tier of the poses ``idx`` (all
        when None) clears its radius + ``m`` (k,)."""
        kernel = search_kernel.kernel_for(self)
        if kernel is not None:
            return kernel.points_clear(p, c, s, fine, m, idx)
        if idx is not None:
            p, c, s = p[idx], c[idx], s[idx]
        pts, radii = (self.points, self.radii) if fine else (self.coarse_points, self.coarse_radii)
        ct, st = c[:, None], s[:, None]
        wx = p[:, 0, None] + ct * pts[None, :, 0] - st * pts[None, :, 1]
        wy = p[:, 1, None] + st * pts[None, :, 0] + ct * pts[None, :, 1]
        clear = self.field.clearance(wx, wy)
        return (clear >= radii[None, :] + m[:, None]).all(axis=1)

    def _centre(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        c, s = np.cos(p[:, 2]), np.sin(p[:, 2])
        kernel = search_kernel.kernel_for(self)
        if kernel is not None:
            return (c, s, *kernel.centre(p, c, s))
        val, off = self.field.lookup(p[:, 0] + c * self.centre[0] - s * self.centre[1],
                                     p[:, 1] + s * self.centre[0] + c * self.centre[1])
        return c, s, val, off

    def _failing(self, p: np.ndarray, m: np.ndarray, c: np.ndarray, s: np.ndarray, val: np.ndarray,
                 off: np.ndarray) -> np.ndarray:
        todo = np.flatnonzero((val - off) < self.r_circ + m)
        if todo.size == 0:
            return todo
        ok = self._points_clear(p, c, s, False, m[todo], todo)
        todo = todo[~ok]
        if todo.size == 0:
            return todo
        ok = self._points_clear(p, c, s, True, m[todo], todo)
        return todo[~ok]

    def failing(self, poses: np.ndarray, margin: float | np.ndarray = 0.0) -> np.ndarray:
        """Indices of the poses (M, 3) that are *not* proven free with ``margin``, tier by tier (most
        poses are settled by one look-up at the footprint centre or a few coarse discs)."""
        p = np.atleast_2d(np.asarray(poses, dtype=float))
        m = np.broadcast_to(np.asarray(margin, dtype=float), (len(p),))
        return self._failing(p, m, *self._centre(p))

    def all_free(self, poses: np.ndarray, margin: float | np.ndarray = 0.0) -> bool:
        """True when every pose (M, 3) is free with ``margin``; stops at the first tier that proves a
        collision, so a blocked candidate costs one batched look-up."""
        p = np.atleast_2d(np.asarray(poses, dtype=float))
        c, s, val, off = self._centre(p)
        if ((val + off) < self.r_in).any():
            return False
        m = np.broadcast_to(np.asarray(margin, dtype=float), (len(p),))
        return self._failing(p, m, c, s, val, off).size == 0

    def pose_free(self, pose: np.ndarray) -> bool:
        """True when the footprint at one world pose is free."""
        return bool(self.poses_free(np.asarray(pose, dtype=float)[None])[0])

    def sweep_free(self, start: np.ndarray, zeta: np.ndarray, sweep_step: float,
                   samples: tuple[np.ndarray, float] | None = None, refine: int = 4) -> bool:
        """True when the footprint stays free while driving ``zeta`` from world pose ``start``.

        Samples every ``sweep_step`` of point travel, each tested with half the travel between
        samples as margin. A sample that fails only because of that margin (its pose is free without
        it) is replaced by two samples a quarter interval either side with half the margin, up to
        ``refine`` times: the test stays rigorous but is only as conservative as a tight spot needs.

        :param samples: precomputed ``sweep_samples(zeta, sweep_step)`` (the search's primitives).
        """
        z = np.asarray(zeta, dtype=float).reshape(3)
        start = np.asarray(start, dtype=float)
        rel, margin = samples if samples is not None else self.sweep_samples(z, sweep_step)
        poses = compose(start[None], rel)
        c, s, val, off = self._centre(poses)
        if ((val + off) < self.r_in).any():
            return False
        bad = self._failing(poses, np.full(len(poses), margin), c, s, val, off)
        if bad.size == 0:
            return True
        n = len(rel) - 1
        frac = bad / max(n, 1)  # the failing samples' positions along the manoeuvre, in [0, 1]
        half = 0.5 / max(n, 1)  # half the sampling interval, in the same unit
        for _ in range(refine):
            if self.failing(compose(start[None], se2_exp(z[None, :] * frac[:, None])), 0.0).size:
                return False
            margin *= 0.5
            half *= 0.5
            frac = np.clip(np.concatenate([frac - half, frac + half]), 0.0, 1.0)
            bad = self.failing(compose(start[None], se2_exp(z[None, :] * frac[:, None])), margin)
            if bad.size == 0:
                return True
            frac = frac[bad]
        return False

    # ------------------------------------------------------------------ clearance

    def _clearance(self, p: np.ndarray, c: np.ndarray, s: np.ndarray, val: np.ndarray, off: np.ndarray,
                   cap: float) -> tuple[np.ndarray, np.ndarray]:
        """Clearance estimates capped at ``cap`` and the indices the pre-checks did not settle."""
        kernel = search_kernel.kernel_for(self)
        if kernel is not None:
            return kernel.clearance(p, c, s, val, off, cap)
        lb = val - off - self.r_circ
        out = np.minimum(lb, cap)
        todo = np.flatnonzero(lb < cap)
        if todo.size == 0:
            return out, todo
        ct, st = c[todo, None], s[todo, None]
        q = p[todo]
        pts = self.coarse_points
        wx = q[:, 0, None] + ct * pts[None, :, 0] - st * pts[None, :, 1]
        wy = q[:, 1, None] + st * pts[None, :, 0] + ct * pts[None, :, 1]
        lb2 = (self.field.clearance(wx, wy) - self.coarse_radii[None, :]).min(axis=1)
        lb = np.maximum(out[todo], lb2)
        out[todo] = np.minimum(lb, cap)
        todo = todo[lb < cap]
        if todo.size == 0:
            return out, todo
        ct, st = c[todo, None], s[todo, None]
        q = p[todo]
        pts = self.outline
        wx = q[:, 0, None] + ct * pts[None, :, 0] - st * pts[None, :, 1]
        wy = q[:, 1, None] + st * pts[None, :, 0] + ct * pts[None, :, 1]
        est = self.field.clearance(wx, wy).min(axis=1)
        out[todo] = np.minimum(np.maximum(out[todo], est), cap)
        return out, todo

    def body_offsets(self, rel: np.ndarray) -> BodyOffsets:
        """The footprint's check points (centre, coarse tiles, outline) expressed in the frame of a
        pose from which the relative poses ``rel`` (P, 3) are reached: a search expansion then places
        every successor's points with one scalar rotation of its parent (:meth:`clearance_offsets`)."""
        r = np.atleast_2d(np.asarray(rel, dtype=float))
        c, s = np.cos(r[:, 2])[:, None], np.sin(r[:, 2])[:, None]

        def place(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            px, py = pts[None, :, 0], pts[None, :, 1]
            return (np.ascontiguousarray(r[:, 0, None] + c * px - s * py),
                    np.ascontiguousarray(r[:, 1, None] + s * px + c * py))

        cx, cy = place(self.centre[None, :])
        kx, ky = place(self.coarse_points)
        ox, oy = place(self.outline)
        return BodyOffsets(cx[:, 0].copy(), cy[:, 0].copy(), kx, ky, ox, oy)

    def clearance_offsets(self, pose: np.ndarray, offsets: BodyOffsets, rows: np.ndarray,
                          cap: float = math.inf) -> np.ndarray:
        """:meth:`clearance` of the poses ``pose ∘ rel[rows]`` (``offsets = body_offsets(rel)``): the
        same three tiers, with the check points placed by one scalar rotation of ``pose``."""
        px, py, th = float(pose[0]), float(pose[1]), float(pose[2])
        c, s = math.cos(th), math.sin(th)
        kernel = search_kernel.kernel_for(self)
        if kernel is not None:
            return kernel.clearance_offsets(pose, c, s, offsets, rows, cap)
        bx, by = offsets.centre_x[rows], offsets.centre_y[rows]
        val, off = self.field.lookup(px + c * bx - s * by, py + s * bx + c * by)
        lb = val - off - self.r_circ
        out = np.minimum(lb, cap)
        todo = np.flatnonzero(lb < cap)
        if todo.size == 0:
            return out
        sub = rows[todo]
        qx, qy = offsets.coarse_x[sub], offsets.coarse_y[sub]
        lb2 = (self.field.clearance(px + c * qx - s * qy, py + s * qx + c * qy) - self.coarse_radii).min(axis=1)
        lb = np.maximum(out[todo], lb2)
        out[todo] = np.minimum(lb, cap)
        keep = lb < cap
        todo, sub = todo[keep], sub[keep]
        if todo.size == 0:
            return out
        qx, qy = offsets.outline_x[sub], offsets.outline_y[sub]
        est = self.field.clearance(px + c * qx - s * qy, py + s * qx + c * qy).min(axis=1)
        out[todo] = np.minimum(np.maximum(out[todo], est), cap)
        return out

    def clearance(self, poses: np.ndarray, cap: float = math.inf) -> np.ndarray:
        """(M,) m, estimated distance from the footprint at each world pose (M, 3) to the nearest
        obstacle, ``min(cap, ·)``. Meaningful for free poses (an obstacle entirely inside the
        footprint is not seen: use the collision tests for that); ≤ 0 where the outline touches one."""
        p = np.atleast_2d(np.asarray(poses, dtype=float))
        return self._clearance(p, *self._centre(p), cap)[0]

    def sweep_clearance(self, start: np.ndarray, zeta: np.ndarray, sweep_step: float, *,
                        samples: tuple[np.ndarray, float] | None = None, cap: float = math.inf,
                        floor: Callable[[np.ndarray], np.ndarray] | None = None,
                        verified: bool = False) -> np.ndarray | None:
        """Clearance along a manoeuvre, or None when it is not free or breaks the ``floor``.

        :returns: (S,) capped clearance estimates at the sweep samples (both ends included).
        :param floor: poses (S, 3) → (S,) m, the smallest clearance allowed at each sample (−inf:
            none); a sample below it rejects the manoeuvre. A :class:`FloorZones` is applied by the
            compiled test; any other callable by the NumPy one.
        :param verified: the sweep is already known to be free: only estimate the clearance.

        The rigorous swept test is that of :meth:`sweep_free`; samples whose pre-check lower bounds
        reach ``cap`` ≥ the sweep margin are free with that margin already and are not tested again.
        """
        z = np.asarray(zeta, dtype=float).reshape(3)
        start = np.asarray(start, dtype=float)
        rel, margin = samples if samples is not None else self.sweep_samples(z, sweep_step)
        poses = compose(start[None], rel)
        kernel = search_kernel.kernel_for(self)
        if kernel is not None and (floor is None or isinstance(floor, FloorZones)):
            status, est = kernel.sweep_clearance(poses, np.cos(poses[:, 2]), np.sin(poses[:, 2]), cap, verified,
                                                 floor, margin)
            if status == 2:  # (the pre-checks proved less than the margin: the refining test decides)
                return est if self.sweep_free(start, z, sweep_step, samples=(rel, margin)) else None
            return est if status == 1 else None
        c, s, val, off = self._centre(poses)
        if not verified and ((val + off) < self.r_in).any():
            return None
        clr, todo = self._clearance(poses, c, s, val, off, cap)
        if floor is not None and (clr < floor(poses)).any():
            return None
        if verified:
            return clr
        if cap < margin:  # the pre-checks proved less than the margin: the plain test
            return clr if self.sweep_free(start, z, sweep_step, samples=(rel, margin)) else None
        proven = todo.size == 0 or bool(self._points_clear(poses, c, s, True, np.full(todo.size, margin),
                                                          todo).all())
        if not proven and not self.sweep_free(start, z, sweep_step, samples=(rel, margin)):
            return None  # (sweep_free refines the samples that failed only because of the margin)
        return clr
