"""The closed loop in **lockstep**: follower core + VCU core + sim core in one process, one clock.

Simulated time advances in fixed physics ticks (100 Hz); the VCU core runs every 20 ms, the
follower core every 100 ms; CAN frames pass between the VCU and the sim as ``can.Message``
objects exactly as they would cross the bus (encoded, with counters and CRCs), and the follower
sees the pose the sim publishes at 50 Hz. Nothing waits on a wall clock, so a run is
deterministic and much faster than real time — what the benchmark runs. The real-time process
set runs the very same cores behind their shells.

:mod:`sim` does not import :mod:`vcu` or :mod:`planner` (DESIGN §2): the cores are found through
the ``caws.cores`` entry points (``vcu`` → ``vcu.core``, ``follower`` → ``planner.follower``), the
same "backends are data" registry pattern python-can uses for its interfaces.
"""

from __future__ import annotations

import importlib
import logging
import time
from dataclasses import dataclass, field, replace
from functools import cache
from importlib.metadata import entry_points
from types import ModuleType
from typing import Any

import can
import numpy as np

from bridge.can.codec import CanCodec
from bridge.model.vehicle import Vehicle
from sim.bus_check import LimitChecker
from sim.metrics import RunRecord
from sim.plant import SimCore, SimParams

log = logging.getLogger(__name__)


@cache
def core_module(name: str) -> ModuleType:
    """The module registered as core ``name`` in the ``caws.cores`` entry points."""
    for ep in entry_points(group="caws.cores"):
        if ep.name == name:
            return importlib.import_module(ep.value)
    raise LookupError(f"no '{name}' core registered (entry points caws.cores); is the package installed?")


def violation_counts(report: Any) -> dict[str, int]:
    """Violations of a :class:`sim.bus_check.Report` counted by kind (angle, rate, speed, ...)."""
    counts: dict[str, int] = {}
    for v in report.violations:
        counts[v.kind] = counts.get(v.kind, 0) + 1
    return counts


@dataclass(frozen=True)
class LockstepParams:
    """Clocks and limits of a lockstep run."""

    vcu_period_s: float = 0.02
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


def run_lockstep(
    vehicle: Vehicle,
    trajectory: Any,
    *,
    start_pose: tuple[float, float, float] | None = None,
    grid: Any = None,
    params: LockstepParams | None = None,
    follower_params: Any = None,
    vcu_config: Any = None,
    keep_frames: bool = False,
) -> ClosedLoopResult:
    """Follow ``trajectory`` (a :class:`bridge.model.trajectory.Trajectory`) in lockstep; return the record.

    :param start_pose: where the robot starts (default: the trajectory's first knot), at rest.
    :param grid: occupancy map (collisions are recorded).
    :param keep_frames: keep every CAN frame (for a candump log); the bus checker sees them anyway.
    """
    p = params or LockstepParams()
    vcu_mod = core_module("vcu")
    fol_mod = core_module("follower")
    codec = CanCodec()
    pose0 = tuple(float(v) for v in (start_pose if start_pose is not None else trajectory.pose[0]))
    sim = SimCore(vehicle, p.sim, pose=pose0, grid=grid, codec=CanCodec())
    vcu = vcu_mod.VcuCore(vehicle, vcu_config, codec)
    if follower_params is None:
        # simulated time: no wall-clock deadline (IPOPT's own time limit is raised to match), so
        # the run does not depend on how loaded the machine is
        base = fol_mod.FollowerParams()
        follower_params = replace(base, wall_clock_deadline=False, mpc=replace(base.mpc, max_wall_s=2.0))
    follower = fol_mod.FollowerCore(vehicle, follower_params)
    checker = LimitChecker(vehicle.source or vehicle.name)
    dt = p.sim.physics_period_s
    vcu_every = max(1, round(p.vcu_period_s / dt))
    fol_every = max(1, round(p.follower_period_s / dt))
    t_end = trajectory.duration + p.max_extra_s
    pending_twists: list[Any] = []
    pending_frames: list[Any] = []
    frames: list[can.Message] = []
    rec: dict[str, list[Any]] = {k: [] for k in ("t", "pose", "twist", "steer", "speed", "slip", "collision")}
    commands: list[tuple[float, float, float, float, float]] = []
    pose_sample = None
    done_at: float | None = None
    out_state, out_reason = "tracking", ""
    wall0 = time.perf_counter()
    first = True
    k = 0
    t = 0.0
    follower.start(trajectory, 0.0)
    while True:
        t = k * dt
        # 1. the plant advances to t under the frames received so far (they act from their tick on)
        so = sim.step(t)
        for msg in so.feedback:
            msg.timestamp = t
            pending_frames.append(vcu_mod.RxFrame(msg, t))
            if keep_frames:
                frames.append(msg)
        st = so.state
        if so.publish or first:
            first = False
            pose_sample = fol_mod.PoseSample(st.x, st.y, st.yaw, st.vx, st.vy, st.wz, t)
            rec["t"].append(t)
            rec["pose"].append((st.x, st.y, st.yaw))
            rec["twist"].append((st.vx, st.vy, st.wz))
            rec["steer"].append(st.steer)
            rec["speed"].append(st.speed)
            rec["slip"].append(st.lateral_slip)
            rec["collision"].append(st.collision)
        # 2. the follower, every 100 ms, on the latest published pose
        if k % fol_every == 0:
            out = follower.step(t, pose_sample)
            out_state, out_reason = out.state, out.reason
            if out.twist is not None:
                vx, vy, wz = out.twist
                pending_twists.append(vcu_mod.TwistCommand(vx, vy, wz, t, out.align))
                commands.append((t, vx, vy, wz, float(out.align)))
            if out.state != "tracking" and done_at is None:
                done_at = t
        # 3. the VCU, every 20 ms: its frames reach the wheel modules
        if k % vcu_every == 0:
            step = vcu.step(
                vcu_mod.CommandInput(twists=tuple(pending_twists)),
                vcu_mod.FeedbackInput(frames=tuple(pending_frames)),
                t,
            )
            pending_twists.clear()
            pending_frames.clear()
            for msg in step.frames:
                msg.timestamp = t
                checker.add(msg, t)
                sim.receive(msg, t)
                if keep_frames:
                    frames.append(msg)
        if done_at is not None and t >= done_at + p.rest_after_s:
            break
        if t >= t_end:
            out_state, out_reason = "failed", f"simulation limit of {t_end:.1f} s reached"
            break
        k += 1
    report = checker.report()
    # On the trajectory's clock, as the real-time runner records: the follower may start the
    # trajectory later than 0 (it first turns the wheels to the plan's first angles).
    keep = np.array(rec["t"]) >= follower.t_start - 0.05
    record = RunRecord(
        t=np.array(rec["t"])[keep] - follower.t_start, pose=np.array(rec["pose"])[keep],
        twist=np.array(rec["twist"])[keep], steer=np.array(rec["steer"])[keep],
        speed=np.array(rec["speed"])[keep], lateral_slip=np.array(rec["slip"])[keep],
        collision=np.array(rec["collision"], dtype=bool)[keep],
    )
    return ClosedLoopResult(
        record=record, follower_state=out_state, follower_reason=out_reason,
        solve_times=list(follower.solve_times), late_steps=follower.late_steps,
        bus_violations=violation_counts(report), peak_steer_fraction=float(report.peak["angle"]), frames=frames,
        sim_time_s=t, wall_time_s=time.perf_counter() - wall0,
        commands=np.array(commands) - [follower.t_start, 0, 0, 0, 0] if commands else np.zeros((0, 5)),
    )
