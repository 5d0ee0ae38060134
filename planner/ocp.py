"""The C-AWS trajectory NLP (the paper's "Trajectory Optimization" section) in CasADi.

This module builds and runs the nonlinear program; preparing its data from a search path and
turning the solution into a :class:`~bridge.model.trajectory.Trajectory` is :mod:`planner.optimizer`.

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
``R(−θ)·(ẋ, ẏ), θ̇`` — the one vehicle model shared with the VCU and the verifier. Three kinds:

- limited (range < π): paper G_δlim, ``limit_product(h, lo, hi)/sin(hi − lo) + δ·|h|² ≤ 0`` at the
  start, middle and λ samples. The scaling makes the row read ≈ −|h|²·(angle inside the limit) near
  either limit for any range; the steering margin δ is a parameter, so retries need no rebuild. A
  half-plane row ``D·(h·u_mid) ≥ 0`` ties the search's direction flag D_w to the in-range heading.
- fixed (range < :attr:`ModelOptions.fixed_steer_range`, e.g. a bicycle's ±0.001° rear wheel):
  rolling along the range middle, an equality at the knot (the product would be a cone of 3·10⁻⁵ rad
  that interior-point solvers crawl along) plus slip cones ``|h×u| ≤ σ·|h·u|`` at the middle and λ.
  Wheels giving identical rows (both rear wheels) contribute them once.
- unlimited (range ≥ π, OMNI): no limit rows.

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

Assembly, reuse and speed
-------------------------

The NLP of any horizon is assembled in MX from six *stage* functions (constraints, cost, their
Jacobian block, gradient, Lagrangian gradient and Hessian blocks) mapped over the intervals; the
dynamics rows' ``+I`` on x_{k+1} is the only coupling, so the NLP Jacobian and Hessian are block
structured and passed to the solvers ready-made (IPOPT options / fatrop's function cache). The
stage functions are generated C, compiled once per vehicle and model into a shared library cached
on disk (``$CAWS_CACHE_DIR``, default ``~/.cache/caws-stack/ocp``, keyed by the hash of the source):
evaluation runs at native speed (Hessian ≈ 10 µs/stage vs ≈ 70 µs in the SX VM) and a new horizon
costs milliseconds to build instead of the seconds of an expanded SX graph. Everything that
differs between problems of one shape is a solver input: start, goal, rest knots and dt ranges are
variable bounds, limits, margins and box edges constraint bounds, reference poses, κ, λ, dwell and
direction flags, box orientations and steering margins parameters — so an NLP is built once per
``(vehicle, horizon, model, solver options)`` and cached (:func:`get_ocp`) in a bounded LRU
(:data:`NLP_CACHE_ENTRIES` entries, :data:`NLP_CACHE_BYTES` estimated by :func:`nlp_bytes`; unbounded,
a service grew by ~24 MB per new horizon).
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
import shutil
import subprocess
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from bridge.model.kinematics import limit_product, wheel_velocity
from bridge.model.vehicle import Vehicle
from planner.cache import MB, BoundedLru, release_memory

log = logging.getLogger(__name__)

NX = 6  #: physical state [x, y, θ, ẋ, ẏ, θ̇]
NM = 4  #: dwell memory [ẍ', ÿ', θ̈', τ]
NS = NX + NM  #: stage state
NU = 4  #: stage control [ẍ, ÿ, θ̈, dt]
INF = math.inf


@dataclass(frozen=True)
class SolverOptions:
    """Numerical settings of the NLP solver (part of :class:`planner.optimizer.OptimizerParams`).

    Defaults were chosen by measurement (``benchmarks/optimize_bench.py``): see the module notes of
    :mod:`planner.optimizer`.
    """

    solver: str = "fatrop"  #: "fatrop" (exploits the stage structure) or "ipopt"
    #: overall (scaled) optimality tolerance. fatrop reaches 1e-4 in ~40 iterations on these
    #: problems but often stalls before 1e-6 (MaxIterExceeded at 500); the primal residual at 1e-4
    #: is ~1e-5 m, well inside the verifier's continuity tolerance — which is what matters.
    tol: float = 1e-4
    constr_viol_tol: float = 1e-6  #: IPOPT: absolute constraint violation at convergence
    acceptable_tol: float = 1e-4  #: "solved to acceptable level" tolerance
    acceptable_iter: int = 10  #: consecutive acceptable iterations before stopping there
    max_iter: int = 300  #: C-AWS car park: p95 152 iterations; beyond ~300 a solve rarely converges (retries do)
    max_wall_time: float = 3.0  #: s, per IPOPT call (a fallback beyond this is not worth waiting for)
    linear_solver: str = "mumps"  #: ma27/ma57 are not shipped with the casadi wheel
    hessian_approximation: str = "exact"  #: or "limited-memory"
    mu_strategy: str = "adaptive"
    mu_init: float = 1e-1
    bound_push: float = 1e-2  #: IPOPT bound_push / bound_frac: keep a good warm start close
    compile: bool = True  #: compile the stage functions to C (cached on disk); else CasADi VM
    compile_flags: tuple[str, ...] = ("-O1",)
    #: "stage": assemble the NLP from mapped (compiled) stage functions and their block derivatives;
    #: "sx": one expanded SX expression with CasADi-generated derivatives (for comparison only:
    #: its build grows to seconds at H ≈ 100)
    assembly: str = "stage"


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
    #: 5e-3 → 8e-3 (verifier: 1e-2): 4 of the 7 S-AWS car-park failures (LocalInfeasibility) solved
    slip: float = 8e-3
    obstacles: bool = False  #: build the corridor rows
    dwell: bool = False  #: build the dwell memory coupling (only needed with phase keyframes)
    #: s: at a stop the wheels start re-steering only this long after the body reached rest — the
    #: drives lag their commands and the VCU turns a wheel only once every wheel has stopped
    #: rolling (turning a rolling wheel scrubs it). The dwell budget is ω·max(τ − this, 0).
    #: Measured in lockstep (sim drive lag 0.1 s, VCU "still" at 0.002 m/s): the turn began up to
    #: 0.55 s after the plan's rest began (0.41 s with "still" at 0.01 m/s).
    dwell_settle_s: float = 0.7


@dataclass
class Layout:
    """Index bookkeeping of one built NLP (all arrays index into x / p / g)."""

    horizon: int  #: number of intervals H the NLP was built for
    n_wheels: int
    limited: np.ndarray  #: bool (N,), wheels with a steering-limit constraint
    ix: np.ndarray  #: (H+1, NS) indices of stage states in x
    iu: np.ndarray  #: (H, NU) indices of stage controls in x
    ip_stage: np.ndarray  #: (H, NP_STAGE) indices of stage parameters in p
    ip_global: np.ndarray  #: (NP_GLOBAL,) indices of global parameters in p
    ig: dict[str, np.ndarray] = field(default_factory=dict)  #: row groups, each (H, n) indices
    nx: int = 0
    ng: int = 0
    np_: int = 0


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
    """Per wheel: "unlimited" (range ≥ π: no limit rows), "fixed" (range below
    :attr:`ModelOptions.fixed_steer_range`: rolls along its middle) or "limited"."""
    out = []
    for w in vehicle.wheels:
        if w.unlimited:
            out.append("unlimited")
        elif w.steer_range < opts.fixed_steer_range:
            out.append("fixed")
        else:
            out.append("limited")
    return out


def _footprint_vertices(vehicle: Vehicle) -> np.ndarray:
    """Convex hull of the footprint (body frame): a convex box contains the polygon iff it
    contains these vertices."""
    from shapely.geometry import MultiPoint

    hull = MultiPoint([tuple(p) for p in vehicle.footprint]).convex_hull
    pts = np.asarray(hull.exterior.coords)[:-1]
    return pts


def _stage_function(vehicle: Vehicle, opts: ModelOptions) -> tuple[ca.Function, dict[str, int]]:
    """The SX function of one interval: (x_k, u_k, p_stage, p_global) → (x_next, g_rows, cost).

    Every row is meaningful for every data pattern (no row is switched off by infinite bounds,
    which would still cost a KKT row): at rest knots the κ-shifted heading vectors take over.
    """
    n = vehicle.n_wheels
    pos = vehicle.positions
    lim = vehicle.steer_limits
    kind = wheel_kinds(vehicle, opts)
    seen_fixed: set[tuple[float, float]] = set()
    xs = ca.SX.sym("x", NS)
    us = ca.SX.sym("u", NU)
    ps = ca.SX.sym("p", n_stage_params(n))
    pg = ca.SX.sym("pg", n_global_params(n))
    s0 = xs[:NX]
    mem = xs[NX:]
    acc = us[:3]
    dt = us[3]
    eps = opts.rate_smoothing
    kap_s, kap_e = ps[P_KS], ps[P_KE]
    z = ps[P_Z]
    lam = ps[P_LAM]
    resume = ps[P_RESUME]
    cphi, sphi = ps[P_BOX.start], ps[P_BOX.start + 1]
    omega = pg[n]

    s_mid = _rk4(s0, acc, 0.5 * dt)
    s_end = _rk4(s0, acc, dt)
    s_lam = _rk4(s0, acc, lam * dt)
    x_next = ca.vertcat(s_end, z * mem[:3] + (1.0 - z) * acc, z * (mem[3] + dt))

    samples = {"s": s0, "m": s_mid, "e": s_end, "l": s_lam}
    body = {k: _body(v, acc) for k, v in samples.items()}
    rows: dict[str, list[Any]] = {
        "speed": [], "accel": [], "rate": [], "rate_i": [], "limit": [], "fixed": [], "slip": [],
        "half": [], "dwell": [], "lateral": [], "corridor": [],
    }
    c_rate = ca.cos(omega * 0.5 * dt)
    for i in range(n):
        wx, wy = float(pos[i, 0]), float(pos[i, 1])
        d_k = ps[P_FIXED + i]
        d_in = ps[P_FIXED + n + i]
        dd = ps[P_FIXED + 2 * n + i]  # D_k·D_{k+1}: −1 where the wheel reverses at knot k+1
        vel, vd1, vd2, acw = {}, {}, {}, {}
        for key, (vx, vy, om, ax, ay, al) in body.items():
            vel[key] = ca.vertcat(*wheel_velocity(vx, vy, om, wx, wy))
            # 1st and 2nd time derivative of the body-frame contact velocity (the frame turns with
            # ω; the world acceleration and θ̈ are constant over the interval).
            vd1[key] = ca.vertcat(*wheel_velocity(ax + om * vy, ay - om * vx, al, wx, wy))
            vd2[key] = ca.vertcat(
                *wheel_velocity(2 * om * ay + al * vy - om * om * vx, -2 * om * ax - al * vx - om * om * vy, 0, wx, wy)
            )
            # Inertial contact acceleration (paper eq. 7) in body coordinates, incl. −θ̇²·w.
            acw[key] = ca.vertcat(*wheel_velocity(ax, ay, al, wx, wy)) - om * om * ca.DM([wx, wy])
        # Heading vectors: the velocity, shifted by κ·v̇ where the body is at rest (κ = 0 elsewhere).
        h = {
            "s": (vel["s"] + kap_s * vd1["s"], vd1["s"] + kap_s * vd2["s"]),
            "m": (vel["m"], vd1["m"]),
            "e": (vel["e"] - kap_e * vd1["e"], vd1["e"] - kap_e * vd2["e"]),
            "l": (vel["l"], vd1["l"]),
        }
        # The heading the wheel stops with (end of an interval ending at rest) or, elsewhere, the
        # λ sample: a parametric choice, so the limit rows never duplicate the next knot's.
        rho = kap_e / opts.keyframe_kappa
        h["x"] = (rho * h["e"][0] + (1.0 - rho) * h["l"][0], rho * h["e"][1] + (1.0 - rho) * h["l"][1])
        rows["speed"] += [ca.sumsqr(vel["s"]), ca.sumsqr(vel["m"])]
        rows["accel"] += [ca.sumsqr(acw["s"]), ca.sumsqr(acw["m"]), ca.sumsqr(acw["e"])]
        hs, hm, he = h["s"][0], h["m"][0], h["e"][0]
        a2s, a2m, a2e = ca.sumsqr(hs), ca.sumsqr(hm), ca.sumsqr(he)
        # Paper G_δ̇lim between consecutive samples. The flag is constant from the start to the
        # middle; the second half may contain a reversal through zero speed (D_k·D_{k+1} = −1:
        # the wheel keeps its line and rolls the other way), which only an unlimited wheel can do
        # while the body moves (a limited wheel's flip becomes a dwell in planner.optimizer).
        if kind[i] == "unlimited":
            # An unlimited wheel takes whichever rolling direction is nearer (the flip is free),
            # so only the angle between the rolling *lines* counts: (a·b)² ≥ cos²(ω·dt/2)·|a|²|b|²,
            # a polynomial, exact and vacuous at zero speed; the search's D_w plays no role.
            rows["rate"] += [
                ca.dot(hs, hm) ** 2 - c_rate**2 * a2s * a2m,
                ca.dot(hm, he) ** 2 - c_rate**2 * a2m * a2e,
            ]
        else:
            rows["rate"] += [
                ca.dot(hs, hm) - c_rate * _smooth_prod(a2s, a2m, eps),
                dd * ca.dot(hm, he) - c_rate * _smooth_prod(a2m, a2e, eps),
            ]
        # Instantaneous heading rate, |h × ḣ| ≤ ω·|h|² (two rows per sample, also at the late
        # sample): polynomial, exact at the sample. The vector-angle rows bound the heading change between samples but
        # not how
        # it is distributed: at low speed a small change of acceleration direction swings the
        # heading fast. At a rest knot h = κ·v̇ and the row bounds the rate the wheel leaves with.
        for key in ("s", "m", "l", "e"):
            v, vd = h[key]
            cr = v[0] * vd[1] - v[1] * vd[0]
            q = omega * ca.sumsqr(v)
            rows["rate_i"] += [q - cr, q + cr]
        mid = 0.5 * float(lim[i, 0] + lim[i, 1])
        um = ca.DM([math.cos(mid), math.sin(mid)])
        if kind[i] == "limited":
            lo, hi = float(lim[i, 0]), float(lim[i, 1])
            # Scaled so that near either limit the row reads ≈ −|h|²·(angle inside the limit);
            # adding δ·|h|² (δ = steering margin, a parameter) then keeps the heading δ inside.
            scale = 1.0 / math.sin(hi - lo)
            margin = pg[i]
            # Samples: start, mid and λ·dt (λ = 1 at an end at rest: the stop heading; else an
            # extra interior sample — the true end is the next interval's start).
            for key in ("s", "m", "x"):
                hv = h[key][0]
                rows["limit"].append(scale * limit_product(hv[0], hv[1], lo, hi) + margin * ca.sumsqr(hv))
        elif kind[i] == "fixed":
            # Rolls along the range middle: h × u_mid = 0, linear in the twist. Wheels that give the
            # same row (the two rear wheels of a bicycle) contribute it once: duplicated equalities
            # would make the constraint Jacobian rank deficient.
            dup = (round(mid, 12), round(wx * math.cos(mid) + wy * math.sin(mid), 9))
            if dup not in seen_fixed:
                seen_fixed.add(dup)
                # At the knot only: a second sample in the same interval constrains the same
                # (lateral) component of the same control again, nearly linearly dependent — the
                # multipliers explode and IPOPT/fatrop crawl. Between knots the world-frame double
                # integrator deviates by O(|v|·Δθ²) (see the verifier's interpolation tolerance).
                hv = h["s"][0]
                rows["fixed"].append(hv[0] * um[1] - hv[1] * um[0])
                # ... and a slip cone at the midpoint: |h × u_mid| ≤ σ·|h·u_mid| (smooth |·|).
                # ... and slip cones |h × u_mid| ≤ σ·|h·u_mid| (smooth |·|) at the midpoint and at
                # λ·dt (the heading the wheel stops with, where the interval ends at rest).
                for key in ("m", "x"):
                    hv = h[key][0]
                    cr = hv[0] * um[1] - hv[1] * um[0]
                    along = ca.sqrt(ca.dot(hv, um) ** 2 + eps * eps)
                    rows["slip"] += [opts.slip * along - cr, opts.slip * along + cr]
        if kind[i] != "unlimited":
            # Half plane of the range middle, signed by the direction flag: makes D·h the in-range
            # heading (needed where the dwell coupling compares headings across a stop; elsewhere
            # strictly satisfied, since |heading − middle| ≤ half range < 90°).
            rows["half"] += [d_k * ca.dot(hs, um), d_k * ca.dot(h["x"][0], um)]
        if opts.dwell:
            # Heading the wheel had when it stopped (−v̇ of the remembered control, body at rest)
            # against the heading it starts with now; budget ω·τ (τ = dwell time so far). Where no
            # dwell ends (resume = 0) the row is the constant 1 ≥ 0.
            c, sn = ca.cos(s0[2]), ca.sin(s0[2])
            axm = c * mem[0] + sn * mem[1]
            aym = -sn * mem[0] + c * mem[1]
            h_stop = -opts.keyframe_kappa * ca.vertcat(*wheel_velocity(axm, aym, mem[2], wx, wy))
            c_dw = ca.cos(omega * ca.fmax(mem[3] - opts.dwell_settle_s, 0.0))
            if kind[i] == "unlimited":  # lines: a quarter turn at most; fmax keeps it C¹
                c_dw = ca.fmax(c_dw, 0.0)
                coupling = ca.dot(h_stop, hs) ** 2 - c_dw**2 * ca.sumsqr(h_stop) * a2s
            else:
                coupling = d_in * d_k * ca.dot(h_stop, hs) - c_dw * _smooth_prod(ca.sumsqr(h_stop), a2s, eps)
            rows["dwell"].append(resume * coupling + (1.0 - resume))
    if vehicle.symmetric:
        # Zero lateral velocity at the control centre, at the knot only (as for fixed wheels), and
        # κ-shifted like the headings: at a knot at rest the row says "no lateral acceleration"
        # instead of being an identically zero equality (a rank-deficient Jacobian). At the
        # midpoint and at λ·dt the same slip cones as for fixed wheels.
        vx_s, vy_s, om_s, _, ay_s, _ = body["s"]
        rows["lateral"].append(vy_s + kap_s * (ay_s - om_s * vx_s))
        vx_e, vy_e, om_e, ax_e, ay_e, _ = body["e"]
        stop = (vx_e - kap_e * (ax_e + om_e * vy_e), vy_e - kap_e * (ay_e - om_e * vx_e))
        vx_l, vy_l = body["l"][0], body["l"][1]
        for lon, lat in (
            (body["m"][0], body["m"][1]),
            (rho * stop[0] + (1.0 - rho) * vx_l, rho * stop[1] + (1.0 - rho) * vy_l),
        ):
            along = ca.sqrt(lon * lon + eps * eps)
            rows["slip"] += [opts.slip * along - lat, opts.slip * along + lat]
    if opts.obstacles:
        verts = _footprint_vertices(vehicle)
        for key in ("s", "m", "e"):
            sv = samples[key]
            c, sn = ca.cos(sv[2]), ca.sin(sv[2])
            for vx_, vy_ in verts:
                px = sv[0] + c * vx_ - sn * vy_
                py = sv[1] + sn * vx_ + c * vy_
                rows["corridor"] += [cphi * px + sphi * py, -sphi * px + cphi * py]

    ref = ps[P_REF]
    cost = (
        (opts.w_acc * (acc[0] ** 2 + acc[1] ** 2) + opts.w_yaw_acc * acc[2] ** 2) * dt
        + opts.w_time * dt
        + opts.w_pos * ((s0[0] - ref[0]) ** 2 + (s0[1] - ref[1]) ** 2)
        + opts.w_yaw * (s0[2] - ref[2]) ** 2
    )
    groups = [k for k in rows if rows[k]]
    counts = {k: len(rows[k]) for k in groups}
    g = ca.vertcat(*[ca.vertcat(*rows[k]) for k in groups])
    fn = ca.Function("stage", [xs, us, ps, pg], [x_next, g, cost], ["x", "u", "p", "pg"], ["xn", "g", "f"])
    return fn, counts


# --------------------------------------------------------------------------- stage derivatives

NZ = NS + NU  #: stage decision variables (x_k, u_k)


@dataclass
class StageFunctions:
    """Per-interval functions from which the NLP of any horizon is assembled.

    With ``g_k = [x_{k+1} − Φ(x_k, u_k); path rows]`` only the first block depends on x_{k+1}
    (linearly, +I), so the NLP Jacobian and Lagrangian Hessian are block-diagonal assemblies of the
    stage blocks below. Compiling these once per vehicle (small C files) and mapping them over the
    horizon makes a new horizon cost milliseconds to build and each evaluation native speed.
    """

    g: ca.Function  #: (x, u, xn, p, pg) → g_k
    f: ca.Function  #: (x, u, p) → f_k
    jac: ca.Function  #: (x, u, p, pg) → ∂g_k/∂(x_k, u_k)
    grad: ca.Function  #: (x, u, p) → ∂f_k/∂(x_k, u_k)
    grad_l: ca.Function  #: (x, u, p, pg, σ, λ_k) → ∇_(x,u) L_k, with L_k = σ·f_k + λ_kᵀ·g_k
    hess_l: ca.Function  #: (x, u, p, pg, σ, λ_k) → ∇²_(x,u) L_k
    hess_triu: ca.Function  #: its upper triangle (IPOPT)
    counts: dict[str, int]  #: path-row groups in stage order
    row_stride: int  #: rows per stage (dynamics + path rows)
    compiled: bool
    build_s: float


def _stage_derivatives(vehicle: Vehicle, model: ModelOptions) -> tuple[list[ca.Function], dict[str, int]]:
    stage, counts = _stage_function(vehicle, model)
    x, u, p, pg = stage.sx_in()
    xn = ca.SX.sym("xn", NS)
    x_next, gpath, f = stage(x, u, p, pg)
    g = ca.vertcat(xn - x_next, gpath)
    z = ca.vertcat(x, u)
    gz = ca.vertcat(-x_next, gpath)  # g without the (linear) x_{k+1} term
    sig = ca.SX.sym("sig")
    lam = ca.SX.sym("lam", g.numel())
    lag = sig * f + ca.dot(lam, gz)
    hess, grad_l = ca.hessian(lag, z)
    # One output each: every mapped call then uses all outputs of the function it maps (a map
    # whose unused outputs are skipped was seen to make repeated IPOPT solves non-deterministic).
    fns = [
        ca.Function("caws_g", [x, u, xn, p, pg], [g]),
        ca.Function("caws_f", [x, u, p], [f]),
        ca.Function("caws_jac", [x, u, p, pg], [ca.jacobian(gz, z)]),
        ca.Function("caws_grad", [x, u, p], [ca.gradient(f, z)]),
        ca.Function("caws_grad_l", [x, u, p, pg, sig, lam], [grad_l]),
        ca.Function("caws_hess_l", [x, u, p, pg, sig, lam], [hess]),
        ca.Function("caws_hess_triu", [x, u, p, pg, sig, lam], [ca.triu(hess)]),
    ]
    return fns, counts


def _cache_dir() -> Path:
    root = os.environ.get("CAWS_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.join(Path.home(), ".cache"), "caws-stack"
    )
    return Path(root) / "ocp"


def _compile(fns: list[ca.Function], flags: tuple[str, ...]) -> list[ca.Function] | None:
    """C code for the stage functions, compiled into a shared library cached on disk by the hash of
    its source (so a changed model or vehicle never loads a stale library). None if no compiler."""
    cc = os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        log.warning("no C compiler found: the NLP stage functions run in the CasADi VM (slower)")
        return None
    with tempfile.TemporaryDirectory() as tmp:
        gen = ca.CodeGenerator("caws_stage.c", {"with_header": False})
        for fn in fns:
            gen.add(fn)
        gen.generate(tmp + os.sep)
        src = Path(tmp, "caws_stage.c").read_bytes()
        digest = hashlib.sha256(src + " ".join(flags).encode() + ca.__version__.encode()).hexdigest()[:20]
        out = _cache_dir() / f"caws_stage_{digest}.so"
        if not out.exists():
            out.parent.mkdir(parents=True, exist_ok=True)
            tmp_so = Path(tmp, "stage.so")
            t0 = time.perf_counter()
            res = subprocess.run(
                [cc, *flags, "-shared", "-fPIC", "-o", str(tmp_so), str(Path(tmp, "caws_stage.c")), "-lm"],
                capture_output=True, text=True, check=False,
            )
            if res.returncode != 0:
                log.warning("compiling the NLP stage functions failed (%s); using the CasADi VM", res.stderr[-500:])
                return None
            part = out.with_suffix(f".{os.getpid()}.part")
            shutil.copyfile(tmp_so, part)
            os.replace(part, out)  # atomic: concurrent processes never load a half-written file
            log.info("compiled NLP stage functions in %.1f s -> %s", time.perf_counter() - t0, out)
    return [ca.external(fn.name(), str(out)) for fn in fns]


#: Stage functions per (vehicle variant, model variant, compile settings): 4 model variants
#: (obstacles × dwell) per vehicle variant; measured ≈ 6 MB of RSS per entry (CasADi expression
#: graphs plus the loaded library). Bounded at 24 entries / 192 MB estimated (8 MB each).
STAGE_BYTES = 8 * MB
_STAGE_CACHE = BoundedLru(24, 24 * STAGE_BYTES, sizer=lambda key, sf: STAGE_BYTES, name="stage functions",
                          on_evict=release_memory)


def get_stage_functions(vehicle: Vehicle, model: ModelOptions, options: SolverOptions) -> StageFunctions:
    """The (compiled, cached) stage functions of this vehicle and model."""
    key = (vehicle, model, options.compile, options.compile_flags)
    with _CACHE_LOCK:
        sf = _STAGE_CACHE.get(key)
    if sf is not None:
        return sf
    t0 = time.perf_counter()
    fns, counts = _stage_derivatives(vehicle, model)
    compiled = _compile(fns, options.compile_flags) if options.compile else None
    use = compiled or fns
    sf = StageFunctions(
        g=use[0], f=use[1], jac=use[2], grad=use[3], grad_l=use[4], hess_l=use[5], hess_triu=use[6], counts=counts,
        row_stride=NS + sum(counts.values()), compiled=compiled is not None, build_s=time.perf_counter() - t0,
    )
    with _CACHE_LOCK:
        _STAGE_CACHE.setdefault(key, sf)
        return _STAGE_CACHE[key]


# --------------------------------------------------------------------------- the NLP


@dataclass
class Ocp:
    """A built NLP with its layout; :meth:`solve` runs it."""

    solver: ca.Function
    layout: Layout
    build_s: float  #: s, wall time of the construction (including the stage functions if new)
    options: SolverOptions
    model: ModelOptions
    stage_counts: dict[str, int]
    lock: threading.Lock = field(default_factory=threading.Lock)

    def solve(self, **kwargs: Any) -> tuple[dict[str, np.ndarray], dict[str, Any], float]:
        """Run the solver; returns (solution arrays, solver stats, wall time of the call in s)."""
        with self.lock:  # a casadi Function's work memory is not shared safely across threads
            t0 = time.perf_counter()
            out = self.solver(**kwargs)
            wall = time.perf_counter() - t0
            stats = dict(self.solver.stats())
        return {k: np.asarray(v).ravel() for k, v in out.items()}, stats, wall


def _nonzeros(m: ca.MX) -> ca.MX:
    """The nonzeros of ``m`` as a column (column-major order), without copying structure."""
    return ca.sparsity_cast(m, ca.Sparsity.dense(m.nnz(), 1))


def _blockdiag_sparsity(block: ca.Sparsity, n: int, tail: int) -> ca.Sparsity:
    """n copies of ``block`` on the diagonal, then an empty ``tail × tail`` block (x_H)."""
    r, c = block.get_triplet()
    r, c = np.asarray(r), np.asarray(c)
    b1, b2 = block.size1(), block.size2()
    rows = np.concatenate([r + k * b1 for k in range(n)]).tolist()
    cols = np.concatenate([c + k * b2 for k in range(n)]).tolist()
    return ca.Sparsity.triplet(n * b1 + tail, n * b2 + tail, rows, cols)


def _jac_triplets(jac: ca.Function, n: int, rs: int) -> tuple[np.ndarray, np.ndarray]:
    """Row/column of every Jacobian nonzero: the stage blocks' (in their nonzero order), then the
    +I entries of x_{k+1} in each stage's dynamics rows."""
    r, c = jac.sparsity_out(0).get_triplet()
    r, c = np.asarray(r), np.asarray(c)
    rows = [r + k * rs for k in range(n)] + [k * rs + np.arange(NS) for k in range(n)]
    cols = [c + k * NZ for k in range(n)] + [(k + 1) * NZ + np.arange(NS) for k in range(n)]
    return np.concatenate(rows), np.concatenate(cols)


