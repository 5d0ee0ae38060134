"""``caws record``: MCAP of the stack's zenoh keys and CAN frames, read back with the mcap reader.

The integration tests compare the file with what an independent observer saw in the same window:
a zenoh-bus reader of its own (frames are identified by ID and the sender's timestamp, which the
zenoh bus carries, so both readers see the same value) and a zenoh subscriber of its own (JSON
messages identified by ``src`` and ``seq``).
"""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import can
import pytest

from bridge.model.messages import Outbox
from bridge.net.topics import Keys
from bridge.tools.record import CAN_FRAME_SCHEMA, KEY_SCHEMAS, McapRecorder, can_frame_doc, json_schema
from sim.stack_probe import LaunchedStack, poll
from tests.helpers.net import free_port

mcap_reader = pytest.importorskip("mcap.reader")


def _conforms(doc: Any, schema: dict[str, Any]) -> list[str]:
    """Problems of ``doc`` against the subset of JSON Schema the recorder writes (an independent check)."""
    types = {"number": (int, float), "integer": (int,), "boolean": (bool,), "string": (str,),
             "object": (dict,), "array": (list,), "null": (type(None),)}
    problems = []
    for name in schema.get("required", []):
        if name not in doc:
            problems.append(f"{name}: missing")
    for name, prop in schema.get("properties", {}).items():
        if name not in doc:
            continue
        value = doc[name]
        if "const" in prop and value != prop["const"]:
            problems.append(f"{name}: {value!r} != {prop['const']!r}")
        kinds = prop.get("type")
        if kinds is not None:
            kinds = [kinds] if isinstance(kinds, str) else kinds
            ok = any(isinstance(value, types[k]) and not (k in ("number", "integer") and isinstance(value, bool))
                     for k in kinds)
            if not ok:
                problems.append(f"{name}: {value!r} is not {kinds}")
        if "enum" in prop and value not in prop["enum"]:
            problems.append(f"{name}: {value!r} not in {prop['enum']}")
        if "minimum" in prop and isinstance(value, (int, float)) and value < prop["minimum"]:
            problems.append(f"{name}: {value!r} < {prop['minimum']}")
        if "maximum" in prop and isinstance(value, (int, float)) and value > prop["maximum"]:
            problems.append(f"{name}: {value!r} > {prop['maximum']}")
    return problems


def _read(path_or_bytes: Path | bytes) -> tuple[Any, list[tuple[Any, Any, Any]]]:
    stream = io.BytesIO(path_or_bytes) if isinstance(path_or_bytes, bytes) else open(path_or_bytes, "rb")  # noqa: SIM115
    with stream:
        reader = mcap_reader.make_reader(stream)
        summary = reader.get_summary()
        messages = list(reader.iter_messages())
    return summary, messages


# --------------------------------------------------------------------------- units


def test_json_schemas_accept_real_messages_and_reject_out_of_range_ones() -> None:
    samples = {
        "caws.pose/1": {"x": 1.0, "y": 2.0, "yaw": 0.1, "vx": 0.0, "vy": 0.0, "wz": 0.0},
        "caws.body_twist/1": {"vx": 0.5, "vy": 0.0, "wz": 0.1, "align": True},
        "caws.goal/1": {"x": 44.0, "y": 30.0, "yaw": 1.57, "method": "omni"},
        "caws.estop/1": {"engage": True},
        "caws.follower_status/1": {"state": "tracking", "progress": 0.5, "tracking_error_m": None,
                                   "heading_error_rad": 0.01},
        "caws.vcu_status/1": {"mode": "ACTIVE", "limits": {}, "faults": {}, "cmd_age_s": 0.01, "counters": {}},
    }
    for schema, fields in samples.items():
        doc = json.loads(Outbox(schema).make(**fields))
        assert _conforms(doc, json_schema(schema)) == [], schema
    # ranges and enums come from bridge.model.messages: a state the decoder refuses is refused here too
    bad = json.loads(Outbox("caws.follower_status/1").make(state="idle", progress=0.0, tracking_error_m=0.0,
                                                            heading_error_rad=0.0))
    bad["state"], bad["progress"] = "flying", 1.5
    assert len(_conforms(bad, json_schema("caws.follower_status/1"))) == 2
    assert set(KEY_SCHEMAS.values()) <= {json_schema(s)["title"] for s in KEY_SCHEMAS.values()}


