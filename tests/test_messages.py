"""Message schemas: good payloads round-trip; every kind of bad payload is rejected with a reason."""

from __future__ import annotations

import json
import logging
import math
import time
from typing import Any

import pytest
import zenoh

from bridge.errors import MessageError
from bridge.model.messages import MAX_PUBLISHERS, POLICIES, SCHEMAS, Inbox, Outbox, Rejected, decode, encode


def _twist(**over: object) -> dict[str, object]:
    doc: dict[str, object] = {"schema": "caws.body_twist/1", "seq": 1, "stamp": 1.0, "vx": 1.0, "vy": 0.0, "wz": 0.1}
    doc.update(over)
    return doc


def test_round_trip_every_simple_schema() -> None:
    cases = {
        "caws.body_twist/1": {"vx": 1.0, "vy": -0.5, "wz": 0.2, "align": True},
        "caws.pose/1": {"x": 1.0, "y": 2.0, "yaw": -3.0, "vx": 0.0, "vy": 0.0, "wz": 0.0},
        "caws.goal/1": {"x": 1.0, "y": 2.0, "yaw": 0.5, "method": "c-aws"},
        "caws.estop/1": {"engage": True},
        "caws.vcu_status/1": {"mode": "ACTIVE", "limits": {}, "faults": {}, "cmd_age_s": None, "counters": {}},
        "caws.follower_status/1": {
            "state": "tracking", "progress": 0.5, "tracking_error_m": 0.01, "heading_error_rad": 0.0,
        },
        "caws.plan_request/1": {"start": {"x": 0, "y": 0, "yaw": 0}, "goal": {"x": 1, "y": 1, "yaw": 1}},
    }
    for schema, fields in cases.items():
        out = Outbox(schema, clock=lambda: 123.0)
        first = decode(schema, out.make(**fields))
        second = decode(schema, out.make(**fields))
        assert first["schema"] == schema and first["seq"] == 0 and second["seq"] == 1
        assert first["stamp"] == 123.0
        for k, v in fields.items():
            assert first[k] == v


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"{not json", "not a UTF-8 JSON"),
        (b"\xff\xfe", "not a UTF-8 JSON"),
        (b"[1, 2]", "JSON object"),
        (json.dumps(_twist(schema="caws.body_twist/2")).encode(), "schema"),
        (json.dumps(_twist(vx="fast")).encode(), "vx: must be a number"),
        (json.dumps(_twist(vx=True)).encode(), "vx: must be a number"),
        (b'{"schema":"caws.body_twist/1","seq":1,"stamp":1,"vx":NaN,"vy":0,"wz":0}', "non-finite"),
        (b'{"schema":"caws.body_twist/1","seq":1,"stamp":1,"vx":Infinity,"vy":0,"wz":0}', "non-finite"),
        (json.dumps(_twist(vx=1e300)).encode(), "vx"),
        (json.dumps(_twist(wz=-1e9)).encode(), "wz"),
        (json.dumps({k: v for k, v in _twist().items() if k != "vy"}).encode(), "vy: missing"),
        (json.dumps(_twist(seq=-1)).encode(), "seq"),
        (json.dumps(_twist(seq=1.5)).encode(), "seq: must be an integer"),
        (json.dumps(_twist(align=1)).encode(), "align"),
    ],
)
def test_bad_twist_rejected_with_reason(payload: bytes, reason: str) -> None:
    with pytest.raises(MessageError, match=reason):
        decode("caws.body_twist/1", payload)


def test_estop_needs_a_real_bool_and_goal_a_known_method() -> None:
    bad = {"schema": "caws.estop/1", "seq": 0, "stamp": 1.0, "engage": 1}
    with pytest.raises(MessageError, match="engage"):
        decode("caws.estop/1", json.dumps(bad))
    goal = {"schema": "caws.goal/1", "seq": 0, "stamp": 1.0, "x": 0, "y": 0, "yaw": 0, "method": "teleport"}
    with pytest.raises(MessageError, match="method"):
        decode("caws.goal/1", json.dumps(goal))


