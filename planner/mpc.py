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
parameters, in stage order (per interval k: the state s_k, the controls u_k and the slacks of the
knots whose rows stage k holds), so every row is local to one stage. It is solved by
fatrop (:attr:`MpcParams.solver`), which exploits that structure, from the shifted previous
solution; a solve fatrop does not finish is redone by IPOPT from the same start (cold), so a
hard problem still gets a command. Why fatrop: on the bench's recorded problems a solve costs
~0.8 ms + 0.27 ms per iteration against IPOPT's ~2.3 ms + 0.85 ms (``benchmarks/mpc_replay_bench.py``),
which brought the bench's slowest solves (p99) under 10 ms for every method. ``solver="ipopt"``
solves the same NLP with IPOPT alone, warm-started with the previous multipliers.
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
from planner.codegen import compile_functions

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
    #: "fatrop" (IPOPT redoes a solve it does not finish) or "ipopt" (alone, multiplier warm start)
    solver: str = "fatrop"
    #: fatrop's tolerance: IPOPT's acceptable level here. At 1e-6 fatrop crawls on the dual
    #: infeasibility once it has the optimum (49–66 of 1,499 recorded OMNI problems ran into max_iter).
    fatrop_tol: float = 1e-4
    #: fatrop's first barrier parameter, and how far it pushes the start inside the bounds
    #: (bound_push = bound_frac): the shifted previous solution is close to the optimum, so start
    #: near the barrier's end and keep the start where it is. On the recorded bench problems
    #: (``benchmarks/mpc_replay_bench.py``, C-AWS / OMNI / W/O Smooth, 571 / 1,016 / 838 solves)
    #: iterations p50 11 / 8 / 11 → 5 / 4 / 6 and CPU p50 −45 / −22 / −37 % against 1e-2 with fatrop's
    #: default push, no IPOPT fallback instead of 1 / 1 / 0.
    fatrop_mu_init: float = 1e-4
    fatrop_bound_push: float = 1e-8
    #: fatrop has no wall-time limit: this bounds a solve (~0.3 ms an iteration) before IPOPT takes over
    fatrop_max_iter: int = 100
    #: evaluate the NLP's functions as compiled C (:mod:`planner.codegen`, cached on disk) instead
    #: of in CasADi's SX virtual machine, which took ~30 % of a fatrop solve (perf, replayed OMNI
    #: problems); without a compiler the VM runs them
    compile: bool = True
    compile_flags: tuple[str, ...] = ("-O1",)
    #: s, the deadline of a solve inside the 100 ms period: IPOPT alone (``solver="ipopt"``) gets all
    #: of it, IPOPT redoing a solve fatrop did not finish half (fatrop's 100 iterations take
    #: ~30 ms), so the two together stay inside the period; the follower counts a solve over it late
    max_wall_s: float = 0.08
    max_iter: int = 200  #: IPOPT; bounded in time by max_wall_s anyway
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
    iterations: int = 0  #: solver iterations (fatrop's plus IPOPT's when IPOPT redid the solve)
    fallback: bool = False  #: IPOPT redid a solve fatrop did not finish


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
    """The NLP of one (vehicle, params): its solver instances, bounds and layout. Shared by every
    :class:`Mpc` of that shape in a process (:data:`_BUILT`); the warm-start state stays per Mpc."""

    fatrop: ca.Function | None  #: the primary solver (None with ``solver="ipopt"``)
    cold: ca.Function  #: IPOPT from the shifted previous solution only (fatrop's fallback)
    warm: ca.Function | None  #: IPOPT with the previous multipliers too (``solver="ipopt"``)
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    idx_s: np.ndarray  #: (N+1, 6) indices of the knot states in x
    idx_u: np.ndarray  #: (N, 3) indices of the controls
    idx_e: np.ndarray  #: (4·N,) indices of the slacks, knots 1..N
    rate_rows: int
    #: a casadi Function's work memory is not shared safely across threads
    lock: threading.Lock = field(default_factory=threading.Lock)

    @property
    def nx(self) -> int:
        """Decision variables."""
        return int(self.lbx.size)


#: Built NLPs by (vehicle, params). Why: building one costs ~0.2–0.4 s (the SX rows, the solver
#: instances, loading the compiled functions; the first build of a shape on a machine also compiles
#: them, 5–9 s), and the lockstep bench starts a follower for every trial (400 per run); a follower
#: node builds one per process either way. Few shapes exist per process (methods × rate rows).
_BUILT = BoundedLru(16, 64 * MB, name="MPC cache")

SOLVERS = ("fatrop", "ipopt")


