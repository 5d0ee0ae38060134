"""The follower's model-predictive controller: the C-AWS model over a short horizon, fixed dt.

Model (the optimizer's, paper eqs. 1–7): world-frame state ``s = [x, y, θ, ẋ, ẏ, θ̇]`` driven by
accelerations ``u = [ẍ, ÿ, θ̈]`` held constant over each interval (a double integrator, which the
zero-order-hold discretisation below integrates exactly). Wheel contact velocities come from the
body-frame twist through :func:`bridge.model.kinematics.wheel_velocity`; the steering limit is the
paper's cross-product constraint :func:`bridge.model.kinematics.limit_product` ≤ 0; wheel speed,
wheel contact acceleration (eq. 7, with the centripetal term), yaw rate and yaw acceleration are
bounded; and the steering rate is bounded against the wheels' *actual* state: at knot k each
wheel's rolling line lies within ``ω·(t_k − lead)`` of the angle it was last commanded to (a
cone on the line, so it holds through the 180° flip and says nothing at rest). Without it, the
first command of a start from rest (or after a stop) is free to point anywhere the position
correction wants, and the wheels turn while the drives already push (tyre scrub, which the
lockstep runs' slide ratio measures).

Wheel constraints are *soft* (L1 slack with a large weight): the measured state of a real robot
can sit slightly outside a limit (slip, noise), and an infeasible QP at 10 Hz would leave the
robot without a command. The first state is the measurement (hard).

The NLP is built once per (vehicle, params) with every reference and the commanded wheel angles as
parameters, solved with IPOPT warm-started from the shifted previous solution (two solver
instances of the one NLP: barrier settings for a cold and for a warm start).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from bridge.model.kinematics import contact_acceleration, limit_product, wheel_velocity
from bridge.model.vehicle import Vehicle
from planner.cache import MB, BoundedLru

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class MpcParams:
    """Tunables of the follower's MPC (SI units)."""

    horizon: int = 10  #: intervals
    dt: float = 0.1  #: s per interval (= the follower period)
    w_pos: float = 60.0  #: weight on position error (1/m²)
    w_yaw: float = 60.0  #: weight on heading error (1/rad²)
    w_vel: float = 1.0  #: weight on velocity error against the reference
    w_acc: float = 0.2  #: weight on linear acceleration
    w_yaw_acc: float = 0.2  #: weight on yaw acceleration
    w_terminal: float = 5.0  #: multiplier of the tracking weights at the last knot
    w_slack: float = 1.0e3  #: L1 weight of wheel-constraint slack
    max_wall_s: float = 0.08  #: IPOPT wall-time limit per solve (the deadline inside 100 ms)
    max_iter: int = 200  #: bounded in time by max_wall_s anyway
    tol: float = 1e-6  #: IPOPT tol
    acceptable_tol: float = 1e-4  #: IPOPT acceptable_tol (after acceptable_iter such iterations)
    acceptable_iter: int = 1  #: one acceptable iteration suffices at 10 Hz (tracking unchanged)
    margin: float = 0.98  #: fraction of each limit the MPC plans with (room for tracking)
    #: s, how far ahead of "now" the knot lies whose angles the wheels were last commanded to
    #: (the follower sends the state one period plus its command lead ahead, and sets this to its
    #: lead): from there on each wheel's rolling line may turn at the steering-rate limit.
    #: None: no steering-rate rows.
    steer_lead_s: float | None = 0.1
    #: rad, the least turn a knot may ask for (DBC angle steps, the servo's lag)
    steer_floor_rad: float = 0.01


@dataclass(frozen=True)
class MpcSolution:
    """One solve: the planned states and controls, and how it went."""

    states: np.ndarray  #: (N+1, 6) world frame
    controls: np.ndarray  #: (N, 3)
    ok: bool
    status: str
    solve_s: float
    max_slack: float


class _Rows:
    """Constraint rows with their bounds, in the order they are added."""

    def __init__(self) -> None:
        self.g: list[Any] = []
        self.lb: list[float] = []
        self.ub: list[float] = []

    def add(self, row: Any, lb: float, ub: float, count: int = 1) -> None:
        self.g.append(row)
        self.lb += [lb] * count
        self.ub += [ub] * count


@dataclass(frozen=True, eq=False)
class _Built:
    """The NLP of one (vehicle, params): its two solver instances, bounds and sizes. Shared by every
    :class:`Mpc` of that shape in a process (:data:`_BUILT`); the warm-start state stays per Mpc."""

    cold: ca.Function
    warm: ca.Function
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    nx: int
    n_s: int
    rate_rows: int
    #: a casadi Function's work memory is not shared safely across threads
    lock: threading.Lock = field(default_factory=threading.Lock)


