"""The closed loop in **lockstep**: follower core + VCU core + sim core in one process, one clock.

Simulated time advances in fixed physics ticks (100 Hz); the VCU core runs every 20 ms, the
follower core every 100 ms; CAN frames pass between the VCU and the sim as ``can.Message``
objects exactly as they would cross the bus (encoded, with counters and CRCs), and the follower
sees the pose the sim publishes at 50 Hz. Nothing waits on a wall clock, so a run is
deterministic and much faster than real time — what the benchmark runs. The real-time process
set runs the very same cores behind their shells.

:mod:`sim` does not import :mod:`vcu` or :mod:`planner` (DESIGN §2): the cores are found through
the ``caws.cores`` entry points (``vcu`` → ``vcu.core``, ``follower`` → ``planner.follower``,
``planner`` → ``planner.methods``), the same "backends are data" registry pattern python-can uses
for its interfaces; :mod:`bridge.model.cores` says, as Protocols, what each of them must offer.
"""

from __future__ import annotations

import importlib
import logging
import time
from dataclasses import dataclass, field, replace
from functools import cache
from importlib.metadata import entry_points
from types import ModuleType
from typing import TYPE_CHECKING, Literal, overload

import can
import numpy as np

from bridge.can.codec import WHEEL_CMD, CanCodec, cycle_time_s
from bridge.model.cores import (
    FollowerCoreLike,
    FollowerModule,
    FollowerParamsLike,
    PlannerModule,
    VcuCoreLike,
    VcuModule,
)
from bridge.model.trajectory import Trajectory
from bridge.model.vehicle import Vehicle
from sim.bus_check import LimitChecker, Report
from sim.core import SimCore
from sim.metrics import RunRecord
from sim.params import SimParams

if TYPE_CHECKING:
    from bridge.model.maps import OccupancyMap

log = logging.getLogger(__name__)

#: The VCU core as the runner sees it: its input classes are opaque (built by the module's own
#: constructors and handed back to the same module's core).
VcuCores = VcuModule[object, object, object, object]
#: The follower core as the runner sees it (its pose samples are opaque).
FollowerCores = FollowerModule[FollowerParamsLike, object]

Pose = tuple[float, float, float]


@overload
def core_module(name: Literal["vcu"]) -> VcuCores: ...
@overload
def core_module(name: Literal["follower"]) -> FollowerCores: ...
@overload
def core_module(name: Literal["planner"]) -> PlannerModule: ...
def core_module(name: str) -> VcuCores | FollowerCores | PlannerModule | ModuleType:
    """The module registered as core ``name`` in the ``caws.cores`` entry points.

    Typed with its Protocol (:mod:`bridge.model.cores`); the modules themselves are not checked
    here (an entry point is data), tests/test_cores.py checks that the registered ones satisfy them.
    """
    return _load_core(name)


@cache
def _load_core(name: str) -> ModuleType:
    for ep in entry_points(group="caws.cores"):
        if ep.name == name:
            return importlib.import_module(ep.value)
    raise LookupError(f"no '{name}' core registered (entry points caws.cores); is the package installed?")


def violation_counts(report: Report) -> dict[str, int]:
    """Violations of a :class:`sim.bus_check.Report` counted by kind (angle, rate, speed, ...)."""
    counts: dict[str, int] = {}
    for v in report.violations:
        counts[v.kind] = counts.get(v.kind, 0) + 1
    return counts


def vcu_cycle_s() -> float:
    """s, the VCU's cycle: the DBC's ``GenMsgCycleTime`` of ``WHEEL_CMD_*`` (50 Hz)."""
    return cycle_time_s(WHEEL_CMD["FL"])


@dataclass(frozen=True)
class LockstepParams:
    """Clocks and limits of a lockstep run."""

    vcu_period_s: float = field(default_factory=vcu_cycle_s)
    follower_period_s: float = 0.1
    max_extra_s: float = 20.0  #: run at most trajectory duration + this
    rest_after_s: float = 0.5  #: after arrived/failed, keep simulating this long (the stop)
    sim: SimParams = field(default_factory=SimParams)


