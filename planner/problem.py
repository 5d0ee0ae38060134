"""The optimizer's problem set-up: its tunables, the start state, and the knot grid read from a search path.

:func:`Problem.prepare` turns a search path (piecewise-constant twists, direction flags D_w, phases
M) into the data of one NLP on a knot grid: reference poses and twists, rest knots and dwells,
direction flags, the dwell coupling and a warm start. It is pure (numpy only) and shared by
:mod:`planner.optimizer` (which solves it), :mod:`planner.corridor` (which grows one box per grid
interval) and :mod:`planner.nlp_io` (which turns it into solver inputs); keeping it here is what
lets those modules import each other one way only.

How the search path is read
---------------------------

- Knot k's twist drives interval k; the last knot is the goal at rest; a zero twist marks a dwell
  (both ends at rest). A phase change between knots k and k+1 makes both keyframes at rest (paper
  G_M), i.e. that interval is a dwell too. The start is at rest iff the measured start state is.
- A *limited* wheel can only reverse its rolling direction at rest (rotating about one wheel of the
  baggage carrier would need another wheel at 90°): where D_w of a limited wheel flips between two
  moving intervals, a dwell is inserted (the search should have put a phase boundary there).
  Every wheel whose servo stops counts as limited here, a ±90° one too
  (:attr:`bridge.model.vehicle.Wheel.continuous`): its line can cross 90° only by a swing.
  For a moving start, D_w of the first interval comes from the start state itself.
- The knot grid is the path's, with steps longer than ``max_step`` or turning more than
  ``max_turn_step`` split: between knots the paper's model (constant world-frame acceleration)
  deviates from a rolling motion by about ``|v|·Δθ²/8``.
- A move from rest to rest gets two intervals at least: with one constant acceleration per
  interval, a single interval at rest at both ends cannot move at all. For a vehicle with fixed
  (locked) wheels a turning step from or to rest gets :data:`REST_TURN_PIECES` at least: such an
  interval moves along one world direction, so it must be straight for a locked wheel to roll.
- ``refine`` multiplies the pieces of chosen reference intervals (the corridor's refinement: see
  :func:`planner.optimizer.optimize_detailed`).
- Optionally (:attr:`OptimizerParams.buckets`) the grid is padded with dwells at the goal up to a
  horizon bucket; the padding is dropped from the output.

Warm start: poses from the path; velocities from its twists, retimed by a forward/backward pass so
that starting and stopping respect half the wheel acceleration limit (the search jumps from cruise
to rest in one step); controls by finite differences; dt from that profile.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from bridge.model.kinematics import wheel_states, wheel_velocity
from bridge.model.se2 import compose, se2_exp
from bridge.model.trajectory import Trajectory
from bridge.model.vehicle import Vehicle
from planner.ocp import ModelOptions, SolverOptions, bucket_horizon
from planner.verify import VerifyParams

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class OptimizerParams:
    """Every tunable of the optimizer (frozen; part of the NLP cache key where structural)."""

    model: ModelOptions = field(default_factory=ModelOptions)
    solver: SolverOptions = field(default_factory=SolverOptions)
    verify: VerifyParams = field(default_factory=VerifyParams)
    dt_min: float = 0.02  #: s, lower bound of every interval (paper's G_t)
    dt_max: float = 1.0  #: s, upper bound of a moving interval
    #: Relative margin on the wheel-speed, wheel-acceleration, steering-rate and yaw limits of the
    #: NLP (the samples are exact; between them the motion may bulge by second-order terms).
    margin: float = 0.01
    #: rad, shrinks each steering range (at most ``steer_margin_frac``·range/2): the angle bulges
    #: between the NLP's samples by up to ~0.3°, which the verifier would flag
    steer_margin: float = 6e-3
    steer_margin_frac: float = 0.05
    corridor_margin: float = 0.05  #: m, box shrink for the vertex bulge between samples
    corridor_sample: float = 0.2  #: m, spacing of the distance-field samples certifying a box free
    corridor_step: float = 0.25  #: m, growth step of each box side
    #: m, how far each box side may grow beyond the reference (the task term keeps the optimum
    #: near the reference anyway, and every growth step costs distance-field samples)
    corridor_max_grow: float = 1.0
    #: times the reference intervals whose box cannot be certified free are halved (and retried)
    corridor_refine: int = 3
    obstacle_margin: float = 0.0  #: m, extra clearance every box (hence the footprint) keeps
    retries: int = 2  #: re-solves with margins × ``margin_growth`` after a failed verification
    margin_growth: float = 3.0
    #: solver tried once more (from the search guess, margins × ``margin_growth``) when every
    #: attempt of ``solver.solver`` failed; None: no fallback
    fallback_solver: str | None = "ipopt"
    #: s, reference intervals longer than this are split into equal sub-intervals (more knots where
    #: the search took long steps, so between-knot deviations stay small)
    max_step: float = 0.6
    #: rad, reference intervals turning more than this are split too: between knots the paper's
    #: world-frame double integrator deviates from a rolling (nonholonomic) motion by ~|v|·Δθ²/8
    max_turn_step: float = 0.25
    #: NLP horizons: None (default) solves each problem on its exact horizon (an NLP is built per
    #: horizon, then cached); a tuple of buckets pads a problem of H intervals with dwells at the
    #: goal up to the smallest bucket ≥ H, so fewer NLPs are built — but padded NLPs take fatrop
    #: far longer to solve (``benchmarks/optimize_bench.py --buckets``).
    buckets: tuple[int, ...] | None = None
    zero_twist: float = 1e-9  #: a reference twist with every |component| below this is a dwell
    #: constraint groups to switch off (the verifier still checks everything unless told to skip
    #: the matching check: ``verify.skip``, as the OMNI method does for the steering rate)
    disable: tuple[str, ...] = ()


@dataclass(frozen=True)
class StartState:
    """The measured state the trajectory must start from (hard constraint).

    ``frame="body"``: (vx, vy) are body-frame m/s (as odometry reports them); ``frame="world"``:
    they are world-frame ẋ, ẏ. ``wz`` is rad/s either way.
    """

    x: float
    y: float
    yaw: float
    vx: float = 0.0
    vy: float = 0.0
    wz: float = 0.0
    frame: str = "body"

    def world_velocity(self) -> tuple[float, float, float]:
        if self.frame == "world":
            return self.vx, self.vy, self.wz
        if self.frame != "body":
            raise ValueError(f"StartState.frame must be 'body' or 'world', got {self.frame!r}")
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return c * self.vx - s * self.vy, s * self.vx + c * self.vy, self.wz

    def body_velocity(self) -> tuple[float, float, float]:
        vxw, vyw, wz = self.world_velocity()
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return c * vxw + s * vyw, -s * vxw + c * vyw, wz


def arc_poses(pose: np.ndarray, twist: np.ndarray, tau: np.ndarray | float) -> np.ndarray:
    """Poses after driving the constant body twists (..., 3) for ``tau`` s from ``pose`` (..., 3)."""
    tw = np.asarray(twist, dtype=float)
    zeta = tw * (np.asarray(tau, dtype=float)[..., None] if np.ndim(tau) else tau)
    return compose(pose, se2_exp(zeta))


def twist_between(p0: np.ndarray, p1: np.ndarray, dt: float) -> np.ndarray:
    """Constant body twist that moves pose p0 to p1 in time dt: the SE(2) logarithm *without*
    wrapping the yaw change (the reference yaw is continuous, and so must the grid's stay;
    :func:`bridge.model.se2.se2_log` wraps it to [−π, π))."""
    dth = float(p1[2] - p0[2])
    c, s = math.cos(p0[2]), math.sin(p0[2])
    dx, dy = p1[0] - p0[0], p1[1] - p0[1]
    bx, by = c * dx + s * dy, -s * dx + c * dy
    if abs(dth) < 1e-9:
        a, b = 1.0, 0.0
    else:
        a, b = math.sin(dth) / dth, (1.0 - math.cos(dth)) / dth
    det = a * a + b * b
    vx = (a * bx + b * by) / det
    vy = (-b * bx + a * by) / det
    return np.array([vx / dt, vy / dt, dth / dt])


@dataclass
class _Reference:
    """The search path per reference interval, flags read (see the module notes)."""

    pose: np.ndarray  #: (Hr+1, 3), yaw continuous and aligned with the start; ends = start, goal
    goal: np.ndarray  #: (3,) goal pose, yaw aligned with the reference
    dt: np.ndarray  #: (Hr,)
    dwell: np.ndarray  #: bool (Hr,)
    phase: np.ndarray  #: (Hr+1,)
    direction: np.ndarray  #: (Hr+1, N) ±1

    @property
    def n(self) -> int:
        return int(self.dt.size)


def _read_reference(
    ref: Trajectory, vehicle: Vehicle, start: StartState, goal: np.ndarray, start_moving: bool, prm: OptimizerParams
) -> _Reference:
    """Align the yaw with the start, pin the ends to start and goal, and read dwells and D_w."""
    hr = ref.n_knots - 1
    pose = np.array(ref.pose, dtype=float)
    yaw = np.unwrap(pose[:, 2])
    yaw += 2.0 * math.pi * round((start.yaw - yaw[0]) / (2.0 * math.pi))
    pose[:, 2] = yaw
    g = np.array(goal, dtype=float)
    g[2] += 2.0 * math.pi * round((yaw[-1] - g[2]) / (2.0 * math.pi))
    pose[0] = (start.x, start.y, start.yaw)
    pose[-1] = g
    tw = np.array(ref.twist, dtype=float)
    phase = np.asarray(ref.phase, dtype=int)
    zero = np.all(np.abs(tw[:hr]) <= prm.zero_twist, axis=1)
    dwell = zero | (phase[:-1] != phase[1:])
    if start_moving and dwell[0]:
        log.warning("reference starts with a keyframe but the start state is moving; ignoring it")
        dwell[0] = False
    if np.any(dwell & ~zero):
        log.info("phase change on moving reference interval(s) %s: a dwell", np.flatnonzero(dwell & ~zero))
    dt = np.maximum(np.diff(np.asarray(ref.t, dtype=float)), 1e-9)
    direction = np.where(np.asarray(ref.direction, dtype=float) < 0.0, -1.0, 1.0)
    if start_moving:  # the measured start decides the rolling direction of the first interval
        limited = np.array([not w.continuous for w in vehicle.wheels])
        ws = wheel_states(vehicle, *start.body_velocity(), guard=False)
        direction[0] = np.where(limited & (ws.speed != 0.0), ws.direction, direction[0])
    out = _Reference(pose, g, dt, dwell, phase, direction)
    return _insert_flip_dwells(out, np.asarray(ref.steer, dtype=float), vehicle, prm)


def _insert_flip_dwells(r: _Reference, steer: np.ndarray, vehicle: Vehicle, prm: OptimizerParams) -> _Reference:
    """A limited wheel reverses its rolling direction only at rest: where D_w flips between two
    moving intervals (the search should have put a phase boundary there), insert a dwell long
    enough to re-steer."""
    limited = np.array([not w.continuous for w in vehicle.wheels])
    flips = [
        k for k in range(1, r.n)
        if not r.dwell[k - 1] and not r.dwell[k] and np.any(limited & (r.direction[k - 1] != r.direction[k]))
    ]
    if not flips:
        return r
    log.info("direction flags flip on moving knot(s) %s: inserting rest dwells there", flips)
    ins = np.array(flips)
    resteer = np.max(np.abs(steer[ins] - steer[ins - 1]), axis=1) / vehicle.max_steer_rate
    return _Reference(
        pose=np.insert(r.pose, ins, r.pose[ins], axis=0),
        goal=r.goal,
        dt=np.insert(r.dt, ins, np.maximum(resteer, prm.dt_min)),
        dwell=np.insert(r.dwell, ins, True),
        phase=np.insert(r.phase, ins, r.phase[ins]),
        direction=np.insert(r.direction, ins, r.direction[ins], axis=0),
    )


def _piece_counts(r: _Reference, start_moving: bool, prm: OptimizerParams, refine: dict[int, int] | None,
                  rest_turn_pieces: int = 1) -> np.ndarray:
    """Grid intervals per reference interval: long or sharply turning steps split evenly, a move
    from rest to rest in two pieces at least, a turning step from or to rest in
    ``rest_turn_pieces`` at least, ``refine`` factors applied."""
    turn = np.abs(np.diff(r.pose[:, 2]))
    need = np.maximum(np.ceil(r.dt / prm.max_step - 1e-9), np.ceil(turn / prm.max_turn_step - 1e-9))
    # A move from rest to rest needs two intervals at least: with one constant acceleration
    # per interval, zero velocity at both ends of a single interval means no motion at all.
    from_rest = np.concatenate([[not start_moving], r.dwell[:-1]])
    to_rest = np.concatenate([r.dwell[1:], [True]])
    need = np.where(from_rest & to_rest, np.maximum(need, 2), need)
    if rest_turn_pieces > 1:
        need = np.where((from_rest | to_rest) & (turn > 1e-9), np.maximum(need, rest_turn_pieces), need)
    counts = np.where(r.dwell, 1, np.maximum(1, need)).astype(int)
    for k, factor in (refine or {}).items():
        if 0 <= k < r.n and not r.dwell[k]:
            counts[k] *= int(factor)
    return counts


@dataclass
class _Grid:
    """The knot grid (H intervals; the last ``H − H_out`` are goal padding)."""

    pose: np.ndarray  #: (H+1, 3)
    twist: np.ndarray  #: (H, 3)
    dt: np.ndarray  #: (H,)
    dwell: np.ndarray  #: bool (H,) reference dwells (the rest flags follow from them)
    phase: np.ndarray  #: (H+1,)
    direction: np.ndarray  #: (H+1, N)
    source: np.ndarray  #: (H+1,) reference knot of each grid knot


def _knot_grid(r: _Reference, counts: np.ndarray, horizon: int, n_wheels: int, prm: OptimizerParams) -> _Grid:
    """Split each reference interval into ``counts[k]`` equal pieces along its constant-twist arc,
    then pad with dwells at the goal up to ``horizon`` (not by splitting steps further: that made
    the NLPs measurably harder, with iteration outliers)."""
    H, H_out = horizon, int(counts.sum())
    gp = np.zeros((H + 1, 3))
    gtw = np.zeros((H, 3))
    gdt = np.zeros(H)
    gdw = np.zeros(H, dtype=bool)
    gph = np.zeros(H + 1, dtype=int)
    gdir = np.ones((H + 1, n_wheels))
    src = np.zeros(H + 1, dtype=int)
    j = 0
    for k in range(r.n):
        twist = np.zeros(3) if r.dwell[k] else twist_between(r.pose[k], r.pose[k + 1], r.dt[k])
        h = r.dt[k] / counts[k]
        for q in range(counts[k]):
            gp[j] = r.pose[k] if q == 0 else arc_poses(r.pose[k], twist, q * h)
            gtw[j], gdt[j], gdw[j] = twist, h, r.dwell[k]
            gph[j], gdir[j], src[j] = r.phase[k], r.direction[k], k
            j += 1
    gp[H_out:] = r.pose[r.n]
    gdw[H_out:] = True
    gdt[H_out:] = prm.dt_min
    gph[H_out:], gdir[H_out:], src[H_out:] = r.phase[r.n], r.direction[r.n], r.n
    return _Grid(gp, gtw, gdt, gdw, gph, gdir, src)


def _rest_and_resume(grid: _Grid, start_moving: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(rest knots, dwell intervals, d_in, resume): the dwell coupling couples the heading a wheel
    stopped with and the one it starts with again by the time spent at rest."""
    H = grid.dt.size
    rest = np.zeros(H + 1, dtype=bool)
    rest[:-1] |= grid.dwell
    rest[1:] |= grid.dwell
    rest[H] = True
    rest[0] = not start_moving
    dwell = rest[:-1] & rest[1:]
    d_in = np.ones((H, grid.direction.shape[1]))
    resume = np.zeros(H, dtype=bool)
    last_moving = None
    for k in range(H):
        if not dwell[k]:
            # moving again after a stop (a dwell, or a single knot at rest)
            if k > 0 and rest[k] and last_moving is not None:
                resume[k] = True
                d_in[k] = grid.direction[last_moving]
            last_moving = k
    return rest, dwell, d_in, resume


