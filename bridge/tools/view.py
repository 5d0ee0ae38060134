"""``caws view [--port 8765]``: a live view of the running stack for the Foxglove app.

Serves the Foxglove WebSocket protocol (``foxglove.websocket.v1``, the ``foxglove-sdk`` server) on
127.0.0.1 only. Open Foxglove → *Open connection* → *Foxglove WebSocket* → ``ws://127.0.0.1:8765``
and add a 3D panel. Topics:

* ``/map`` (``foxglove.Grid``): the occupancy map, 100 = occupied, 0 = free, in frame ``map``;
  sent again every few seconds, so a client that connects later gets it too;
* ``/robot`` (``foxglove.SceneUpdate``): the footprint and the wheels (each wheel a rectangle of
  its diameter, turned to the steering angle the VCU last sent);
* ``/paths`` (``foxglove.SceneUpdate``): the planned path (the latest trajectory, green) and the
  driven path (the poses seen, blue);
* ``/tf`` (``foxglove.FrameTransform``): ``map`` → ``base_link`` at the robot's pose;
* the stack's own JSON keys ``caws/<robot>/state/pose``, ``…/vcu/status``, ``…/follower/status``
  (JSON, with the JSON Schemas ``caws record`` writes) for plots and raw views.

``foxglove-sdk`` is an optional dependency: without it the command says
``pip install 'caws-stack[view]'`` and exits 2. The geometry is a pure core (:func:`footprint_world`,
:func:`wheel_outlines`, :class:`PathTrace`, :func:`planned_path`); the shell only moves data.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from typing import TYPE_CHECKING, Any

from bridge.errors import ConfigError, StackError

if TYPE_CHECKING:
    import zenoh

    from bridge.model.maps import OccupancyMap
    from bridge.model.vehicle import Vehicle
    from bridge.net.topics import Keys


log = logging.getLogger(__name__)

HELP = "live view for the Foxglove app: map, robot footprint and wheels, planned and driven paths"

INSTALL_HINT = "pip install 'caws-stack[view]'"
DEFAULT_PORT = 8765
HOST = "127.0.0.1"  #: loopback only: the view carries the robot's state unauthenticated
MAP_EVERY_S = 2.0
WHEEL_WIDTH_M = 0.18

Point = tuple[float, float]


# --------------------------------------------------------------------------- pure core


def _to_world(pose: Sequence[float], pts: Iterable[Point]) -> list[Point]:
    x, y, yaw = pose[0], pose[1], pose[2]
    c, s = math.cos(yaw), math.sin(yaw)
    return [(x + c * px - s * py, y + s * px + c * py) for px, py in pts]


def footprint_world(vehicle: Vehicle, pose: Sequence[float]) -> list[Point]:
    """The vehicle's footprint polygon (body frame) placed at ``pose`` (x, y, yaw): world points."""
    return _to_world(pose, [(float(px), float(py)) for px, py in vehicle.footprint])


def wheel_outlines(vehicle: Vehicle, pose: Sequence[float], steer: Sequence[float] | None = None,
                   width: float = WHEEL_WIDTH_M) -> list[list[Point]]:
    """One rectangle per wheel (length = the wheel's diameter), turned by its steering angle (rad,
    body frame; 0 when unknown), at ``pose``: four world corners each, in the order of the wheels."""
    half_l, half_w = vehicle.wheel_radius, width / 2.0
    out = []
    for i, w in enumerate(vehicle.wheels):
        d = float(steer[i]) if steer is not None and i < len(steer) else 0.0
        c, s = math.cos(d), math.sin(d)
        corners = [(half_l, half_w), (-half_l, half_w), (-half_l, -half_w), (half_l, -half_w)]
        body = [(w.x + c * cx - s * cy, w.y + s * cx + c * cy) for cx, cy in corners]
        out.append(_to_world(pose, body))
    return out


def planned_path(trajectory: dict[str, Any] | None) -> list[Point]:
    """The (x, y) of a ``caws.trajectory/1`` document's knots; empty for none or a failure."""
    if not trajectory or not trajectory.get("ok"):
        return []
    return [(float(k["x"]), float(k["y"])) for k in trajectory.get("knots", [])]


class PathTrace:
    """The driven path: a point whenever the robot has moved ``min_step`` m, at most ``max_points``
    (beyond that every second point is dropped, so a long run keeps its shape in bounded memory)."""

    def __init__(self, min_step: float = 0.05, max_points: int = 20_000) -> None:
        self.min_step = min_step
        self.max_points = max_points
        self.points: list[Point] = []

    def add(self, x: float, y: float) -> bool:
        """Append (x, y) if far enough from the last point; True when appended."""
        if self.points:
            lx, ly = self.points[-1]
            if math.hypot(x - lx, y - ly) < self.min_step:
                return False
        self.points.append((x, y))
        if len(self.points) > self.max_points:
            self.points = [*self.points[:-1:2], self.points[-1]]  # the newest point always stays
        return True