@dataclass
class ClosedLoopResult:
    """Everything a lockstep run recorded."""

    record: RunRecord
    follower_state: str
    follower_reason: str
    solve_times: list[float]
    late_steps: int
    bus_violations: dict[str, int]
    peak_steer_fraction: float  #: largest |steering angle| on the bus / the wheel's limit
    frames: list[can.Message]
    sim_time_s: float
    wall_time_s: float
    #: (F, 5) t (trajectory clock, as ``record``), vx, vy, wz, align (1: steer-only) the follower sent
    commands: np.ndarray

    @property
    def limit_violations(self) -> int:
        return int(sum(self.bus_violations.values()))


#: s, the follower MPC's IPOPT wall-time limit in lockstep: never reached, so its iteration limit
#: alone ends a solve and a run's outcome is the same on a slow or loaded machine (it was 2 s, which
#: a loaded machine could hit).
LOCKSTEP_SOLVE_WALL_S = 1e6


def lockstep_follower_params(follower: FollowerCores) -> FollowerParamsLike:
    """The follower's defaults for simulated time: no wall-clock deadline, and IPOPT's own time
    limit out of reach (:data:`LOCKSTEP_SOLVE_WALL_S`), so a run depends on work, not on how fast or
    loaded the machine is."""
    base = follower.FollowerParams()
    return replace(base, wall_clock_deadline=False, mpc=replace(base.mpc, max_wall_s=LOCKSTEP_SOLVE_WALL_S))


_RECORDED = ("t", "pose", "twist", "steer", "speed", "slip", "collision")


class _Lockstep:
    """One lockstep run's state; :meth:`tick` is one physics tick of the three cores."""

    def __init__(self, vehicle: Vehicle, pose0: Pose, grid: OccupancyMap | None, p: LockstepParams,
                 keep_frames: bool) -> None:
        self.vcu_mod = core_module("vcu")
        self.fol_mod = core_module("follower")
        self.sim = SimCore(vehicle, p.sim, pose=pose0, grid=grid, codec=CanCodec())
        self.vcu: VcuCoreLike[object, object] = self.vcu_mod.VcuCore(vehicle, None, CanCodec())
        self.follower: FollowerCoreLike[object] = self.fol_mod.FollowerCore(
            vehicle, lockstep_follower_params(self.fol_mod)
        )
        self.checker = LimitChecker(vehicle.source or vehicle.name)
        dt = p.sim.physics_period_s
        self.vcu_every = max(1, round(p.vcu_period_s / dt))
        self.fol_every = max(1, round(p.follower_period_s / dt))
        self.keep_frames = keep_frames
        self.pending_twists: list[object] = []
        self.pending_frames: list[object] = []
        self.frames: list[can.Message] = []
        self.rec: dict[str, list[object]] = {k: [] for k in _RECORDED}
        self.commands: list[tuple[float, float, float, float, float]] = []
        self.pose_sample: object | None = None
        self.first = True
        self.done_at: float | None = None
        self.state, self.reason = "tracking", ""

    def tick(self, k: int, t: float) -> None:
        """Physics tick ``k`` at ``t``: the plant, then the follower and the VCU when they are due."""
        self._plant(t)
        if k % self.fol_every == 0:
            self._follower(t)
        if k % self.vcu_every == 0:
            self._vcu(t)

    def _plant(self, t: float) -> None:
        """1. The plant advances to ``t`` under the frames received so far (they act from their tick on)."""
        so = self.sim.step(t)
        for msg in so.feedback:
            msg.timestamp = t
            self.pending_frames.append(self.vcu_mod.RxFrame(msg, t))
            if self.keep_frames:
                self.frames.append(msg)
        st = so.state
        if so.publish or self.first:
            self.first = False
            self.pose_sample = self.fol_mod.PoseSample(st.x, st.y, st.yaw, st.vx, st.vy, st.wz, t)
            for key, value in zip(_RECORDED, (t, (st.x, st.y, st.yaw), (st.vx, st.vy, st.wz), st.steer,
                                              st.speed, st.lateral_slip, st.collision), strict=True):
                self.rec[key].append(value)

    def _follower(self, t: float) -> None:
        """2. The follower, every 100 ms, on the latest published pose."""
        out = self.follower.step(t, self.pose_sample)
        self.state, self.reason = out.state, out.reason
        if out.twist is not None:
            vx, vy, wz = out.twist
            self.pending_twists.append(self.vcu_mod.TwistCommand(vx, vy, wz, t, out.align))
            self.commands.append((t, vx, vy, wz, float(out.align)))
        if out.state != "tracking" and self.done_at is None:
            self.done_at = t

    def _vcu(self, t: float) -> None:
        """3. The VCU, every 20 ms: its frames reach the wheel modules (and the bus checker)."""
        step = self.vcu.step(
            self.vcu_mod.CommandInput(twists=tuple(self.pending_twists)),
            self.vcu_mod.FeedbackInput(frames=tuple(self.pending_frames)),
            t,
        )
        self.pending_twists.clear()
        self.pending_frames.clear()
        for msg in step.frames:
            msg.timestamp = t
            self.checker.add(msg, t)
            self.sim.receive(msg, t)
            if self.keep_frames:
                self.frames.append(msg)

    def record(self) -> RunRecord:
        """The published samples on the trajectory's clock, as the real-time runner records: the
        follower may start the trajectory later than 0 (it first turns the wheels to the plan's
        first angles)."""
        rec, t0 = self.rec, self.follower.t_start
        keep = np.array(rec["t"]) >= t0 - 0.05
        return RunRecord(
            t=np.array(rec["t"])[keep] - t0, pose=np.array(rec["pose"])[keep],
            twist=np.array(rec["twist"])[keep], steer=np.array(rec["steer"])[keep],
            speed=np.array(rec["speed"])[keep], lateral_slip=np.array(rec["slip"])[keep],
            collision=np.array(rec["collision"], dtype=bool)[keep],
        )

    def sent_commands(self) -> np.ndarray:
        """(F, 5) the follower's commands, time on the trajectory's clock."""
        if not self.commands:
            return np.zeros((0, 5))
        return np.array(self.commands) - [self.follower.t_start, 0, 0, 0, 0]