def _jac_sparsity(jac: ca.Function, n: int, rs: int) -> ca.Sparsity:
    rows, cols = _jac_triplets(jac, n, rs)
    return ca.Sparsity.triplet(n * rs, n * NZ + NS, rows.tolist(), cols.tolist())


def _jac_order(jac: ca.Function, n: int, rs: int) -> list[int]:
    """Permutation taking [stage nonzeros…, identity ones…] to the global column-major order."""
    rows, cols = _jac_triplets(jac, n, rs)
    key = cols.astype(np.int64) * (n * rs) + rows
    return np.argsort(key, kind="stable").tolist()


def build_ocp(vehicle: Vehicle, horizon: int, model: ModelOptions, options: SolverOptions) -> Ocp:
    """Assemble the NLP for ``horizon`` intervals from mapped stage functions.

    Variables are ordered ``[x_0, u_0, x_1, u_1, …, x_H]`` and every interval's constraint block
    ``[x_{k+1} − Φ(x_k, u_k); path rows_k]`` follows in the same order: fatrop's structure
    detection needs exactly this (gap-closing rows first, +I on x_{k+1}).
    """
    t0 = time.perf_counter()
    if options.assembly == "sx":
        return _build_sx(vehicle, horizon, model, options, t0)
    sf = get_stage_functions(vehicle, model, options)
    n = vehicle.n_wheels
    nps, npg = n_stage_params(n), n_global_params(n)
    H = int(horizon)
    rs = sf.row_stride
    nx = H * NZ + NS
    ng = H * rs
    w = ca.MX.sym("w", nx)
    p = ca.MX.sym("p", H * nps + npg)
    lam_f = ca.MX.sym("lam_f")
    lam_g = ca.MX.sym("lam_g", ng)
    body = ca.reshape(w[: H * NZ], NZ, H)
    X = body[:NS, :]
    U = body[NS:, :]
    Xn = ca.horzcat(X[:, 1:], w[H * NZ :]) if H > 1 else w[H * NZ :]
    P = ca.reshape(p[: H * nps], nps, H)
    PG = ca.repmat(p[H * nps :], 1, H)
    g = ca.vec(sf.g.map(H)(X, U, Xn, P, PG))
    f = ca.sum2(sf.f.map(H)(X, U, P))
    # Jacobian and Hessian straight from the mapped stage nonzeros: one constant permutation
    # (Jacobian: interleave the +I of x_{k+1} in the dynamics rows) and a sparsity cast, instead of
    # H slices, a block concatenation and a sparse addition on every evaluation.
    J = sf.jac.map(H)(X, U, P, PG)
    jac_nz = ca.vertcat(_nonzeros(J), ca.DM.ones(H * NS))[_jac_order(sf.jac, H, rs)]
    jac = ca.sparsity_cast(jac_nz, _jac_sparsity(sf.jac, H, rs))
    grad = ca.densify(ca.vertcat(ca.vec(sf.grad.map(H)(X, U, P)), ca.MX(NS, 1)))
    LF, LAM = ca.repmat(lam_f, 1, H), ca.reshape(lam_g, rs, H)
    LG = sf.grad_l.map(H)(X, U, P, PG, LF, LAM)
    LH = sf.hess_l.map(H)(X, U, P, PG, LF, LAM)
    hess = ca.sparsity_cast(_nonzeros(LH), _blockdiag_sparsity(sf.hess_l.sparsity_out(0), H, NS))
    lam_dyn = ca.reshape(lam_g, rs, H)[:NS, :]  # ∂/∂x_{k+1} of λ_kᵀ(x_{k+1} − …)
    shift = ca.vertcat(lam_dyn, ca.MX(NU, H))
    gl = ca.densify(ca.vertcat(ca.vec(LG), ca.MX(NS, 1)) + ca.vertcat(ca.MX(NZ, 1), ca.vec(shift))[:nx])
    fns = {
        # Used by the Nlpsol base class for the multipliers of the bounds (lam_x); lam_p is unused.
        "grad": ca.Function(
            "nlp_grad", [w, p, lam_f, lam_g], [f, ca.densify(g), gl, ca.densify(ca.MX(p.numel(), 1))],
            ["x", "p", "lam_f", "lam_g"],
            ["f", "g", "grad_gamma_x", "grad_gamma_p"],
        ),
        "jac": ca.Function("nlp_jac_g", [w, p], [ca.densify(g), jac], ["x", "p"], ["g", "jac_g_x"]),
        "grad_ipopt": ca.Function("nlp_grad_f", [w, p], [f, grad], ["x", "p"], ["f", "grad_f_x"]),
        "grad_fatrop": ca.Function("nlp_grad_f", [w, p], [grad], ["x", "p"], ["grad_f_x"]),
        "hess_ipopt": ca.Function(
            "nlp_hess_l", [w, p, lam_f, lam_g],
            [ca.sparsity_cast(_nonzeros(sf.hess_triu.map(H)(X, U, P, PG, LF, LAM)),
                              _blockdiag_sparsity(sf.hess_triu.sparsity_out(0), H, NS))],
            ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"],
        ),
        "hess_fatrop": ca.Function(
            "nlp_hess_l", [w, p, lam_f, lam_g], [gl, hess], ["x", "p", "lam_f", "lam_g"],
            ["grad_gamma_x", "hess_gamma_x_x"],
        ),
    }
    layout = _layout(vehicle, H, sf.counts)
    solver = _make_solver({"x": w, "p": p, "f": f, "g": g}, fns, options, H, rs)
    build = time.perf_counter() - t0
    log.debug("built %s NLP: H=%d, %d vars, %d rows in %.3f s", options.solver, H, nx, ng, build)
    return Ocp(solver, layout, build, options, model, sf.counts)


