"""The per-interval model of the C-AWS trajectory NLP (the paper's "Trajectory Optimization"): the
stage function — one interval's dynamics, constraint rows and cost — in CasADi SX.

:mod:`planner.ocp` assembles the NLP of any horizon from this one function (and its derivatives);
the numbers a problem feeds it are stage parameters whose layout (``P_*``) is defined here too.

Formulation (H intervals, knots 0..H; world frame, SI units)
--------------------------------------------------------------

*Variables.* Per knot the paper's state ``x = [x, y, θ, ẋ, ẏ, θ̇]`` plus a 4-element dwell memory
``m = [ẍ', ÿ', θ̈', τ]``; per interval the control ``u = [ẍ, ÿ, θ̈]`` and its length ``dt`` (a decision
variable, paper's G_t; it is the 4th control of the stage, as fatrop's stage structure needs).

*G_c.* ``x_{k+1} = RK4(x_k, u_k, dt_k)``. For this double integrator with piecewise-constant input
RK4 is exact (the motion is a quadratic in time), which the verifier exploits independently.

*Samples.* Every interval is checked inside its own stage (stage-local for fatrop) at its start
(knot k), middle, end (knot k+1 via RK4) and a late sample at ``λ·dt`` (λ = 0.9 where the interval
ends at rest — a wheel's heading can swing there while the body comes to a stop — else 0.75).
Rows that would merely repeat the next knot's (limits at the end) use the late sample instead:
duplicated rows make the constraint Jacobian rank deficient.

*Wheels* use the body-frame contact velocity of :func:`bridge.model.kinematics.wheel_velocity` on
``R(−θ)·(ẋ, ẏ), θ̇`` — the one vehicle model shared with the VCU and the verifier — and its
contact acceleration :func:`bridge.model.kinematics.contact_acceleration` (eq. 7). Four kinds:

- limited (range < π): paper G_δlim, ``limit_product(h, lo, hi)/sin(hi − lo) + δ·|h|² ≤ 0`` at the
  start, middle and λ samples. The scaling makes the row read ≈ −|h|²·(angle inside the limit) near
  either limit for any range; the steering margin δ is a parameter, so retries need no rebuild. A
  half-plane row ``D·(h·u_mid) ≥ 0`` ties the search's direction flag D_w to the in-range heading.
- fixed (range < :attr:`ModelOptions.fixed_steer_range`, e.g. a bicycle's ±0.001° rear wheel):
  rolling along the range middle, an equality at the knot (the product would be a cone of 3·10⁻⁵ rad
  that interior-point solvers crawl along) plus slip cones ``|h×u| ≤ σ·|h·u|`` at the quarter,
  middle and λ samples. Wheels giving identical equalities (both rear wheels) contribute them
  once; the cones stay per wheel (the same lateral velocity is a larger angle at the slower one).
- unlimited (range ≥ 2π, OMNI): no limit rows; rate and dwell rows on rolling lines (the flip is free).
- half_turn (π ≤ range < 2π, e.g. ±90°): every line is reachable, so no limit rows, but the servo
  stops at its limits: a line crossing a limit while rolling would swing the wheel ~180°. Rate,
  dwell and half-plane rows as for a limited wheel (signed headings, the search's D_w; the limit
  product would divide by sin(hi − lo) = 0 at exactly ±90°).

*G_δ̇lim* (paper, vector angle) between consecutive samples: ``D·D'·(a·b) ≥ cos(ω·dt/2)·S(|a|²|b|²)``
with the smooth product norm ``S(q) = sqrt(q + ε⁴) − ε²`` — C^∞, equal to |a||b| up to ε², exactly 0
when a or b vanishes: vacuous at zero speed (a stopped wheel has no heading), never 0/0 or NaN (the
authors' ``D = v_x/|v_x|`` was). D·D' = D_k·D_{k+1} on the second half of an interval (a reversal
through zero speed). Unlimited wheels take the nearer rolling direction, so for them only the
angle between rolling *lines* counts: ``(a·b)² ≥ cos²(·)·|a|²|b|²`` (polynomial, flip-free).
The vector angle bounds the change between samples but not its distribution — at low speed a
small change of acceleration direction swings the heading fast — so the instantaneous rate
``|h × ḣ| ≤ ω·|h|²`` is bounded at all four samples too (polynomial, exact at the sample).

*Zero speed.* At a knot where the body is at rest (phase keyframe G_M, start from rest, goal) a
wheel's heading is the direction of its acceleration (``v ≈ v̇·(t − t_k)``): the sample vectors
there are ``h = v ± κ·v̇`` (``ḣ = v̇ ± κ·v̈``) with κ = 1 s at such knots only (a parameter), so the
limit and rate rows act on the heading the wheel really leaves or stops with. Re-steering *while
stopped* takes time too: a dwell interval (both ends at rest) carries the last moving control and
the time spent at rest in the memory ``m``, and the interval that moves again requires
``angle(D_in·h_stop, D_out·h_go) ≤ ω·max(τ − τ_settle, 0)`` — stage-local, so fatrop keeps its
structure. τ_settle (:attr:`ModelOptions.dwell_settle_s`) is the time real drives take to stop
rolling before a wheel may turn without scrubbing.

*Limits.* Wheel speed ``|v_w|² ≤ v_max²`` (start, middle); contact acceleration, paper eq. 7 with
the centripetal term, ``|a + θ̈·K(θ)w − θ̇²·R(θ)w|² ≤ a_max²`` at start, middle and end (all with
u_k); yaw rate and yaw acceleration as bounds (exact: θ̇ is affine between knots, θ̈ constant).
S-AWS (symmetric): zero lateral velocity of the centre at the knot (κ-shifted: "no lateral
acceleration" at rest) plus the slip cones. Margins on all limits are bounds or parameters.

*Obstacles.* The footprint hull's vertices at the start, middle and end of interval k stay in its
oriented box B_k (:mod:`planner.corridor`): rows linear in the vertex positions, box edges as bounds.

*Objective.* ``Σ (uᵀAu + w_t)·dt + Σ (w_p·|p − p_ref|² + w_θ·(θ − θ_ref)²)`` — control effort,
time, and the paper's task term (L2 distance to the search path's poses).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from bridge.model.kinematics import contact_acceleration, limit_product, wheel_velocity
from bridge.model.vehicle import Vehicle

NX = 6  #: physical state [x, y, θ, ẋ, ẏ, θ̇]
NM = 4  #: dwell memory [ẍ', ÿ', θ̈', τ]
NS = NX + NM  #: stage state
NU = 4  #: stage control [ẍ, ÿ, θ̈, dt]


@dataclass(frozen=True)
class ModelOptions:
    """The structural and weighting knobs of the NLP (hashable: part of the cache key)."""

    w_acc: float = 0.2  #: A for ẍ, ÿ ((m/s²)⁻² per s)
    w_yaw_acc: float = 0.5  #: A for θ̈ ((rad/s²)⁻² per s)
    w_time: float = 0.3  #: weight of the total time (per s)
    w_pos: float = 0.5  #: task term: squared position distance to the search path (per m², per knot)
    w_yaw: float = 0.5  #: task term: squared yaw distance to the search path (per rad², per knot)
    rate_smoothing: float = 1e-4  #: ε of S(q) = sqrt(q + ε⁴) − ε², m/s (see module docstring)
    keyframe_kappa: float = 1.0  #: κ, s: weight of v̇ in the heading vector at knots at rest
    #: rad: a wheel whose steering range is narrower than this (e.g. a bicycle's locked rear wheel,
    #: ±0.001°) rolls along the middle of its range: an equality instead of a degenerate cone
    fixed_steer_range: float = 1e-3
    #: rad: between knots a fixed wheel (and an S-AWS centre) may slip sideways by at most this
    #: angle at the interval midpoint — the paper's world-frame double integrator cannot roll
    #: exactly between knots, and an equality there would over-constrain each interval's control
    #: (the verifier allows 1e-2; a tighter cone made S-AWS car-park problems locally infeasible)
    slip: float = 8e-3
    obstacles: bool = False  #: build the corridor rows
    dwell: bool = False  #: build the dwell memory coupling (only needed with phase keyframes)
    #: s: at a stop the wheels start re-steering only this long after the body reached rest — the
    #: drives lag their commands and the VCU turns a wheel only once every wheel has stopped
    #: rolling (turning a rolling wheel scrubs it). The dwell budget is ω·max(τ − this, 0); the
    #: value covers the lag measured in lockstep with the sim's drive model.
    dwell_settle_s: float = 0.7



# --------------------------------------------------------------------------- model pieces


def _rk4(s: Any, u: Any, h: Any) -> Any:
    """One RK4 step of ``d/dt [p, θ, v, θ̇] = [v, θ̇, u]`` (exact for this double integrator)."""

    def f(z: Any) -> Any:
        return ca.vertcat(z[3], z[4], z[5], u[0], u[1], u[2])

    k1 = f(s)
    k2 = f(s + 0.5 * h * k1)
    k3 = f(s + 0.5 * h * k2)
    k4 = f(s + h * k3)
    return s + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def _body(s: Any, u: Any) -> tuple[Any, Any, Any, Any, Any, Any]:
    """Body-frame velocity (vx, vy, ω) and the body-frame components of the world acceleration."""
    c, sn = ca.cos(s[2]), ca.sin(s[2])
    vx = c * s[3] + sn * s[4]
    vy = -sn * s[3] + c * s[4]
    ax = c * u[0] + sn * u[1]
    ay = -sn * u[0] + c * u[1]
    return vx, vy, s[5], ax, ay, u[2]


def _smooth_prod(a2: Any, b2: Any, eps: float) -> Any:
    """S(|a|²|b|²) = sqrt(|a|²|b|² + ε⁴) − ε²: a C^∞ stand-in for |a||b|, exactly 0 at zero speed."""
    e2 = eps * eps
    return ca.sqrt(a2 * b2 + e2 * e2) - e2


# --------------------------------------------------------------------------- parameters

# Stage parameter layout (per interval k).
P_REF = slice(0, 3)  # reference pose at knot k
P_KS = 3  # κ at the start of the interval (knot k at rest), s
P_KE = 4  # κ at the end of the interval (knot k+1 at rest), s
P_Z = 5  # 1: interval k is a dwell (memory holds), 0: memory takes u_k
P_BOX = slice(6, 8)  # corridor box orientation (cos φ, sin φ)
P_LAM = 8  # λ: where in the interval the late sample lies (0.9 if it ends at rest, else 0.75)
P_RESUME = 9  # 1: interval k resumes motion after a dwell (the dwell coupling row is active)
P_FIXED = 10  # number of wheel-independent stage parameters; then per wheel: d_k, d_in, d_k·d_k+1


def n_stage_params(n_wheels: int) -> int:
    return P_FIXED + 3 * n_wheels


def n_global_params(n_wheels: int) -> int:
    # per wheel: the steering margin δ (rad); then the steering-rate limit ω used in the rows
    return n_wheels + 1



# --------------------------------------------------------------------------- stage function


def wheel_kinds(vehicle: Vehicle, opts: ModelOptions) -> list[str]:
    """Per wheel: "unlimited" (range ≥ 2π: no limit rows, rolling lines), "half_turn" (π ≤ range
    < 2π: every line reachable, but a flip only at rest), "fixed" (range below
    :attr:`ModelOptions.fixed_steer_range`: rolls along its middle) or "limited"."""
    out = []
    for w in vehicle.wheels:
        if w.continuous:
            out.append("unlimited")
        elif w.unlimited:
            out.append("half_turn")
        elif w.steer_range < opts.fixed_steer_range:
            out.append("fixed")
        else:
            out.append("limited")
    return out


def footprint_hull(vehicle: Vehicle) -> np.ndarray:
    """Convex hull of the footprint (body frame), (V, 2): a convex box contains the polygon iff it
    contains these vertices (the corridor rows here and :mod:`planner.corridor` use them)."""
    from shapely.geometry import MultiPoint

    hull = MultiPoint([tuple(p) for p in vehicle.footprint]).convex_hull
    return np.asarray(hull.exterior.coords)[:-1]


#: Row groups of a stage, in stage order (empty groups are dropped).
ROW_GROUPS = ("speed", "accel", "rate", "rate_i", "limit", "fixed", "slip", "half", "dwell", "lateral", "corridor")


@dataclass
class _Stage:
    """The symbols of one interval and the motion samples derived from them."""

    xs: Any  #: stage state (NS)
    us: Any  #: stage control (NU)
    ps: Any  #: stage parameters
    pg: Any  #: global parameters
    samples: dict[str, Any]  #: "s" start, "m" middle, "e" end, "l" late (λ·dt) states
    body: dict[str, tuple[Any, Any, Any, Any, Any, Any]]  #: per sample: vx, vy, ω, ax, ay, α (body frame)
    x_next: Any
    #: 1 where the interval ends at rest (the stop heading), else 0 (the late sample); set by
    #: :func:`_heading_vectors`
    rho: Any
    c_rate: Any  #: cos(ω·dt/2)

    @property
    def s0(self) -> Any:
        return self.xs[:NX]

    @property
    def mem(self) -> Any:
        return self.xs[NX:]


def _stage_symbols(n: int, opts: ModelOptions) -> _Stage:
    """Symbols, the RK4 samples and their body-frame velocities and accelerations."""
    xs = ca.SX.sym("x", NS)
    us = ca.SX.sym("u", NU)
    ps = ca.SX.sym("p", n_stage_params(n))
    pg = ca.SX.sym("pg", n_global_params(n))
    s0, mem, acc, dt = xs[:NX], xs[NX:], us[:3], us[3]
    z, lam = ps[P_Z], ps[P_LAM]
    s_mid = _rk4(s0, acc, 0.5 * dt)
    s_end = _rk4(s0, acc, dt)
    s_lam = _rk4(s0, acc, lam * dt)
    x_next = ca.vertcat(s_end, z * mem[:3] + (1.0 - z) * acc, z * (mem[3] + dt))
    samples = {"s": s0, "m": s_mid, "e": s_end, "l": s_lam}
    body = {k: _body(v, acc) for k, v in samples.items()}
    return _Stage(xs, us, ps, pg, samples, body, x_next, None, ca.cos(pg[n] * 0.5 * dt))


_Headings = dict[str, tuple[Any, Any]]  #: per sample: (heading vector h, its rate ḣ)


def _heading_vectors(
    st: _Stage, wx: float, wy: float, opts: ModelOptions
) -> tuple[_Headings, dict[str, Any], dict[str, Any]]:
    """Per sample the wheel's heading vector and its rate ``(h, ḣ)``, its contact velocity and its
    inertial contact acceleration (eq. 7), all body frame. Where the body is at rest the velocity
    is shifted by κ·v̇ (κ = 0 elsewhere), so the heading is the one the wheel leaves or stops with."""
    vel, vd1, vd2, acw = {}, {}, {}, {}
    for key, (vx, vy, om, ax, ay, al) in st.body.items():
        vel[key] = ca.vertcat(*wheel_velocity(vx, vy, om, wx, wy))
        # 1st and 2nd time derivative of the body-frame contact velocity (the frame turns with
        # ω; the world acceleration and θ̈ are constant over the interval).
        vd1[key] = ca.vertcat(*wheel_velocity(ax + om * vy, ay - om * vx, al, wx, wy))
        vd2[key] = ca.vertcat(
            *wheel_velocity(2 * om * ay + al * vy - om * om * vx, -2 * om * ax - al * vx - om * om * vy, 0, wx, wy)
        )
        acw[key] = ca.vertcat(*contact_acceleration(ax, ay, al, om, wx, wy))
    kap_s, kap_e = st.ps[P_KS], st.ps[P_KE]
    rho = st.ps[P_KE] / opts.keyframe_kappa
    st.rho = rho  # (built per wheel; the S-AWS rows use the last one)
    h = {
        "s": (vel["s"] + kap_s * vd1["s"], vd1["s"] + kap_s * vd2["s"]),
        "m": (vel["m"], vd1["m"]),
        "e": (vel["e"] - kap_e * vd1["e"], vd1["e"] - kap_e * vd2["e"]),
        "l": (vel["l"], vd1["l"]),
    }
    # The heading the wheel stops with (end of an interval ending at rest) or, elsewhere, the
    # λ sample: a parametric choice, so the limit rows never duplicate the next knot's.
    h["x"] = (rho * h["e"][0] + (1.0 - rho) * h["l"][0], rho * h["e"][1] + (1.0 - rho) * h["l"][1])
    return h, vel, acw


def _rate_rows(
    st: _Stage, h: _Headings, a2: tuple[Any, Any, Any], kind: str, dd: Any, eps: float
) -> tuple[list[Any], list[Any]]:
    """(vector-angle rows between consecutive samples, instantaneous-rate rows at every sample);
    ``a2`` holds |h|² at the start, middle and end."""
    hs, hm, he = h["s"][0], h["m"][0], h["e"][0]
    a2s, a2m, a2e = a2
    c_rate = st.c_rate
    # Paper G_δ̇lim between consecutive samples. The flag is constant from the start to the
    # middle; the second half may contain a reversal through zero speed (D_k·D_{k+1} = −1:
    # the wheel keeps its line and rolls the other way), which only an unlimited wheel can do
    # while the body moves (a limited wheel's flip becomes a dwell in planner.problem).
    if kind == "unlimited":
        # An unlimited wheel takes whichever rolling direction is nearer (the flip is free),
        # so only the angle between the rolling *lines* counts: (a·b)² ≥ cos²(ω·dt/2)·|a|²|b|²,
        # a polynomial, exact and vacuous at zero speed; the search's D_w plays no role.
        rate = [
            ca.dot(hs, hm) ** 2 - c_rate**2 * a2s * a2m,
            ca.dot(hm, he) ** 2 - c_rate**2 * a2m * a2e,
        ]
    else:
        rate = [
            ca.dot(hs, hm) - c_rate * _smooth_prod(a2s, a2m, eps),
            dd * ca.dot(hm, he) - c_rate * _smooth_prod(a2m, a2e, eps),
        ]
    # Instantaneous heading rate, |h × ḣ| ≤ ω·|h|² (two rows per sample, also at the late
    # sample): polynomial, exact at the sample. The vector-angle rows bound the heading change
    # between samples but not how it is distributed: at low speed a small change of acceleration
    # direction swings the heading fast. At a rest knot h = κ·v̇ and the row bounds the rate the
    # wheel leaves with.
    omega = st.pg[st.pg.numel() - 1]
    rate_i = []
    for key in ("s", "m", "l", "e"):
        v, vd = h[key]
        cr = v[0] * vd[1] - v[1] * vd[0]
        q = omega * ca.sumsqr(v)
        rate_i += [q - cr, q + cr]
    return rate, rate_i


def _limit_rows(h: _Headings, lo: float, hi: float, margin: Any) -> list[Any]:
    """Paper G_δlim at the start, middle and λ samples, scaled so that near either limit the row
    reads ≈ −|h|²·(angle inside the limit); adding δ·|h|² (δ = steering margin, a parameter) then
    keeps the heading δ inside."""
    scale = 1.0 / math.sin(hi - lo)
    rows = []
    for key in ("s", "m", "x"):
        hv = h[key][0]
        rows.append(scale * limit_product(hv[0], hv[1], lo, hi) + margin * ca.sumsqr(hv))
    return rows


def _quarter_velocity(st: _Stage, wx: float, wy: float) -> Any:
    """Body-frame contact velocity of the wheel at ``(wx, wy)`` a quarter into the interval."""
    s_q = _rk4(st.s0, st.us[:3], 0.25 * st.us[3])
    vx, vy, om, _, _, _ = _body(s_q, st.us[:3])
    return ca.vertcat(*wheel_velocity(vx, vy, om, wx, wy))


def _fixed_rows(h: _Headings, um: Any, opts: ModelOptions, h_quarter: Any) -> tuple[list[Any], list[Any]]:
    """(rolling equality at the knot, slip cones at the quarter, middle and λ samples) of a fixed
    wheel that rolls along the range middle ``um``. The quarter sample: between the equality at
    the knot and the middle the slip angle bulges (measured: up to 0.0146 rad between samples
    that both hold 0.008 on intervals turning ~0.5 rad, against the verifier's 0.01)."""
    eps = opts.rate_smoothing
    # At the knot only: a second sample in the same interval constrains the same (lateral)
    # component of the same control again, nearly linearly dependent — the multipliers explode
    # and IPOPT/fatrop crawl. Between knots the world-frame double integrator deviates by
    # O(|v|·Δθ²) (see the verifier's interpolation tolerance).
    hv = h["s"][0]
    fixed = [hv[0] * um[1] - hv[1] * um[0]]
    # ... and slip cones |h × u_mid| ≤ σ·|h·u_mid| (smooth |·|) at a quarter, the midpoint and λ·dt
    # (the heading the wheel stops with, where the interval ends at rest).
    slip = []
    for hv in (h_quarter, h["m"][0], h["x"][0]):
        cr = hv[0] * um[1] - hv[1] * um[0]
        along = ca.sqrt(ca.dot(hv, um) ** 2 + eps * eps)
        slip += [opts.slip * along - cr, opts.slip * along + cr]
    return fixed, slip


def _dwell_row(
    st: _Stage, hs: Any, a2s: Any, kind: str, d_k: Any, d_in: Any, wx: float, wy: float, opts: ModelOptions
) -> Any:
    """The dwell coupling: the heading the wheel had when it stopped (−v̇ of the remembered
    control, body at rest) against the heading it starts with now, budget ω·τ (τ = dwell time so
    far). Where no dwell ends (resume = 0) the row is the constant 1 ≥ 0."""
    s0, mem = st.s0, st.mem
    eps = opts.rate_smoothing
    omega = st.pg[st.pg.numel() - 1]
    resume = st.ps[P_RESUME]
    c, sn = ca.cos(s0[2]), ca.sin(s0[2])
    axm = c * mem[0] + sn * mem[1]
    aym = -sn * mem[0] + c * mem[1]
    h_stop = -opts.keyframe_kappa * ca.vertcat(*wheel_velocity(axm, aym, mem[2], wx, wy))
    c_dw = ca.cos(omega * ca.fmax(mem[3] - opts.dwell_settle_s, 0.0))
    if kind == "unlimited":  # lines: a quarter turn at most; fmax keeps it C¹
        c_dw = ca.fmax(c_dw, 0.0)
        coupling = ca.dot(h_stop, hs) ** 2 - c_dw**2 * ca.sumsqr(h_stop) * a2s
    else:
        coupling = d_in * d_k * ca.dot(h_stop, hs) - c_dw * _smooth_prod(ca.sumsqr(h_stop), a2s, eps)
    return resume * coupling + (1.0 - resume)


def _wheel_rows(
    st: _Stage, vehicle: Vehicle, i: int, kind: str, opts: ModelOptions, rows: dict[str, list[Any]],
    seen_fixed: set[tuple[float, float]],
) -> None:
    """Append wheel ``i``'s rows to ``rows`` (speed, acceleration, rates, limit or fixed rolling,
    the direction half plane and the dwell coupling)."""
    n = vehicle.n_wheels
    wx, wy = float(vehicle.positions[i, 0]), float(vehicle.positions[i, 1])
    lo, hi = float(vehicle.steer_limits[i, 0]), float(vehicle.steer_limits[i, 1])
    d_k = st.ps[P_FIXED + i]
    d_in = st.ps[P_FIXED + n + i]
    dd = st.ps[P_FIXED + 2 * n + i]  # D_k·D_{k+1}: −1 where the wheel reverses at knot k+1
    h, vel, acw = _heading_vectors(st, wx, wy, opts)
    rows["speed"] += [ca.sumsqr(vel["s"]), ca.sumsqr(vel["m"])]
    rows["accel"] += [ca.sumsqr(acw["s"]), ca.sumsqr(acw["m"]), ca.sumsqr(acw["e"])]
    # |h|² at the start, middle and end: one expression each, shared by the rows below
    a2 = (ca.sumsqr(h["s"][0]), ca.sumsqr(h["m"][0]), ca.sumsqr(h["e"][0]))
    rate, rate_i = _rate_rows(st, h, a2, kind, dd, opts.rate_smoothing)
    rows["rate"] += rate
    rows["rate_i"] += rate_i
    mid = 0.5 * float(vehicle.steer_limits[i, 0] + vehicle.steer_limits[i, 1])
    um = ca.DM([math.cos(mid), math.sin(mid)])
    if kind == "limited":
        rows["limit"] += _limit_rows(h, lo, hi, st.pg[i])
    elif kind == "fixed":
        # Wheels that give the same row (the two rear wheels of a bicycle) contribute it once:
        # duplicated equalities would make the constraint Jacobian rank deficient.
        # The slip cones are not shared: the same lateral velocity is a larger slip angle at the
        # slower wheel (the inner rear wheel of a turn), so every fixed wheel keeps its own.
        dup = (round(mid, 12), round(wx * math.cos(mid) + wy * math.sin(mid), 9))
        fixed, slip = _fixed_rows(h, um, opts, _quarter_velocity(st, wx, wy))
        if dup not in seen_fixed:
            seen_fixed.add(dup)
            rows["fixed"] += fixed
        rows["slip"] += slip
    if kind != "unlimited":
        # Half plane of the range middle, signed by the direction flag: makes D·h the in-range
        # heading (needed where the dwell coupling compares headings across a stop; elsewhere
        # strictly satisfied, since |heading − middle| ≤ half range < 90°).
        rows["half"] += [d_k * ca.dot(h["s"][0], um), d_k * ca.dot(h["x"][0], um)]
    if opts.dwell:
        rows["dwell"].append(_dwell_row(st, h["s"][0], a2[0], kind, d_k, d_in, wx, wy, opts))


def _symmetric_rows(st: _Stage, opts: ModelOptions) -> tuple[list[Any], list[Any]]:
    """S-AWS: (zero lateral velocity of the control centre at the knot, slip cones at the middle
    and λ samples). κ-shifted like the headings: at a knot at rest the row says "no lateral
    acceleration" instead of being an identically zero equality (a rank-deficient Jacobian)."""
    eps = opts.rate_smoothing
    kap_s, kap_e, rho, body = st.ps[P_KS], st.ps[P_KE], st.rho, st.body
    vx_s, vy_s, om_s, _, ay_s, _ = body["s"]
    lateral = [vy_s + kap_s * (ay_s - om_s * vx_s)]
    vx_e, vy_e, om_e, ax_e, ay_e, _ = body["e"]
    stop = (vx_e - kap_e * (ax_e + om_e * vy_e), vy_e - kap_e * (ay_e - om_e * vx_e))
    vx_l, vy_l = body["l"][0], body["l"][1]
    slip = []
    for lon, lat in (
        (body["m"][0], body["m"][1]),
        (rho * stop[0] + (1.0 - rho) * vx_l, rho * stop[1] + (1.0 - rho) * vy_l),
    ):
        along = ca.sqrt(lon * lon + eps * eps)
        slip += [opts.slip * along - lat, opts.slip * along + lat]
    return lateral, slip


def _corridor_rows(st: _Stage, vehicle: Vehicle) -> list[Any]:
    """The footprint hull's vertices at the start, middle and end, in the box frame (cos φ, sin φ)."""
    cphi, sphi = st.ps[P_BOX.start], st.ps[P_BOX.start + 1]
    rows = []
    for key in ("s", "m", "e"):
        sv = st.samples[key]
        c, sn = ca.cos(sv[2]), ca.sin(sv[2])
        for vx_, vy_ in footprint_hull(vehicle):
            px = sv[0] + c * vx_ - sn * vy_
            py = sv[1] + sn * vx_ + c * vy_
            rows += [cphi * px + sphi * py, -sphi * px + cphi * py]
    return rows


def _stage_cost(st: _Stage, opts: ModelOptions) -> Any:
    """Control effort and time, plus the task term at knot k."""
    acc, dt, s0, ref = st.us[:3], st.us[3], st.s0, st.ps[P_REF]
    return (
        (opts.w_acc * (acc[0] ** 2 + acc[1] ** 2) + opts.w_yaw_acc * acc[2] ** 2) * dt
        + opts.w_time * dt
        + opts.w_pos * ((s0[0] - ref[0]) ** 2 + (s0[1] - ref[1]) ** 2)
        + opts.w_yaw * (s0[2] - ref[2]) ** 2
    )


def stage_function(vehicle: Vehicle, opts: ModelOptions) -> tuple[ca.Function, dict[str, int]]:
    """The SX function of one interval: (x_k, u_k, p_stage, p_global) → (x_next, g_rows, cost),
    and the number of rows of each group (in stage order).

    Every row is meaningful for every data pattern (no row is switched off by infinite bounds,
    which would still cost a KKT row): at rest knots the κ-shifted heading vectors take over.
    """
    st = _stage_symbols(vehicle.n_wheels, opts)
    rows: dict[str, list[Any]] = {k: [] for k in ROW_GROUPS}
    seen_fixed: set[tuple[float, float]] = set()
    for i, kind in enumerate(wheel_kinds(vehicle, opts)):
        _wheel_rows(st, vehicle, i, kind, opts, rows, seen_fixed)
    if vehicle.symmetric:
        lateral, slip = _symmetric_rows(st, opts)
        rows["lateral"] += lateral
        rows["slip"] += slip
    if opts.obstacles:
        rows["corridor"] += _corridor_rows(st, vehicle)
    groups = [k for k in rows if rows[k]]
    counts = {k: len(rows[k]) for k in groups}
    g = ca.vertcat(*[ca.vertcat(*rows[k]) for k in groups])
    fn = ca.Function(
        "stage", [st.xs, st.us, st.ps, st.pg], [st.x_next, g, _stage_cost(st, opts)], ["x", "u", "p", "pg"],
        ["xn", "g", "f"],
    )
    return fn, counts
