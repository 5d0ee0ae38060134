"""The closed loop in **real time** through the real process set (zenoh + CAN).

Starts the router and the nodes (sim, vcu, follower, and the planner when a goal is given) as OS
processes, hands them a trajectory (or a goal for the planner), and records what a user would see:
the pose stream, the follower's status and commands, and every frame on the CAN bus (checked
against the vehicle's limits as it arrives, optionally written as a candump log). The result has
the same shape as a lockstep run, so both can be compared and scored with :mod:`sim.metrics`.
"""

from __future__ import annotations

import logging
import math
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import numpy as np

from bridge.can.candump import CandumpWriter
from bridge.can.codec import WHEEL_FB, CanCodec
from bridge.errors import StackError
from bridge.model.messages import Inbox, Outbox
from bridge.model.vehicle import Vehicle
from bridge.shell.launch import NODES, LaunchConfig, Launcher
from sim.bus_check import LimitChecker
from sim.closed_loop import violation_counts
from sim.metrics import RunRecord

if TYPE_CHECKING:
    import can as pycan  # ``can`` is run_realtime's bus-spec argument
    import zenoh

    from bridge.net.topics import Keys
    from bridge.tools.record import McapRecorder

log = logging.getLogger(__name__)


@dataclass
class RealtimeResult:
    """What a real-time run recorded."""

    record: RunRecord
    trajectory: dict[str, Any] | None  #: the caws.trajectory/1 document followed
    follower_state: str
    follower_reason: str
    solve_ms: list[float]
    bus_violations: dict[str, int]
    peak_steer_fraction: float
    frames: int
    wall_time_s: float
    bus_time_tolerance_s: float
    statuses: list[dict[str, Any]] = field(default_factory=list)

    @property
    def limit_violations(self) -> int:
        return int(sum(self.bus_violations.values()))


class _Recorder:
    """Collects pose, status and CAN traffic from zenoh/python-can threads (thread-safe).

    The candump log is stamped with this observer's receive clock, not the senders' stamps (which
    interleave out of order across senders): see :mod:`bridge.can.candump` for why.
    """

    def __init__(self, vehicle: Vehicle, checker: LimitChecker, log_file: IO[str] | None, channel: str) -> None:
        self.lock = threading.Lock()
        self.vehicle = vehicle
        self.checker = checker
        self.log_file = log_file
        self.candump = CandumpWriter(log_file, channel) if log_file is not None else None
        self.channel = channel
        self.codec = CanCodec()
        self.poses: list[dict[str, Any]] = []
        self.statuses: list[dict[str, Any]] = []
        self.trajectories: list[dict[str, Any]] = []
        self.frames = 0
        self.fb_ids = {self.codec.message_id(WHEEL_FB[w.name]): i for i, w in enumerate(vehicle.wheels)}
        self.wheel_steer = [0.0] * vehicle.n_wheels
        self.wheel_speed = [0.0] * vehicle.n_wheels
        #: every decoded WHEEL_FB: (sender stamp, wheel index, steer rad, speed m/s), for pairing
        #: each pose with its own step's frames when the record is built (:func:`_paired_wheels`)
        self.feedback: list[tuple[float, int, float, float]] = []
        self.pose_in = Inbox("caws.pose/1", "pose")
        self.status_in = Inbox("caws.follower_status/1", "follower/status")
        self.traj_in = Inbox("caws.trajectory/1", "planner/trajectory")
        self.mcap: McapRecorder | None = None  #: when the run records MCAP

    def on_frame(self, msg: pycan.Message) -> None:
        with self.lock:
            self.frames += 1
            self.checker.add(msg, msg.timestamp)
            idx = self.fb_ids.get(msg.arbitration_id)
            if idx is not None:
                try:
                    sig = self.codec.decode(msg).signals
                    self.wheel_steer[idx] = math.radians(float(sig["STEER_ANGLE"]))
                    self.wheel_speed[idx] = float(sig["WHEEL_SPEED"])
                    self.feedback.append((float(msg.timestamp), idx, self.wheel_steer[idx], self.wheel_speed[idx]))
                except Exception:
                    pass
            if self.candump is not None:
                self.candump.write(msg)
            if self.mcap is not None:
                self.mcap.write_frame(msg)

    def on_pose(self, sample: zenoh.Sample) -> None:
        msg = self.pose_in.decode_sample(sample)
        if msg is not None:
            with self.lock:
                msg["_steer"] = list(self.wheel_steer)
                msg["_speed"] = list(self.wheel_speed)
                self.poses.append(msg)

    def on_status(self, sample: zenoh.Sample) -> None:
        msg = self.status_in.decode_sample(sample)
        if msg is not None:
            with self.lock:
                self.statuses.append(msg)

    def on_trajectory(self, sample: zenoh.Sample) -> None:
        msg = self.traj_in.decode_sample(sample)
        if msg is not None:
            with self.lock:
                self.trajectories.append(msg)


