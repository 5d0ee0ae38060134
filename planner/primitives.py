"""Manoeuvres of an all-wheel-steering body: SE(2) arcs, the spherical ICM sampling, the primitive table.

Every manoeuvre of the search is a *constant body twist* held for some time. What it does to the
pose only depends on the **integrated twist** ``ζ = ξ·dt = (ζx, ζy, ζθ)`` (m, m, rad, body frame at
the manoeuvre's start): a rotation by ζθ about the instantaneous centre of motion (ICM)
``c = (−ζy/ζθ, ζx/ζθ)``, or a translation by (ζx, ζy) when ζθ = 0. The rate at which it is driven
(hence real velocities ξ = ζ/dt) is decided separately by :func:`min_duration`, from the vehicle's
speed, acceleration and steering-rate limits, so velocities are always real velocities consistent
with the knot spacing (the authors' node "velocities" are displacements, §6 bug 4).

The paper's primitive table (section "Path Initialization", authors' numbers in authors-code.md §2):

1. ICM radius samples ``ε_i = (π/(2N) − ε₀)·i + ε₀``, i = 0..N, ``r = tan ε`` (spherical coordinates: ε = 0
   is a rotation in place, ε → π/2 a translation);
2. directions ``ψ_j = −π + 2πj/M``, j = 0..M, the ICM at ``(r cos ψ, r sin ψ)`` in the body frame;
3. an ICM is kept only if every wheel can roll around it within its limits, tested with the
   cross-product product of :func:`bridge.model.kinematics.limit_product` (the 180° flip built in);
   S-AWS keeps only ICMs on the body y axis (vy = 0 at the centre);
4. yaw changes ``linspace(−Δθ_max, Δθ_max, K)``, capped so that the control centre's arc is at most
   ``L_c``: ``Δθ ← sign(Δθ)·min(|Δθ|, L_c/r)``;
5. duplicates (end pose within ``tol`` on all of dx, dy, dθ of an earlier entry) dropped, in the
   authors' loop order ε → ψ → Δθ;
6. (this project) the last ε ring (r ≈ 1.4e4 m) is tested for feasibility as the exact
   translations it becomes, and a vehicle with locked wheels (range < :data:`LOCKED_RANGE`, the
   paper's bicycle) also gets ICMs on their common axle line at the grid's radii, after the grid
   (:func:`locked_axle_icms`): its feasible ICM set is that line, which the grid misses unless
   the axle passes through the control centre. Neither changes the table of a vehicle without
   locked wheels.

With the authors' settings (N = M = K = 8, Δθ_max = π/4, L_c = √2/2, tol = 0.1, ε₀ = 1e-5) this
gives 46 feasible ICM points of 81 and 122 primitives at ±75° (the regression test checks it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from bridge.model.kinematics import limit_product, wheel_velocity
from bridge.model.se2 import SMALL_ANGLE, relative, se2_exp, se2_log, wrap_angle, wrap_scalar
from bridge.model.vehicle import Vehicle

#: Below this (rad) a yaw change is a pure translation; below ``_TINY_ICM`` (m) an ICM is the centre.
_TINY_YAW = 1e-6
_TINY_ICM = 1e-3
#: ICMs farther than this (m) are sampled translations (ε within ~1e-3 rad of π/2).
_TRANSLATION_R = 1e3
#: Wheels displaced less than this (m) over a manoeuvre are "not rolling": no direction, no flag.
ZERO_ARC = 1e-9
#: Numerical slack of the limit tests (relative to the squared displacement).
_LIMIT_TOL = 1e-12
#: rad: a wheel whose steering range is narrower than this is *locked* (a bicycle's ±0.001° rear
#: wheel): it can only roll about ICMs on (a hair's width around) its axle line, a set of zero
#: area that the spherical grid misses unless the line happens to be one of its rays.
LOCKED_RANGE = 1e-3


# --------------------------------------------------------------------------- SE(2)


def icm_zeta(icm: np.ndarray, dtheta: np.ndarray) -> np.ndarray:
    """Integrated twist of a rotation by ``dtheta`` about ``icm`` (body frame): ``(θ c_y, −θ c_x, θ)``."""
    c = np.asarray(icm, dtype=float)
    th = np.asarray(dtheta, dtype=float)
    return np.stack([th * c[..., 1], -th * c[..., 0], th], axis=-1)


# --------------------------------------------------------------------------- wheels


@dataclass(frozen=True)
class WheelReps:
    """How every wheel realises a batch of P manoeuvres (arrays over P and the N wheels).

    Representation 0 rolls forward along the steering angle (D_w = +1), representation 1 uses the
    180° flip (angle + π, speed negated, D_w = −1). A limited wheel (range < π) has exactly one valid
    representation for a feasible manoeuvre; an unlimited one may have both.
    """

    arc: np.ndarray  #: (P, N) m ≥ 0, length of each wheel contact's path
    angle: np.ndarray  #: (P, N, 2) rad, steering angle of each representation (inside the limits)
    ok: np.ndarray  #: (P, N, 2) bool, representation reachable within the limits
    feasible: np.ndarray  #: (P,) bool, every rolling wheel has a valid representation

    def take(self, index: np.ndarray | slice) -> WheelReps:
        return WheelReps(self.arc[index], self.angle[index], self.ok[index], self.feasible[index])


def wheel_reps(vehicle: Vehicle, zeta: np.ndarray) -> WheelReps:
    """Per-wheel steering representations of the manoeuvres ``zeta`` (P, 3).

    Feasibility of a limited wheel uses the sign of cross products (:func:`limit_product`), never a
    wrapped angle, so a direction near ±π is judged correctly; the angle itself is measured from
    the middle of the range (no wrap discontinuity inside the range either).
    """
    z = np.atleast_2d(np.asarray(zeta, dtype=float))
    pos = vehicle.positions
    lim = vehicle.steer_limits
    lo, hi = lim[:, 0], lim[:, 1]
    mid = 0.5 * (lo + hi)
    half = 0.5 * (hi - lo)
    unlimited = half >= 0.5 * math.pi - 1e-12
    vx, vy = wheel_velocity(z[:, 0:1], z[:, 1:2], z[:, 2:3], pos[:, 0], pos[:, 1])  # (P, N) m
    arc = np.hypot(vx, vy)
    cm, sm = np.cos(mid), np.sin(mid)
    rel_a = np.arctan2(cm * vy - sm * vx, cm * vx + sm * vy)  # direction relative to mid, (−π, π]
    rel_b = np.where(rel_a > 0.0, rel_a - math.pi, rel_a + math.pi)
    tol = 1e-9
    ok_a = np.abs(rel_a) <= half + tol
    ok_b = np.abs(rel_b) <= half + tol
    line_ok = limit_product(vx, vy, lo, hi) <= _LIMIT_TOL * arc * arc
    # Limited wheels: the cross-product test decides feasibility; it agrees with the angle test
    # except on the boundary, where it is the authority (it is what the optimizer enforces).
    ok_a = np.where(unlimited, ok_a, line_ok & (np.abs(rel_a) <= 0.5 * math.pi))
    ok_b = np.where(unlimited, ok_b, line_ok & (np.abs(rel_a) > 0.5 * math.pi))
    still = arc < ZERO_ARC
    ok_a = ok_a | still
    ok_b = ok_b | still
    ang_a = np.clip(mid + np.clip(rel_a, -half, half), lo, hi)
    ang_b = np.clip(mid + np.clip(rel_b, -half, half), lo, hi)
    ang_a = np.where(still, np.nan, ang_a)
    ang_b = np.where(still, np.nan, ang_b)
    feasible = np.all(ok_a | ok_b, axis=1)
    if vehicle.symmetric:
        # S-AWS: front and rear steer mirror-symmetrically, which is exactly "no lateral velocity
        # at the centre" for a fore-aft symmetric layout.
        feasible &= np.abs(z[:, 1]) <= 1e-9 * np.maximum(1.0, np.abs(z).max(axis=1))
    return WheelReps(arc, np.stack([ang_a, ang_b], axis=-1), np.stack([ok_a, ok_b], axis=-1), feasible)


def zeta_feasible(vehicle: Vehicle, zeta: np.ndarray) -> np.ndarray:
    """(P,) True where every wheel can realise the manoeuvre within its limits (S-AWS: vy = 0)."""
    return wheel_reps(vehicle, zeta).feasible


def min_time(vehicle: Vehicle, zeta: np.ndarray, arc: np.ndarray | None = None) -> np.ndarray:
    """(P,) s, the shortest time to drive each manoeuvre at constant twist within the speed limits."""
    z = np.atleast_2d(np.asarray(zeta, dtype=float))
    if arc is None:
        arc = wheel_reps(vehicle, z).arc
    return np.maximum(arc.max(axis=1) / vehicle.max_wheel_speed, np.abs(z[:, 2]) / vehicle.max_yaw_rate)


def min_duration(
    disp: np.ndarray,
    rate: np.ndarray,
    accel: np.ndarray,
    lower: np.ndarray,
    *,
    end_at_rest: bool = False,
) -> np.ndarray:
    """Shortest dt ≥ ``lower`` with which every actuator can move from its current rate to ``disp/dt``.

    Actuator j (a wheel's drive, or the body yaw) covers the signed displacement ``disp[:, j]``
    (m or rad) at the constant rate ``disp/dt`` and starts from ``rate[..., j]`` (m/s or rad/s).
    The change must fit its acceleration limit within the step: ``|disp/dt − rate| ≤ accel·dt``,
    i.e. the two quadratic conditions ``accel·dt² ± (rate·dt − disp) ≥ 0``. Each fails exactly on
    the open interval between its real roots, so the feasible dt are the complement of at most
    2J intervals: start at ``lower`` and jump past every interval that contains the current dt
    (each jump lands on the smallest value that interval does not exclude, so the fixed point is
    the minimum). Closed form per interval, vectorised over the P candidates.

    :param disp: (P, J) signed displacement per actuator.
    :param rate: (J,) or (P, J) rate before the step.
    :param accel: (J,) acceleration limits (> 0).
    :param lower: (P,) s, lower bound (> 0: speed limits, steering time).
    :param end_at_rest: the step must also be able to stop at its end (``|disp/dt| ≤ accel·dt``).
    """
    d = np.atleast_2d(np.asarray(disp, dtype=float))
    b = np.asarray(rate, dtype=float)
    b_t = b.T if b.ndim == 2 else b[:, None]
    return min_duration_t(np.ascontiguousarray(d.T), b_t, np.asarray(accel, dtype=float)[:, None],
                          np.asarray(lower, dtype=float).reshape(-1), end_at_rest=end_at_rest)


def min_duration_t(d: np.ndarray, b: np.ndarray, a: np.ndarray, lower: np.ndarray, *,
                   end_at_rest: bool = False) -> np.ndarray:
    """:func:`min_duration` on the transposed layout the search's inner loop uses: ``d`` (J, P),
    ``b`` (J, 1) or (J, P), ``a`` (J, 1). Reductions over the short axis 0 are several times
    cheaper in numpy than over a short last axis."""
    t = np.array(lower, dtype=float)
    if end_at_rest:
        # Stopping within the step: |d|/t ≤ a t, i.e. t ≥ sqrt(|d| / a).
        t = np.maximum(t, np.sqrt(np.abs(d) / a).max(axis=0))
    inv2a = 0.5 / a
    bb = b * b
    fad = 4.0 * a * d
    # Q1 = a t² + b t − d: roots (−b ± √(b² + 4ad)) / 2a.  Q2 = a t² − b t + d: (b ± √(b² − 4ad)) / 2a.
    disc = np.concatenate([bb + fad, bb - fad])
    root = np.sqrt(np.maximum(disc, 0.0))
    bs = np.concatenate([-b + 0.0 * d, b + 0.0 * d])
    inv = np.concatenate([inv2a, inv2a])
    lo = (bs - root) * inv
    hi = np.where(disc > 0.0, (bs + root) * inv, -np.inf)
    hi *= 1.0 - 1e-12
    for _ in range(d.shape[0] * 2 + 1):
        inside = (lo < t) & (t < hi)
        if not inside.any():
            break
        t = np.maximum(t, np.where(inside, hi, 0.0).max(axis=0) / (1.0 - 1e-12))
    return t


@dataclass(frozen=True)
class ManoeuvreSet:
    """P manoeuvres with everything about them that does not depend on the state they start from.

    For vehicles whose wheels are all limited (range < π) the representation of every rolling wheel
    is forced, so its steering angle, D_w flag and signed displacement are fixed per manoeuvre, and
    so is the time to drive it from rest: the search's inner loop then only has to handle the
    state-dependent part (steering change, speed change).
    """

    zeta: np.ndarray  #: (P, 3)
    reps: WheelReps
    t_min: np.ndarray  #: (P,) s at the speed limits
    forced: bool  #: every wheel limited: the arrays below are valid
    rep1: np.ndarray  #: (P, N) bool, the flipped representation (D_w = −1)
    angle: np.ndarray  #: (P, N) rad (NaN for a wheel that does not roll)
    dflag: np.ndarray  #: (P, N) int8, ±1 (0 for a wheel that does not roll)
    still: np.ndarray  #: (P, N) bool
    disp: np.ndarray  #: (P, N+1) signed wheel arcs (m) and the yaw change (rad)
    dt_rest: np.ndarray  #: (P,) s, from rest
    dt_rest_stop: np.ndarray  #: (P,) s, from rest to rest
    # Transposed copies (wheels × manoeuvres) for the search's inner loop.
    angle_t: np.ndarray  #: (N, P), 0 where the wheel does not roll
    rolls_t: np.ndarray  #: (N, P) bool, the wheel rolls
    dflag_t: np.ndarray  #: (N, P) int8
    disp_t: np.ndarray  #: (N+1, P)

    @property
    def size(self) -> int:
        return int(self.zeta.shape[0])

    @classmethod
    def build(cls, vehicle: Vehicle, zeta: np.ndarray, reps: WheelReps | None = None) -> ManoeuvreSet:
        z = np.atleast_2d(np.asarray(zeta, dtype=float))
        reps = reps if reps is not None else wheel_reps(vehicle, z)
        lim = vehicle.steer_limits
        forced = bool(np.all((lim[:, 1] - lim[:, 0]) < math.pi - 1e-9))
        still = reps.arc < ZERO_ARC
        rep1 = reps.ok[..., 1] & ~reps.ok[..., 0] & ~still
        angle = np.where(rep1, reps.angle[..., 1], reps.angle[..., 0])
        dflag = np.where(still, 0, np.where(rep1, -1, 1)).astype(np.int8)
        disp = np.concatenate([reps.arc * np.where(rep1, -1.0, 1.0), z[:, 2:3]], axis=1)
        t_min = min_time(vehicle, z, reps.arc)
        accel = np.concatenate([np.full(vehicle.n_wheels, vehicle.max_wheel_accel), [vehicle.max_yaw_accel]])
        zero = np.zeros(vehicle.n_wheels + 1)
        return cls(
            zeta=z, reps=reps, t_min=t_min, forced=forced, rep1=rep1, angle=angle, dflag=dflag, still=still,
            disp=disp,
            dt_rest=min_duration(disp, zero, accel, t_min),
            dt_rest_stop=min_duration(disp, zero, accel, t_min, end_at_rest=True),
            angle_t=np.ascontiguousarray(np.where(still, 0.0, angle).T),
            rolls_t=np.ascontiguousarray(~still.T),
            dflag_t=np.ascontiguousarray(dflag.T),
            disp_t=np.ascontiguousarray(disp.T),
        )

    def take(self, rows: np.ndarray | slice) -> ManoeuvreSet:
        """The subset ``rows`` (for the goal connection, which times one edge at a time; a slice
        gives views instead of copies)."""
        return ManoeuvreSet(
            self.zeta[rows], self.reps.take(rows), self.t_min[rows], self.forced, self.rep1[rows],
            self.angle[rows], self.dflag[rows], self.still[rows], self.disp[rows], self.dt_rest[rows],
            self.dt_rest_stop[rows], self.angle_t[:, rows], self.rolls_t[:, rows], self.dflag_t[:, rows],
            self.disp_t[:, rows],
        )


# --------------------------------------------------------------------------- the primitive table


def icm_samples(n_eps: int, n_psi: int, eps0: float = 1e-5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The spherical ICM grid: (ε, ψ, ICM (x, y)) for i = 0..n_eps, j = 0..n_psi (ε outer, ψ inner)."""
    i = np.arange(n_eps + 1)
    j = np.arange(n_psi + 1)
    eps = (math.pi / (2 * n_eps) - eps0) * i + eps0
    psi = -math.pi + 2.0 * math.pi * j / n_psi
    e, p = np.meshgrid(eps, psi, indexing="ij")
    e, p = e.ravel(), p.ravel()
    r = np.tan(e)
    return e, p, np.column_stack([r * np.cos(p), r * np.sin(p)])


def icm_feasible(vehicle: Vehicle, icm: np.ndarray) -> np.ndarray:
    """(M,) True where every wheel can roll around the ICM within its limits (rotation sense irrelevant)."""
    c = np.atleast_2d(np.asarray(icm, dtype=float))
    zeta = icm_zeta(c, np.ones(len(c)))  # unit rotation: the wheel directions only depend on the ICM
    return wheel_reps(vehicle, zeta).feasible


def icm_or_translation_feasible(vehicle: Vehicle, icm: np.ndarray) -> np.ndarray:
    """(M,) :func:`icm_feasible`, except that an ICM farther than ``_TRANSLATION_R`` is judged as
    the exact translation :func:`build_table` turns it into (velocity ``(c_y, −c_x)``, no yaw).

    The two differ only for a nearly locked wheel: rear wheels locked at ±0.001° at x = −1.26 m
    would need 1.26 m / 1.4e4 m = 0.005° to roll about the last ε ring's ICMs, so the ring's
    straight-ahead samples were lost although driving straight is feasible.
    """
    c = np.atleast_2d(np.asarray(icm, dtype=float))
    zeta = icm_zeta(c, np.ones(len(c)))
    far = np.hypot(c[:, 0], c[:, 1]) > _TRANSLATION_R
    zeta[far, 2] = 0.0
    return wheel_reps(vehicle, zeta).feasible


def locked_axle_icms(vehicle: Vehicle, radii: np.ndarray) -> np.ndarray:
    """(K, 2) body-frame ICMs on the axle line of the vehicle's locked wheels (:data:`LOCKED_RANGE`),
    at signed distances ``±radii`` (m) from the line's point nearest the control centre, and that
    point itself; (0, 2) when no wheel is locked or the locked wheels' lines differ (their feasible
    ICMs are then at most one point, a rotation the grid samples as well as any).

    A locked wheel confines every feasible ICM to its axle line (the paper's bicycle case), which a
    spherical grid of ICMs hits only if the line is one of its rays (an axle through the control
    centre): without these samples a bicycle whose rear axle is not there could not turn.
    """
    lines = set()
    for w in vehicle.wheels:
        if w.steer_range >= LOCKED_RANGE:
            continue
        mid = 0.5 * (w.steer_min + w.steer_max)
        d = np.array([-math.sin(mid), math.cos(mid)])  # along the axle line
        foot = np.array([w.x, w.y]) - float(np.dot([w.x, w.y], d)) * d
        if d[1] < 0.0 or (d[1] == 0.0 and d[0] < 0.0):  # one orientation per line (mid and mid ± π)
            d = -d
        lines.add((round(float(foot[0]), 9), round(float(foot[1]), 9), round(float(d[0]), 9), round(float(d[1]), 9)))
    if len(lines) != 1:
        return np.zeros((0, 2))
    fx, fy, dx, dy = lines.pop()
    s = np.concatenate([[0.0], np.asarray(radii, dtype=float), -np.asarray(radii, dtype=float)])
    return np.column_stack([fx + s * dx, fy + s * dy])


@lru_cache(maxsize=64)
def axle_offset(vehicle: Vehicle) -> float:
    """m, body x of the axle line the locked wheels confine the ICMs to when it is perpendicular to
    the body x axis (rear wheels locked straight), else 0: where a car-like turn's ICMs lie."""
    line = locked_axle_icms(vehicle, np.array([1.0]))
    if len(line) and abs(line[1, 0] - line[0, 0]) < 1e-9:
        return float(line[0, 0])
    return 0.0


@dataclass(frozen=True)
class PrimitiveTable:
    """The search's manoeuvres, built once per (vehicle, sampling settings)."""

    zeta: np.ndarray  #: (P, 3) integrated body twist per primitive
    end: np.ndarray  #: (P, 3) relative end pose (dx, dy, dθ)
    eps: np.ndarray  #: (P,) spherical ICM coordinate ε (rad; π/2 ≈ translation)
    psi: np.ndarray  #: (P,) spherical ICM coordinate ψ (rad)
    reps: WheelReps  #: per-wheel representations
    t_min: np.ndarray  #: (P,) s, shortest time at the vehicle's speed limits
    moves: ManoeuvreSet  #: the state-independent part of every primitive's timing
    icm_total: int  #: ICM grid points sampled (including the ψ = ±π duplicate)
    icm_feasible: int  #: ICM grid points every wheel can roll around

    @property
    def size(self) -> int:
        return int(self.zeta.shape[0])


def build_table(
    vehicle: Vehicle,
    *,
    n_eps: int = 8,
    n_psi: int = 8,
    yaw_max: float = math.pi / 4,
    n_yaw: int = 8,
    max_arc: float = math.sqrt(2.0) / 2.0,
    dedup_tol: float = 0.1,
    eps0: float = 1e-5,
    axle_line: bool = True,
) -> PrimitiveTable:
    """Build the paper's primitive table for ``vehicle`` (see the module docstring for the steps).

    :param axle_line: for a vehicle with locked wheels, also sample their axle line
        (:func:`locked_axle_icms`, this project's addition: step 6 of the module docstring);
        False gives the authors' table.
    """
    eps, psi, icm = icm_samples(n_eps, n_psi, eps0)
    # The last ε ring is tested as the exact translations it becomes below.
    keep_icm = icm_or_translation_feasible(vehicle, icm)
    if vehicle.symmetric:
        keep_icm &= np.abs(icm[:, 0]) <= 1e-9 * np.maximum(1.0, np.abs(icm[:, 1]))
    icm_total = len(icm)
    # Locked wheels: the feasible ICMs are a line; sample it at the grid's finite radii (after the
    # grid, so a vehicle without locked wheels gets exactly the grid's table, and line points that
    # repeat a grid ray are dropped as duplicates).
    radii = np.tan(np.unique(eps[(eps > 2.0 * eps0) & (np.tan(eps) <= _TRANSLATION_R)]))
    line = locked_axle_icms(vehicle, radii) if axle_line else np.zeros((0, 2))
    if len(line):
        line_ok = icm_feasible(vehicle, line)
        icm = np.vstack([icm, line])
        eps = np.concatenate([eps, np.arctan(np.hypot(line[:, 0], line[:, 1]))])
        psi = np.concatenate([psi, np.arctan2(line[:, 1], line[:, 0])])
        keep_icm = np.concatenate([keep_icm, line_ok])
    yaws = np.linspace(-yaw_max, yaw_max, n_yaw)
    ends: list[np.ndarray] = []
    rows: list[tuple[float, float, np.ndarray, np.ndarray]] = []
    for k in np.flatnonzero(keep_icm):
        r = math.hypot(icm[k, 0], icm[k, 1])
        for w in yaws:
            dth = math.copysign(min(abs(w), max_arc / r), w) if r > 0.0 else w
            z = icm_zeta(icm[k], np.array(dth))
            end = se2_exp(z)
            if ends and np.any(np.all(np.abs(np.asarray(ends) - end) <= dedup_tol, axis=1)):
                continue
            ends.append(end)
            rows.append((eps[k], psi[k], z, end))
    zeta = np.array([row[2] for row in rows]).reshape(-1, 3)
    # Exact translations and rotations in place where the sampling meant them (ε ≈ π/2, ε ≈ 0):
    # no spurious 5e-5 rad yaw on a straight line, no 1e-5 m drift on a rotation.
    icm_r = np.array([math.tan(row[0]) for row in rows])
    # ε ≈ π/2 (the last ε sample, r = tan ε ≈ 1.4e4 m) means a translation.
    trans = (np.abs(zeta[:, 2]) < _TINY_YAW) | (icm_r > _TRANSLATION_R)
    if np.any(trans):
        zeta[trans, 2] = 0.0  # same initial velocity direction and length, no rotation
    spin = icm_r < _TINY_ICM
    zeta[spin, :2] = 0.0
    if vehicle.symmetric:
        zeta[:, 1] = 0.0
    reps = wheel_reps(vehicle, zeta)
    assert bool(np.all(reps.feasible)), "an ICM kept by icm_feasible must give feasible primitives"
    return PrimitiveTable(
        zeta=zeta,
        end=se2_exp(zeta),
        eps=np.array([row[0] for row in rows]),
        psi=np.array([row[1] for row in rows]),
        reps=reps,
        t_min=min_time(vehicle, zeta, reps.arc),
        moves=ManoeuvreSet.build(vehicle, zeta, reps),
        icm_total=icm_total,
        icm_feasible=int(keep_icm[:icm_total].sum()),
    )


def min_turn_radius(vehicle: Vehicle, r_max: float = 50.0) -> float:
    """Smallest ρ such that every ICM ``(0, ±ρ')`` with ρ' ≥ ρ is feasible (car-like turning).

    Used for the Dubins-style goal connections: arcs whose ICM lies on the body y axis keep the
    centre's velocity along the heading, which every layout (also S-AWS and the bicycle) can drive.
    A vehicle whose locked wheels confine the ICMs to an axle line ``x = x_a`` (:func:`axle_offset`)
    turns about ``(x_a, ±ρ')`` instead: ρ is then measured along that line.
    :returns: ρ in m, or ``inf`` if even ``r_max`` is infeasible.
    """
    rho = np.geomspace(1e-3, r_max, 2000)
    xa = np.full_like(rho, axle_offset(vehicle))
    c = np.concatenate([np.column_stack([xa, rho]), np.column_stack([xa, -rho])])
    ok = icm_feasible(vehicle, c)
    ok = ok[: len(rho)] & ok[len(rho):]
    if not ok[-1]:
        return math.inf
    bad = np.flatnonzero(~ok)
    return float(rho[bad[-1] + 1]) if bad.size else float(rho[0])


@lru_cache(maxsize=64)
def _wheel_constants(vehicle: Vehicle) -> tuple[tuple[tuple[float, ...], ...], bool]:
    rows = []
    for w in vehicle.wheels:
        if w.unlimited:
            continue
        rows.append((w.x, w.y, math.sin(w.steer_min), math.cos(w.steer_min), math.sin(w.steer_max),
                     math.cos(w.steer_max)))
    return tuple(rows), vehicle.symmetric


def segment_feasible(vehicle: Vehicle, zeta: tuple[float, float, float] | np.ndarray) -> bool:
    """Scalar twin of :func:`zeta_feasible` for one manoeuvre (same cross-product test, pure Python:
    the goal connection tests a handful of segments, where numpy's per-call cost dominates)."""
    wheels, symmetric = _wheel_constants(vehicle)
    zx, zy, zt = float(zeta[0]), float(zeta[1]), float(zeta[2])
    if symmetric and abs(zy) > 1e-9 * max(1.0, abs(zx), abs(zy), abs(zt)):
        return False
    for x, y, s_lo, c_lo, s_hi, c_hi in wheels:
        vx = zx - zt * y
        vy = zy + zt * x
        a2 = vx * vx + vy * vy
        if a2 < ZERO_ARC * ZERO_ARC:
            continue
        if (vx * s_lo - vy * c_lo) * (vx * s_hi - vy * c_hi) > _LIMIT_TOL * a2:
            return False
    return True


@lru_cache(maxsize=64)
def feasible_translation_boundaries(vehicle: Vehicle) -> tuple[float, ...]:
    """Body-frame translation directions (rad) on the boundary of the feasible set (and 0, π if
    feasible): the candidates where the least-rotation intermediate heading of a
    rotate-translate-rotate connection can lie."""
    out = []
    for a in translation_directions(vehicle):
        for nudge in (0.0, -1e-7, 1e-7):
            d = float(a) + nudge
            if segment_feasible(vehicle, (math.cos(d), math.sin(d), 0.0)):
                out.append(d)
                break
    return tuple(out)


@lru_cache(maxsize=64)
def translation_directions(vehicle: Vehicle) -> np.ndarray:
    """Body-frame directions (rad) that bound the feasible translation set: every wheel limit and its
    flip, plus 0 and π. A pure translation moves every wheel the same way, so the feasible set is an
    intersection of (double) sectors whose end points are among these angles."""
    lim = vehicle.steer_limits
    cands = np.concatenate([lim[:, 0], lim[:, 1], lim[:, 0] + math.pi, lim[:, 1] + math.pi, [0.0, math.pi]])
    return np.unique(np.round(wrap_angle(cands), 12))


# --------------------------------------------------------------------------- goal connections


@dataclass(frozen=True)
class Connection:
    """A candidate analytic connection to the goal: a sequence of constant-twist segments."""

    kind: str  #: "arc", "rtr" (rotate-translate-rotate, incl. its 1- and 2-segment cases), "dubins"
    segments: tuple[np.ndarray, ...]  #: integrated twists, each in the body frame at its own start


def ends_at(start: np.ndarray, segments: tuple[np.ndarray, ...] | list[np.ndarray], goal: np.ndarray,
            tol: float = 1e-6) -> bool:
    """True when driving ``segments`` from ``start`` ends on ``goal`` (position and heading, to ``tol``)."""
    # Scalar arithmetic (the formulas of se2_exp and compose): called for every candidate shot.
    x, y, th = (float(v) for v in start)
    for z in segments:
        zx, zy, dth = float(z[0]), float(z[1]), float(z[2])
        if abs(dth) < SMALL_ANGLE:
            sc, cc = 1.0 - dth * dth / 6.0, dth / 2.0
        else:
            half = math.sin(0.5 * dth)
            sc, cc = math.sin(dth) / dth, 2.0 * half * half / dth
        dx, dy = sc * zx - cc * zy, cc * zx + sc * zy
        c, s = math.cos(th), math.sin(th)
        x, y, th = x + c * dx - s * dy, y + s * dx + c * dy, th + dth
    gx, gy, gth = (float(v) for v in goal)
    return bool(math.hypot(gx - x, gy - y) <= tol and abs(wrap_scalar(gth - th)) <= tol)


def _nonzero(segments: list[np.ndarray]) -> list[np.ndarray]:
    return [z for z in segments if math.hypot(z[0], z[1]) > 1e-9 or abs(z[2]) > 1e-9]


def arc_connection(start: np.ndarray, goal: np.ndarray) -> Connection:
    """The single constant twist from ``start`` to ``goal`` (a rotation about their common ICM)."""
    return Connection("arc", (se2_log(relative(start, goal)),))


def _rtr_raw(vehicle: Vehicle, start: np.ndarray, goal: np.ndarray, keep: int = 2) -> list[Connection]:
    """Rotate in place, translate, rotate in place — with the intermediate heading chosen so the
    translation's body-frame direction is feasible, and as little rotation as possible.

    The optimum of ``|θm − θs| + |θg − θm|`` over the feasible θm is either the start or goal
    heading or a boundary of the feasible translation set (:func:`translation_directions`); the
    ``keep`` candidates with the least rotation whose translation is feasible are returned.
    """
    th_s = float(start[2])
    d_total = wrap_scalar(float(goal[2]) - th_s)
    dx, dy = float(goal[0] - start[0]), float(goal[1] - start[1])
    dist = math.hypot(dx, dy)
    if dist < 1e-9:
        return [Connection("rtr", (np.array([0.0, 0.0, d_total]),))]
    phi = math.atan2(dy, dx)
    cands = []
    for th_m in (th_s, th_s + d_total):
        a = phi - th_m
        if segment_feasible(vehicle, (math.cos(a), math.sin(a), 0.0)):
            cands.append(th_m)
    cands += [phi - a for a in feasible_translation_boundaries(vehicle)]
    scored = []
    for th_m in cands:
        r1 = wrap_scalar(th_m - th_s)
        th_m = th_s + r1
        r2 = wrap_scalar(th_s + d_total - th_m)
        scored.append((abs(r1) + abs(r2), r1, th_m, r2))
    scored.sort(key=lambda t: t[0])
    out: list[Connection] = []
    seen: list[float] = []
    for _, r1, th_m, r2 in scored:
        if any(abs(wrap_scalar(th_m - o)) < 1e-6 for o in seen):
            continue
        seen.append(th_m)
        alpha = phi - th_m
        trans = np.array([dist * math.cos(alpha), dist * math.sin(alpha), 0.0])
        if not segment_feasible(vehicle, trans):
            continue
        out.append(Connection("rtr", tuple(_nonzero([np.array([0.0, 0.0, r1]), trans, np.array([0.0, 0.0, r2])]))))
        if len(out) >= keep:
            break
    return out


def _dubins_forward(p: np.ndarray, g: np.ndarray, rho: float) -> list[list[np.ndarray]]:
    """The four CSC Dubins words (LSL, RSR, LSR, RSL) from p to g, driven forward."""
    two_pi = 2.0 * math.pi

    def m(a: float) -> float:
        a = a % two_pi
        return 0.0 if a > two_pi - 1e-9 else a

    x, y, th = (float(v) for v in p)
    gx, gy, gth = (float(v) for v in g)
    st, ct, sg, cg = math.sin(th), math.cos(th), math.sin(gth), math.cos(gth)
    cl1 = (x - rho * st, y + rho * ct)
    cr1 = (x + rho * st, y - rho * ct)
    cl2 = (gx - rho * sg, gy + rho * cg)
    cr2 = (gx + rho * sg, gy - rho * cg)
    words = []

    def seg_l(a: float) -> np.ndarray:
        return np.array([rho * a, 0.0, a])

    def seg_r(a: float) -> np.ndarray:
        return np.array([rho * a, 0.0, -a])

    def seg_s(s: float) -> np.ndarray:
        return np.array([s, 0.0, 0.0])

    # LSL and RSR: outer tangents.
    vx, vy = cl2[0] - cl1[0], cl2[1] - cl1[1]
    beta = math.atan2(vy, vx)
    words.append([seg_l(m(beta - th)), seg_s(math.hypot(vx, vy)), seg_l(m(gth - beta))])
    vx, vy = cr2[0] - cr1[0], cr2[1] - cr1[1]
    beta = math.atan2(vy, vx)
    words.append([seg_r(m(th - beta)), seg_s(math.hypot(vx, vy)), seg_r(m(beta - gth))])
    # LSR and RSL: inner tangents, only when the circles are apart.
    vx, vy = cr2[0] - cl1[0], cr2[1] - cl1[1]
    d = math.hypot(vx, vy)
    if d >= 2.0 * rho:
        s = math.sqrt(max(d * d - 4.0 * rho * rho, 0.0))
        beta = math.atan2(vy, vx) + math.atan2(2.0 * rho, s)
        words.append([seg_l(m(beta - th)), seg_s(s), seg_r(m(beta - gth))])
    vx, vy = cl2[0] - cr1[0], cl2[1] - cr1[1]
    d = math.hypot(vx, vy)
    if d >= 2.0 * rho:
        s = math.sqrt(max(d * d - 4.0 * rho * rho, 0.0))
        beta = math.atan2(vy, vx) - math.atan2(2.0 * rho, s)
        words.append([seg_r(m(th - beta)), seg_s(s), seg_l(m(gth - beta))])
    return words


def _axle_point(pose: np.ndarray, xa: float) -> np.ndarray:
    """The pose of the body point ``(xa, 0)`` (same heading)."""
    c, s = math.cos(float(pose[2])), math.sin(float(pose[2]))
    return np.array([float(pose[0]) + xa * c, float(pose[1]) + xa * s, float(pose[2])])


def _dubins_raw(start: np.ndarray, goal: np.ndarray, rho: float, xa: float = 0.0) -> list[Connection]:
    """CSC connections with turning radius ``rho``, all forward or all backward (unchecked for the
    wheels). They need only ICMs on the body y axis, so they exist for car-like layouts (S-AWS, the
    bicycle) that can neither crab nor rotate in place.

    ``xa`` ≠ 0 (m): the ICMs lie on the line ``x = xa`` instead (a bicycle whose locked rear axle
    is not at the control centre): the words are those of the axle point ``(xa, 0)``, whose
    velocity is along the heading, and each segment's twist is moved to the control centre,
    ``ζ_y ← ζ_y − ζ_θ·xa``."""
    if not math.isfinite(rho):
        return []
    p = np.asarray(start, dtype=float)
    g = np.asarray(goal, dtype=float)
    if xa != 0.0:
        out_a = []
        for conn in _dubins_raw(_axle_point(p, xa), _axle_point(g, xa), rho):
            out_a.append(Connection("dubins", tuple(np.array([z[0], z[1] - z[2] * xa, z[2]]) for z in conn.segments)))
        return out_a
    out = []
    for w in _dubins_forward(p, g, rho):
        segs = _nonzero(w)
        if segs:
            out.append(Connection("dubins", tuple(segs)))
    # Backward words: the forward words of the pose pair turned by π, driven in reverse.
    for w in _dubins_forward(np.array([p[0], p[1], p[2] + math.pi]), np.array([g[0], g[1], g[2] + math.pi]), rho):
        segs = _nonzero([np.array([-z[0], 0.0, z[2]]) for z in w])
        if segs:
            out.append(Connection("dubins", tuple(segs)))
    return out


def _feasible(vehicle: Vehicle, cands: list[Connection]) -> list[Connection]:
    """Keep the candidates whose every segment is within the wheels' limits."""
    return [c for c in cands if all(segment_feasible(vehicle, z) for z in c.segments)]


def connections(vehicle: Vehicle, start: np.ndarray, goal: np.ndarray, rho: float) -> list[Connection]:
    """Every feasible analytic connection from ``start`` to ``goal`` (unordered): the single arc, the
    two best rotate-translate-rotate variants and the Dubins CSC words (forward and backward).

    Every segment is within the wheels' limits; that it ends on the goal is guaranteed by
    construction and checked by :func:`ends_at` before the search uses one. Collision is the
    caller's business.
    """
    rtr = _feasible(vehicle, _rtr_raw(vehicle, start, goal, 2))
    dubins = _dubins_raw(start, goal, rho, axle_offset(vehicle))
    return _feasible(vehicle, [arc_connection(start, goal), *dubins]) + rtr


def estimate_time(vehicle: Vehicle, conn: Connection) -> float:
    """s, a cheap ranking of a connection: each segment at the speed limits, plus a stop wherever the
    motion reverses or switches between rotating in place and translating."""
    v, w = vehicle.max_wheel_speed, vehicle.max_yaw_rate
    est, prev = 0.0, None
    t_stop = 2.0 * v / vehicle.max_wheel_accel
    for z in conn.segments:
        est += max(math.hypot(z[0], z[1]) / v, abs(z[2]) / w)
        kind = ("spin" if math.hypot(z[0], z[1]) < 1e-9 else ("fwd" if z[0] >= 0.0 else "back"))
        if prev is not None and kind != prev:
            est += t_stop
        prev = kind
    return est