def run_lockstep(
    vehicle: Vehicle,
    trajectory: Trajectory,
    *,
    start_pose: Pose | None = None,
    grid: OccupancyMap | None = None,
    params: LockstepParams | None = None,
    keep_frames: bool = False,
) -> ClosedLoopResult:
    """Follow ``trajectory`` in lockstep (the registered VCU and follower cores, default tunables); the record.

    :param start_pose: where the robot starts (default: the trajectory's first knot), at rest.
    :param grid: occupancy map (collisions are recorded).
    :param keep_frames: keep every CAN frame (for a candump log); the bus checker sees them anyway.
    """
    p = params or LockstepParams()
    x0, y0, yaw0 = (float(v) for v in (start_pose if start_pose is not None else trajectory.pose[0]))
    run = _Lockstep(vehicle, (x0, y0, yaw0), grid, p, keep_frames)
    dt = p.sim.physics_period_s
    t_end = trajectory.duration + p.max_extra_s
    wall0 = time.perf_counter()
    k = 0
    t = 0.0
    run.follower.start(trajectory, 0.0)
    while True:
        t = k * dt
        run.tick(k, t)
        if run.done_at is not None and t >= run.done_at + p.rest_after_s:
            break
        if t >= t_end:
            run.state, run.reason = "failed", f"simulation limit of {t_end:.1f} s reached"
            break
        k += 1
    report = run.checker.report()
    return ClosedLoopResult(
        record=run.record(), follower_state=run.state, follower_reason=run.reason,
        solve_times=list(run.follower.solve_times), late_steps=run.follower.late_steps,
        bus_violations=violation_counts(report), peak_steer_fraction=float(report.peak["angle"]),
        frames=run.frames, sim_time_s=t, wall_time_s=time.perf_counter() - wall0,
        commands=run.sent_commands(),
    )