@dataclass
class Problem:
    """The data of one optimization problem on the (possibly resampled) knot grid."""

    H: int  #: intervals of the NLP (the knot grid, padded with dwells at the goal to the bucket)
    H_out: int  #: intervals of the knot grid proper (the output has H_out + 1 knots)
    ref_pose: np.ndarray  #: (H+1, 3) reference poses, yaw continuous and aligned with the start
    ref_twist: np.ndarray  #: (H, 3) body twist of each reference interval (from the poses)
    ref_dt: np.ndarray  #: (H,)
    rest: np.ndarray  #: bool (H+1,) knots where the body is at rest
    dwell: np.ndarray  #: bool (H,) intervals with both ends at rest
    direction: np.ndarray  #: (H+1, N) ±1, D_w of the interval starting at each knot
    d_in: np.ndarray  #: (H, N) ±1, D of the last moving interval before the dwell ending at knot k
    resume: np.ndarray  #: bool (H,) intervals that start moving after a dwell (coupling active)
    start_x: np.ndarray  #: (6,) world state
    goal: np.ndarray  #: (3,) goal pose, yaw aligned with the reference
    phase: np.ndarray  #: (H+1,)
    start_moving: bool
    source_knot: np.ndarray  #: (H+1,) reference knot each grid knot lies in (floor)
    guess_w: np.ndarray  #: (H+1, 6) warm-start states
    guess_u: np.ndarray  #: (H, 3) warm-start controls
    guess_dt: np.ndarray  #: (H,)

    @classmethod
    def prepare(
        cls,
        ref: Trajectory,
        vehicle: Vehicle,
        start: StartState,
        goal: np.ndarray,
        prm: OptimizerParams,
        refine: dict[int, int] | None = None,
    ) -> Problem:
        """Flags, the knot grid (the path's knots, long steps split) and the warm start.

        ``refine`` maps an interval of the (dwell-inserted) reference to a factor its piece count
        is multiplied by: where no certified-free corridor box contains a long sweep, shorter
        pieces get smaller boxes. The flag rules are in the module notes.
        """
        vxw, vyw, wz = start.world_velocity()
        start_x = np.array([start.x, start.y, start.yaw, vxw, vyw, wz])
        start_moving = bool(np.any(np.abs(start_x[3:]) > 0.0))
        # 1. the reference per interval: aligned yaw, dwells, D_w, rest dwells where D_w flips
        r = _read_reference(ref, vehicle, start, goal, start_moving, prm)
        # 2. the knot grid, padded up to the horizon bucket
        counts = _piece_counts(r, start_moving, prm, refine, _rest_turn_pieces(vehicle, prm))
        H_out = int(counts.sum())
        H = bucket_horizon(H_out, prm.buckets)
        grid = _knot_grid(r, counts, H, vehicle.n_wheels, prm)
        # 3. rest knots, dwells and the dwell coupling
        rest, dwell, d_in, resume = _rest_and_resume(grid, start_moving)
        # 4. warm start: poses from the path; its twists, retimed so that speeding up and stopping
        # respect (half) the wheel acceleration limit
        wv, dtg = retime(vehicle, grid.pose, grid.twist, grid.dt, rest, start_x, prm)
        w0 = np.column_stack([grid.pose, wv])
        u0 = (wv[1:] - wv[:-1]) / dtg[:, None]
        u0[dwell] = 0.0
        return cls(
            H=H, H_out=H_out, ref_pose=grid.pose, ref_twist=grid.twist, ref_dt=grid.dt, rest=rest, dwell=dwell,
            direction=grid.direction, d_in=d_in, resume=resume, start_x=start_x, goal=r.goal, phase=grid.phase,
            start_moving=start_moving, source_knot=grid.source, guess_w=w0, guess_u=u0, guess_dt=dtg,
        )


