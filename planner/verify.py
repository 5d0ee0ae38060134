"""Independent post-check of an optimized trajectory against every vehicle constraint.

The verifier is deliberately *not* the optimizer's formulation seen twice. It shares only the
documented vehicle model (:func:`bridge.model.kinematics.wheel_velocity`: contact velocity of a rigid
body) and re-derives everything else with different means:

- the motion between knots is the one the trajectory itself implies — constant world-frame linear
  and yaw acceleration over each interval, recovered from the knot velocities as
  ``(v_{k+1} − v_k)/dt`` — integrated in closed form (a quadratic in time), with the knot positions
  checked against it ("continuity");
- steering angles come from ``atan2`` relative to the middle of the range
  (:func:`bridge.model.kinematics.angle_from_mid`), folded by the 180° flip (not from the
  cross-product test), and are checked at dense samples inside every interval;
- the steering *rate* is measured along a flip-aware heading chain: between consecutive samples at
  which the wheel rolls (faster than :attr:`VerifyParams.rate_speed`), the heading change must fit
  the rate limit times the elapsed time — also across a stop, so a wheel re-steering while at rest
  must be given that time;
- the contact acceleration is a central finite difference of the world-frame contact velocity
  (not paper eq. 7);
- collisions: the whole footprint (interior grid and boundary) against the distance field at every
  knot, and its boundary at every dense sample (an obstacle can only enter a moving footprint
  through its boundary).

Each check reports its worst value, how far that exceeds the limit, and where (time, interval,
wheel), in a :class:`VerifyReport`.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol, cast

import numpy as np

from bridge.model.kinematics import angle_from_mid, wheel_velocity
from bridge.model.maps import ClearanceField
from bridge.model.se2 import wrap_angle
from bridge.model.trajectory import Trajectory
from bridge.model.vehicle import Vehicle


@dataclass(frozen=True)
class VerifyParams:
    """Sampling density and tolerances of the verifier."""

    sample_dt: float = 0.01  #: s, spacing of the dense samples inside each interval (at most)
    min_samples: int = 8  #: samples per interval at least (excluding its start)
    rel_tol: float = 1e-3  #: relative tolerance on speed, acceleration, rate and yaw limits
    abs_speed_tol: float = 1e-4  #: m/s (and rad/s), absolute slack for limits near zero
    #: rad, tolerance on steering angles: at most this, and at most ``steer_tol_frac`` of a
    #: wheel's half range (so a ±0.001° wheel is held to a proportionally tight standard at knots).
    steer_tol: float = 1e-3
    steer_tol_frac: float = 0.05
    #: rad, between knots only: a wheel whose range is narrower than ``nonholonomic_range`` (a
    #: bicycle's locked rear wheel) and an S-AWS centre may slip sideways by this angle. The
    #: paper's model — constant world-frame acceleration per interval — cannot roll exactly
    #: between knots; at the knots themselves the tight tolerances above apply.
    slip_tol: float = 1e-2
    nonholonomic_range: float = 1e-3
    pose_tol: float = 1e-6  #: m and rad: start and goal (they are hard constraints: exact)
    #: m and rad: knot k+1 vs where the implied motion of interval k ends (0.1 mm: the solver's
    #: primal residual at its tolerance, far below anything physical)
    continuity_tol: float = 1e-4
    still_speed: float = 1e-3  #: m/s, below this a wheel is stopped (its heading is free)
    #: m/s: the steering-rate check counts samples where the wheel rolls at least this fast. A
    #: wheel whose velocity passes *near* zero swings its rolling line fast there; a VCU holds
    #: the angle at such speeds and the resulting side slip is bounded by this speed. Slower
    #: stretches count as stops: the heading change across them must still fit the elapsed time.
    rate_speed: float = 0.05
    lateral_tol: float = 1e-6  #: m/s, S-AWS: body lateral velocity at the knots (+ slip between)
    footprint_spacing: float = 0.1  #: m, spacing of footprint sample points
    min_clearance: float = 0.0  #: m, required distance-field value at every footprint point
    #: checks left out of the report (e.g. ``("steer_rate",)`` for the paper's OMNI baseline,
    #: which plans as a mass point and leaves the steering to the VCU)
    skip: tuple[str, ...] = ()


@dataclass(frozen=True)
class Check:
    """The worst case of one constraint over the trajectory."""

    name: str
    value: float  #: the worst value of the checked quantity (units of the check)
    limit: float  #: the limit it is compared with
    excess: float  #: how far the worst value exceeds the limit + tolerance (≤ 0: fine)
    t: float = 0.0  #: s, where
    interval: int = -1  #: interval (or knot) index, −1 if not applicable
    wheel: str = ""  #: wheel name, "" if not applicable

    @property
    def ok(self) -> bool:
        return not (self.excess > 0.0)  # NaN fails too

    def __str__(self) -> str:
        where = f"t={self.t:.3f}s"
        if self.interval >= 0:
            where += f" k={self.interval}"
        if self.wheel:
            where += f" {self.wheel}"
        return f"{self.name}: {self.value:.6g} vs {self.limit:.6g} ({where})"


@dataclass(frozen=True)
class VerifyReport:
    """Results of :func:`verify`: one :class:`Check` per constraint."""

    checks: dict[str, Check] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return all(c.ok for c in self.checks.values())

    def __getitem__(self, name: str) -> Check:
        return self.checks[name]

    def failed(self) -> list[Check]:
        return [c for c in self.checks.values() if not c.ok]

    def summary(self) -> str:
        bad = self.failed()
        if not bad:
            return "ok"
        return "; ".join(str(c) for c in bad)


@dataclass
class Samples:
    """Dense samples of the motion a trajectory implies (exposed for plots and tests)."""

    t: np.ndarray  #: (S,) s
    interval: np.ndarray  #: (S,) interval index of each sample
    pose: np.ndarray  #: (S, 3)
    vel: np.ndarray  #: (S, 3) world ẋ, ẏ, θ̇
    acc: np.ndarray  #: (S, 3) world ẍ, ÿ, θ̈ (constant per interval)
    tau: np.ndarray  #: (S,) s since the start of the interval


def implied_accelerations(traj: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    """World velocities at the knots and the constant accelerations between them.

    :returns: ``(vel (K, 3), acc (K−1, 3))``.
    """
    yaw = traj.pose[:, 2]
    c, s = np.cos(yaw), np.sin(yaw)
    vx, vy, wz = traj.twist[:, 0], traj.twist[:, 1], traj.twist[:, 2]
    vel = np.column_stack([c * vx - s * vy, s * vx + c * vy, wz])
    acc = np.diff(vel, axis=0) / traj.dt[:, None]
    return vel, acc


def sample(traj: Trajectory, params: VerifyParams | None = None) -> Samples:
    """Dense samples (interval starts included, the final knot appended) of the implied motion."""
    prm = params or VerifyParams()
    vel, acc = implied_accelerations(traj)
    dts = traj.dt
    ts, ks, taus = [], [], []
    for k, dt in enumerate(dts):
        n = max(prm.min_samples, math.ceil(dt / prm.sample_dt))
        tau = np.arange(n) * (dt / n)
        ts.append(traj.t[k] + tau)
        ks.append(np.full(n, k))
        taus.append(tau)
    K = traj.n_knots
    ts.append(np.array([traj.t[-1]]))
    ks.append(np.array([K - 2]))
    taus.append(np.array([dts[-1]]))
    t = np.concatenate(ts)
    kk = np.concatenate(ks)
    tau = np.concatenate(taus)
    a = acc[kk]
    p0 = traj.pose[kk]
    v0 = vel[kk]
    pose = p0 + v0 * tau[:, None] + 0.5 * a * tau[:, None] ** 2
    v = v0 + a * tau[:, None]
    return Samples(t=t, interval=kk, pose=pose, vel=v, acc=a, tau=tau)


def _contact_world(vehicle: Vehicle, pose: np.ndarray, vel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World-frame contact velocity of every wheel, (S, N) x and y."""
    yaw = pose[:, 2:3]
    c, s = np.cos(yaw), np.sin(yaw)
    vxb = c * vel[:, 0:1] + s * vel[:, 1:2]
    vyb = -s * vel[:, 0:1] + c * vel[:, 1:2]
    bx, by = wheel_velocity(vxb, vyb, vel[:, 2:3], vehicle.positions[None, :, 0], vehicle.positions[None, :, 1])
    return c * bx - s * by, s * bx + c * by


