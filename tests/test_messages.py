"""Message schemas: good payloads round-trip; every kind of bad payload is rejected with a reason."""

from __future__ import annotations

import json
import math

import pytest

from bridge.errors import MessageError
from bridge.messages import Inbox, Outbox, decode, encode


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
    assert inbox.decode(json.dumps(_twist()).encode()) is not None
    assert inbox.rejected == 100 and inbox.accepted == 1
    assert sum(inbox.reasons.values()) == 100
