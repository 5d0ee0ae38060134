"""The search's expansion model: what driving one primitive from a node's wheel state costs.

A node carries its wheel state (:class:`WheelState`); an edge is one constant-twist manoeuvre timed
from that state by :class:`EdgeModel` (time cost in seconds, phase changes where a wheel must flip its
direction flag, see :mod:`planner.search`'s docstring, "What an edge costs"). The same model times
the search's successor batches, and the goal connector's segments (:func:`time_segments`), so a path's
knot spacing is its time cost whichever way an edge was found. :func:`successor_poses` places a
primitive table's end poses at a node (the first step of every expansion).

Separate from the search loop so the timing rules can be tested on hand-built states.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bridge.model.se2 import compose_terms, wrap_angle
from bridge.model.vehicle import Vehicle
from planner.primitives import ManoeuvreSet, min_duration, min_duration_t


@dataclass(frozen=True)
class WheelState:
    """What a node carries besides its pose (vehicle wheel order)."""

    steer: np.ndarray  #: (N,) rad, NaN = unknown (the start, when not given)
    dflag: np.ndarray  #: (N,) int, D_w ∈ {−1, +1}; 0 = not defined yet
    rate: np.ndarray  #: (N+1,) signed wheel speeds (m/s) and the yaw rate (rad/s)
    moving: bool  #: False only at the start (at rest)


@dataclass(frozen=True)
class EdgeBatch:
    """The timing and outcome of P candidate edges from one state."""

    feasible: np.ndarray  #: (P,) bool
    cost: np.ndarray  #: (P,) s = wait + dt
    dt: np.ndarray  #: (P,) s, duration of the move
    wait: np.ndarray  #: (P,) s, at-rest time before the move (braking + re-steering)
    stop: np.ndarray  #: (P,) bool, the edge starts with a phase change
    steer: np.ndarray  #: (P, N)
    dflag: np.ndarray  #: (P, N) int8
    rate: np.ndarray  #: (P, N+1)


class EdgeModel:
    """Edge timing of one vehicle: Δg from the state before an edge and the edge's manoeuvre."""

    def __init__(self, vehicle: Vehicle) -> None:
        n = vehicle.n_wheels
        self.n = n
        self.accel = np.concatenate([np.full(n, vehicle.max_wheel_accel), [vehicle.max_yaw_accel]])
        self.accel_t = self.accel[:, None]
        self.steer_rate = vehicle.max_steer_rate
        lim = vehicle.steer_limits
        self.continuous = (lim[:, 1] - lim[:, 0]) >= 2.0 * math.pi - 1e-9

    def _dsteer(self, ang: np.ndarray, steer: np.ndarray, still: np.ndarray) -> np.ndarray:
        d = ang - steer
        if self.continuous.any():
            d = np.where(self.continuous, wrap_angle(d), d)
        return np.where(still | ~np.isfinite(d), 0.0, np.abs(d))

    def step(self, state: WheelState, moves: ManoeuvreSet, *, end_at_rest: bool = False) -> EdgeBatch:
        """Time P candidate manoeuvres from ``state``.

        Option A rolls on: every wheel keeps its D_w flag, steers while moving (dt ≥ steering
        time) and changes speed within dt. Option B stops first (phase change): brake every
        actuator (``max |rate|/accel``), re-steer at rest to the representation needing the least
        steering, and go from rest. For all-limited vehicles the representation is forced, so B is
        only used where A would break a flag; with wheels that have both representations B is also
        taken wherever it is faster (flipping can beat swinging a wheel round).
        """
        if moves.forced:
            return self._step_forced(state, moves, end_at_rest)
        return self._step_free(state, moves, end_at_rest)

    def _step_forced(self, state: WheelState, mv: ManoeuvreSet, end_at_rest: bool) -> EdgeBatch:
        # Hot path of the search (all-limited vehicles): wheels × manoeuvres layout, no fancy indexing.
        p_count = mv.size
        rolls = mv.rolls_t
        known = np.isfinite(state.steer)
        steer0 = np.where(known, state.steer, 0.0)[:, None]
        dsteer = np.abs(mv.angle_t - steer0)
        if not known.all():
            dsteer *= known[:, None]
        t_re = (dsteer * rolls).max(axis=0) / self.steer_rate
        feasible = mv.reps.feasible
        dt = mv.dt_rest_stop.copy() if end_at_rest else mv.dt_rest.copy()
        if state.moving:
            flag = state.dflag[:, None]
            same = ((mv.dflag_t == flag) | ~rolls | (flag == 0)).all(axis=0)
            rows = np.flatnonzero(same)
            if rows.size == p_count:
                dt = min_duration_t(mv.disp_t, state.rate[:, None], self.accel_t, np.maximum(mv.t_min, t_re),
                                    end_at_rest=end_at_rest)
            elif rows.size:
                dt[rows] = min_duration_t(mv.disp_t[:, rows], state.rate[:, None], self.accel_t,
                                          np.maximum(mv.t_min[rows], t_re[rows]), end_at_rest=end_at_rest)
            t_stop = float(np.max(np.abs(state.rate) / self.accel))
            wait = np.where(same, 0.0, t_stop + t_re)
            stop = ~same
        else:
            wait = t_re
            stop = np.zeros(p_count, dtype=bool)
        steer = np.where(rolls, mv.angle_t, state.steer[:, None]).T
        dflag = np.where(rolls, mv.dflag_t, state.dflag[:, None]).T
        rate = (mv.disp_t / dt).T
        cost = np.where(feasible, wait + dt, np.inf)
        return EdgeBatch(feasible, cost, dt, wait, stop, steer, dflag, rate)

    def _step_free(self, state: WheelState, mv: ManoeuvreSet, end_at_rest: bool) -> EdgeBatch:
        reps = mv.reps
        arc = reps.arc
        p_count = arc.shape[0]
        still = mv.still
        ok0, ok1 = reps.ok[..., 0], reps.ok[..., 1]
        d0 = self._dsteer(reps.angle[..., 0], state.steer, still)
        d1 = self._dsteer(reps.angle[..., 1], state.steer, still)
        dth = mv.zeta[:, 2:3]
        near = ok1 & (~ok0 | (d1 < d0))  # the representation needing the least steering

        def timed(rep1: np.ndarray, lower: np.ndarray, rate0: np.ndarray) -> tuple[np.ndarray, ...]:
            disp = np.concatenate([arc * np.where(rep1, -1.0, 1.0), dth], axis=1)
            dts = min_duration(disp, rate0, self.accel, lower, end_at_rest=end_at_rest)
            ang = np.where(rep1, reps.angle[..., 1], reps.angle[..., 0])
            steer = np.where(still, state.steer, ang)
            dflag = np.where(still, state.dflag, np.where(rep1, -1, 1)).astype(np.int8)
            return dts, steer, dflag, disp / dts[:, None]

        feasible = reps.feasible
        t_re_b = np.max(np.where(near, d1, d0), axis=1) / self.steer_rate
        dt_b, steer_b, dflag_b, rate_b = timed(near, mv.t_min, np.zeros(self.n + 1))
        if not state.moving:
            cost = np.where(feasible, t_re_b + dt_b, np.inf)
            return EdgeBatch(feasible, cost, dt_b, t_re_b, np.zeros(p_count, bool), steer_b, dflag_b, rate_b)
        wait_b = float(np.max(np.abs(state.rate) / self.accel)) + t_re_b
        keep1 = np.broadcast_to((state.dflag == -1)[None, :], arc.shape)
        keep1 = np.where((state.dflag == 0)[None, :], near, keep1)
        ok_a = feasible & np.all(still | np.where(keep1, ok1, ok0), axis=1)
        t_re_a = np.max(np.where(keep1, d1, d0), axis=1) / self.steer_rate
        dt_a, steer_a, dflag_a, rate_a = timed(keep1, np.maximum(mv.t_min, t_re_a), state.rate)
        cost_a = np.where(ok_a, dt_a, np.inf)
        cost_b = np.where(feasible, wait_b + dt_b, np.inf)
        use_b = cost_b < cost_a
        pick = use_b[:, None]
        return EdgeBatch(
            feasible=feasible & (ok_a | use_b),
            cost=np.where(use_b, cost_b, cost_a),
            dt=np.where(use_b, dt_b, dt_a),
            wait=np.where(use_b, wait_b, 0.0),
            stop=use_b,
            steer=np.where(pick, steer_b, steer_a),
            dflag=np.where(pick, dflag_b, dflag_a).astype(np.int8),
            rate=np.where(pick, rate_b, rate_a),
        )