def test_encode_refuses_invalid_and_nan() -> None:
    with pytest.raises(MessageError):
        encode("caws.body_twist/1", {"seq": 0, "stamp": 1.0, "vx": math.nan, "vy": 0.0, "wz": 0.0})
    with pytest.raises(MessageError, match="unknown schema"):
        encode("caws.nothing/1", {})


def _traj(**over: object) -> dict[str, object]:
    wheels = [{"name": n, "steer": 0.0, "speed": 0.0} for n in ("FL", "FR", "RL", "RR")]
    knots = [
        {"t": t, "x": t, "y": 0.0, "yaw": 0.0, "vx": 0.0, "vy": 0.0, "wz": 0.0, "phase": 0, "wheels": wheels}
        for t in (0.0, 1.0)
    ]
    doc: dict[str, object] = {
        "schema": "caws.trajectory/1", "ok": True, "method": "search", "vehicle": "v",
        "timing": {"search_s": 0.1, "optimize_s": 0.0, "headless_s": 0.0}, "knots": knots,
    }
    doc.update(over)
    return doc


def test_trajectory_documents() -> None:
    assert decode("caws.trajectory/1", json.dumps(_traj()))["ok"] is True
    err = {"schema": "caws.trajectory/1", "ok": False, "error": {"code": "no_path", "message": "m"}}
    assert decode("caws.trajectory/1", json.dumps(err))["ok"] is False
    with pytest.raises(MessageError, match="error"):
        decode("caws.trajectory/1", json.dumps({"schema": "caws.trajectory/1", "ok": False}))
    doc = _traj()
    doc["knots"][1]["t"] = 0.0  # type: ignore[index]
    with pytest.raises(MessageError, match="strictly increasing"):
        decode("caws.trajectory/1", json.dumps(doc))
    doc = _traj()
    doc["knots"][1]["wheels"] = doc["knots"][1]["wheels"][:3]  # type: ignore[index]
    with pytest.raises(MessageError, match="wheels"):
        decode("caws.trajectory/1", json.dumps(doc))
    with pytest.raises(MessageError, match="knots"):
        decode("caws.trajectory/1", json.dumps(_traj(knots=[])))


def test_inbox_counts_and_survives() -> None:
    inbox = Inbox("caws.body_twist/1", name="test")
    for _ in range(100):
        assert inbox.decode(b"garbage") is None
    assert inbox.decode(json.dumps(_twist(stamp=time.time())).encode()) is not None
    assert inbox.rejected == 100 and inbox.accepted == 1
    assert inbox.reasons == {"not_json": 100}
    assert "not a UTF-8 JSON" in inbox.last_reason


# ---------------------------------------------------------------- sizes, nesting, odd failures

class _Clock:
    """A settable clock (wall or monotonic) for deterministic freshness tests."""

    def __init__(self, t: float) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


class _NoCopy:
    """A ZBytes stand-in whose length is huge and whose copy must never be made."""

    def __init__(self, n: int) -> None:
        self.n = n

    def __len__(self) -> int:
        return self.n

    def to_bytes(self) -> bytes:
        raise AssertionError("the payload was copied before its size was checked")


def test_size_limit_per_schema_is_checked_before_copying() -> None:
    assert POLICIES["caws.body_twist/1"].max_bytes <= 4096  # a twist is ~200 bytes
    assert POLICIES["caws.trajectory/1"].max_bytes >= 8 * 1024 * 1024  # a trajectory may be MBs
    inbox = Inbox("caws.body_twist/1")
    assert inbox.decode(_NoCopy(10 * 1024 * 1024)) is None
    assert inbox.decode_sample(type("S", (), {"payload": _NoCopy(5000)})()) is None
    big = b"[" + b"0," * (5 * 1024 * 1024) + b"0]"
    assert inbox.decode(big) is None
    assert inbox.reasons == {"too_large": 3} and inbox.accepted == 0
    with pytest.raises(Rejected, match="exceeds") as info:
        decode("caws.body_twist/1", "x" * 3000)
    assert info.value.code == "too_large"
    # the same size is fine where the schema allows MBs (it fails later, as a schema error)
    with pytest.raises(MessageError, match="JSON object"):
        decode("caws.trajectory/1", big)