def _bus_pump(bus: pycan.BusABC, rec: _Recorder, stop: threading.Event) -> None:
    while not stop.is_set():
        try:
            msg = bus.recv(timeout=0.2)
        except Exception as exc:
            log.warning("CAN receive failed: %s", exc)
            continue
        if msg is not None:
            rec.on_frame(msg)


def run_realtime(
    vehicle: Vehicle,
    *,
    trajectory: dict[str, Any] | None = None,
    goal: tuple[float, float, float] | None = None,
    method: str = "c-aws",
    start_pose: tuple[float, float, float],
    can: str = "zenoh:vcan0",
    vehicle_arg: str | None = None,
    map_path: str | None = None,
    robot: str = "robot0",
    zenoh_port: int | None = None,
    timeout_s: float = 180.0,
    candump_path: str | Path | None = None,
    mcap_path: str | Path | None = None,
    on_progress: Callable[[dict[str, Any], dict[str, Any] | None], None] | None = None,
    output: IO[str] | None = None,
    bus_time_tolerance_s: float = 0.02,
    plant: str = "kinematic",
) -> RealtimeResult:
    """Run the process set on ``can`` and follow ``trajectory`` (or plan to ``goal`` first).

    :param vehicle: the vehicle (for the bus checker and the record).
    :param vehicle_arg: what to pass the nodes as ``--vehicle`` (default: the vehicle's file).
    :param mcap_path: also record every stack key and CAN frame there as MCAP
        (:class:`bridge.tools.record.McapRecorder`; needs the ``record`` extra).
    :param on_progress: called about every 0.2 s with the latest follower status and pose.
    :param bus_time_tolerance_s: slack added to each frame interval by the bus checker. The VCU
        limits every frame's change to limit × cycle time (the contract a wheel module sees); in
        real time the send stamps jitter by a few ms, so the default (one cycle) checks exactly
        that per-frame cap. Lockstep runs check the exact elapsed time (no jitter there).
    :param plant: the sim node's physics, ``kinematic`` or ``dynamic`` (its ``--plant``).
    :raises StackError: nodes not ready, no trajectory, or the run timed out.
    """
    if (trajectory is None) == (goal is None):
        raise ValueError("give exactly one of trajectory or goal")
    from bridge.can.bus import open_bus
    from bridge.net.session import resolve_port

    port = resolve_port(zenoh_port)
    state_dir = tempfile.TemporaryDirectory(prefix="caws-run-state-")
    names = ["sim", "vcu", "follower"] + (["planner"] if goal is not None else [])
    cfg = LaunchConfig(
        nodes=[NODES[n] for n in names], can=can, vehicle=vehicle_arg or vehicle.source, map=map_path,
        robot=robot, zenoh_port=port, output=output, node_args=_node_args(start_pose, state_dir.name, plant),
    )
    checker = LimitChecker(vehicle.source or vehicle.name, time_tolerance_s=bus_time_tolerance_s)
    log_file = open(candump_path, "w", encoding="utf-8") if candump_path else None  # noqa: SIM115
    channel = can.split(":", 1)[1] if ":" in can else can
    rec = _Recorder(vehicle, checker, log_file, channel)
    stop = threading.Event()
    wall0 = time.monotonic()
    try:
        with Launcher(cfg) as launcher:
            keys = launcher.keys
            session = launcher.session
            bus_kwargs: dict[str, Any] = {"zenoh_port": port, "robot": robot} if can.startswith("zenoh:") else {}
            bus = open_bus(can, **bus_kwargs)
            if mcap_path is not None:  # the MCAP recorder hook: every key plus the frames
                from bridge.tools.record import McapRecorder, subscribe_all

                rec.mcap = McapRecorder(mcap_path, robot=robot, can_channel=channel)
            pump = threading.Thread(target=_bus_pump, args=(bus, rec, stop), daemon=True)
            pump.start()
            subs = [*(subscribe_all(session, rec.mcap) if rec.mcap is not None else ()),
                session.declare_subscriber(keys.pose, rec.on_pose),
                session.declare_subscriber(keys.follower_status, rec.on_status),
                session.declare_subscriber(keys.trajectory, rec.on_trajectory),
            ]
            try:
                launcher.start_all()
                launcher.wait_ready(120.0)
                _wait(lambda: bool(rec.poses), 30.0, "no pose from the sim")
                if trajectory is not None:
                    session.put(keys.trajectory, _encode_trajectory(trajectory))
                elif goal is not None:
                    trajectory = _request_plan(session, keys, rec, goal, method)
                state = _follow_until_done(launcher, rec, timeout_s, on_progress)
                time.sleep(0.6)  # record the stop
            finally:
                stop.set()
                pump.join(timeout=2.0)
                for s in subs:
                    s.undeclare()
                bus.shutdown()
    finally:
        if log_file is not None:
            log_file.close()
        if rec.mcap is not None:
            rec.mcap.close()
        state_dir.cleanup()
    with rec.lock:
        statuses = list(rec.statuses)
        poses = _paired_wheels(list(rec.poses), list(rec.feedback))
    record = _record_from(poses, statuses, trajectory)
    last = statuses[-1] if statuses else {"state": state, "reason": ""}
    report = checker.report()
    return RealtimeResult(
        record=record, trajectory=trajectory, follower_state=last["state"], follower_reason=last.get("reason", ""),
        solve_ms=[s["solve_ms"] for s in statuses if s.get("solve_ms") is not None],
        bus_violations=violation_counts(report), peak_steer_fraction=float(report.peak["angle"]),
        frames=rec.frames, wall_time_s=time.monotonic() - wall0, bus_time_tolerance_s=bus_time_tolerance_s,
        statuses=statuses,
    )