class MemoStepper:
    """:meth:`EdgeModel.step` of one fixed manoeuvre set (the search's primitive table), memoised by
    the wheel state it starts from.

    Why: a node's wheel state is what the manoeuvre into it left behind, and most manoeuvres run at
    their speed limits, so the same few hundred states (steering angles, D_w flags, rates) recur
    across thousands of expansions (about 80 % of the steps on the car-park benchmark). The step is
    a pure function of the state, so a hit returns exactly the batch a fresh step would compute.
    The memo is bounded (oldest entries evicted first); the returned batches are shared, read-only.
    """

    def __init__(self, model: EdgeModel, moves: ManoeuvreSet, capacity: int = 2048) -> None:
        self.model = model
        self.moves = moves
        self.capacity = int(capacity)
        self._memo: dict[tuple[bytes, bytes, bytes, bool], EdgeBatch] = {}
        self.hits = 0
        self.misses = 0

    def step(self, state: WheelState) -> EdgeBatch:
        """``model.step(state, moves)``, from the memo when this state was seen before."""
        key = (state.steer.tobytes(), state.dflag.tobytes(), state.rate.tobytes(), state.moving)
        eb = self._memo.get(key)
        if eb is not None:
            self.hits += 1
            return eb
        self.misses += 1
        eb = self.model.step(state, self.moves)
        for arr in (eb.feasible, eb.cost, eb.dt, eb.wait, eb.stop, eb.steer, eb.dflag, eb.rate):
            arr.setflags(write=False)
        if len(self._memo) >= self.capacity:
            del self._memo[next(iter(self._memo))]
        self._memo[key] = eb
        return eb