def test_recorder_round_trip_channels_schemas_and_counts() -> None:
    buf = io.BytesIO()
    keys = Keys("r1")
    pose = Outbox("caws.pose/1")
    with McapRecorder(buf, robot="r1", can_channel="vcan9") as rec:
        for i in range(5):
            assert rec.write_json(keys.pose, pose.make(x=float(i), y=0.0, yaw=0.0, vx=0.0, vy=0.0, wz=0.0))
        assert not rec.write_json(keys.pose, b'{"schema": "caws.pose/1", "x": "nan"}')  # left out, counted
        frames = [can.Message(arbitration_id=0x100 + i, data=bytes([i, 0xAB]), is_extended_id=False,
                              timestamp=1_700_000_000.0 + i * 0.02) for i in range(3)]
        for f in frames:
            rec.write_frame(f)
    summary, messages = _read(buf.getvalue())
    topics = {c.topic: c for c in summary.channels.values()}
    expected = {getattr(keys, k) for k in KEY_SCHEMAS} | {keys.can_frames("vcan9")}
    assert set(topics) == expected
    for channel in topics.values():
        schema = summary.schemas[channel.schema_id]
        assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
        assert json.loads(schema.data)["title"] == schema.name
    assert summary.schemas[topics[keys.pose].schema_id].name == "caws.pose/1"
    assert summary.schemas[topics[keys.can_frames("vcan9")].schema_id].name == CAN_FRAME_SCHEMA
    counts = summary.statistics.channel_message_counts
    assert counts[topics[keys.pose].id] == 5 and counts[topics[keys.can_frames("vcan9")].id] == 3
    assert rec.rejected[keys.pose] == 1
    can_docs = [json.loads(m.data) for _s, c, m in messages if c.topic == keys.can_frames("vcan9")]
    assert [(d["id"], d["data"], d["dlc"]) for d in can_docs] == [(0x100, "00AB", 2), (0x101, "01AB", 2),
                                                                   (0x102, "02AB", 2)]
    frame_schema = json.loads(summary.schemas[topics[keys.can_frames("vcan9")].schema_id].data)
    assert all(_conforms(d, frame_schema) == [] for d in can_docs)
    poses = [(m.sequence, json.loads(m.data)["x"]) for _s, c, m in messages if c.topic == keys.pose]
    assert poses == [(i, float(i)) for i in range(5)]
    assert can_frame_doc(frames[0], "vcan9")["timestamp"] == pytest.approx(1_700_000_000.0)


