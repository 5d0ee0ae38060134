"""The planner service: plans on request over zenoh.

Interface (keys from :class:`bridge.topics.Keys`, payloads from :mod:`bridge.messages`):

* queryable ``caws/<robot>/planner/plan``: a ``caws.plan_request/1`` (start, goal, optional method and
  vehicle preset) is answered with a ``caws.trajectory/1`` document — the trajectory, or
  ``{"ok": false, "error": {"code", "message"}}`` for a bad request or no path;
* subscriber ``caws/<robot>/goal`` (``caws.goal/1``): plans from the latest ``caws/<robot>/state/pose``
  and publishes the result (trajectory or error document) on ``caws/<robot>/planner/trajectory``; a
  newer goal cancels the one being planned;
* liveliness token ``caws/<robot>/alive/planner`` once ready (map loaded, primitive tables built).

Functional core / thin shell: :class:`PlannerCore` turns payloads into documents and never raises
(a bad request is an error reply, the service never dies of one); :func:`serve` owns the session, the
declarations and one worker thread (planning takes up to ``max_time_s``; zenoh's callback threads
only enqueue). SIGINT/SIGTERM close everything and exit 0.
"""

from __future__ import annotations

import argparse
import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from bridge.errors import ConfigError, MessageError, StackError
from bridge.maps import OccupancyMap
from bridge.vehicle import Vehicle

log = logging.getLogger(__name__)

HELP = "planner service: answers plan requests and goals over zenoh"
NODE = "planner"


@dataclass
class PlannerCore:
    """Payload in, ``caws.trajectory/1`` document out; pure apart from the latest-pose memory."""

    grid: OccupancyMap
    vehicle: Vehicle
    method: str = "c-aws"
    params: Any = None  #: planner.search.SearchParams
    vehicles: dict[str, Vehicle] = field(default_factory=dict)  #: presets loaded on request
    latest_pose: tuple[float, float, float] | None = None
    counters: dict[str, int] = field(default_factory=lambda: {"requests": 0, "errors": 0, "goals": 0})

    def __post_init__(self) -> None:
        from bridge.messages import Inbox
        from planner.search import SearchParams, prepare

        self.params = self.params or SearchParams()
        self.vehicles.setdefault(self.vehicle.name, self.vehicle)
        self._pose_inbox = Inbox("caws.pose/1", "state/pose")
        self._goal_inbox = Inbox("caws.goal/1", "goal")
        prepare(self.grid, self.vehicle, self.params)  # tables and distance field before "ready"

    # ----------------------------------------------------------------- planning

    def plan_document(self, start: Any, goal: Any, method: str | None = None, vehicle: str | None = None,
                      should_cancel: Callable[[], bool] | None = None) -> dict[str, Any]:
        """Plan and return the trajectory document, or the error document (never raises)."""
        from bridge.vehicle import load_vehicle, preset_names
        from planner.errors import error_code
        from planner.methods import plan
        from planner.path import error_document

        try:
            veh = self.vehicle
            if vehicle is not None and vehicle != self.vehicle.name:
                if vehicle not in preset_names():  # presets only: a request must not name files
                    raise ConfigError(f"unknown vehicle preset {vehicle!r}; presets: {', '.join(preset_names())}")
                veh = self.vehicles.setdefault(vehicle, load_vehicle(vehicle))
            traj = plan(self.grid, start, goal, veh, method or self.method, self.params, should_cancel=should_cancel)
            return traj.to_json()
        except StackError as exc:
            self.counters["errors"] += 1
            code = "bad_request" if isinstance(exc, ConfigError) else error_code(exc)
            log.info("plan failed (%s): %s", code, exc)
            return error_document(code, str(exc))
        except Exception as exc:  # a bug must not take the service down
            self.counters["errors"] += 1
            log.exception("internal error while planning")
            return error_document("internal_error", f"{type(exc).__name__}: {exc}")

    def handle_request(self, payload: bytes | None,
                       should_cancel: Callable[[], bool] | None = None) -> dict[str, Any]:
        """A ``caws.plan_request/1`` payload → a trajectory or error document."""
        from bridge.messages import decode
        from planner.path import error_document

        self.counters["requests"] += 1
        try:
            if payload is None:
                raise MessageError("empty query: send a caws.plan_request/1 document as the payload")
            req = decode("caws.plan_request/1", payload)
        except MessageError as exc:
            self.counters["errors"] += 1
            log.info("bad plan request: %s", exc)
            return error_document("bad_request", f"bad plan request: {exc}")
        s, g = req["start"], req["goal"]
        return self.plan_document((s["x"], s["y"], s["yaw"]), (g["x"], g["y"], g["yaw"]), req.get("method"),
                                  req.get("vehicle"), should_cancel)

    def handle_pose(self, payload: bytes) -> None:
        msg = self._pose_inbox.decode(payload)
        if msg is not None:
            self.latest_pose = (msg["x"], msg["y"], msg["yaw"])

    def decode_goal(self, payload: bytes) -> dict[str, Any] | None:
        """The validated goal message, or None (counted, logged once per burst)."""
        return self._goal_inbox.decode(payload)

    def handle_goal(self, goal: dict[str, Any], should_cancel: Callable[[], bool] | None = None) -> dict[str, Any]:
        """Plan from the latest pose to a validated goal message."""
        from planner.path import error_document

        self.counters["goals"] += 1
        if self.latest_pose is None:
            return error_document("no_pose", "no pose received on state/pose yet: cannot plan to the goal")
        return self.plan_document(self.latest_pose, (goal["x"], goal["y"], goal["yaw"]), goal.get("method"),
                                  None, should_cancel)