#: Built NLPs by (vehicle, params). Why: building one costs ~0.15 s (the SX rows, then two IPOPT
#: instances), and the lockstep bench starts a follower for every trial (400 per run); a follower
#: node builds one per process either way. Few shapes exist per process (methods × rate rows).
_BUILT = BoundedLru(16, 64 * MB, name="MPC cache")


class Mpc:
    """Build once; :meth:`solve` each cycle with the measured state and the reference window."""

    def __init__(self, vehicle: Vehicle, params: MpcParams | None = None) -> None:
        self.vehicle = vehicle
        self.params = p = params or MpcParams()
        self.n = p.horizon
        key = (vehicle, p)
        built = _BUILT.get(key)
        if built is None:
            built = _BUILT.setdefault(key, self._build())
        self._built = built
        self.rate_rows = built.rate_rows  #: steering-rate rows in the NLP (0 with ``steer_lead_s=None``)
        self._nx, self._n_s = built.nx, built.n_s
        self._lbx, self._ubx, self._lbg, self._ubg = built.lbx, built.ubx, built.lbg, built.ubg
        self._cold, self._warm = built.cold, built.warm
        self._last: MpcSolution | None = None
        self._lam_x: np.ndarray | None = None
        self._lam_g: np.ndarray | None = None

    def _build(self) -> _Built:
        """The NLP with every reference and the commanded wheel angles as parameters."""
        p, n = self.params, self.n
        s = ca.SX.sym("s", 6, n + 1)
        u = ca.SX.sym("u", 3, n)
        # per knot k ≥ 1: one slack per wheel-constraint family
        e = ca.SX.sym("e", 4, n)
        s0 = ca.SX.sym("s0", 6)
        ref = ca.SX.sym("ref", 6, n + 1)
        # per wheel: the unit vector of the rolling line it was last commanded to (body frame)
        line = ca.SX.sym("line", 2, self.vehicle.n_wheels)
        rows = _Rows()
        self.rate_rows = 0  # counted by _wheel_rows
        rows.add(s[:, 0] - s0, 0.0, 0.0, 6)
        cost = self._dynamics(rows, s, u)
        for k in range(1, n + 1):
            self._wheel_rows(rows, k, s, u, e[:, k - 1], line)
            cost += p.w_slack * ca.sum1(e[:, k - 1])
        cost = self._add_tracking_cost(cost, s, ref)
        x = ca.vertcat(ca.vec(s), ca.vec(u), ca.vec(e))
        nx, n_s = int(x.shape[0]), 6 * (n + 1)
        lbx, ubx = self._variable_bounds(nx, n_s)
        nlp = {"x": x, "p": ca.vertcat(s0, ca.vec(ref), ca.vec(line)), "f": cost, "g": ca.vertcat(*rows.g)}
        cold, warm = self._solvers(nlp)
        for a in (lbx, ubx):
            a.setflags(write=False)
        lbg, ubg = np.array(rows.lb), np.array(rows.ub)
        lbg.setflags(write=False)
        ubg.setflags(write=False)
        return _Built(cold, warm, lbx, ubx, lbg, ubg, nx, n_s, self.rate_rows)

    def _dynamics(self, rows: _Rows, s: Any, u: Any) -> Any:
        """The zero-order-hold double integrator as equality rows; returns the control cost."""
        cost: Any = 0
        for k in range(self.n):
            acc = u[:, k]
            rows.add(s[:, k + 1] - self.step(s[:, k], acc), 0.0, 0.0, 6)
            cost += self.control_cost(acc)
        return cost

    def step(self, state: Any, acc: Any) -> Any:
        """The state one interval on under constant acceleration ``acc`` (the exact zero-order
        hold of the double integrator)."""
        dt = self.params.dt
        pos, vel = state[0:3], state[3:6]
        return ca.vertcat(pos + vel * dt + 0.5 * acc * dt * dt, vel + acc * dt)

    def control_cost(self, acc: Any) -> Any:
        """One interval's acceleration cost."""
        p = self.params
        return p.w_acc * (acc[0] ** 2 + acc[1] ** 2) + p.w_yaw_acc * acc[2] ** 2

    def _wheel_rows(self, rows: _Rows, k: int, s: Any, u: Any, slack: Any, line: Any) -> None:
        """Knot k's soft wheel rows: speed, steering rate against the commanded lines, steering
        limit, contact acceleration (eq. 7); S-AWS: no lateral velocity (hard)."""
        p, vehicle, n = self.params, self.vehicle, self.n
        vmax = p.margin * vehicle.max_wheel_speed
        amax = p.margin * vehicle.max_wheel_accel
        th, vx_w, vy_w, om = s[2, k], s[3, k], s[4, k], s[5, k]
        c, si = ca.cos(th), ca.sin(th)
        vbx, vby = c * vx_w + si * vy_w, -si * vx_w + c * vy_w
        acc = u[:, min(k, n - 1)] if k < n else u[:, n - 1]
        turn = self._turn_bound(k)
        for i, w in enumerate(vehicle.wheels):
            wx_, wy_ = wheel_velocity(vbx, vby, om, w.x, w.y)
            rows.add(wx_**2 + wy_**2 - slack[0], -ca.inf, vmax**2)
            if turn is not None:
                # Steering rate against the wheels' actual state: the rolling line at knot k
                # lies within ω·(t_k − lead) of the commanded line, either direction
                # (|h × u|² ≤ sin²(bound)·|h|², flip-free, vacuous at rest). The optimizer's
                # rate rows bound the change between samples and say nothing at zero speed,
                # where a start's tracking corrections would otherwise pick any direction and
                # the wheels turn while the drives already push (tyre scrub).
                cross = wx_ * line[1, i] - wy_ * line[0, i]
                rows.add(cross**2 - math.sin(turn) ** 2 * (wx_**2 + wy_**2) - slack[3], -ca.inf, 0.0)
                self.rate_rows += 1
            if not w.unlimited:
                # normalised by the speed scale so the slack is comparable across speeds
                rows.add(limit_product(wx_, wy_, w.steer_min, w.steer_max) - slack[1], -ca.inf, 0.0)
            # contact acceleration (eq. 7) in the world frame: the wheel offset rotated into it
            wxw, wyw = c * w.x - si * w.y, si * w.x + c * w.y
            ax, ay = contact_acceleration(acc[0], acc[1], acc[2], om, wxw, wyw)
            rows.add(ax**2 + ay**2 - slack[2], -ca.inf, amax**2)
        if vehicle.symmetric:
            rows.add(vby, 0.0, 0.0)

    def _add_tracking_cost(self, cost: Any, s: Any, ref: Any) -> Any:
        """``cost`` plus the pose and velocity error against the reference at every knot (the last
        one weighted up)."""
        p, n = self.params, self.n
        for k in range(n + 1):
            wt = p.w_terminal if k == n else 1.0
            d = s[:, k] - ref[:, k]
            cost += wt * (p.w_pos * (d[0] ** 2 + d[1] ** 2) + p.w_yaw * d[2] ** 2)
            cost += wt * p.w_vel * (d[3] ** 2 + d[4] ** 2 + d[5] ** 2)
        return cost

    def _variable_bounds(self, nx: int, n_s: int) -> tuple[np.ndarray, np.ndarray]:
        """Yaw rate on the states, yaw acceleration on the controls, slack ≥ 0."""
        p, vehicle, n = self.params, self.vehicle, self.n
        lbx = np.full(nx, -np.inf)
        ubx = np.full(nx, np.inf)
        for k in range(1, n + 1):
            lbx[6 * k + 5] = -p.margin * vehicle.max_yaw_rate
            ubx[6 * k + 5] = p.margin * vehicle.max_yaw_rate
        for k in range(n):
            lbx[n_s + 3 * k + 2] = -vehicle.max_yaw_accel
            ubx[n_s + 3 * k + 2] = vehicle.max_yaw_accel
        lbx[n_s + 3 * n :] = 0.0
        return lbx, ubx

    def _solvers(self, nlp: dict[str, Any]) -> tuple[ca.Function, ca.Function]:
        """(cold, warm) IPOPT instances of the one NLP."""
        cold, warm = self.solver_options()
        return ca.nlpsol("follower_mpc_cold", "ipopt", nlp, cold), ca.nlpsol("follower_mpc", "ipopt", nlp, warm)

    def solver_options(self) -> tuple[dict[str, Any], dict[str, Any]]:
        """The IPOPT options of the (cold, warm) instances (``benchmarks/mpc_replay_bench.py``
        replays recorded problems with variants of them)."""
        p = self.params
        opts: dict[str, Any] = {
            "ipopt.print_level": 0,
            "print_time": False,
            "ipopt.sb": "yes",
            "ipopt.max_iter": p.max_iter,
            "ipopt.max_wall_time": p.max_wall_s,
            "ipopt.tol": p.tol,
            "ipopt.acceptable_tol": p.acceptable_tol,
            "ipopt.acceptable_iter": p.acceptable_iter,
            "ipopt.warm_start_init_point": "yes",
            "ipopt.mu_init": 1e-3,
            "ipopt.linear_solver": "mumps",
            # MUMPS' own scaling of this small, well-scaled KKT system costs ~15 % of a solve
            # (lockstep OMNI, 3 pairs: CPU p50 3.4 -> 2.9 ms, same iteration counts)
            "ipopt.mumps_scaling": 0,
            "ipopt.mumps_permuting_scaling": 0,
        }
        #: from scratch (a new trajectory, after a rest): a moderate barrier (``opts``).
        # Warm-started from the shifted previous solution and its multipliers: start the barrier
        # near the previous one's end and keep the iterate where it was (far fewer iterations
        # than a cold start, tracking unchanged); from scratch this barrier struggles.
        warm: dict[str, Any] = {**opts, "ipopt.mu_init": 1e-5, "ipopt.warm_start_bound_push": 1e-6,
                "ipopt.warm_start_mult_bound_push": 1e-6, "ipopt.warm_start_slack_bound_push": 1e-6}
        return opts, warm

    def initial_guess(self, s0: np.ndarray, ref: np.ndarray) -> np.ndarray:
        """Warm start: the previous solution shifted by one interval, else the reference."""
        n = self.n
        if self._last is not None and self._last.ok:
            st = np.vstack([self._last.states[1:], self._last.states[-1:]])
            st[0] = s0
            ctl = np.vstack([self._last.controls[1:], self._last.controls[-1:]])
        else:
            st = ref.T.copy()
            st[0] = s0
            ctl = np.zeros((n, 3))
        return np.concatenate([st.reshape(-1), ctl.reshape(-1), np.zeros(4 * n)])

    def _turn_bound(self, k: int) -> float | None:
        """rad, how far knot ``k``'s rolling lines may lie from the commanded ones (None: no row;
        beyond 90° a line constraint says nothing)."""
        p = self.params
        if p.steer_lead_s is None:
            return None
        turn = max(p.margin * self.vehicle.max_steer_rate * (k * p.dt - p.steer_lead_s), p.steer_floor_rad)
        return turn if turn < 0.5 * math.pi else None

    def solve(self, s0: np.ndarray, ref: np.ndarray, wheel_angles: np.ndarray | None = None) -> MpcSolution:
        """Solve for the measured state ``s0`` (6,) and the reference ``ref`` (6, N+1), world frame.

        :param wheel_angles: (n_wheels,) rad, the angles the wheels were last commanded to (what
            the VCU holds at rest); None: the middle of each range.
        """
        n = self.n
        x0 = self.initial_guess(s0, ref)
        ang = np.mean(self.vehicle.steer_limits, axis=1) if wheel_angles is None else np.asarray(wheel_angles)
        pv = np.concatenate([s0, ref.T.reshape(-1), np.column_stack([np.cos(ang), np.sin(ang)]).reshape(-1)])
        args = {"x0": x0, "p": pv, "lbx": self._lbx, "ubx": self._ubx, "lbg": self._lbg, "ubg": self._ubg}
        solver = self._cold
        if self._lam_x is not None and self._lam_g is not None:
            args["lam_x0"], args["lam_g0"] = self._lam_x, self._lam_g
            solver = self._warm
        with self._built.lock:
            t0 = time.perf_counter()
            out = solver(**args)
            solve_s = time.perf_counter() - t0
            stats = solver.stats()
        status = str(stats.get("return_status", "?"))
        ok = bool(stats.get("success", False)) or status in ("Solved_To_Acceptable_Level",)
        x = np.asarray(out["x"]).reshape(-1)
        if not np.all(np.isfinite(x)):
            ok = False
        states = x[: self._n_s].reshape(n + 1, 6)
        controls = x[self._n_s : self._n_s + 3 * n].reshape(n, 3)
        max_slack = float(np.max(x[self._n_s + 3 * n :])) if n else 0.0
        sol = MpcSolution(states, controls, ok, status, solve_s, max_slack)
        if ok:
            self._last = sol
            self._lam_x = np.asarray(out["lam_x"]).reshape(-1)
            self._lam_g = np.asarray(out["lam_g"]).reshape(-1)
        return sol

    def shifted_previous(self, steps: int = 1) -> MpcSolution | None:
        """The last good plan advanced by ``steps`` intervals (for a missed deadline)."""
        if self._last is None or steps > self.n:
            return None
        st = np.vstack([self._last.states[steps:]] + [self._last.states[-1:]] * steps)
        ctl = np.vstack([self._last.controls[steps:]] + [np.zeros((1, 3))] * steps)
        return MpcSolution(st, ctl, True, "shifted", 0.0, self._last.max_slack)

    def reset(self) -> None:
        """Forget the warm start (new trajectory)."""
        self._last = None
        self._lam_x = self._lam_g = None


def world_to_body(state: np.ndarray) -> tuple[float, float, float]:
    """Body-frame twist (vx, vy, wz) of a world-frame state row [x, y, θ, ẋ, ẏ, θ̇]."""
    th = float(state[2])
    c, s = math.cos(th), math.sin(th)
    return (float(c * state[3] + s * state[4]), float(-s * state[3] + c * state[4]), float(state[5]))
