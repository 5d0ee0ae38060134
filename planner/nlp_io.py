"""What goes into one NLP solve and what comes out: a :class:`~planner.problem.Problem` as solver
inputs (x0, variable and constraint bounds, parameters), and the solution read back as a
:class:`~bridge.model.trajectory.Trajectory`.

The NLP of :mod:`planner.ocp` is built once per shape; everything that differs between problems
of one shape is one of these inputs (the layout of :class:`planner.ocp.Layout` says where each
goes). Both directions are pure functions of their arguments.
"""

from __future__ import annotations

import math

import numpy as np

from bridge.model.kinematics import wheel_states
from bridge.model.trajectory import Trajectory
from bridge.model.vehicle import Vehicle
from planner.corridor import Corridor
from planner.ocp import NX, P_BOX, P_FIXED, P_KE, P_KS, P_LAM, P_REF, P_RESUME, P_Z, Layout, Ocp
from planner.problem import OptimizerParams, Problem


def solver_args(
    prob: Problem,
    ocp: Ocp,
    vehicle: Vehicle,
    prm: OptimizerParams,
    scale: float,
    boxes: Corridor | None,
    guess: np.ndarray | None,
) -> dict[str, np.ndarray]:
    """x0, bounds and parameters for one solve (``scale`` multiplies every margin; ``guess``, a
    previous attempt's solution, replaces the warm start)."""
    lay = ocp.layout
    if lay.horizon != prob.H:
        raise ValueError(f"NLP built for {lay.horizon} intervals, problem has {prob.H}")
    margin = min(prm.margin * scale, 0.2)
    omega = vehicle.max_steer_rate * (1.0 - margin)
    dwell_max = math.pi / omega + prm.model.dwell_settle_s  # a half turn after the settle time
    lbx, ubx, x0 = _variable_bounds(prob, lay, vehicle, prm, margin, dwell_max)
    if guess is not None:
        x0 = guess.copy()
    x0 = np.clip(x0, lbx, ubx)
    p = _parameters(prob, ocp, vehicle, prm, scale, omega, boxes)
    lbg, ubg = _constraint_bounds(prob, lay, vehicle, prm, margin)
    if "corridor" in lay.ig and boxes is not None:
        _corridor_bounds(lbg, ubg, lay.ig["corridor"], boxes, prm.corridor_margin * scale)
    return {"x0": x0, "lbx": lbx, "ubx": ubx, "lbg": lbg, "ubg": ubg, "p": p}