def _layout(vehicle: Vehicle, H: int, counts: dict[str, int]) -> Layout:
    n = vehicle.n_wheels
    nps, npg = n_stage_params(n), n_global_params(n)
    rs = NS + sum(counts.values())
    ig: dict[str, np.ndarray] = {"dyn": np.array([k * rs + np.arange(NS) for k in range(H)], dtype=int)}
    off = NS
    for key, cnt in counts.items():
        ig[key] = np.array([k * rs + off + np.arange(cnt) for k in range(H)], dtype=int)
        off += cnt
    return Layout(
        horizon=H, n_wheels=n, limited=np.array([not wh.unlimited for wh in vehicle.wheels]),
        ix=np.array([k * NZ + np.arange(NS) for k in range(H + 1)], dtype=int),
        iu=np.array([k * NZ + NS + np.arange(NU) for k in range(H)], dtype=int),
        ip_stage=np.arange(H * nps).reshape(H, nps), ip_global=np.arange(H * nps, H * nps + npg), ig=ig,
        nx=H * NZ + NS, ng=H * rs, np_=H * nps + npg,
    )


def _build_sx(vehicle: Vehicle, horizon: int, model: ModelOptions, options: SolverOptions, t0: float) -> Ocp:
    """The same NLP as one expanded SX graph; CasADi derives Jacobian and Hessian itself."""
    stage, counts = _stage_function(vehicle, model)
    H = int(horizon)
    lay = _layout(vehicle, H, counts)
    nps = n_stage_params(vehicle.n_wheels)
    w = ca.SX.sym("w", lay.nx)
    p = ca.SX.sym("p", lay.np_)
    pg = p[H * nps :]
    g_parts, f = [], 0
    for k in range(H):
        xk = w[lay.ix[k, 0] : lay.ix[k, -1] + 1]
        uk = w[lay.iu[k, 0] : lay.iu[k, -1] + 1]
        xn = w[lay.ix[k + 1, 0] : lay.ix[k + 1, -1] + 1]
        x_next, gk, fk = stage(xk, uk, p[k * nps : (k + 1) * nps], pg)
        g_parts += [xn - x_next, gk]
        f = f + fk
    rs = NS + sum(counts.values())
    solver = _make_solver({"x": w, "p": p, "f": f, "g": ca.vertcat(*g_parts)}, None, options, H, rs)
    return Ocp(solver, lay, time.perf_counter() - t0, options, model, counts)


