"""The sim process: :class:`sim.core.SimCore` on a real CAN bus and zenoh, in real time.

Why a separate shell: the core is what the lockstep benchmark runs; this module only does the I/O
around it (DESIGN §2), so the process and the benchmark cannot drift apart. It

* receives every frame of the bus on a :class:`can.Notifier` thread and queues it with its
  ``time.monotonic()`` arrival time; the 100 Hz loop (:func:`bridge.shell.node.run_periodic`) hands the
  queue to the core, steps it and sends the ``WHEEL_FB_*`` frames it produced (50 Hz);
* publishes ``caws/<robot>/state/pose`` (``caws.pose/1``, 50 Hz) with the body twist, the largest
  lateral slip and, with ``--map``, the collision flag;
* teleports on ``caws/<robot>/sim/reset`` (``caws.sim_reset/1``); the zenoh callback only queues
  the request, the loop applies it, so the core is only ever touched by one thread;
* declares ``caws/<robot>/alive/sim`` once everything is set up (the launcher's "ready").
"""

from __future__ import annotations

import argparse
import logging
import math
import queue
import threading
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import can

from bridge.errors import ConfigError
from bridge.model.messages import Inbox, Outbox
from bridge.net.topics import Keys
from bridge.shell.node import apply_common, declare_alive, run_periodic, stop_event
from sim.core import SimCore
from sim.params import SimParams
from sim.plant import PlantState

if TYPE_CHECKING:
    import zenoh


log = logging.getLogger(__name__)

NODE = "sim"
#: Bound of the pose schema's max_lateral_slip (bridge.model.messages.MAX_SPEED).
_MAX_SLIP_FIELD = 100.0
#: Seconds between summaries of rejected frames and send errors (never one log line per frame).
_REPORT_EVERY_S = 5.0


@dataclass(frozen=True)
class SimConfig:
    """Everything the sim process needs, resolved from flags and environment."""

    keys: Keys
    vehicle: str | None = None  #: preset name or .toml path (None: the default preset)
    can: str | None = None  #: bus spec (None: python-can config, else socketcan:vcan0)
    map: str | None = None  #: map YAML for collision reporting
    pose: tuple[float, float, float] = (0.0, 0.0, 0.0)  #: initial x (m), y (m), yaw (rad)
    params: SimParams = field(default_factory=SimParams)


def config_from_args(args: argparse.Namespace) -> SimConfig:
    """Build the config from the flags of :func:`sim.command.add_arguments`.

    Also exports ``--zenoh-port`` (``$CAWS_ZENOH_PORT``) so the CAN bus's own session joins the same
    router. Tuning flags left unset keep the :class:`SimParams` defaults.

    :raises ConfigError: a bad robot name, port, pose or parameter.
    """
    keys = apply_common(args)
    pose = (float(args.x), float(args.y), float(args.yaw))
    if not all(math.isfinite(v) for v in pose):
        raise ConfigError(f"initial pose must be finite, got --x {args.x} --y {args.y} --yaw {args.yaw}")
    overrides: dict[str, Any] = {
        name: float(value)
        for name, value in (
            ("steer_time_constant_s", getattr(args, "steer_tau", None)),
            ("drive_time_constant_s", getattr(args, "drive_tau", None)),
            ("watchdog_timeout_s", getattr(args, "watchdog", None)),
        )
        if value is not None
    }
    plant = getattr(args, "plant", None)
    if plant == "dynamic":
        from sim.dynamics import import_mujoco

        import_mujoco()  # one line (pip install mujoco) now, not a traceback once the bus is open
    if plant:
        overrides["plant"] = str(plant)
    params = SimParams(**overrides)
    return SimConfig(keys=keys, vehicle=args.vehicle, can=args.can, map=args.map, pose=pose, params=params)


class _FrameQueue(can.Listener):
    """Notifier → loop hand-over: frames with their arrival time (monotonic)."""

    def __init__(self) -> None:
        self.queue: queue.SimpleQueue[tuple[can.Message, float]] = queue.SimpleQueue()
        self.errors = 0

    def on_message_received(self, msg: can.Message) -> None:
        self.queue.put((msg, time.monotonic()))

    def on_error(self, exc: Exception) -> None:
        self.errors += 1
        if self.errors <= 5 or self.errors % 1000 == 0:
            log.error("CAN receive failed (%d so far): %s", self.errors, exc)


