"""The CAN ⇄ zenoh mirror: forwards every frame, decodes on request, writes only allow-listed ones."""

from __future__ import annotations

import json
import time

import can
import pytest

from bridge.can.codec import CanCodec
from bridge.errors import ConfigError
from bridge.net.mirror import MirrorCore

CMD = {"STEER_ANGLE": 12.5, "WHEEL_SPEED": 1.25, "ENABLE": 1}


def test_core_refuses_writes_by_default_and_outside_the_allow_list() -> None:
    codec = CanCodec()
    closed = MirrorCore(codec)
    assert not closed.may_write(codec.encode("WHEEL_CMD_FL", CMD))
    core = MirrorCore(codec, frozenset({"ESTOP"}))
    assert core.may_write(codec.encode("ESTOP", {"REQUEST": 1}))
    assert not core.may_write(codec.encode("WHEEL_CMD_FL", CMD))
    assert not core.may_write(can.Message(arbitration_id=0x7FF, data=b"\0" * 8, is_extended_id=False))
    assert core.counters["zenoh_written"] == 1 and core.counters["zenoh_refused"] == 2
    with pytest.raises(ConfigError, match="NOT_A_MESSAGE"):
        MirrorCore(codec, frozenset({"NOT_A_MESSAGE"}))


def test_core_decodes_and_counts_bad_frames() -> None:
    codec = CanCodec()
    core = MirrorCore(CanCodec(), decode=True)
    name, signals = core.from_can(codec.encode("WHEEL_CMD_FR", CMD))  # type: ignore[misc]
    assert name == "WHEEL_CMD_FR"
    assert signals["STEER_ANGLE"] == pytest.approx(12.5) and signals["WHEEL_SPEED"] == pytest.approx(1.25)
    bad = codec.encode("WHEEL_CMD_FR", CMD)
    bad.data[0] ^= 0x01
    assert core.from_can(bad) is None
    assert core.counters["decode_errors"] == 1 and core.counters["can_rx"] == 2


@pytest.mark.integration
def test_mirror_process_forwards_decodes_and_guards_writes(caws_stack) -> None:  # type: ignore[no-untyped-def]
    """Source bus zenoh:vcan0 mirrored onto zenoh:mirror0 by a real `python -m bridge` process."""
    stack = caws_stack(
        nodes=("bridge",), can="zenoh:vcan0",
        node_args={"bridge": ["--channel", "mirror0", "--decode", "--allow-write", "ESTOP"]},
    )
    from bridge.can.bus import open_bus

    source = stack.bus()  # on vcan0 (the "real" bus here)
    mirror = open_bus("zenoh:mirror0", zenoh_port=stack.port)
    got_signals: list[dict] = []
    sub = stack.session.declare_subscriber(
        stack.keys.can_signals("mirror0", "WHEEL_CMD_RL"),
        lambda s: got_signals.append(json.loads(s.payload.to_bytes())),
    )
    try:
        codec = CanCodec()
        sent = [codec.encode("WHEEL_CMD_RL", {**CMD, "WHEEL_SPEED": i / 100}) for i in range(50)]
        # the mirror may still be subscribing: resend until the first frame is seen
        deadline = time.monotonic() + 30
        seen = []
        while not seen and time.monotonic() < deadline:
            source.send(sent[0])
            msg = mirror.recv(timeout=0.5)
            if msg is not None:
                seen.append(msg)
        assert seen, "mirror forwarded nothing"
        for m in sent[1:]:
            source.send(m)
        rx = []
        deadline = time.monotonic() + 30
        while len(rx) < 49 and time.monotonic() < deadline:
            msg = mirror.recv(timeout=0.5)
            if msg is not None and bytes(msg.data) in {bytes(m.data) for m in sent[1:]}:
                rx.append(bytes(msg.data))
        assert rx == [bytes(m.data) for m in sent[1:]]  # all, in order
        deadline = time.monotonic() + 20
        while not got_signals and time.monotonic() < deadline:
            time.sleep(0.05)
        assert got_signals and got_signals[-1]["schema"] == "caws.can_signals/1"
        assert got_signals[-1]["signals"]["STEER_ANGLE"] == pytest.approx(12.5)
        # writes: ESTOP allowed through to the source bus, a wheel command refused
        wheel = codec.encode("WHEEL_CMD_FL", CMD)
        estop = codec.encode("ESTOP", {"REQUEST": 1})
        mirror.send(wheel)
        mirror.send(estop)
        got = []
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and not any(m.arbitration_id == estop.arbitration_id for m in got):
            msg = source.recv(timeout=0.5)
            if msg is not None:
                got.append(msg)
        ids = [m.arbitration_id for m in got]
        assert estop.arbitration_id in ids
        assert wheel.arbitration_id not in ids
    finally:
        sub.undeclare()
        mirror.shutdown()