def _make_solver(
    nlp: dict[str, Any], fns: dict[str, ca.Function] | None, options: SolverOptions, horizon: int, row_stride: int
) -> ca.Function:
    """The IPOPT or fatrop solver; ``fns`` are the assembled derivative functions (None: let
    CasADi generate them, for the SX assembly)."""
    common: dict[str, Any] = {"print_time": False, "error_on_fail": False, "calc_lam_p": False}
    if options.solver == "ipopt":
        ipopt = {
            "print_level": 0,
            "sb": "yes",
            "tol": options.tol,
            "constr_viol_tol": options.constr_viol_tol,
            "acceptable_tol": options.acceptable_tol,
            "acceptable_iter": options.acceptable_iter,
            "max_iter": options.max_iter,
            "max_wall_time": options.max_wall_time,
            "linear_solver": options.linear_solver,
            "hessian_approximation": options.hessian_approximation,
            "mu_strategy": options.mu_strategy,
            "mu_init": options.mu_init,
            "bound_push": options.bound_push,
            "bound_frac": options.bound_push,
        }
        if fns is not None:
            common["cache"] = {
                "nlp_jac_g": fns["jac"], "nlp_grad_f": fns["grad_ipopt"], "nlp_hess_l": fns["hess_ipopt"],
                "nlp_grad": fns["grad"],
            }
        return ca.nlpsol("caws", "ipopt", nlp, {**common, "ipopt": ipopt})
    if options.solver == "fatrop":
        # Row types: per stage the NS dynamics rows are equalities, the path rows inequalities.
        equality = ([True] * NS + [False] * (row_stride - NS)) * horizon
        fatrop = {
            "print_level": 0,
            "tol": options.tol,
            "max_iter": options.max_iter,
            "mu_init": options.mu_init,
        }
        if fns is not None:
            common["cache"] = {
                "nlp_jac_g": fns["jac"], "nlp_grad_f": fns["grad_fatrop"], "nlp_hess_l": fns["hess_fatrop"],
                "nlp_grad": fns["grad"],
            }
        # The stage structure is known exactly, so declare it: casadi's automatic detection costs
        # O(H²) at init (120 ms at H = 100, 250 ms at H = 150; manual: a few ms).
        structure = {
            "structure_detection": "manual", "N": horizon,
            "nx": [NS] * (horizon + 1), "nu": [NU] * horizon + [0], "ng": [row_stride - NS] * horizon + [0],
        }
        return ca.nlpsol(
            "caws", "fatrop", nlp, {**common, **structure, "equality": equality, "fatrop": fatrop}
        )
    raise ValueError(f"unknown solver {options.solver!r} (use 'ipopt' or 'fatrop')")