def _variable_bounds(
    prob: Problem, lay: Layout, vehicle: Vehicle, prm: OptimizerParams, margin: float, dwell_max: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(lbx, ubx, x0): yaw rate, rest knots, start and goal on the states; yaw acceleration and dt
    on the controls; the warm start (with the dwell memory run through its recursion)."""
    H = prob.H
    lbx = np.full(lay.nx, -np.inf)
    ubx = np.full(lay.nx, np.inf)
    x0 = np.zeros(lay.nx)
    yaw_rate = vehicle.max_yaw_rate * (1.0 - margin)
    yaw_acc = vehicle.max_yaw_accel * (1.0 - margin)
    ix, iu = lay.ix, lay.iu
    # --- states: yaw-rate bounds, rest knots, start, goal
    lbx[ix[:, 5]], ubx[ix[:, 5]] = -yaw_rate, yaw_rate
    x0[ix[:, :NX].ravel()] = prob.guess_w.ravel()
    rest = np.flatnonzero(prob.rest)
    lbx[ix[rest][:, 3:6].ravel()] = 0.0
    ubx[ix[rest][:, 3:6].ravel()] = 0.0
    lbx[ix[0, :NX]] = ubx[ix[0, :NX]] = prob.start_x
    x0[ix[0, :NX]] = prob.start_x
    lbx[ix[0, NX:]] = ubx[ix[0, NX:]] = 0.0
    lbx[ix[H, :3]] = ubx[ix[H, :3]] = prob.goal
    # --- controls: yaw acceleration, dwell (no motion), dt bounds
    lbx[iu[:, 2]], ubx[iu[:, 2]] = -yaw_acc, yaw_acc
    lbx[iu[:, 3]], ubx[iu[:, 3]] = prm.dt_min, prm.dt_max
    dw = np.flatnonzero(prob.dwell)
    # A dwell's control is *not* fixed by bounds: the rest velocities at both ends already
    # force u = 0 through the dynamics, and fixing it twice leaves all-fixed dynamics rows
    # (a singular KKT system; fatrop stalls on it).
    ubx[iu[dw, 3]] = dwell_max
    x0[iu[:, :3].ravel()] = prob.guess_u.ravel()
    x0[iu[:, 3]] = np.where(prob.dwell, np.clip(prob.ref_dt, prm.dt_min, dwell_max), prob.guess_dt)
    mem = np.zeros(4)
    for k in range(H):  # memory guess by running its recursion
        z = 1.0 if prob.dwell[k] else 0.0
        mem = np.concatenate([z * mem[:3] + (1 - z) * x0[iu[k, :3]], [z * (mem[3] + x0[iu[k, 3]])]])
        x0[ix[k + 1, NX:]] = mem
    return lbx, ubx, x0


def _parameters(
    prob: Problem, ocp: Ocp, vehicle: Vehicle, prm: OptimizerParams, scale: float, omega: float,
    boxes: Corridor | None,
) -> np.ndarray:
    """Stage parameters (reference, κ, λ, dwell and direction flags, box orientation) and the
    global ones (steering margins, the rate limit)."""
    lay = ocp.layout
    H, n = prob.H, vehicle.n_wheels
    p = np.zeros(lay.np_)
    ps = np.zeros((H, lay.ip_stage.shape[1]))
    kap = ocp.model.keyframe_kappa
    ps[:, P_REF] = prob.ref_pose[:H]
    ps[:, P_KS] = np.where(prob.rest[:H], kap, 0.0)
    ps[:, P_KE] = np.where(prob.rest[1:], kap, 0.0)
    ps[:, P_Z] = prob.dwell.astype(float)
    ps[:, P_LAM] = np.where(prob.rest[1:], 0.9, 0.75)
    ps[:, P_RESUME] = prob.resume.astype(float)
    ps[:, P_FIXED : P_FIXED + n] = prob.direction[:H]
    ps[:, P_FIXED + n : P_FIXED + 2 * n] = prob.d_in
    # D_k·D_{k+1} for the second rate pair; an end at rest keeps the interval's own flag (the
    # stop heading belongs to the motion that stops)
    dd = prob.direction[:H] * prob.direction[1:]
    dd[prob.rest[1:]] = 1.0
    ps[:, P_FIXED + 2 * n :] = dd
    ps[:, P_BOX] = (1.0, 0.0)
    if boxes is not None:
        ps[:, P_BOX.start] = np.cos(boxes.phi)
        ps[:, P_BOX.start + 1] = np.sin(boxes.phi)
    p[lay.ip_stage.ravel()] = ps.ravel()
    pg = np.zeros(lay.ip_global.size)
    lim = vehicle.steer_limits
    for i in range(n):
        half = 0.5 * (lim[i, 1] - lim[i, 0])
        pg[i] = min(prm.steer_margin * scale, prm.steer_margin_frac * scale * half, 0.5 * half)
    pg[n] = omega
    p[lay.ip_global] = pg
    return p


#: row groups whose rows a dwell stage makes identically zero (freed there)
_WHEEL_GROUPS = ("rate", "rate_i", "limit", "fixed", "half", "lateral", "slip")


def _constraint_bounds(
    prob: Problem, lay: Layout, vehicle: Vehicle, prm: OptimizerParams, margin: float
) -> tuple[np.ndarray, np.ndarray]:
    """(lbg, ubg) of every row group: dynamics equalities, limits with margins, one-sided rows;
    rows freed on a moving start, on dwells and for the ``disable``d groups."""
    lbg = np.full(lay.ng, -np.inf)
    ubg = np.full(lay.ng, np.inf)
    ig = lay.ig
    lbg[ig["dyn"].ravel()] = 0.0
    ubg[ig["dyn"].ravel()] = 0.0
    ubg[ig["speed"].ravel()] = (vehicle.max_wheel_speed * (1.0 - margin)) ** 2
    ubg[ig["accel"].ravel()] = (vehicle.max_wheel_accel * (1.0 - margin)) ** 2
    for group in ("rate", "rate_i", "half", "slip", "dwell"):  # one-sided: ≥ 0
        if group in ig:
            lbg[ig[group].ravel()] = 0.0
    if "limit" in ig:
        ubg[ig["limit"].ravel()] = 0.0
    for group in ("fixed", "lateral"):  # equalities
        if group in ig:
            lbg[ig[group].ravel()] = 0.0
            ubg[ig[group].ravel()] = 0.0
    if prob.start_moving:
        # Rows on the measured start alone are constants (validated up front): free them, so
        # a start exactly at a limit does not meet a margin it cannot satisfy.
        ubg[ig["speed"][0, 0::2]] = np.inf
        if "limit" in ig:
            ubg[ig["limit"][0, 0::3]] = np.inf
        for group in ("fixed", "lateral"):
            if group in ig:
                lbg[ig[group][0]], ubg[ig[group][0]] = -np.inf, np.inf
    dw = np.flatnonzero(prob.dwell)
    free = [g for g in _WHEEL_GROUPS if g in ig and dw.size]  # a dwell stage's wheel rows are zero
    for group in free:
        lbg[ig[group][dw].ravel()] = -np.inf
        ubg[ig[group][dw].ravel()] = np.inf
    for group in prm.disable:
        if group in ig:
            lbg[ig[group].ravel()] = -np.inf
            ubg[ig[group].ravel()] = np.inf
    return lbg, ubg


def _corridor_bounds(lbg: np.ndarray, ubg: np.ndarray, rows: np.ndarray, boxes: Corridor, shrink: float) -> None:
    """Box edges (shrunk by ``shrink``) as the bounds of the corridor rows (H, 3 samples × V
    vertices × 2 axes), in place."""
    nv = rows.shape[1] // 6
    lo = np.stack([boxes.u_lo, boxes.v_lo], axis=1) + shrink  # (H, 2)
    hi = np.stack([boxes.u_hi, boxes.v_hi], axis=1) - shrink
    lbg[rows.ravel()] = np.tile(lo, (1, 3 * nv)).ravel()
    ubg[rows.ravel()] = np.tile(hi, (1, 3 * nv)).ravel()


def extract(prob: Problem, w: np.ndarray, ocp: Ocp, vehicle: Vehicle, method: str) -> Trajectory:
    """Knots 0..H_out of the solution (the bucket padding dropped) as a Trajectory: body twists
    and wheel states chained knot to knot (flips consistent). At knots at rest the commanded
    angle is the heading of the adjacent motion, so a follower pre-steers."""
    lay = ocp.layout
    H = prob.H_out
    xs = w[lay.ix[: H + 1, :NX]]
    us = w[lay.iu[:H, :3]]
    dts = w[lay.iu[:H, 3]]
    xs[0] = prob.start_x
    xs[H, :3] = prob.goal  # the padding dwells hold it there (to the solver's tolerance)
    xs[H, 3:] = 0.0
    xs[prob.rest[: H + 1], 3:] = 0.0
    t = np.concatenate([[0.0], np.cumsum(np.maximum(dts, 0.0))])
    c, s = np.cos(xs[:, 2]), np.sin(xs[:, 2])
    vx = c * xs[:, 3] + s * xs[:, 4]
    vy = -s * xs[:, 3] + c * xs[:, 4]
    twist = np.column_stack([vx, vy, xs[:, 5]])
    n = vehicle.n_wheels
    steer = np.zeros((H + 1, n))
    speed = np.zeros((H + 1, n))
    direc = np.ones((H + 1, n))
    prev = None
    for k in range(H + 1):
        if prob.rest[k]:
            # At rest the wheel heading is that of its acceleration: towards the next motion
            # (or, at the end of a motion, the way it came), so the follower pre-steers.
            if k < H and not prob.dwell[k]:
                a, sign = us[k], 1.0
            elif k > 0 and not prob.dwell[k - 1]:
                a, sign = us[k - 1], -1.0
            else:
                a, sign = np.zeros(3), 1.0
            axb = c[k] * a[0] + s[k] * a[1]
            ayb = -s[k] * a[0] + c[k] * a[1]
            ws = wheel_states(vehicle, sign * axb, sign * ayb, sign * a[2], prev_steer=prev)
            steer[k] = ws.steer
            direc[k] = ws.direction
            speed[k] = 0.0
        else:
            ws = wheel_states(vehicle, vx[k], vy[k], xs[k, 5], prev_steer=prev)
            steer[k], speed[k], direc[k] = ws.steer, ws.speed, ws.direction
        prev = steer[k]
    return Trajectory(
        t=t, pose=xs[:, :3].copy(), twist=twist, steer=steer, speed=speed, direction=direc,
        phase=prob.phase[: H + 1].copy(), wheel_names=vehicle.wheel_names, method=method, vehicle=vehicle.name,
    )