@dataclass(frozen=True)
class Edge:
    """One timed edge of a path (what :func:`planner.assembly.assemble` turns into knots)."""

    zeta: np.ndarray  #: (3,) integrated twist
    dt: float  #: s, duration of the move
    wait: float  #: s, at-rest time before it (braking + re-steering)
    steer: np.ndarray  #: (N,) rad
    dflag: np.ndarray  #: (N,) D_w flags
    rate: np.ndarray  #: (N+1,) wheel speeds and yaw rate
    phase: int  #: manoeuvre phase M of the move

def successor_poses(pose: np.ndarray, ends: tuple[np.ndarray, np.ndarray, np.ndarray]
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World (x, y, θ) arrays of the relative end poses ``ends`` = (dx, dy, dθ) driven from ``pose``
    (SE(2) composition with scalar cos/sin: the expansion's first step, once per popped node)."""
    px, py, pth = (float(v) for v in pose)
    ex, ey, eth = ends
    sx, sy = compose_terms(px, py, math.cos(pth), math.sin(pth), ex, ey)
    return sx, sy, pth + eth


def split_segment(zeta: np.ndarray, max_arc: float, yaw_max: float) -> list[np.ndarray]:
    """Split a connection segment into equal edges no longer than a primitive (``max_arc`` of the
    control centre, ``yaw_max`` of yaw), so goal connections have the search's knot spacing."""
    n = max(1, math.ceil(max(math.hypot(zeta[0], zeta[1]) / max_arc, abs(zeta[2]) / yaw_max) - 1e-9))
    return [zeta / n] * n


def time_segments(model: EdgeModel, vehicle: Vehicle, state: WheelState, phase: int,
                  segments: tuple[np.ndarray, ...] | list[np.ndarray], max_arc: float,
                  yaw_max: float) -> tuple[float, list[Edge]] | None:
    """Time a goal connection edge by edge from ``state`` (``phase``: the node's manoeuvre phase),
    each segment split by :func:`split_segment`; the last edge ends at rest.

    :returns: (total time in s, edges), or None if a segment is not feasible for the wheels.
    """
    pieces = [p for z in segments for p in split_segment(np.asarray(z, dtype=float), max_arc, yaw_max)]
    moves = ManoeuvreSet.build(vehicle, np.array(pieces))
    if not bool(np.all(moves.reps.feasible)):
        return None
    edges: list[Edge] = []
    total = 0.0
    last = len(pieces) - 1
    for k, z in enumerate(pieces):
        eb = model.step(state, moves.take(slice(k, k + 1)), end_at_rest=(k == last))  # (views, no copies)
        if not bool(eb.feasible[0]):
            return None
        if bool(eb.stop[0]):
            phase += 1
        edges.append(Edge(z, float(eb.dt[0]), float(eb.wait[0]), eb.steer[0].copy(), eb.dflag[0].copy(),
                          eb.rate[0].copy(), phase))
        total += float(eb.cost[0])
        state = WheelState(eb.steer[0], eb.dflag[0], eb.rate[0], True)
    return total, edges
