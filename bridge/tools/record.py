"""``caws record OUT.mcap [--duration S] [--can SPEC]``: record the running stack to MCAP.

MCAP is the log format of ROS 2 bags and of Foxglove, so a recording opens in Foxglove, in
``mcap`` CLI tools and in any MCAP reader. What is recorded:

* every JSON key of the stack (goal, trajectory, body twist, E-stop, sim reset, pose, VCU status,
  follower status) on a channel whose topic is the zenoh key, message encoding ``json``, with a
  JSON Schema derived from :data:`bridge.model.messages.SCHEMAS` (so the schema and the decoder cannot
  drift apart). The payload is stored byte for byte as zenoh carried it, after the stateless
  schema check of :func:`bridge.model.messages.decode` (a payload that fails it is counted and left out:
  a channel's messages always match its schema);
* the raw CAN frames of one bus (default the stack's ``zenoh:vcan0``; any spec of
  :func:`bridge.can.bus.open_bus`) on one channel ``caws/<robot>/can/<channel>/frames`` with the
  JSON schema ``caws.can_frame/1`` (id, data hex, dlc, flags, the frame's own timestamp).

Message times: ``log_time`` is this host's receive time, ``publish_time`` the sender's stamp (the
JSON ``stamp``, or the frame's timestamp), both in ns since the Unix epoch; ``sequence`` is the
JSON ``seq`` (mod 2³²). The writer is :class:`McapRecorder`, also used by ``caws demo``.

The recording stops on Ctrl-C, SIGTERM or ``--duration`` and the file is always finished (summary
and index written), so the mcap reader opens it. ``mcap`` is an optional dependency: without it
the command says ``pip install 'caws-stack[record]'`` and exits 2.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from bridge.errors import ConfigError

if TYPE_CHECKING:
    import can
    import zenoh


log = logging.getLogger(__name__)

HELP = "record the stack's zenoh keys and CAN frames to an MCAP file (Foxglove, ROS 2 tools)"

INSTALL_HINT = "pip install 'caws-stack[record]'"
CAN_FRAME_SCHEMA = "caws.can_frame/1"
#: Stack key (a :class:`bridge.net.topics.Keys` property) → the schema its payloads carry.
KEY_SCHEMAS: dict[str, str] = {
    "goal": "caws.goal/1",
    "trajectory": "caws.trajectory/1",
    "body_twist": "caws.body_twist/1",
    "estop": "caws.estop/1",
    "sim_reset": "caws.sim_reset/1",
    "pose": "caws.pose/1",
    "vcu_status": "caws.vcu_status/1",
    "follower_status": "caws.follower_status/1",
}
#: Why 256 KiB chunks: a chunk is the unit lost if the process is killed with SIGKILL; the
#: stack produces ~50 kB/s, so at most a few seconds are at stake.
CHUNK_SIZE = 256 * 1024

_JSON_TYPES = {"float": "number", "int": "integer", "bool": "boolean", "str": "string",
               "dict": "object", "list": "array"}


# --------------------------------------------------------------------------- pure core: schemas


def json_schema(schema: str) -> dict[str, Any]:
    """A JSON Schema (draft 2020-12) of one stack schema, derived from :data:`bridge.model.messages.SCHEMAS`.

    Types, required fields, numeric ranges, enums and nullability come from the field specs; the
    deep checks of a trajectory's knots are described structurally (the decoder stays the authority).
    """
    from bridge.model.messages import SCHEMAS

    if schema == CAN_FRAME_SCHEMA:
        return can_frame_schema()
    if schema not in SCHEMAS:
        raise ConfigError(f"no message schema {schema!r}; known: {', '.join(sorted(SCHEMAS))}")
    props: dict[str, Any] = {"schema": {"const": schema}}
    required = ["schema"]
    for name, f in SCHEMAS[schema].items():
        prop: dict[str, Any] = {"type": _JSON_TYPES.get(f.kind, "object")} if f.kind != "any" else {}
        if f.choices is not None:
            prop["enum"] = list(f.choices)
        if f.lo is not None and math.isfinite(f.lo):
            prop["minimum"] = f.lo
        if f.hi is not None and math.isfinite(f.hi):
            prop["maximum"] = f.hi
        if f.nullable and "type" in prop:
            prop["type"] = [prop["type"], "null"]
        props[name] = prop
        if f.required:
            required.append(name)
    if schema == "caws.trajectory/1":
        props.update(_trajectory_extras())
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": schema, "type": "object",
            "properties": props, "required": required}


def _trajectory_extras() -> dict[str, Any]:
    num = {"type": "number"}
    wheel = {"type": "object", "required": ["name", "steer", "speed"],
             "properties": {"name": {"type": "string"}, "steer": num, "speed": num,
                            "direction": {"type": "integer", "minimum": -1, "maximum": 1}}}
    knot = {"type": "object", "required": ["t", "x", "y", "yaw", "vx", "vy", "wz", "phase", "wheels"],
            "properties": {**{k: num for k in ("t", "x", "y", "yaw", "vx", "vy", "wz")},
                           "phase": {"type": "integer", "minimum": 0},
                           "wheels": {"type": "array", "items": wheel}}}
    return {
        "knots": {"type": "array", "items": knot},
        "timing": {"type": "object", "properties": {k: num for k in ("search_s", "optimize_s", "headless_s")}},
        "error": {"type": "object", "required": ["code", "message"],
                  "properties": {"code": {"type": "string"}, "message": {"type": "string"}}},
    }


def can_frame_schema() -> dict[str, Any]:
    """JSON Schema of ``caws.can_frame/1``, one raw CAN frame as seen on the bus."""
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema", "title": CAN_FRAME_SCHEMA, "type": "object",
        "properties": {
            "schema": {"const": CAN_FRAME_SCHEMA},
            "timestamp": {"type": "number", "description": "the frame's timestamp, s since the Unix epoch"},
            "channel": {"type": "string"},
            "id": {"type": "integer", "minimum": 0, "maximum": 0x1FFF_FFFF, "description": "arbitration id"},
            "extended": {"type": "boolean"},
            "dlc": {"type": "integer", "minimum": 0, "maximum": 64},
            "data": {"type": "string", "pattern": "^([0-9A-F]{2})*$", "description": "payload, upper-case hex"},
            "remote": {"type": "boolean"},
            "error": {"type": "boolean"},
            "fd": {"type": "boolean"},
            "brs": {"type": "boolean"},
            "esi": {"type": "boolean"},
        },
        "required": ["schema", "timestamp", "id", "extended", "dlc", "data", "remote", "error", "fd"],
    }


def can_frame_doc(msg: can.Message, channel: str) -> dict[str, Any]:
    """A python-can ``Message`` as a ``caws.can_frame/1`` document."""
    data = bytes(msg.data or b"")
    return {
        "schema": CAN_FRAME_SCHEMA, "timestamp": float(msg.timestamp), "channel": channel,
        "id": int(msg.arbitration_id), "extended": bool(msg.is_extended_id), "dlc": int(msg.dlc),
        "data": data.hex().upper(), "remote": bool(msg.is_remote_frame), "error": bool(msg.is_error_frame),
        "fd": bool(msg.is_fd), "brs": bool(msg.bitrate_switch), "esi": bool(msg.error_state_indicator),
    }


def _ns(seconds: float) -> int:
    return max(0, round(seconds * 1e9))


# --------------------------------------------------------------------------- the writer


def _require_mcap() -> Any:
    try:
        import mcap.writer
    except ImportError:
        raise ConfigError(f"recording MCAP needs the mcap package: {INSTALL_HINT}") from None
    return mcap.writer


class McapRecorder:
    """Thread-safe MCAP writer of the stack's channels (zenoh callbacks and a bus thread write to it).

    :param out: a path or a binary stream; a path's file is created (its directory must exist).
    :param robot: robot name (the topics are its zenoh keys).
    :param can_channel: the CAN channel name for the frames' topic, or None for no CAN channel.
    Use as a context manager, or call :meth:`close` (idempotent): the file is finished then.
    """

    def __init__(self, out: str | Path | IO[bytes], *, robot: str = "robot0", can_channel: str | None = "vcan0",
                 metadata: Mapping[str, str] | None = None) -> None:
        writer_mod = _require_mcap()
        from bridge.net.topics import Keys

        self.keys = Keys(robot)
        self._lock = threading.Lock()
        self._own: IO[bytes] | None = None
        if isinstance(out, (str, Path)):
            try:
                self._own = open(out, "wb")  # noqa: SIM115 - closed in close()
            except OSError as exc:
                raise ConfigError(f"cannot write {out}: {exc.strerror or exc}") from None
            stream: IO[bytes] = self._own
        else:
            stream = out
        self.path = str(out) if isinstance(out, (str, Path)) else None
        compression = writer_mod.CompressionType.NONE
        try:
            import zstandard  # noqa: F401

            compression = writer_mod.CompressionType.ZSTD
        except ImportError:
            pass
        self._writer = writer_mod.Writer(stream, chunk_size=CHUNK_SIZE, compression=compression)
        self._writer.start(profile="", library="caws-stack record")
        if metadata:
            self._writer.add_metadata("caws", dict(metadata))
        self.topics: dict[str, int] = {}  #: topic → channel id
        self.schemas: dict[str, str] = {}  #: topic → schema name
        self.counts: Counter[str] = Counter()  #: topic → messages written
        self.rejected: Counter[str] = Counter()  #: topic → payloads left out (not valid for the schema)
        self._closed = False
        for prop, schema in KEY_SCHEMAS.items():
            self._add_channel(getattr(self.keys, prop), schema)
        self.can_topic = None
        self.can_channel = can_channel
        if can_channel is not None:
            self.can_topic = self.keys.can_frames(can_channel)
            self._add_channel(self.can_topic, CAN_FRAME_SCHEMA)

    def _add_channel(self, topic: str, schema: str) -> None:
        data = json.dumps(json_schema(schema), separators=(",", ":")).encode("utf-8")
        sid = self._writer.register_schema(name=schema, encoding="jsonschema", data=data)
        self.topics[topic] = self._writer.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        self.schemas[topic] = schema

    def write_json(self, topic: str, payload: Any, log_time: float | None = None) -> bool:
        """Write one zenoh payload (bytes-like or ``ZBytes``) on ``topic``; False if left out."""
        from bridge.model.messages import MessageError, decode

        schema = self.schemas.get(topic)
        if schema is None:
            raise KeyError(f"no channel for topic {topic!r}")
        recv = time.time() if log_time is None else log_time
        try:
            msg = decode(schema, payload)
            raw = payload.to_bytes() if hasattr(payload, "to_bytes") else bytes(payload)
        except MessageError as exc:
            with self._lock:
                self.rejected[topic] += 1
                first = self.rejected[topic] == 1
            if first:
                log.warning("not recording a %s payload on %s: %s", schema, topic, exc)
            return False
        stamp = msg.get("stamp")
        publish = _ns(stamp) if isinstance(stamp, (int, float)) else _ns(recv)
        seq = msg.get("seq")
        self._add(topic, raw, _ns(recv), publish, int(seq) & 0xFFFF_FFFF if isinstance(seq, int) else 0)
        return True

    def write_frame(self, msg: can.Message, log_time: float | None = None) -> None:
        """Write one python-can frame on the CAN channel."""
        if self.can_topic is None:
            raise KeyError("this recorder has no CAN channel")
        assert self.can_channel is not None
        recv = time.time() if log_time is None else log_time
        raw = json.dumps(can_frame_doc(msg, self.can_channel), separators=(",", ":")).encode("utf-8")
        self._add(self.can_topic, raw, _ns(recv), _ns(float(msg.timestamp)) or _ns(recv), 0)

    def _add(self, topic: str, data: bytes, log_ns: int, publish_ns: int, seq: int) -> None:
        with self._lock:
            if self._closed:
                return  # a late zenoh callback after close: nothing to write to any more
            self._writer.add_message(channel_id=self.topics[topic], log_time=log_ns, data=data,
                                     publish_time=publish_ns, sequence=seq)
            self.counts[topic] += 1

    def close(self) -> None:
        """Finish the file (summary, indexes) and close it if this recorder opened it."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._writer.finish()
            finally:
                if self._own is not None:
                    self._own.close()

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --------------------------------------------------------------------------- the shell