# --------------------------------------------------------------------------- the shell


def _encode(doc: dict[str, Any], seq: int) -> bytes:
    from bridge.messages import encode

    return encode("caws.trajectory/1", {**doc, "seq": seq, "stamp": time.time()})


def serve(core: PlannerCore, keys: Any, stop: threading.Event) -> None:
    """Declare the interface on a session and work until ``stop`` is set."""
    from bridge.node import declare_alive
    from bridge.zenoh_session import open_session

    jobs: queue.Queue[tuple[str, Any]] = queue.Queue()
    goal_gen = [0]  # bumped per goal: a newer goal cancels the one being planned
    seq = [0]

    def next_seq() -> int:
        seq[0] += 1
        return seq[0]

    def on_query(query: Any) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else None
        jobs.put(("query", (query, payload)))

    def on_goal(sample: Any) -> None:
        msg = core.decode_goal(sample.payload.to_bytes())
        if msg is not None:
            goal_gen[0] += 1
            jobs.put(("goal", (goal_gen[0], msg)))

    def on_pose(sample: Any) -> None:
        core.handle_pose(sample.payload.to_bytes())

    with open_session() as session:
        publisher = session.declare_publisher(keys.trajectory)
        declared = [
            publisher,
            session.declare_queryable(keys.plan, on_query),
            session.declare_subscriber(keys.goal, on_goal),
            session.declare_subscriber(keys.pose, on_pose),
        ]
        token = declare_alive(session, keys, NODE)
        try:
            while not stop.is_set():
                try:
                    kind, item = jobs.get(timeout=0.1)
                except queue.Empty:
                    continue
                try:
                    if kind == "query":
                        query, payload = item
                        doc = core.handle_request(payload, should_cancel=stop.is_set)
                        query.reply(keys.plan, _encode(doc, next_seq()))
                        query.drop()
                    else:
                        gen, msg = item

                        def cancelled(gen: int = gen) -> bool:
                            return stop.is_set() or goal_gen[0] != gen

                        doc = core.handle_goal(msg, should_cancel=cancelled)
                        if not cancelled() or doc.get("ok"):
                            publisher.put(_encode(doc, next_seq()))
                except Exception:  # the service never dies of one request
                    log.exception("failed to answer a %s", kind)
        finally:
            token.undeclare()
            for d in declared:
                try:
                    d.undeclare()
                except Exception:  # pragma: no cover - already gone at session close
                    pass
    log.info("stopped after %s", core.counters)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from bridge.node import add_common_arguments
    from planner.methods import DEFAULT_METHOD, METHODS

    add_common_arguments(parser, can=False)
    parser.add_argument("--map", metavar="MAP.yaml", default=None, help="map (default: the shipped car park)")
    parser.add_argument("--method", choices=METHODS, default=DEFAULT_METHOD,
                        help=f"method when a request names none (default: {DEFAULT_METHOD})")
    parser.add_argument("--max-time", type=float, default=None, metavar="S", help="search time budget per plan")


def run(args: argparse.Namespace) -> int:
    from bridge.maps import load_map, parking_lot_map_path
    from bridge.node import apply_common, stop_event
    from bridge.vehicle import load_vehicle
    from planner.search import SearchParams

    keys = apply_common(args)
    stop = stop_event()
    grid = load_map(args.map or parking_lot_map_path())
    vehicle = load_vehicle(args.vehicle)
    params = SearchParams(max_time_s=args.max_time) if args.max_time is not None else SearchParams()
    core = PlannerCore(grid, vehicle, args.method, params)
    log.info("planner on %s with %s, default method %s", grid.source, vehicle.name, args.method)
    serve(core, keys, stop)
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m planner``."""
    from bridge.node import node_main

    return node_main("planner", HELP, add_arguments, run, argv)