#: grid pieces at least of a turning reference step that starts or ends at rest, for a vehicle with
#: fixed (locked) wheels. Within an interval that starts (ends) at rest the paper's model moves
#: along one world direction, so a locked wheel rolls at the interval's far knot only if the body
#: does not turn over it: that piece must be straight. Split, the straight piece is a short one
#: and the warm start (which turns throughout) is close to it; unsplit the solver stalled in local
#: infeasibility. Measured on 20 car-park pairs (plan(..., work_budget=True)), shipped bicycle /
#: rear-symmetric layout: 15 / – verified unsplit, 19 / 18 in three pieces, 20 / 19 in four.
REST_TURN_PIECES = 4


def _rest_turn_pieces(vehicle: Vehicle, prm: OptimizerParams) -> int:
    """:data:`REST_TURN_PIECES` for a vehicle with a fixed wheel (range below
    :attr:`ModelOptions.fixed_steer_range`), else 1 (no change to the grid)."""
    fixed = any(not w.unlimited and w.steer_range < prm.model.fixed_steer_range for w in vehicle.wheels)
    return REST_TURN_PIECES if fixed else 1


def _rot(yaw: np.ndarray, vx: np.ndarray, vy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    c, s = np.cos(yaw), np.sin(yaw)
    return c * vx - s * vy, s * vx + c * vy


def _body_twist(x: np.ndarray) -> tuple[float, float, float]:
    c, s = math.cos(x[2]), math.sin(x[2])
    return c * x[3] + s * x[4], -s * x[3] + c * x[4], float(x[5])


def _turn_from_start(tw: np.ndarray, start: tuple[float, float, float], dt: np.ndarray, rate: float) -> np.ndarray:
    """Knot twists whose body-frame travel direction leaves the moving start's at most ``rate``
    rad/s (speeds kept): the wheels cannot re-steer faster, and a guess that jumps to the path's
    direction in one interval (a start moving along x on a diagonal path) violates the steering
    rows by ~1 there — fatrop then spent ~140 of its 161 toy iterations in tiny steps."""
    a0 = math.atan2(start[1], start[0])
    t = np.concatenate([[0.0], np.cumsum(dt)])
    out = tw.copy()
    for k in range(1, tw.shape[0]):
        speed = math.hypot(tw[k, 0], tw[k, 1])
        if speed <= 1e-9:
            continue
        d = math.remainder(math.atan2(tw[k, 1], tw[k, 0]) - a0, 2.0 * math.pi)
        cap = rate * t[k]
        if abs(d) <= cap:
            break  # the path's own direction is reachable from here on
        a = a0 + math.copysign(cap, d)
        out[k, 0], out[k, 1] = speed * math.cos(a), speed * math.sin(a)
    return out


def retime(
    vehicle: Vehicle,
    pose: np.ndarray,
    twist: np.ndarray,
    dt: np.ndarray,
    rest: np.ndarray,
    start_x: np.ndarray,
    prm: OptimizerParams,
) -> tuple[np.ndarray, np.ndarray]:
    """Knot velocities (world) and interval times of an acceleration-limited speed profile.

    The path metric is the largest wheel contact displacement of each interval, so a turn in
    place is timed like a drive. Returns ``(vel (H+1, 3), dt (H,))``.
    """
    H = dt.size
    px, py = vehicle.positions[:, 0], vehicle.positions[:, 1]
    cw = np.array([np.max(np.hypot(*wheel_velocity(t[0], t[1], t[2], px, py))) for t in twist])  # m/s
    dist = cw * dt  # m per interval (contact metric)
    a = 0.5 * vehicle.max_wheel_accel
    cap = np.zeros(H + 1)  # speed cap at each knot (contact metric): the slower adjacent interval
    cap[:H] = cw
    cap[1:] = np.where(cap[1:] > 0.0, np.minimum(cap[1:], cw), cw)
    cap[rest] = 0.0
    v0 = float(np.max(np.hypot(*wheel_velocity(*_body_twist(start_x), px, py))))
    cap[0] = v0
    sig = cap.copy()
    for k in range(H):  # forward: speeding up
        sig[k + 1] = min(sig[k + 1], math.sqrt(sig[k] ** 2 + 2.0 * a * dist[k]))
    for k in range(H - 1, -1, -1):  # backward: stopping
        sig[k] = min(sig[k], math.sqrt(sig[k + 1] ** 2 + 2.0 * a * dist[k]))
    sig[0] = v0
    avg = 0.5 * (sig[:-1] + sig[1:])
    dtg = np.where((avg > 1e-6) & (dist > 0.0), dist / np.maximum(avg, 1e-6), dt)
    dtg = np.clip(dtg, prm.dt_min, prm.dt_max)
    # knot velocity: the adjacent intervals' twists (averaged), scaled to the profile speed
    both = np.zeros((H + 1, 3))
    both[:H] += twist
    both[1:] += twist
    cnt = np.zeros(H + 1)
    cnt[:H] += 1
    cnt[1:] += 1
    tw = both / cnt[:, None]
    sw = np.array([np.max(np.hypot(*wheel_velocity(t[0], t[1], t[2], px, py))) for t in tw])
    f = np.where(sw > 1e-9, sig / np.maximum(sw, 1e-9), 0.0)
    tw = tw * f[:, None]
    if v0 > 0.0:
        tw = _turn_from_start(tw, _body_twist(start_x), dtg, 0.5 * vehicle.max_steer_rate)
    vel = np.zeros((H + 1, 3))
    vel[:, 0], vel[:, 1] = _rot(pose[:, 2], tw[:, 0], tw[:, 1])
    vel[:, 2] = tw[:, 2]
    vel[rest] = 0.0
    vel[0] = start_x[3:]
    return vel, dtg