def test_zenoh_zbytes_payloads_are_decoded() -> None:
    out = Outbox("caws.body_twist/1")
    zb = zenoh.ZBytes(out.make(vx=0.1, vy=0.0, wz=0.0))
    inbox = Inbox("caws.body_twist/1")
    msg = inbox.decode(zb)
    assert msg is not None and msg["vx"] == 0.1
    assert inbox.decode(zenoh.ZBytes(b"x" * 5000)) is None and inbox.reasons == {"too_large": 1}


def test_deep_nesting_is_a_counted_rejection_not_a_traceback() -> None:
    deep = b'{"schema":"caws.trajectory/1","ok":true,"knots":' + b"[" * 200_000 + b"]" * 200_000 + b"}"
    inbox = Inbox("caws.trajectory/1")
    assert inbox.decode(deep) is None
    twist_inbox = Inbox("caws.body_twist/1")
    assert twist_inbox.decode(b"[" * 1020 + b"]" * 1020) is None  # under the size limit, too deep
    assert inbox.reasons == {"too_deep": 1} and twist_inbox.reasons == {"too_deep": 1}


def test_any_decoding_failure_is_counted() -> None:
    class Broken:
        def __len__(self) -> int:
            return 10

        def to_bytes(self) -> bytes:
            raise RuntimeError("buffer gone")

    inbox = Inbox("caws.body_twist/1")
    assert inbox.decode(Broken()) is None
    assert inbox.decode(12345) is None  # not a payload at all
    assert inbox.decode_sample(object()) is None  # no .payload
    assert inbox.reasons == {"error": 3}


def test_schema_errors_count_as_schema() -> None:
    inbox = Inbox("caws.body_twist/1")
    assert inbox.decode(json.dumps(_twist(stamp=time.time(), vx="fast"))) is None
    assert "vx: must be a number" in inbox.last_reason
    assert inbox.decode(json.dumps(_twist(stamp=time.time(), src=""))) is None  # empty publisher id
    assert inbox.decode(json.dumps(_twist(stamp=time.time(), src=7))) is None
    assert inbox.reasons == {"schema": 3}


# ---------------------------------------------------------------- publisher ids, freshness, replay

def test_outbox_stamps_a_random_publisher_id() -> None:
    a, b = Outbox("caws.body_twist/1"), Outbox("caws.body_twist/1")
    ma = json.loads(a.make(vx=0.0, vy=0.0, wz=0.0))
    mb = json.loads(b.make(vx=0.0, vy=0.0, wz=0.0))
    assert len(ma["src"]) == 16 and int(ma["src"], 16) >= 0
    assert ma["src"] != mb["src"] and ma["src"] == a.src
    for schema in POLICIES:  # the id is a valid optional field of every schema
        assert "src" in SCHEMAS[schema] and not SCHEMAS[schema]["src"].required


def _twist_at(stamp: float, seq: int, src: str | None = "aa") -> bytes:
    doc = _twist(stamp=stamp, seq=seq)
    if src is not None:
        doc["src"] = src
    return json.dumps(doc).encode()


def _rig(schema: str = "caws.body_twist/1") -> tuple[Inbox, _Clock, _Clock]:
    wall, mono = _Clock(1.7e9), _Clock(100.0)
    return Inbox(schema, wall=wall, clock=mono), wall, mono


@pytest.mark.parametrize(
    ("offset", "code"),
    [(-3600.0, "stale"), (-0.6, "stale"), (86400.0, "future"), (0.3, "future")],
)
def test_twist_outside_the_stamp_window_is_refused(offset: float, code: str) -> None:
    inbox, wall, _ = _rig()
    assert inbox.decode(_twist_at(wall.t + offset, 1)) is None
    assert inbox.reasons == {code: 1}


def test_twist_from_1970_is_stale_and_window_edges_pass() -> None:
    inbox, wall, _ = _rig()
    assert inbox.decode(_twist_at(1.0, 1)) is None
    assert inbox.decode(_twist_at(wall.t - 0.45, 2)) is not None
    assert inbox.decode(_twist_at(wall.t + 0.2, 3)) is not None
    assert inbox.reasons == {"stale": 1} and inbox.accepted == 2