def _json_writer(rec: McapRecorder, topic: str) -> Callable[[zenoh.Sample], None]:
    def write(sample: zenoh.Sample) -> None:
        rec.write_json(topic, sample.payload)

    return write


def subscribe_all(session: zenoh.Session, rec: McapRecorder) -> list[Any]:
    """Declare one zenoh subscriber per JSON channel of ``rec``; undeclare them when done."""
    subs = []
    for topic in rec.schemas:
        if topic == rec.can_topic:
            continue
        subs.append(session.declare_subscriber(topic, _json_writer(rec, topic)))
    return subs


def pump_bus(bus: Any, rec: McapRecorder, stop: threading.Event) -> None:
    """Copy frames from ``bus`` to ``rec`` until ``stop`` (a thread's body)."""
    while not stop.is_set():
        try:
            msg = bus.recv(timeout=0.2)
        except Exception as exc:
            log.warning("CAN receive failed: %s", exc)
            stop.wait(0.2)
            continue
        if msg is not None:
            rec.write_frame(msg)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out", metavar="OUT.mcap", help="the MCAP file to write (overwritten)")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="stop after S seconds (default: until Ctrl-C or SIGTERM)")
    parser.add_argument("--can", default="zenoh:vcan0", metavar="SPEC",
                        help="CAN bus to record (default zenoh:vcan0, the stack's; 'none' for no CAN)")
    parser.add_argument("--robot", default=None, help="robot name (default $CAWS_ROBOT or robot0)")
    parser.add_argument("--zenoh-port", type=int, default=None, help="router port (default 7447)")