def _node_args(start_pose: tuple[float, float, float], state_dir: str,
               plant: str = "kinematic") -> dict[str, list[str]]:
    """The sim starts at ``start_pose``; the VCU keeps its E-stop latch in a state dir of its own: an
    E-stop latched earlier on this robot name (in the user's state dir) must not hold an emulated
    run, and the run's own latch must not outlive it. The sim gets the plant to run."""
    x0, y0, th0 = start_pose
    return {
        "sim": ["--x", repr(float(x0)), "--y", repr(float(y0)), "--yaw", repr(float(th0)), "--plant", plant],
        "vcu": ["--state-dir", state_dir],
    }


def _follow_until_done(launcher: Launcher, rec: _Recorder, timeout_s: float,
                       on_progress: Callable[[dict[str, Any], dict[str, Any] | None], None] | None) -> str:
    """Poll the follower's status until it arrived, failed or stopped (that state), a node failed or
    ``timeout_s`` passed (:class:`StackError`)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        launcher.check()
        with rec.lock:
            status = rec.statuses[-1] if rec.statuses else None
            pose = rec.poses[-1] if rec.poses else None
        if on_progress is not None and status is not None:
            on_progress(status, pose)
        if status is not None and status["state"] in ("arrived", "failed", "stopped"):
            return str(status["state"])
        if launcher.failures:
            raise StackError("; ".join(launcher.failures))
        time.sleep(0.2)
    raise StackError(f"the run did not finish within {timeout_s:.0f} s")


def _request_plan(session: zenoh.Session, keys: Keys, rec: _Recorder, goal: tuple[float, float, float],
                  method: str) -> dict[str, Any]:
    """Publish the goal until the planner answers with a trajectory (it may not have a pose yet)."""
    gx, gy, gyaw = goal
    out = Outbox("caws.goal/1")
    deadline = time.monotonic() + 120.0
    while True:
        seen = len(rec.trajectories)
        session.put(keys.goal, out.make(x=gx, y=gy, yaw=gyaw, method=method))

        def answered(n: int = seen) -> bool:
            return len(rec.trajectories) > n

        _wait(answered, max(1.0, deadline - time.monotonic()),
              "the planner published no trajectory")
        doc = rec.trajectories[-1]
        if doc["ok"]:
            return doc
        err = doc["error"]
        if err["code"] != "no_pose" or time.monotonic() > deadline:
            raise StackError(f"planner: {err['code']}: {err['message']}")
        time.sleep(0.3)  # the planner has not seen the sim's pose yet


def _encode_trajectory(doc: dict[str, Any]) -> bytes:
    from bridge.model.messages import encode

    return encode("caws.trajectory/1", doc)


def _wait(cond: Callable[[], bool], timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise StackError(f"{what} within {timeout:.0f} s")
        time.sleep(0.05)


def _paired_wheels(poses: list[dict[str, Any]], feedback: list[tuple[float, int, float, float]],
                   slack_s: float = 1e-4) -> list[dict[str, Any]]:
    """The poses with each wheel's angle and speed from the newest WHEEL_FB frame *sent* no later
    than the pose (sender stamps, one host's wall clock): the sim sends a step's feedback frames,
    then its pose, but over two zenoh sessions, and the pose usually arrives first (637 of 784
    on the demo's run) — the arrival-time snapshot then holds the previous step's angles, 20 ms
    stale, which scored λ ~90× the lockstep figure. A wheel with no frame yet keeps the snapshot."""
    fb = sorted(feedback)
    order = sorted(range(len(poses)), key=lambda k: poses[k]["stamp"])
    out = [dict(p) for p in poses]
    steer: dict[int, float] = {}
    speed: dict[int, float] = {}
    j = 0
    for k in order:
        limit = poses[k]["stamp"] + slack_s
        while j < len(fb) and fb[j][0] <= limit:
            _ts, idx, st, sp = fb[j]
            steer[idx], speed[idx] = st, sp
            j += 1
        out[k]["_steer"] = [steer.get(i, v) for i, v in enumerate(poses[k]["_steer"])]
        out[k]["_speed"] = [speed.get(i, v) for i, v in enumerate(poses[k]["_speed"])]
    return out


def _record_from(poses: list[dict[str, Any]], statuses: list[dict[str, Any]], traj: dict[str, Any] | None) -> RunRecord:
    """Pose messages → a RunRecord on the trajectory's clock (t = 0 when the follower started it)."""
    duration = float(traj["knots"][-1]["t"]) if traj and traj.get("ok") else 0.0
    t_start = None
    # the first status inside the trajectory (progress is clamped to 0 while the follower still
    # turns the wheels before the start), else the first tracking one
    for s in statuses:
        if s["state"] == "tracking" and 0.0 < s["progress"] < 1.0:
            t_start = s["stamp"] - s["progress"] * duration
            break
    for s in statuses if t_start is None else ():
        if s["state"] == "tracking":
            t_start = s["stamp"] - s["progress"] * duration
            break
    if t_start is None:
        t_start = poses[0]["stamp"] if poses else 0.0
    poses = [p for p in poses if p["stamp"] >= t_start - 0.05]
    n = len(poses)
    n_w = len(poses[0]["_steer"]) if poses else 4
    slip = np.zeros((n, n_w))
    if n:
        slip[:, 0] = [p.get("max_lateral_slip", 0.0) for p in poses]
    return RunRecord(
        t=np.array([p["stamp"] - t_start for p in poses]),
        pose=np.array([[p["x"], p["y"], p["yaw"]] for p in poses]).reshape(n, 3),
        twist=np.array([[p["vx"], p["vy"], p["wz"]] for p in poses]).reshape(n, 3),
        steer=np.array([p["_steer"] for p in poses]).reshape(n, n_w),
        speed=np.array([p["_speed"] for p in poses]).reshape(n, n_w),
        lateral_slip=slip,
        collision=np.array([bool(p.get("collision", False)) for p in poses], dtype=bool),
    )