class _Loop:
    """One 100 Hz cycle: resets, received frames, the core, feedback frames, the pose."""

    def __init__(
        self, core: SimCore, bus: can.BusABC, frames: _FrameQueue, resets: queue.SimpleQueue[dict[str, Any]],
        publisher: Any, with_collision: bool,
    ) -> None:
        self.core = core
        self.bus = bus
        self.frames = frames
        self.resets = resets
        self.publisher = publisher
        self.with_collision = with_collision
        self.outbox = Outbox("caws.pose/1")
        self.tx_errors = 0
        self._collision_events = core.state.collision_events
        self._reported: tuple[int, int, int] = (0, 0, 0)
        self._next_report = time.monotonic() + _REPORT_EVERY_S

    def step(self, now: float) -> None:
        core = self.core
        reset = None
        while True:
            try:
                reset = self.resets.get_nowait()
            except queue.Empty:
                break
        if reset is not None:  # only the newest request matters
            state = core.reset(reset["x"], reset["y"], reset["yaw"])
            self._collision_events = state.collision_events
            log.info("reset to x=%.3f y=%.3f yaw=%.4f", state.x, state.y, state.yaw)
        while True:
            try:
                msg, t_rx = self.frames.queue.get_nowait()
            except queue.Empty:
                break
            core.receive(msg, t_rx)
        out = core.step(now)
        for msg in out.feedback:
            try:
                self.bus.send(msg)
            except can.CanError as exc:
                self.tx_errors += 1
                if self.tx_errors <= 5 or self.tx_errors % 1000 == 0:
                    log.error("sending %s failed (%d so far): %s", msg, self.tx_errors, exc)
        if out.publish:
            self._publish(out.state)
        if now >= self._next_report:
            self._next_report = now + _REPORT_EVERY_S
            self._report()

    def _publish(self, s: PlantState) -> None:
        fields: dict[str, Any] = {
            "x": s.x, "y": s.y, "yaw": s.yaw, "vx": s.vx, "vy": s.vy, "wz": s.wz,
            "max_lateral_slip": min(s.max_lateral_slip, _MAX_SLIP_FIELD),
        }
        if self.with_collision:
            fields["collision"] = s.collision
            if s.collision_events > self._collision_events:
                log.warning(
                    "collision at x=%.2f y=%.2f yaw=%.3f (%d blocked cells under the footprint)",
                    s.x, s.y, s.yaw, s.collision_cells,
                )
            self._collision_events = s.collision_events
        self.publisher.put(self.outbox.make(**fields))

    def _report(self) -> None:
        st = self.core.adapter.stats
        now = (st.rejected, st.untrusted, self.tx_errors)
        if now != self._reported:
            log.warning(
                "ignored %d bad WHEEL_CMD frames (per wheel %s), %d with a bad counter history; "
                "%d feedback frames failed to send",
                st.rejected, st.per_wheel_rejected, st.untrusted, self.tx_errors,
            )
            self._reported = now


def run(config: SimConfig, stop: threading.Event | None = None) -> int:
    """Run the sim until ``stop`` is set (default: SIGINT / SIGTERM). Returns the exit code.

    :raises ConfigError: bad vehicle, map or bus spec, or no zenoh router (before anything runs).
    :raises BusError: the bus exists but cannot be opened.
    """
    from bridge.can.bus import open_bus
    from bridge.model.vehicle import load_vehicle
    from bridge.net.session import open_session
    from bridge.shell.sched import raise_priority

    raise_priority()  # before any thread or session: they inherit it
    vehicle = load_vehicle(config.vehicle)
    grid = None
    if config.map:
        from bridge.model.maps import load_map

        grid = load_map(config.map)
        log.info("collision reporting against %s (%d x %d cells of %.3f m)",
                 grid.source, grid.cols, grid.rows, grid.resolution)
    core = SimCore(vehicle, config.params, pose=config.pose, grid=grid)
    if stop is None:
        stop = stop_event()
    keys = config.keys
    with open_session() as session:
        bus = open_bus(config.can, can_filters=core.adapter.can_filters())
        notifier: can.Notifier | None = None
        publisher: Any = None
        subscriber: Any = None
        token: Any = None
        try:
            frames = _FrameQueue()
            notifier = can.Notifier(bus, [frames], timeout=0.1)
            publisher = session.declare_publisher(keys.pose)
            resets: queue.SimpleQueue[dict[str, Any]] = queue.SimpleQueue()
            inbox = Inbox("caws.sim_reset/1", keys.sim_reset)

            def on_reset(sample: zenoh.Sample) -> None:
                msg = inbox.decode_sample(sample)
                if msg is not None:
                    resets.put(msg)

            subscriber = session.declare_subscriber(keys.sim_reset, on_reset)
            loop = _Loop(core, bus, frames, resets, publisher, with_collision=grid is not None)
            log.info(
                "vehicle %s on %s, start pose (%.3f, %.3f, %.4f), %s plant, physics %.0f Hz, output %.0f Hz",
                vehicle.name, config.can or "python-can default", *config.pose, config.params.plant,
                1.0 / config.params.physics_period_s, 1.0 / config.params.output_period_s,
            )
            token = declare_alive(session, keys, NODE)
            stats = run_periodic(config.params.physics_period_s, loop.step, stop)
            st = core.adapter.stats
            log.info(
                "stopped after %d cycles (%d overruns); WHEEL_CMD accepted %d, rejected %d, untrusted %d",
                stats.cycles, stats.overruns, st.accepted, st.rejected, st.untrusted,
            )
        finally:
            for entity in (token, subscriber, publisher):
                if entity is not None:
                    try:
                        entity.undeclare()
                    except Exception:  # best effort while shutting down
                        log.debug("undeclare failed", exc_info=True)
            if notifier is not None:
                notifier.stop()
            bus.shutdown()
    return 0