def test_repeated_or_decreasing_seq_is_a_replay_per_publisher() -> None:
    inbox, wall, _ = _rig()
    t = wall.t
    assert inbox.decode(_twist_at(t, 5, "aa")) is not None
    assert inbox.decode(_twist_at(t, 5, "aa")) is None  # repeated
    assert inbox.decode(_twist_at(t, 4, "aa")) is None  # decreasing
    assert inbox.decode(_twist_at(t, 0, "bb")) is not None  # another publisher has its own order
    assert inbox.decode(_twist_at(t, 6, "aa")) is not None
    assert inbox.decode(_twist_at(t, 3, None)) is not None  # no src: one anonymous publisher
    assert inbox.decode(_twist_at(t, 3, None)) is None
    assert inbox.reasons == {"replay": 3} and inbox.accepted == 4


def test_seq_memory_is_forgotten_after_silence_and_bounded() -> None:
    inbox, wall, mono = _rig()
    assert inbox.decode(_twist_at(wall.t, 9, None)) is not None
    mono.t += 0.5
    assert inbox.decode(_twist_at(wall.t, 0, None)) is None  # still remembered: replay
    mono.t += 5.0
    wall.t += 5.0
    assert inbox.decode(_twist_at(wall.t, 0, None)) is not None  # a restarted anonymous script
    for i in range(MAX_PUBLISHERS + 10):  # many publishers: the memory stays bounded
        assert inbox.decode(_twist_at(wall.t, 1, f"p{i}")) is not None
    assert len(inbox._seen) == MAX_PUBLISHERS


def test_estop_engage_always_accepted_clear_must_be_fresh_and_in_order() -> None:
    inbox, wall, _ = _rig("caws.estop/1")

    def estop(engage: bool, seq: int, stamp: float) -> bytes:
        return json.dumps({"schema": "caws.estop/1", "seq": seq, "stamp": stamp, "src": "cc",
                           "engage": engage}).encode()

    assert inbox.decode(estop(True, 10, 1.0)) is not None  # a 1970 ENGAGE: still engages
    assert inbox.decode(estop(True, 10, wall.t)) is not None  # repeated ENGAGE: still engages
    assert inbox.decode(estop(False, 11, wall.t - 3600)) is None  # stale CLEAR
    assert inbox.decode(estop(False, 11, wall.t + 3600)) is None  # future CLEAR
    assert inbox.decode(estop(False, 9, wall.t)) is None  # CLEAR from before the ENGAGE
    assert inbox.decode(estop(False, 11, wall.t)) is not None
    assert inbox.decode(estop(False, 11, wall.t)) is None  # replayed CLEAR
    assert inbox.reasons == {"stale": 1, "future": 1, "replay": 2}


def test_goal_has_a_generous_age_bound_and_state_none() -> None:
    goal, wall, _ = _rig("caws.goal/1")

    def doc(schema: str, stamp: float, **f: Any) -> str:
        return json.dumps({"schema": schema, "seq": 0, "stamp": stamp, **f})

    assert goal.decode(doc("caws.goal/1", wall.t - 5.0, x=0, y=0, yaw=0)) is not None
    assert goal.decode(doc("caws.goal/1", wall.t - 60.0, x=0, y=0, yaw=0)) is None
    assert goal.reasons == {"stale": 1}
    pose, wall, _ = _rig("caws.pose/1")
    for _ in range(2):  # old and repeated poses: the latest wins, no check
        assert pose.decode(doc("caws.pose/1", 1.0, x=0, y=0, yaw=0, vx=0, vy=0, wz=0)) is not None
    traj, _, _ = _rig("caws.trajectory/1")
    assert traj.decode(json.dumps(_traj(stamp=1.0, seq=1))) is not None
    assert traj.decode(json.dumps(_traj(stamp=1.0, seq=1))) is not None


def test_outbox_messages_pass_a_live_inbox() -> None:
    for schema, fields in {
        "caws.body_twist/1": {"vx": 0.1, "vy": 0.0, "wz": 0.0},
        "caws.estop/1": {"engage": False},
        "caws.goal/1": {"x": 1.0, "y": 0.0, "yaw": 0.0},
    }.items():
        out, inbox = Outbox(schema), Inbox(schema)
        for _ in range(20):
            assert inbox.decode(out.make(**fields)) is not None, inbox.last_reason