def occupancy_bytes(grid: OccupancyMap) -> bytes:
    """The map as one uint8 per cell (100 occupied, 0 free), row 0 = lowest y, as ``foxglove.Grid`` wants."""
    import numpy as np

    return (np.asarray(grid.occupied, dtype=np.uint8) * 100).tobytes(order="C")


# --------------------------------------------------------------------------- the shell


def _require_foxglove() -> Any:
    try:
        import foxglove
        import foxglove.channels
        import foxglove.messages
    except ImportError:
        raise ConfigError(f"the live view needs the foxglove-sdk package: {INSTALL_HINT}") from None
    return foxglove


class _State:
    """What the zenoh callbacks saw last (thread-safe)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.pose: dict[str, Any] | None = None
        self.steer: list[float] | None = None
        self.trajectory: dict[str, Any] | None = None
        self.trace = PathTrace()
        self.dirty = False


class FoxgloveView:
    """Channels on one foxglove ``Context``, and the conversion of the stack's state into them."""

    def __init__(self, vehicle: Vehicle, grid: OccupancyMap, keys: Keys, context: Any = None) -> None:
        fg = _require_foxglove()
        from foxglove.channels import FrameTransformChannel, GridChannel, SceneUpdateChannel

        from bridge.tools.record import json_schema

        self.fg, self.vehicle, self.grid, self.keys = fg, vehicle, grid, keys
        self.context = context if context is not None else fg.Context()
        ctx = self.context
        self.map_ch = GridChannel("/map", context=ctx)
        self.robot_ch = SceneUpdateChannel("/robot", context=ctx)
        self.paths_ch = SceneUpdateChannel("/paths", context=ctx)
        self.tf_ch = FrameTransformChannel("/tf", context=ctx)
        self.json_ch = {
            key: fg.Channel(key, schema=json_schema(schema), message_encoding="json", context=ctx)
            for key, schema in ((keys.pose, "caws.pose/1"), (keys.vcu_status, "caws.vcu_status/1"),
                                (keys.follower_status, "caws.follower_status/1"))
        }
        self._map_bytes = occupancy_bytes(grid)

    # ---- messages ----------------------------------------------------------------------------

    def _line(self, pts: Sequence[Point], rgba: tuple[float, float, float, float], thickness: float,
              loop: bool = False) -> Any:
        from foxglove.messages import Color, LinePrimitive, LinePrimitiveLineType, Point3

        kind = LinePrimitiveLineType.LineLoop if loop else LinePrimitiveLineType.LineStrip
        r, g, b, a = rgba
        return LinePrimitive(type=kind, thickness=thickness, scale_invariant=False,
                             points=[Point3(x=x, y=y, z=0.05) for x, y in pts], color=Color(r=r, g=g, b=b, a=a))

    def publish_map(self) -> None:
        from foxglove.messages import (
            Grid,
            PackedElementField,
            PackedElementFieldNumericType,
            Pose,
            Quaternion,
            Vector2,
            Vector3,
        )

        g = self.grid
        ox, oy, oyaw = g.origin
        msg = Grid(
            frame_id="map", column_count=int(g.cols),
            pose=Pose(position=Vector3(x=ox, y=oy, z=0.0),
                      orientation=Quaternion(x=0.0, y=0.0, z=math.sin(oyaw / 2), w=math.cos(oyaw / 2))),
            cell_size=Vector2(x=g.resolution, y=g.resolution), row_stride=int(g.cols), cell_stride=1,
            fields=[PackedElementField(name="occupancy", offset=0, type=PackedElementFieldNumericType.Uint8)],
            data=self._map_bytes,
        )
        self.map_ch.log(msg)

    def publish_state(self, pose: dict[str, Any] | None, steer: Sequence[float] | None,
                      trajectory: dict[str, Any] | None, driven: Sequence[Point]) -> None:
        from foxglove.messages import FrameTransform, Quaternion, SceneEntity, SceneUpdate, Vector3

        if pose is not None:
            p = (pose["x"], pose["y"], pose["yaw"])
            lines = [self._line(footprint_world(self.vehicle, p), (1.0, 0.6, 0.1, 1.0), 0.06, loop=True)]
            lines += [self._line(w, (0.1, 0.1, 0.1, 1.0), 0.05, loop=True)
                      for w in wheel_outlines(self.vehicle, p, steer)]
            self.robot_ch.log(SceneUpdate(entities=[SceneEntity(frame_id="map", id="robot", lines=lines)]))
            self.tf_ch.log(FrameTransform(
                parent_frame_id="map", child_frame_id="base_link",
                translation=Vector3(x=p[0], y=p[1], z=0.0),
                rotation=Quaternion(x=0.0, y=0.0, z=math.sin(p[2] / 2), w=math.cos(p[2] / 2))))
        entities = []
        plan = planned_path(trajectory)
        if len(plan) >= 2:
            entities.append(SceneEntity(frame_id="map", id="planned",
                                        lines=[self._line(plan, (0.1, 0.8, 0.2, 1.0), 0.08)]))
        if len(driven) >= 2:
            entities.append(SceneEntity(frame_id="map", id="driven",
                                        lines=[self._line(driven, (0.1, 0.4, 1.0, 1.0), 0.06)]))
        if entities:
            self.paths_ch.log(SceneUpdate(entities=entities))

    def publish_json(self, key: str, msg: dict[str, Any]) -> None:
        self.json_ch[key].log(msg)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--port", type=int, default=DEFAULT_PORT,
                        help=f"WebSocket port on {HOST} (default {DEFAULT_PORT}; 0: any free port)")
    parser.add_argument("--vehicle", default=None, help="vehicle preset or .toml (default baggage_carrier)")
    parser.add_argument("--map", default=None, metavar="MAP.yaml", help="occupancy map (default: the car park)")
    parser.add_argument("--rate", type=float, default=10.0, help="scene updates per second (default 10)")
    parser.add_argument("--robot", default=None, help="robot name (default $CAWS_ROBOT or robot0)")
    parser.add_argument("--zenoh-port", type=int, default=None, help="router port (default 7447)")