class Mpc:
    """Build once; :meth:`solve` each cycle with the measured state and the reference window."""

    def __init__(self, vehicle: Vehicle, params: MpcParams | None = None) -> None:
        self.vehicle = vehicle
        self.params = p = params or MpcParams()
        if p.solver not in SOLVERS:
            raise ValueError(f"MpcParams.solver {p.solver!r}: use one of {', '.join(SOLVERS)}")
        self.n = p.horizon
        key = (vehicle, p)
        built = _BUILT.get(key)
        if built is None:
            built = _BUILT.setdefault(key, self._build())
        self._built = built
        self.rate_rows = built.rate_rows  #: steering-rate rows in the NLP (0 with ``steer_lead_s=None``)
        self._last: MpcSolution | None = None
        self._lam_x: np.ndarray | None = None
        self._lam_g: np.ndarray | None = None

    def _build(self) -> _Built:
        """The stage-ordered NLP with every reference and the commanded wheel angles as parameters.

        Stage k < N holds s_k, u_k and the slacks of knot k (knot 0 is the measurement and has
        none; the last stage carries knot N's too). Its rows are the dynamics to s_{k+1} and knot
        k's wheel rows; the last stage's also knot N's, written with s_N = Φ(s_{N−1}, u_{N−1}) —
        exact, the dynamics being the double integrator — so every row is stage-local, as fatrop's
        structure needs. The measured state is fixed through the bounds of s_0 (per solve).
        """
        p, n, veh = self.params, self.n, self.vehicle
        S = [ca.SX.sym(f"s{k}", 6) for k in range(n + 1)]
        U = [ca.SX.sym(f"u{k}", 3) for k in range(n)]
        E = [ca.SX.sym(f"e{k}", 4) for k in range(n + 1)]  # E[k]: knot k's slacks (E[0] unused)
        ref = ca.SX.sym("ref", 6, n + 1)
        # per wheel: the unit vector of the rolling line it was last commanded to (body frame)
        line = ca.SX.sym("line", 2, veh.n_wheels)
        s_rows = ca.horzcat(*S[:n], self.step(S[n - 1], U[n - 1]))  # knot N's rows in stage N-1's variables
        u_mat, e_mat = ca.horzcat(*U), ca.horzcat(*E[1:])
        g: list[Any] = []
        lbg: list[float] = []
        ubg: list[float] = []
        equality: list[bool] = []
        ng: list[int] = []
        nu: list[int] = []
        parts: list[Any] = []
        idx_s: list[np.ndarray] = []  # where each block of x sits, filled as it is appended
        idx_u: list[np.ndarray] = []
        idx_e: list[np.ndarray] = []
        off = 0  # the length of x so far
        cost: Any = 0
        self.rate_rows = 0  # counted by _wheel_rows
        for k in range(n):
            g.append(S[k + 1] - self.step(S[k], U[k]))
            lbg += [0.0] * 6
            ubg += [0.0] * 6
            equality += [True] * 6
            cost += self.control_cost(U[k])
            rows = _Rows()
            knots = ([k] if k >= 1 else []) + ([n] if k == n - 1 else [])
            for kk in knots:
                self._wheel_rows(rows, kk, s_rows, u_mat, e_mat[:, kk - 1], line)
                cost += p.w_slack * ca.sum1(E[kk])
            g += rows.g
            lbg += rows.lb
            ubg += rows.ub
            equality += [lo == hi for lo, hi in zip(rows.lb, rows.ub, strict=True)]
            ng.append(len(rows.lb))
            nu.append(3 + 4 * len(knots))
            parts += [S[k], U[k]] + [E[kk] for kk in knots]
            idx_s.append(off + np.arange(6))
            idx_u.append(off + 6 + np.arange(3))
            off += 9
            for _ in knots:
                idx_e.append(off + np.arange(4))
                off += 4
        idx_s.append(off + np.arange(6))
        parts.append(S[n])
        cost = self._add_tracking_cost(cost, ca.horzcat(*S), ref)
        x = ca.vertcat(*parts)
        nx = int(x.shape[0])
        lay = (np.array(idx_s), np.array(idx_u), np.concatenate(idx_e))
        lbx, ubx = self._variable_bounds(nx, *lay)
        nlp = {"x": x, "p": ca.vertcat(ca.vec(ref), ca.vec(line)), "f": cost, "g": ca.vertcat(*g)}
        cold_opts, warm_opts = self.solver_options()
        structure = {"structure_detection": "manual", "N": n, "nx": [6] * (n + 1), "nu": [*nu, 0],
                     "ng": [*ng, 0], "equality": equality}
        if p.solver == "fatrop":  # IPOPT, the fallback, has half the deadline (MpcParams.max_wall_s)
            specs = {"cold": ("follower_mpc_cold", "ipopt", {**cold_opts, "ipopt.max_wall_time": 0.5 * p.max_wall_s}),
                     "fatrop": ("follower_mpc_fatrop", "fatrop", {**self.fatrop_options(), **structure})}
        else:
            specs = {"cold": ("follower_mpc_cold", "ipopt", cold_opts), "warm": ("follower_mpc", "ipopt", warm_opts)}
        solvers = {k: ca.nlpsol(name, plugin, nlp, opts) for k, (name, plugin, opts) in specs.items()}
        if p.compile:
            solvers = _compiled(solvers, specs, nlp, p.compile_flags) or solvers
        fatrop, warm, cold = solvers.get("fatrop"), solvers.get("warm"), solvers["cold"]
        lbg_a, ubg_a = np.array(lbg), np.array(ubg)
        for a in (lbx, ubx, lbg_a, ubg_a, *lay):
            a.setflags(write=False)
        return _Built(fatrop, cold, warm, lbx, ubx, lbg_a, ubg_a, *lay, rate_rows=self.rate_rows)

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

    def _variable_bounds(self, nx: int, idx_s: np.ndarray, idx_u: np.ndarray,
                         idx_e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Yaw rate on the states, yaw acceleration on the controls, slack ≥ 0 (s_0 is fixed to the
        measurement per solve)."""
        p, vehicle = self.params, self.vehicle
        lbx = np.full(nx, -np.inf)
        ubx = np.full(nx, np.inf)
        rate = p.margin * vehicle.max_yaw_rate
        lbx[idx_s[1:, 5]], ubx[idx_s[1:, 5]] = -rate, rate
        lbx[idx_u[:, 2]], ubx[idx_u[:, 2]] = -vehicle.max_yaw_accel, vehicle.max_yaw_accel
        lbx[idx_e] = 0.0
        return lbx, ubx

    def fatrop_options(self) -> dict[str, Any]:
        """The fatrop instance's options (``benchmarks/mpc_replay_bench.py`` replays recorded
        problems with variants of them)."""
        p = self.params
        return {"print_time": False, "error_on_fail": False,
                "fatrop": {"print_level": 0, "tol": p.fatrop_tol, "mu_init": p.fatrop_mu_init,
                           "bound_push": p.fatrop_bound_push, "bound_frac": p.fatrop_bound_push,
                           "max_iter": p.fatrop_max_iter}}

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

    def initial_guess(self, s0: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Warm start, states (N+1, 6) and controls (N, 3): the previous solution shifted by one
        interval, else the reference at rest."""
        n = self.n
        if self._last is not None and self._last.ok:
            st = np.vstack([self._last.states[1:], self._last.states[-1:]])
            ctl = np.vstack([self._last.controls[1:], self._last.controls[-1:]])
        else:
            st = ref.T.copy()
            ctl = np.zeros((n, 3))
        st[0] = s0
        return st, ctl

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
        b, n = self._built, self.n
        s0, ref = np.asarray(s0, dtype=float), np.asarray(ref, dtype=float)
        bad = [name for name, a in (("s0", s0), ("ref", ref), ("wheel_angles", wheel_angles))
               if a is not None and not np.all(np.isfinite(a))]
        if bad:  # fatrop would spin on them, and a non-finite s_0 bound is refused outright
            log.warning("MPC input %s not finite: no solve this period", ", ".join(bad))
            return MpcSolution(np.zeros((n + 1, 6)), np.zeros((n, 3)), False, f"non-finite {', '.join(bad)}", 0.0, 0.0)
        st, ctl = self.initial_guess(s0, ref)
        x0 = np.zeros(b.nx)
        x0[b.idx_s] = st
        x0[b.idx_u] = ctl
        lbx, ubx = b.lbx.copy(), b.ubx.copy()
        lbx[b.idx_s[0]] = ubx[b.idx_s[0]] = s0
        ang = np.mean(self.vehicle.steer_limits, axis=1) if wheel_angles is None else np.asarray(wheel_angles)
        pv = np.concatenate([ref.T.reshape(-1), np.column_stack([np.cos(ang), np.sin(ang)]).reshape(-1)])
        args: dict[str, Any] = {"x0": x0, "p": pv, "lbx": lbx, "ubx": ubx, "lbg": b.lbg, "ubg": b.ubg}
        fallback = False
        with b.lock:
            t0 = time.perf_counter()
            if b.fatrop is not None:
                out, status, ok, iterations = _run(b.fatrop, args)
                if not ok:  # IPOPT, from the same start, gives the command
                    fallback = True
                    log.debug("fatrop did not finish (%s) after %d iterations: IPOPT redoes the solve",
                              status, iterations)
                    out, status, ok, more = _run(b.cold, args)
                    iterations += more
            else:
                solver = b.cold
                if self._lam_x is not None and self._lam_g is not None and b.warm is not None:
                    args["lam_x0"], args["lam_g0"] = self._lam_x, self._lam_g
                    solver = b.warm
                out, status, ok, iterations = _run(solver, args)
            solve_s = time.perf_counter() - t0
        x = np.asarray(out["x"]).reshape(-1)
        sol = MpcSolution(x[b.idx_s].reshape(n + 1, 6), x[b.idx_u].reshape(n, 3), ok, status, solve_s,
                          float(np.max(x[b.idx_e])) if n else 0.0, iterations, fallback)
        if ok:
            self._last = sol
            if b.fatrop is None:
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