# --------------------------------------------------------------------------- cache

#: Horizons NLPs are built for (:attr:`planner.optimizer.OptimizerParams.buckets`): steps of
#: ≤ 1/8 above 32, so the extra knots cost at most ~12 % more solve time.
DEFAULT_BUCKETS = (
    8, 12, 16, 20, 24, 28, 32, 36, 40, 45, 50, 56, 63, 71, 80, 90, 101, 113, 127, 143, 161, 181, 203, 228,
    256, 288, 324, 364, 410, 461, 518,
)


def bucket_horizon(h: int, buckets: tuple[int, ...] | None) -> int:
    """The horizon to build for ``h`` intervals: the smallest bucket ≥ h (h itself without buckets
    or beyond the largest)."""
    if buckets:
        for b in buckets:
            if b >= h:
                return int(b)
    return int(h)


def nlp_bytes(horizon: int) -> int:
    """Estimated resident bytes of one built *and solved* NLP of ``horizon`` intervals.

    Measured on the car park (baggage carrier, fatrop, RSS growth per new horizon in a long-running
    planner, 30 plans): 0.5–0.7 MB per interval (H = 68: +41 MB, H = 106: +46 MB, H = 127: +70 MB);
    the build alone is small (H = 160: +18 MB), the solver's work memory comes with the first solve.
    Modelled conservatively as 2 MB + 0.7 MB per interval.
    """
    return int(2 * MB + 0.7 * MB * max(int(horizon), 0))