def run(args: argparse.Namespace) -> int:
    from bridge.can.bus import open_bus, parse_bus_spec
    from bridge.net.session import open_session, resolve_port
    from bridge.net.topics import resolve_robot
    from bridge.shell.node import stop_event

    _require_mcap()
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise ConfigError(f"--duration {args.duration}: must be a positive number of seconds")
    out = Path(args.out)
    if out.is_dir():
        raise ConfigError(f"{out} is a directory; give a file name such as {out / 'run.mcap'}")
    if not out.parent.is_dir():
        raise ConfigError(f"{out}: directory {out.parent} does not exist")
    robot = resolve_robot(args.robot)
    spec = None if str(args.can).lower() == "none" else parse_bus_spec(args.can)
    port = resolve_port(args.zenoh_port)
    stop = stop_event()
    with open_session(port) as session:
        bus = None
        if spec is not None:
            kwargs: dict[str, Any] = {"zenoh_port": port, "robot": robot} if spec.interface == "zenoh" else {}
            bus = open_bus(str(spec), **kwargs)
        try:
            with McapRecorder(out, robot=robot, can_channel=spec.channel if spec else None,
                              metadata={"robot": robot, "can": str(spec) if spec else "none"}) as rec:
                subs = subscribe_all(session, rec)
                pump = None
                if bus is not None:
                    pump = threading.Thread(target=pump_bus, args=(bus, rec, stop), daemon=True, name="can-record")
                    pump.start()
                until = f"for {args.duration:g} s" if args.duration else "Ctrl-C to stop"
                print(f"caws record: recording {len(rec.topics)} channels to {out} ({until})",
                      file=sys.stderr, flush=True)
                t0 = time.monotonic()
                try:
                    stop.wait(args.duration)
                finally:
                    stop.set()
                    for sub in subs:
                        sub.undeclare()
                    if pump is not None:
                        pump.join(timeout=2.0)
                elapsed = time.monotonic() - t0
        finally:
            if bus is not None:
                bus.shutdown()
    total = sum(rec.counts.values())
    root = rec.keys.root + "/"
    per = ", ".join(f"{t.removeprefix(root)} {n}" for t, n in sorted(rec.counts.items()))
    print(f"caws record: wrote {total} messages in {elapsed:.1f} s to {out} ({per or 'nothing heard'})",
          file=sys.stderr)
    return 0