def _compiled(solvers: dict[str, ca.Function], specs: dict[str, tuple[str, str, dict[str, Any]]],
              nlp: dict[str, Any], flags: tuple[str, ...]) -> dict[str, ca.Function] | None:
    """The same solvers on compiled copies of the functions CasADi derived for them (objective,
    rows, gradients, Jacobian, Hessian: each solver's own ``get_function``), or None when nothing
    could be compiled (then logged by :func:`planner.codegen.compile_functions`)."""
    unique: dict[str, ca.Function] = {}
    wanted: dict[str, dict[str, str]] = {}
    for key, solver in solvers.items():
        wanted[key] = {}
        for name in solver.get_function():
            fn = solver.get_function(name)
            # functions shared by the instances (same structure) are compiled once
            plugin = specs[key][1]
            cname = f"caws_mpc_{name}_{plugin}" if name in ("nlp_grad_f", "nlp_hess_l") else f"caws_mpc_{name}"
            if cname not in unique:
                args = fn.sx_in()
                unique[cname] = ca.Function(cname, args, fn.call(args), fn.name_in(), fn.name_out())
            wanted[key][name] = cname
    what = "the follower MPC's NLP functions (else the CasADi VM runs them)"
    try:
        built = compile_functions(list(unique.values()), flags, name="caws_mpc", subdir="mpc", what=what)
        if built is None:
            return None
        return _on_compiled(dict(zip(unique, built[0], strict=True)), wanted, specs, nlp)
    except RuntimeError as exc:  # a library that will not load (e.g. a noexec cache directory)
        log.warning("using %s failed (%s): the CasADi VM runs them", what, str(exc).strip()[-300:])
        return None