def test_replays_keep_a_publisher_remembered() -> None:
    inbox, wall, mono = _rig()
    assert inbox.decode(_twist_at(wall.t, 50)) is not None
    for _ in range(10):  # replays for longer than the memory: each one refreshes it
        mono.t += 1.0
        wall.t += 1.0
        assert inbox.decode(_twist_at(wall.t, 49)) is None
    assert inbox.reasons == {"replay": 10}


def _dbc_status_message() -> Any:
    """VCU_STATUS read straight from the DBC file with cantools (independent of the codec)."""
    import cantools

    from dbc import DBC_PATH

    return cantools.database.load_file(str(DBC_PATH), strict=True).get_message_by_name("VCU_STATUS")


def test_vcu_modes_and_flags_are_the_dbcs() -> None:
    from bridge.model.messages import vcu_modes, vcu_status_flags

    msg = _dbc_status_message()
    table = msg.get_signal_by_name("MODE").choices
    assert vcu_modes() == tuple(str(table[k]) for k in sorted(table))
    assert "FAULT" in vcu_modes() and "INIT" in vcu_modes()
    flags = vcu_status_flags()
    assert flags["limits"] == tuple(s.name[6:].lower() for s in msg.signals if s.name.startswith("LIMIT_"))
    assert flags["faults"] == tuple(s.name[6:].lower() for s in msg.signals if s.name.startswith("FAULT_"))
    assert {"fb_crc", "foreign_cmd", "fb_mismatch"} <= set(flags["faults"])


def test_vcu_status_mode_is_checked_against_the_dbc() -> None:
    base = {"limits": {}, "faults": {}, "cmd_age_s": None, "counters": {}}
    for mode in _dbc_status_message().get_signal_by_name("MODE").choices.values():
        assert decode("caws.vcu_status/1", Outbox("caws.vcu_status/1").make(mode=str(mode), **base))["mode"] == mode
    doc = {"schema": "caws.vcu_status/1", "seq": 0, "stamp": 1.0, "mode": "DRIVING", **base}
    with pytest.raises(MessageError, match="mode: must be one of INIT, ACTIVE, TIMEOUT, ESTOP, FAULT, got 'DRIVING'"):
        decode("caws.vcu_status/1", json.dumps(doc).encode())


def test_the_vcu_reports_every_dbc_flag_on_zenoh() -> None:
    """The zenoh status names every flag the DBC's VCU_STATUS has (it may add finer ones)."""
    from bridge.model.messages import vcu_status_flags
    from vcu.core import FAULT_NAMES, LIMIT_NAMES

    flags = vcu_status_flags()
    assert set(flags["limits"]) <= set(LIMIT_NAMES)
    assert set(flags["faults"]) <= set(FAULT_NAMES)


def test_method_fields_take_the_registry_names() -> None:
    from bridge.model.methods import NAMES

    for name in NAMES:
        assert decode("caws.goal/1", Outbox("caws.goal/1").make(x=0.0, y=0.0, yaw=0.0, method=name))["method"] == name
    doc = {"schema": "caws.goal/1", "seq": 0, "stamp": 1.0, "x": 0.0, "y": 0.0, "yaw": 0.0, "method": "fast"}
    with pytest.raises(MessageError, match="method: must be one of"):
        decode("caws.goal/1", json.dumps(doc).encode())


def test_an_inbox_flood_of_bad_payloads_is_counted_in_full_and_logged_once_per_burst(
    caplog: pytest.LogCaptureFixture,
) -> None:
    from bridge.model.messages import Inbox

    inbox = Inbox("caws.body_twist/1", name="cmd/body_twist", burst_s=3600.0)
    with caplog.at_level(logging.WARNING, logger="bridge.model.messages"):
        for i in range(100):
            assert inbox.decode(b"{not json" + str(i).encode()) is None
    assert inbox.rejected == 100
    assert sum(inbox.reasons.values()) == 100
    lines = [r.getMessage() for r in caplog.records if "rejected" in r.getMessage()]
    assert len(lines) == 1 and "cmd/body_twist" in lines[0]