def _footprint_points(vehicle: Vehicle, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """(boundary points, interior grid points) of the footprint polygon, body frame."""
    fp = np.asarray(vehicle.footprint, dtype=float)
    return _footprint_points_cached(tuple(map(tuple, fp.tolist())), float(spacing))


@functools.lru_cache(maxsize=32)
def _footprint_points_cached(footprint: tuple[tuple[float, ...], ...], spacing: float) -> tuple[np.ndarray, np.ndarray]:
    # cached: the shapely point-in-polygon loop would otherwise run in every verification
    from shapely.geometry import Point, Polygon

    poly = Polygon(footprint)
    ring = poly.exterior
    n_b = max(8, math.ceil(ring.length / spacing))
    boundary = np.array([ring.interpolate(i / n_b, normalized=True).coords[0] for i in range(n_b)])
    x0, y0, x1, y1 = poly.bounds
    gx = np.arange(x0 + spacing / 2, x1, spacing)
    gy = np.arange(y0 + spacing / 2, y1, spacing)
    grid = np.array([(x, y) for x in gx for y in gy if poly.contains(Point(x, y))]).reshape(-1, 2)
    boundary.setflags(write=False)
    grid.setflags(write=False)
    return boundary, grid


def _pose_min(distance_field: ClearanceField, points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Per pose (S, 3) the smallest clearance of the body ``points`` (P, 2) placed there; in C when
    the field offers it (:meth:`planner.search_kernel.FieldClearance.pose_min`: the same bits, no
    S × P temporaries: ~5 ms of a car-park plan in NumPy)."""
    compiled = getattr(distance_field, "pose_min", None)
    if compiled is not None:
        return np.asarray(compiled(points, pose), dtype=float)
    world = _transform(points, pose)
    return np.asarray(distance_field(world.reshape(-1, 2)), dtype=float).reshape(world.shape[:2]).min(axis=1)


def _transform(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Body points (P, 2) at poses (S, 3) → world (S, P, 2)."""
    c, s = np.cos(pose[:, 2])[:, None], np.sin(pose[:, 2])[:, None]
    x = pose[:, 0:1] + c * points[None, :, 0] - s * points[None, :, 1]
    y = pose[:, 1:2] + s * points[None, :, 0] + c * points[None, :, 1]
    return np.stack([x, y], axis=-1)


def _max_check(name: str, values: np.ndarray, limit: float, tol: float, smp: Samples, names: Sequence[str]) -> Check:
    """Worst of ``values`` (S,) or (S, N) against ``limit``."""
    vals = np.asarray(values, dtype=float)
    if vals.size == 0:
        return Check(name, 0.0, limit, -tol)
    flat = np.nan_to_num(vals, nan=np.inf).reshape(vals.shape[0], -1)
    idx = np.unravel_index(int(np.argmax(flat)), flat.shape)
    worst = float(vals.reshape(flat.shape)[idx])
    wheel = names[int(idx[1])] if vals.ndim == 2 and len(names) == flat.shape[1] else ""
    return Check(name, worst, limit, worst - limit - tol, float(smp.t[idx[0]]), int(smp.interval[idx[0]]), wheel)


class StartLike(Protocol):
    """A required start as the optimizer states it (:class:`planner.problem.StartState`)."""

    @property
    def x(self) -> float: ...
    @property
    def y(self) -> float: ...
    @property
    def yaw(self) -> float: ...
    def body_velocity(self) -> tuple[float, float, float]: ...


def verify(
    traj: Trajectory,
    vehicle: Vehicle,
    *,
    start: StartLike | Sequence[float] | np.ndarray | None = None,
    goal: Sequence[float] | None = None,
    distance_field: ClearanceField | None = None,
    params: VerifyParams | None = None,
) -> VerifyReport:
    """Check ``traj`` against every limit of ``vehicle`` (and the map), densely between knots.

    :param start: the required start: an object with ``x, y, yaw`` and ``body_velocity()``
        (:class:`planner.problem.StartState`) or ``(x, y, yaw[, vx, vy, wz])`` with a body twist.
        None: not checked.
    :param goal: the required final pose ``(x, y, yaw)`` (at rest). None: only "at rest" is checked.
    :param distance_field: a :class:`~bridge.model.maps.ClearanceField` ((M, 2) world points →
        (M,) clearance in m); None: no collision check.
    """
    prm = params or VerifyParams()
    checks: dict[str, Check] = {}
    smp = sample(traj, prm)
    # 1. continuity: knot k+1 must be where the implied motion of interval k ends
    checks["continuity"] = _continuity(traj, prm)
    # 2. start, goal, keyframes at rest
    checks.update(_endpoints(traj, start, goal, prm))
    # 3. wheel speed and contact acceleration, yaw rate and acceleration at the dense samples
    cwx, cwy = _contact_world(vehicle, smp.pose, smp.vel)
    spd = np.hypot(cwx, cwy)
    checks.update(_limits(traj, vehicle, smp, spd, prm))
    # 4. steering angles and rate, from the body-frame contact velocity
    yaw = smp.pose[:, 2:3]
    c, s = np.cos(yaw), np.sin(yaw)
    bx = c * cwx + s * cwy
    by = -s * cwx + c * cwy
    checks.update(_steering(vehicle, smp, bx, by, spd, prm))
    # 5. S-AWS: no lateral velocity (slip cone between knots)
    if vehicle.symmetric:
        checks.update(_lateral(traj, smp, prm))
    # 6. collision
    if distance_field is not None:
        checks["clearance"] = _clearance(traj, vehicle, smp, distance_field, prm)
    return VerifyReport({k: c for k, c in checks.items() if k not in prm.skip})


def _continuity(traj: Trajectory, prm: VerifyParams) -> Check:
    vel_k, acc_k = implied_accelerations(traj)
    dts = traj.dt
    pred = traj.pose[:-1] + vel_k[:-1] * dts[:, None] + 0.5 * acc_k * dts[:, None] ** 2
    err = np.abs(traj.pose[1:] - pred)
    err_xy = np.hypot(err[:, 0], err[:, 1])
    k = int(np.argmax(np.maximum(err_xy, err[:, 2]))) if err.size else 0
    worst = float(max(err_xy[k], err[k, 2])) if err.size else 0.0
    return Check("continuity", worst, 0.0, worst - prm.continuity_tol, float(traj.t[k + 1]), k)


def _endpoints(
    traj: Trajectory,
    start: StartLike | Sequence[float] | np.ndarray | None,
    goal: Sequence[float] | None,
    prm: VerifyParams,
) -> dict[str, Check]:
    """Start pose and twist, goal pose, rest at the goal and at every phase keyframe."""
    checks: dict[str, Check] = {}
    if start is not None:
        if hasattr(start, "body_velocity"):
            st = cast(StartLike, start)
            sp = np.array([st.x, st.y, st.yaw])
            sv = np.array(st.body_velocity())
        else:
            vals = np.asarray(start, dtype=float)
            sp = vals[:3]
            sv = vals[3:6] if vals.size >= 6 else np.zeros(3)
        dp = max(float(np.hypot(*(traj.pose[0, :2] - sp[:2]))), abs(float(wrap_angle(traj.pose[0, 2] - sp[2]))))
        dv = float(np.max(np.abs(traj.twist[0] - sv)))
        checks["start_pose"] = Check("start_pose", dp, 0.0, dp - prm.pose_tol, 0.0, 0)
        checks["start_twist"] = Check("start_twist", dv, 0.0, dv - prm.abs_speed_tol, 0.0, 0)
    if goal is not None:
        g = np.asarray(goal, dtype=float)
        dg = max(float(np.hypot(*(traj.pose[-1, :2] - g[:2]))), abs(float(wrap_angle(traj.pose[-1, 2] - g[2]))))
        checks["goal_pose"] = Check("goal_pose", dg, 0.0, dg - prm.pose_tol, float(traj.t[-1]), traj.n_knots - 1)
    rest_end = float(np.max(np.abs(traj.twist[-1])))
    checks["goal_rest"] = Check("goal_rest", rest_end, 0.0, rest_end - prm.abs_speed_tol, float(traj.t[-1]))
    ph = traj.phase
    key = np.zeros(traj.n_knots, dtype=bool)
    key[:-1] |= ph[:-1] != ph[1:]
    key[1:] |= ph[:-1] != ph[1:]
    if key.any():
        kv = np.max(np.abs(traj.twist[key]), axis=1)
        j = int(np.argmax(kv))
        kidx = int(np.flatnonzero(key)[j])
        checks["keyframe_rest"] = Check(
            "keyframe_rest", float(kv[j]), 0.0, float(kv[j]) - prm.abs_speed_tol, float(traj.t[kidx]), kidx
        )
    return checks


def _limits(traj: Trajectory, vehicle: Vehicle, smp: Samples, spd: np.ndarray, prm: VerifyParams) -> dict[str, Check]:
    """Wheel speed; contact acceleration by central differences inside each interval (controls
    are constant there; not paper eq. 7); body yaw rate and acceleration."""
    names = vehicle.wheel_names
    checks: dict[str, Check] = {}
    vmax = vehicle.max_wheel_speed
    checks["wheel_speed"] = _max_check("wheel_speed", spd, vmax, vmax * prm.rel_tol + prm.abs_speed_tol, smp, names)
    vel_k, _ = implied_accelerations(traj)
    dts = traj.dt
    h = np.minimum(1e-4, 0.25 * dts[smp.interval])
    tau_c = np.clip(smp.tau, h, dts[smp.interval] - h)
    pk = traj.pose[smp.interval]
    vk = vel_k[smp.interval]
    ak = smp.acc

    def at(tt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pose = pk + vk * tt[:, None] + 0.5 * ak * tt[:, None] ** 2
        return _contact_world(vehicle, pose, vk + ak * tt[:, None])

    ax1, ay1 = at(tau_c + h)
    ax0, ay0 = at(tau_c - h)
    acc_w = np.hypot(ax1 - ax0, ay1 - ay0) / (2.0 * h)[:, None]
    amax = vehicle.max_wheel_accel
    checks["wheel_accel"] = _max_check("wheel_accel", acc_w, amax, amax * prm.rel_tol + 1e-4, smp, names)
    wmax, amax_y = vehicle.max_yaw_rate, vehicle.max_yaw_accel
    checks["yaw_rate"] = _max_check("yaw_rate", np.abs(smp.vel[:, 2]), wmax, wmax * prm.rel_tol + 1e-6, smp, names)
    checks["yaw_accel"] = _max_check(
        "yaw_accel", np.abs(smp.acc[:, 2]), amax_y, amax_y * prm.rel_tol + 1e-6, smp, names
    )
    return checks


def _steering(
    vehicle: Vehicle, smp: Samples, bx: np.ndarray, by: np.ndarray, spd: np.ndarray, prm: VerifyParams
) -> dict[str, Check]:
    """Steering angles (dense and at the knots) and the steering rate along a flip-aware heading
    chain, from the body-frame contact velocities (bx, by) (S, N)."""
    names = vehicle.wheel_names
    checks: dict[str, Check] = {}
    lim = vehicle.steer_limits
    mid = 0.5 * (lim[:, 0] + lim[:, 1])
    half = 0.5 * (lim[:, 1] - lim[:, 0])
    # the heading chain of a wheel whose servo stops (range < 2π, ±90° too) is its in-range angle
    limited = np.array([not w.continuous for w in vehicle.wheels])
    rel = angle_from_mid(bx, by, mid[None, :])  # direction relative to the range middle
    folded = np.where(rel > 0.5 * math.pi, rel - math.pi, np.where(rel < -0.5 * math.pi, rel + math.pi, rel))
    moving = spd > prm.still_speed
    angle_err = np.where(moving & limited[None, :], np.maximum(np.abs(folded) - half[None, :], 0.0), 0.0)
    tol_knot = np.maximum(np.minimum(prm.steer_tol, prm.steer_tol_frac * half), 1e-9)
    nonholonomic = (lim[:, 1] - lim[:, 0]) < prm.nonholonomic_range
    tol_dense = np.where(nonholonomic, prm.slip_tol, tol_knot)
    at_knot = smp.tau == 0.0
    at_knot[-1] = True
    angle_checks = (("steer_angle", np.ones_like(at_knot), tol_dense), ("steer_angle_knots", at_knot, tol_knot))
    for name, mask, tol in angle_checks:
        ratio = np.where(limited[None, :] & mask[:, None], angle_err - tol[None, :], -np.inf)
        j = np.unravel_index(int(np.argmax(ratio)), ratio.shape)
        checks[name] = Check(
            name, float(angle_err[j]), 0.0, float(ratio[j]), float(smp.t[j[0]]), int(smp.interval[j[0]]),
            names[j[1]],
        )
    rate = _steer_rate(vehicle, smp, bx, by, spd, mid, folded, limited, prm)
    if rate is not None:
        checks["steer_rate"] = rate
    return checks


def _steer_rate(
    vehicle: Vehicle, smp: Samples, bx: np.ndarray, by: np.ndarray, spd: np.ndarray, mid: np.ndarray,
    folded: np.ndarray, limited: np.ndarray, prm: VerifyParams,
) -> Check | None:
    """The worst heading change between consecutive rolling samples against the rate limit times
    the elapsed time (None: no wheel rolls at two samples)."""
    rate_worst = (-np.inf, 0.0, 0, 0)
    wmax_s = vehicle.max_steer_rate
    rolling = spd > prm.rate_speed
    for i in range(vehicle.n_wheels):
        idx = np.flatnonzero(rolling[:, i])
        if idx.size < 2:
            continue
        if limited[i]:
            head = mid[i] + folded[idx, i]
            if vehicle.wheels[i].unlimited:
                head = _keep_limit_side(head, mid[i], 0.5 * math.pi, prm.steer_tol)
        else:
            # the wheel takes the nearer of the two rolling directions: a continuous rolling *line*,
            # i.e. the unwrapped doubled angle, halved
            head = 0.5 * np.unwrap(2.0 * np.arctan2(by[idx, i], bx[idx, i]))
        dphi = np.abs(np.diff(head))
        dtt = np.diff(smp.t[idx])
        excess = dphi - wmax_s * (1.0 + prm.rel_tol) * dtt - 1e-6
        q = int(np.argmax(excess))
        if excess[q] > rate_worst[0]:
            rate_worst = (float(excess[q]), float(dphi[q] / max(dtt[q], 1e-12)), int(idx[q]), i)
    if not math.isfinite(rate_worst[0]):
        return None
    ex, val, si, wi = rate_worst
    return Check("steer_rate", val, wmax_s, ex, float(smp.t[si]), int(smp.interval[si]), vehicle.wheel_names[wi])


def _keep_limit_side(head: np.ndarray, mid: float, fold: float, tol: float) -> np.ndarray:
    """A half-turn wheel's heading chain (π ≤ range < 2π) with the fold at ``mid ± fold`` made
    sticky: a line within ``tol`` of the fold has an angle on either side of it (a ±90° wheel
    crabbing at 90° is also at −90°), so such a sample takes the side of the sample before. Without
    this, a crab held at the limit within the solver's tolerance reads as 180° jumps."""
    out = head.copy()
    near = np.flatnonzero(np.abs(np.abs(head - mid) - fold) <= tol)
    for k in near:
        if k == 0:
            continue
        other = out[k] - math.copysign(math.pi, out[k] - mid)
        if abs(other - out[k - 1]) < abs(out[k] - out[k - 1]):
            out[k] = other
    return out


def _lateral(traj: Trajectory, smp: Samples, prm: VerifyParams) -> dict[str, Check]:
    """S-AWS: body lateral velocity within the slip cone between knots, zero at the knots."""
    lat = np.abs(-np.sin(smp.pose[:, 2]) * smp.vel[:, 0] + np.cos(smp.pose[:, 2]) * smp.vel[:, 1])
    lon = np.abs(np.cos(smp.pose[:, 2]) * smp.vel[:, 0] + np.sin(smp.pose[:, 2]) * smp.vel[:, 1])
    excess = lat - prm.slip_tol * lon - prm.lateral_tol - prm.abs_speed_tol
    j = int(np.argmax(excess))
    lat_k = np.abs(traj.twist[:, 1])
    q = int(np.argmax(lat_k))
    return {
        "lateral": Check("lateral", float(lat[j]), 0.0, float(excess[j]), float(smp.t[j]), int(smp.interval[j])),
        "lateral_knots": Check(
            "lateral_knots", float(lat_k[q]), 0.0, float(lat_k[q]) - prm.lateral_tol, float(traj.t[q]), q
        ),
    }


def _clearance(
    traj: Trajectory, vehicle: Vehicle, smp: Samples, distance_field: ClearanceField, prm: VerifyParams
) -> Check:
    """The whole footprint at every knot, its boundary at every dense sample (an obstacle can
    only enter a moving footprint through its boundary)."""
    boundary, grid = _footprint_points(vehicle, prm.footprint_spacing)
    full = np.vstack([boundary, grid])
    mk = _pose_min(distance_field, full, traj.pose)
    md = _pose_min(distance_field, boundary, smp.pose)
    if float(mk.min()) <= float(md.min()):
        j = int(np.argmin(mk))
        worst, tt, kk = float(mk[j]), float(traj.t[j]), j
    else:
        j = int(np.argmin(md))
        worst, tt, kk = float(md[j]), float(smp.t[j]), int(smp.interval[j])
    return Check("clearance", worst, prm.min_clearance, prm.min_clearance - worst, tt, kk)