def run(args: argparse.Namespace) -> int:
    from bridge.model.maps import load_map, parking_lot_map_path
    from bridge.model.messages import Inbox
    from bridge.model.vehicle import load_vehicle
    from bridge.net.session import open_session
    from bridge.net.topics import Keys, resolve_robot
    from bridge.shell.node import stop_event

    fg = _require_foxglove()
    if not 0 <= args.port < 65536:
        raise ConfigError(f"--port {args.port}: must be 0..65535")
    if not (math.isfinite(args.rate) and 0 < args.rate <= 100):
        raise ConfigError(f"--rate {args.rate}: must be in (0, 100] Hz")
    vehicle = load_vehicle(args.vehicle)
    grid = load_map(args.map or parking_lot_map_path())
    keys = Keys(resolve_robot(args.robot))
    stop = stop_event()
    state = _State()
    view = FoxgloveView(vehicle, grid, keys)
    inboxes = {k: Inbox(s, k) for k, s in ((keys.pose, "caws.pose/1"), (keys.vcu_status, "caws.vcu_status/1"),
                                           (keys.follower_status, "caws.follower_status/1"),
                                           (keys.trajectory, "caws.trajectory/1"))}

    def on_sample(key: str, sample: zenoh.Sample) -> None:
        msg = inboxes[key].decode_sample(sample)
        if msg is None:
            return
        with state.lock:
            if key == keys.pose:
                state.pose = msg
                state.trace.add(float(msg["x"]), float(msg["y"]))
            elif key == keys.vcu_status and isinstance(msg.get("wheels"), list):
                state.steer = [float(w.get("steer", 0.0)) for w in msg["wheels"] if isinstance(w, dict)]
            elif key == keys.trajectory and msg.get("ok"):
                state.trajectory = msg
                state.trace = PathTrace()  # a new plan: the driven path starts again
            state.dirty = True
        if key in view.json_ch:
            view.publish_json(key, msg)

    with open_session(args.zenoh_port) as session:
        try:
            server = fg.start_server(name=f"caws {keys.robot}", host=HOST, port=args.port, context=view.context)
        except Exception as exc:  # the SDK raises its own error type when the port is taken
            raise StackError(f"cannot serve on {HOST}:{args.port}: {exc}; choose another --port") from None
        def handler(key: str) -> Callable[[Any], None]:
            return lambda sample: on_sample(key, sample)

        subs = [session.declare_subscriber(k, handler(k)) for k in inboxes]
        print(f"caws view: Foxglove WebSocket on ws://{HOST}:{server.port} for {keys.root} "
              "(Foxglove: Open connection → Foxglove WebSocket)", file=sys.stderr, flush=True)
        try:
            next_map = 0.0
            period = 1.0 / args.rate
            while not stop.is_set():
                now = time.monotonic()
                if now >= next_map:
                    view.publish_map()
                    next_map = now + MAP_EVERY_S
                with state.lock:
                    dirty, state.dirty = state.dirty, False
                    snapshot = (state.pose, state.steer, state.trajectory, list(state.trace.points))
                if dirty:
                    view.publish_state(*snapshot)
                stop.wait(period)
        finally:
            for s in subs:
                s.undeclare()
            server.stop()
    print("caws view: stopped", file=sys.stderr)
    return 0