def _on_compiled(ext: dict[str, ca.Function], wanted: dict[str, dict[str, str]],
                 specs: dict[str, tuple[str, str, dict[str, Any]]], nlp: dict[str, Any]) -> dict[str, ca.Function]:
    """The solvers of ``specs`` on the compiled functions ``ext`` (``wanted``: per solver, CasADi's
    name of each function and its compiled one)."""
    # the solvers call these under CasADi's names: MX wrappers around the compiled functions
    w, pp = ca.MX.sym("x", nlp["x"].numel()), ca.MX.sym("p", nlp["p"].numel())
    mx_nlp = {"x": w, "p": pp, "f": ext["caws_mpc_nlp_f"](w, pp), "g": ext["caws_mpc_nlp_g"](w, pp)}
    out = {}
    for key, (name, plugin, opts) in specs.items():
        cache = {}
        for fname, cname in wanted[key].items():
            if fname in ("nlp_f", "nlp_g"):
                continue
            e = ext[cname]
            syms: list[ca.MX] = [ca.MX.sym(e.name_in(i), e.sparsity_in(i)) for i in range(e.n_in())]
            cache[fname] = ca.Function(fname, syms, e.call(syms), e.name_in(), e.name_out())
        out[key] = ca.nlpsol(name, plugin, mx_nlp, {**opts, "cache": cache})
    return out


def _run(solver: ca.Function, args: dict[str, Any]) -> tuple[dict[str, Any], str, bool, int]:
    """One solver call: its outputs, return status, whether it gives a usable command (converged,
    or IPOPT's acceptable level, and finite), and its iterations."""
    out = solver(**args)
    stats = solver.stats()
    status = stats.get("return_status", "?")
    if not isinstance(status, str):  # fatrop's is a number: CasADi's name for it
        status = str(stats.get("unified_return_status", status))
    ok = bool(stats.get("success", False)) or status == "Solved_To_Acceptable_Level"
    ok = ok and bool(np.all(np.isfinite(np.asarray(out["x"]))))
    return out, status, ok, int(stats.get("iter_count", 0))