#: Bounds of the NLP cache (one entry per vehicle, horizon, model variant and solver options).
#: 16 entries / 160 MB estimated: ≈ 12 car-park NLPs of a typical 80–100 intervals. A miss costs a
#: build of 25 ms (H = 40) to 240 ms (H = 150); :func:`configure_cache` changes the bounds.
NLP_CACHE_ENTRIES = 16
NLP_CACHE_BYTES = 160 * MB

_CACHE = BoundedLru(NLP_CACHE_ENTRIES, NLP_CACHE_BYTES, sizer=lambda key, ocp: nlp_bytes(key[1]),
                    name="NLP cache", on_evict=release_memory)
_CACHE_LOCK = threading.RLock()


def configure_cache(max_entries: int | None = None, max_bytes: int | None = None) -> None:
    """Set the NLP cache's bounds (count, estimated bytes), e.g. from a service's flags."""
    _CACHE.resize(max_entries, max_bytes)


def cache_stats() -> dict[str, Any]:
    """The NLP and stage-function caches' entries, estimated bytes, hits and evictions."""
    return {"nlp": _CACHE.stats(), "stages": _STAGE_CACHE.stats()}


def get_ocp(vehicle: Vehicle, horizon: int, model: ModelOptions, options: SolverOptions) -> tuple[Ocp, bool]:
    """The cached NLP for this shape, building it on first use. Returns (ocp, was_built_now)."""
    key = (vehicle, int(horizon), model, options)
    with _CACHE_LOCK:
        ocp = _CACHE.get(key)
    if ocp is not None:
        return ocp, False
    ocp = build_ocp(vehicle, horizon, model, options)
    with _CACHE_LOCK:
        _CACHE.setdefault(key, ocp)
        return _CACHE[key], True


def clear_cache(stages: bool = False) -> None:
    """Drop every cached NLP (and with ``stages`` the in-memory stage functions too)."""
    with _CACHE_LOCK:
        _CACHE.clear()
        if stages:
            _STAGE_CACHE.clear()