def test_missing_mcap_is_one_line_with_the_extra_to_install(tmp_path: Path) -> None:
    code = (
        "import sys, importlib.abc\n"
        "class Block(importlib.abc.MetaPathFinder):\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name == 'mcap' or name.startswith('mcap.'):\n"
        "            raise ImportError('blocked for the test')\n"
        "sys.meta_path.insert(0, Block())\n"
        "from bridge.cli import main\n"
        f"sys.exit(main(['record', {str(tmp_path / 'x.mcap')!r}, '--duration', '1']))\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "pip install 'caws-stack[record]'" in lines[0], proc.stderr
    assert not (tmp_path / "x.mcap").exists()


def test_bad_arguments_fail_fast(tmp_path: Path) -> None:
    for argv, words in (([str(tmp_path / "no" / "x.mcap")], "does not exist"),
                        ([str(tmp_path)], "is a directory"),
                        ([str(tmp_path / "x.mcap"), "--duration", "-1"], "--duration"),
                        ([str(tmp_path / "x.mcap"), "--can", "udp_multicast:x"], "udp_multicast")):
        proc = subprocess.run([sys.executable, "-m", "bridge.cli", "record", *argv], capture_output=True,
                              text=True, timeout=60)
        assert proc.returncode == 2 and words in proc.stderr, (argv, proc.stderr)
        assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr


# --------------------------------------------------------------------------- against a running stack


class _Observer:
    """An independent zenoh subscriber (pose, VCU status, body twist): (src, seq) of what it heard."""

    def __init__(self, session: Any, keys: Keys) -> None:
        self.lock = threading.Lock()
        self.heard: dict[str, list[tuple[str, int, float]]] = {}
        self.subs = [session.declare_subscriber(k, lambda s, k=k: self._on(k, s))
                     for k in (keys.pose, keys.vcu_status, keys.body_twist)]

    def _on(self, key: str, sample: Any) -> None:
        doc = json.loads(sample.payload.to_bytes())
        with self.lock:
            self.heard.setdefault(key, []).append((doc.get("src", ""), doc["seq"], doc["stamp"]))

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()


def _record(stack: LaunchedStack, out: Path, *extra: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "bridge.cli", "record", str(out), "--zenoh-port", str(stack.port),
         "--robot", stack.robot, *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=stack.env, start_new_session=True,
    )


def _finish(proc: subprocess.Popen[str], timeout: float) -> tuple[int, str]:
    try:
        _out, err = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(10)
    return proc.returncode, err


@pytest.mark.integration
def test_record_matches_what_the_bus_and_zenoh_carried(tmp_path: Path) -> None:
    port, robot = free_port(), "rec0"
    with LaunchedStack(port, robot, tmp_path / "state", nodes="vcu,sim") as stack:
        stack.wait_ready()
        observer = _Observer(stack.session, stack.keys)
        try:
            stack.twist = (0.3, 0.0, 0.05)
            poll(lambda: stack.decoded("WHEEL_CMD_FL"), 60, "wheel frames on the bus")
            # 1. --duration: stops by itself, exit 0
            out = tmp_path / "run.mcap"
            proc = _record(stack, out, "--duration", "6")
            rc, err = _finish(proc, 120)
            assert rc == 0, err
            assert "wrote" in err
            summary, messages = _read(out)
            # 2. SIGTERM mid-recording: the file is still finished and readable
            out2 = tmp_path / "term.mcap"
            proc2 = _record(stack, out2)
            try:
                poll(lambda: out2.exists() and out2.stat().st_size > 0, 60, "the recorder started")
                time.sleep(0.5)  # let a little traffic in before the signal (not an assertion)
            finally:
                os.kill(proc2.pid, signal.SIGTERM)
            rc2, err2 = _finish(proc2, 60)
            assert rc2 == 0, err2
            summary2, _ = _read(out2)
            assert summary2 is not None and summary2.statistics.message_count > 0
        finally:
            stack.twist = None
            observer.close()
        keys = stack.keys
        topics = {c.topic: c for c in summary.channels.values()}
        assert set(topics) == {getattr(keys, k) for k in KEY_SCHEMAS} | {keys.can_frames("vcan0")}
        for prop, schema in KEY_SCHEMAS.items():
            assert summary.schemas[topics[getattr(keys, prop)].schema_id].name == schema
        # CAN: the frames identified by (id, sender timestamp); inside the window (a margin of 0.3 s
        # off each edge, where the two readers start and stop at different instants) the sets agree
        rec_frames = [json.loads(m.data) for _s, c, m in messages if c.topic == keys.can_frames("vcan0")]
        assert rec_frames, "no CAN frames recorded"
        t_lo, t_hi = rec_frames[0]["timestamp"] + 0.3, rec_frames[-1]["timestamp"] - 0.3
        wheel_ids = {stack.codec.message_id(f"WHEEL_CMD_{w}") for w in ("FL", "FR", "RL", "RR")}
        with stack._lock:
            seen = [m for m, _t in stack.frames]
        mine = Counter((d["id"], round(d["timestamp"], 6)) for d in rec_frames
                       if d["id"] in wheel_ids and t_lo <= d["timestamp"] <= t_hi)
        theirs = Counter((m.arbitration_id, round(m.timestamp, 6)) for m in seen
                         if m.arbitration_id in wheel_ids and t_lo <= m.timestamp <= t_hi)
        assert len(theirs) > 4 * 100, f"only {len(theirs)} WHEEL_CMD frames in ~5 s"  # 4 IDs at 50 Hz
        assert mine == theirs
        # and overall, the counts differ only at the edges (a few cycles of 4 frames)
        n_rec = sum(1 for d in rec_frames if d["id"] in wheel_ids)
        n_seen = sum(1 for m in seen if m.arbitration_id in wheel_ids
                     and rec_frames[0]["timestamp"] <= m.timestamp <= rec_frames[-1]["timestamp"])
        assert abs(n_rec - n_seen) <= 8, (n_rec, n_seen)
        # zenoh: pose, VCU status and body twist by (src, seq) inside the same window
        for key in (keys.pose, keys.vcu_status, keys.body_twist):
            got = {(json.loads(m.data).get("src", ""), m.sequence) for _s, c, m in messages
                   if c.topic == key and t_lo <= m.publish_time / 1e9 <= t_hi}
            heard = {(src, seq) for src, seq, stamp in observer.heard.get(key, []) if t_lo <= stamp <= t_hi}
            assert heard, f"the observer heard nothing on {key}"
            assert got == heard, key
            counts = summary.statistics.channel_message_counts[topics[key].id]
            assert counts == sum(1 for _s, c, _m in messages if c.topic == key)
