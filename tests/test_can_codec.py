"""The DBC codec: CRC, validation, encode/decode round trip, counters, freshness, statistics.

Expected bytes and CRCs are computed independently here (a bitwise CRC, hand-packed frames), not
with the code under test.
"""

from __future__ import annotations

import math
import random

import can
import cantools
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.can.codec import (
    ESTOP,
    EXPECTED_SIGNALS,
    VCU_STATUS,
    WHEEL_CMD,
    WHEEL_FB,
    WHEELS,
    CanCodec,
    ChecksumError,
    CounterError,
    CounterErrorKind,
    DbcContractError,
    DecodedFrame,
    DlcError,
    FrameReceiver,
    MissingSignalError,
    NonFiniteSignalError,
    SignalError,
    SignalRangeError,
    SignalTypeError,
    UnknownFrameError,
    UnknownMessageError,
    UnknownSignalError,
)
from bridge.can.crc import CRC8_J1850_TABLE, crc8_j1850, frame_crc
from bridge.errors import CodecError, StackError
from dbc import DBC_PATH, load_database

STATUS_FLAGS = [
    "LIMIT_STEER_ANGLE",
    "LIMIT_STEER_RATE",
    "LIMIT_WHEEL_SPEED",
    "LIMIT_WHEEL_ACCEL",
    "FAULT_CMD_INVALID",
    "FAULT_FB_CRC",
    "FAULT_FB_COUNTER",
    "FAULT_FB_STALE",
    "FAULT_CAN_TX",
    "FAULT_FOREIGN_CMD",
    "FAULT_FB_MISMATCH",
]
CMD = {"STEER_ANGLE": 12.34, "WHEEL_SPEED": -1.5, "ENABLE": 1}
FB = {"STEER_ANGLE": -30.0, "WHEEL_SPEED": 0.75, "FAULT": "NONE"}


def crc8_bitwise(data: bytes) -> int:
    """Reference CRC-8 SAE J1850, one bit at a time, straight from its definition."""
    crc = 0xFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


def seal(frame_id: int, payload7: bytes) -> bytes:
    """An 8-byte payload with the reference CRC in the last byte."""
    assert len(payload7) == 7
    return payload7 + bytes([crc8_bitwise(frame_id.to_bytes(2, "big") + payload7)])


def frame(frame_id: int, data: bytes, **kw: object) -> can.Message:
    return can.Message(arbitration_id=frame_id, data=data, is_extended_id=False, **kw)


@pytest.fixture
def codec() -> CanCodec:
    return CanCodec()


def valid_values(name: str) -> dict[str, object]:
    if name in WHEEL_CMD.values():
        return dict(CMD)
    if name in WHEEL_FB.values():
        return dict(FB)
    if name == VCU_STATUS:
        return {"MODE": "ACTIVE", **dict.fromkeys(STATUS_FLAGS, 0), "CMD_AGE": 40}
    return {"REQUEST": "ENGAGE"}


# --------------------------------------------------------------------------------------------------
# CRC
# --------------------------------------------------------------------------------------------------


def test_crc_check_value() -> None:
    assert crc8_j1850(b"123456789") == 0x4B
    assert crc8_bitwise(b"123456789") == 0x4B


@pytest.mark.parametrize(
    ("data", "crc"),
    [
        # Test vectors of the AUTOSAR CRC library specification for CRC8 SAE J1850.
        (bytes([0x00, 0x00, 0x00, 0x00]), 0x59),
        (bytes([0xF2, 0x01, 0x83]), 0x37),
        (bytes([0x0F, 0xAA, 0x00, 0x55]), 0x79),
        (bytes([0x00, 0xFF, 0x55, 0x11]), 0xB8),
        (bytes([0x33, 0x22, 0x55, 0xAA, 0xBB, 0xCC, 0xDD, 0xEE, 0xFF]), 0xCB),
        (bytes([0x92, 0x6B, 0x55]), 0x8C),
        (bytes([0xFF, 0xFF, 0xFF, 0xFF]), 0x74),
    ],
)
def test_crc_autosar_vectors(data: bytes, crc: int) -> None:
    assert crc8_j1850(data) == crc
    assert crc8_bitwise(data) == crc


def test_crc_table_is_precomputed() -> None:
    assert isinstance(CRC8_J1850_TABLE, tuple) and len(CRC8_J1850_TABLE) == 256
    assert CRC8_J1850_TABLE[0] == 0 and CRC8_J1850_TABLE[1] == 0x1D


@given(st.binary(max_size=64))
def test_crc_table_matches_bitwise_reference(data: bytes) -> None:
    assert crc8_j1850(data) == crc8_bitwise(data)


@given(st.integers(0, 0x7FF), st.binary(min_size=7, max_size=7))
def test_frame_crc_covers_id_then_payload(frame_id: int, payload: bytes) -> None:
    assert frame_crc(frame_id, payload) == crc8_bitwise(frame_id.to_bytes(2, "big") + payload)


def test_encoded_frame_matches_hand_packed_bytes(codec: CanCodec) -> None:
    msg = codec.encode("WHEEL_CMD_FL", CMD, counter=5)
    # STEER_ANGLE 12.34 deg / 0.01 = 1234 = 0x04D2; WHEEL_SPEED -1.5 / 0.001 = -1500 = 0xFA24;
    # ENABLE bit 32; COUNTER 5 in bits 48..51; little-endian.
    payload7 = bytes([0xD2, 0x04, 0x24, 0xFA, 0x01, 0x00, 0x05])
    assert bytes(msg.data) == seal(0x100, payload7)
    assert msg.arbitration_id == 0x100
    assert msg.is_extended_id is False
    assert msg.dlc == 8
    assert not msg.is_fd and not msg.is_remote_frame


def test_every_single_bit_flip_is_detected(codec: CanCodec) -> None:
    for name in codec.message_names:
        good = codec.encode(name, valid_values(name))
        codec.decode(good)  # sanity: the unflipped frame passes
        for bit in range(64):
            data = bytearray(good.data)
            data[bit // 8] ^= 1 << (bit % 8)
            with pytest.raises(ChecksumError) as info:
                codec.decode(frame(good.arbitration_id, bytes(data)))
            assert info.value.message == name


def test_same_payload_under_another_id_fails_the_crc(codec: CanCodec) -> None:
    good = codec.encode("WHEEL_CMD_FL", CMD)
    for wheel in ("FR", "RL", "RR"):
        with pytest.raises(ChecksumError):
            codec.decode(frame(codec.message_id(WHEEL_CMD[wheel]), bytes(good.data)))
    fb = codec.encode("WHEEL_FB_RL", FB)
    with pytest.raises(ChecksumError):
        codec.decode(frame(codec.message_id("WHEEL_FB_RR"), bytes(fb.data)))


# --------------------------------------------------------------------------------------------------
# Start-up and helpers
# --------------------------------------------------------------------------------------------------


def test_helpers(codec: CanCodec) -> None:
    db = load_database()
    for m in db.messages:
        assert codec.message_id(m.name) == m.frame_id
        assert codec.message_name(m.frame_id) == m.name
        assert codec.cycle_time_s(m.name) == pytest.approx(m.cycle_time / 1000)
        assert codec.dlc(m.name) == 8
    assert codec.cycle_time_s("WHEEL_CMD_FL") == pytest.approx(0.02)
    assert codec.cycle_time_s(ESTOP) == pytest.approx(0.1)
    assert codec.message_name(0x7FF) is None
    assert [WHEEL_CMD[w] for w in WHEELS] == ["WHEEL_CMD_FL", "WHEEL_CMD_FR", "WHEEL_CMD_RL", "WHEEL_CMD_RR"]
    assert [WHEEL_FB[w] for w in WHEELS] == ["WHEEL_FB_FL", "WHEEL_FB_FR", "WHEEL_FB_RL", "WHEEL_FB_RR"]
    assert codec.limits("WHEEL_CMD_RR") == {
        "STEER_ANGLE": (-180.0, 180.0),
        "WHEEL_SPEED": (-30.0, 30.0),
        "ENABLE": (0.0, 1.0),
    }
    specs = codec.signal_specs("WHEEL_FB_FL")
    assert set(specs) == {"STEER_ANGLE", "WHEEL_SPEED", "FAULT"}  # COUNTER/CHECKSUM are the codec's
    assert specs["STEER_ANGLE"].resolution == pytest.approx(0.01)
    assert specs["WHEEL_SPEED"].unit == "m/s"
    assert codec.signal_specs(VCU_STATUS)["MODE"].choices == {
        "INIT": 0,
        "ACTIVE": 1,
        "TIMEOUT": 2,
        "ESTOP": 3,
        "FAULT": 4,
    }
    with pytest.raises(UnknownMessageError, match="WHEEL_CMD_XX"):
        codec.message_id("WHEEL_CMD_XX")


def test_expected_signals_cover_the_design() -> None:
    assert set(EXPECTED_SIGNALS) == {*WHEEL_CMD.values(), *WHEEL_FB.values(), VCU_STATUS, ESTOP}
    assert set(EXPECTED_SIGNALS[VCU_STATUS]) >= {"MODE", "CMD_AGE", *STATUS_FLAGS}


def _db_from(text: str) -> cantools.database.can.Database:
    return cantools.database.load_string(text, database_format="dbc", strict=True)


def test_constructor_rejects_a_dbc_without_an_expected_signal() -> None:
    text = DBC_PATH.read_text(encoding="ascii")
    fb_rr = text.index("BO_ 275 WHEEL_FB_RR")
    fault = text.index(" SG_ FAULT", fb_rr)
    broken = text[:fault] + text[text.index("\n", fault) + 1 :]
    val = broken.index("VAL_ 275 FAULT")
    broken = broken[:val] + broken[broken.index("\n", val) + 1 :]
    with pytest.raises(DbcContractError, match=r"WHEEL_FB_RR.*FAULT"):
        CanCodec(_db_from(broken))


def test_constructor_rejects_a_missing_expected_message() -> None:
    with pytest.raises(DbcContractError, match="NO_SUCH_MSG"):
        CanCodec(expected={"NO_SUCH_MSG": ["X"]})
    with pytest.raises(DbcContractError, match=r"ESTOP.*SOURCE"):
        CanCodec(expected={ESTOP: ["REQUEST", "SOURCE"]})


def test_constructor_rejects_checksum_not_in_last_byte() -> None:
    text = DBC_PATH.read_text(encoding="ascii")
    start = text.index("BO_ 128 ESTOP")
    block_end = text.index("\n\n", start)
    block = text[start:block_end].replace("CHECKSUM : 56|8", "CHECKSUM : 8|8")
    with pytest.raises(DbcContractError, match=r"ESTOP.*CHECKSUM"):
        CanCodec(_db_from(text[:start] + block + text[block_end:]))


def test_constructor_rejects_a_range_that_does_not_fit_the_bits() -> None:
    text = DBC_PATH.read_text(encoding="ascii")
    start = text.index("BO_ 288 VCU_STATUS")
    block_end = text.index("\n\n", start)
    block = text[start:block_end].replace(
        "CMD_AGE : 24|14@1+ (1,0) [0|10000]", "CMD_AGE : 24|14@1+ (1,0) [0|20000]"
    )
    with pytest.raises(DbcContractError, match=r"VCU_STATUS.CMD_AGE"):
        CanCodec(_db_from(text[:start] + block + text[block_end:]))


def test_errors_belong_to_the_stack_tree() -> None:
    for cls in (SignalError, UnknownFrameError, DlcError, ChecksumError, CounterError, DbcContractError):
        assert issubclass(cls, CodecError) and issubclass(cls, StackError)


# --------------------------------------------------------------------------------------------------
# Encode validation
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, np.float64("nan")])
@pytest.mark.parametrize("signal", ["STEER_ANGLE", "WHEEL_SPEED"])
def test_encode_rejects_non_finite(codec: CanCodec, signal: str, bad: float) -> None:
    with pytest.raises(NonFiniteSignalError) as info:
        codec.encode("WHEEL_CMD_FR", {**CMD, signal: bad})
    err = info.value
    assert (err.message, err.signal) == ("WHEEL_CMD_FR", signal)
    assert signal in str(err) and "WHEEL_CMD_FR" in str(err)


@pytest.mark.parametrize(
    ("message", "signal", "value", "limit"),
    [
        ("WHEEL_CMD_FL", "STEER_ANGLE", 180.01, 180.0),
        ("WHEEL_CMD_FL", "STEER_ANGLE", 180.0 + 1e-9, 180.0),
        ("WHEEL_CMD_FL", "STEER_ANGLE", -180.01, -180.0),
        ("WHEEL_CMD_FL", "WHEEL_SPEED", 30.001, 30.0),
        ("WHEEL_CMD_FL", "WHEEL_SPEED", -30.001, -30.0),
        ("WHEEL_CMD_FL", "ENABLE", 2, 1.0),
        ("WHEEL_CMD_FL", "ENABLE", -1, 0.0),
        ("WHEEL_FB_RL", "STEER_ANGLE", 1e6, 180.0),
        ("VCU_STATUS", "CMD_AGE", 10001, 10000.0),
        ("VCU_STATUS", "MODE", 5, 4.0),
        ("ESTOP", "REQUEST", 3, 2.0),
    ],
)
def test_encode_rejects_out_of_range(
    codec: CanCodec, message: str, signal: str, value: float, limit: float
) -> None:
    with pytest.raises(SignalRangeError) as info:
        codec.encode(message, {**valid_values(message), signal: value})
    err = info.value
    assert (err.message, err.signal, err.value, err.limit) == (message, signal, value, limit)
    assert signal in str(err) and str(limit) in str(err)


def test_encode_accepts_the_exact_limits(codec: CanCodec) -> None:
    for angle, speed in ((-180.0, -30.0), (180.0, 30.0)):
        msg = codec.encode("WHEEL_CMD_FL", {"STEER_ANGLE": angle, "WHEEL_SPEED": speed, "ENABLE": 0})
        decoded = codec.decode(msg)
        assert decoded["STEER_ANGLE"] == angle and decoded["WHEEL_SPEED"] == speed


def test_encode_rejects_missing_signal(codec: CanCodec) -> None:
    values = dict(CMD)
    del values["WHEEL_SPEED"]
    with pytest.raises(MissingSignalError) as info:
        codec.encode("WHEEL_CMD_RL", values)
    assert (info.value.message, info.value.signal) == ("WHEEL_CMD_RL", "WHEEL_SPEED")
    assert "WHEEL_SPEED" in str(info.value)


def test_encode_rejects_unknown_signal(codec: CanCodec) -> None:
    with pytest.raises(UnknownSignalError) as info:
        codec.encode("WHEEL_CMD_RL", {**CMD, "STEER_ANGEL": 1.0})
    assert info.value.signal == "STEER_ANGEL"
    assert "STEER_ANGEL" in str(info.value) and "STEER_ANGLE" in str(info.value)  # the hint
    # A typo instead of the right name: the unknown name is reported, not the missing one.
    values = dict(CMD)
    values["WHEEL_SPED"] = values.pop("WHEEL_SPEED")
    with pytest.raises(UnknownSignalError, match="WHEEL_SPED"):
        codec.encode("WHEEL_CMD_RL", values)


@pytest.mark.parametrize("owned", ["COUNTER", "CHECKSUM"])
def test_encode_rejects_codec_owned_signals(codec: CanCodec, owned: str) -> None:
    with pytest.raises(UnknownSignalError, match=owned):
        codec.encode("WHEEL_CMD_FL", {**CMD, owned: 1})


@pytest.mark.parametrize(
    ("signal", "value"),
    [
        ("STEER_ANGLE", None),
        ("STEER_ANGLE", "12.5"),  # a string is only a choice name, never a number
        ("STEER_ANGLE", [1.0]),
        ("STEER_ANGLE", 1 + 2j),
        ("ENABLE", "ON"),  # not a choice of ENABLE
        ("ENABLE", 0.5),  # enums and flags are whole numbers
    ],
)
def test_encode_rejects_wrong_types(codec: CanCodec, signal: str, value: object) -> None:
    with pytest.raises(SignalTypeError) as info:
        codec.encode("WHEEL_CMD_FL", {**CMD, signal: value})
    assert (info.value.message, info.value.signal) == ("WHEEL_CMD_FL", signal)


def test_encode_accepts_choice_names_numpy_and_bool(codec: CanCodec) -> None:
    a = codec.encode("WHEEL_CMD_FL", {"STEER_ANGLE": 1.0, "WHEEL_SPEED": 2.0, "ENABLE": "ENABLED"}, counter=0)
    b = codec.encode(
        "WHEEL_CMD_FL",
        {"STEER_ANGLE": np.float64(1.0), "WHEEL_SPEED": np.float32(2.0), "ENABLE": True},
        counter=0,
    )
    c = codec.encode("WHEEL_CMD_FL", {"STEER_ANGLE": 1, "WHEEL_SPEED": 2, "ENABLE": np.int64(1)}, counter=0)
    assert bytes(a.data) == bytes(b.data) == bytes(c.data)


def test_unknown_message_name(codec: CanCodec) -> None:
    with pytest.raises(UnknownMessageError):
        codec.encode("WHEEL_CMD", CMD)


def test_rejected_encode_does_not_advance_the_counter(codec: CanCodec) -> None:
    codec.encode("WHEEL_CMD_FL", CMD)
    assert codec.next_counter("WHEEL_CMD_FL") == 1
    with pytest.raises(NonFiniteSignalError):
        codec.encode("WHEEL_CMD_FL", {**CMD, "STEER_ANGLE": math.nan})
    assert codec.next_counter("WHEEL_CMD_FL") == 1
    assert codec.decode(codec.encode("WHEEL_CMD_FL", CMD)).counter == 1


@pytest.mark.parametrize("bad", [-1, 16, 1.0, "3"])
def test_encode_rejects_a_bad_forced_counter(codec: CanCodec, bad: object) -> None:
    with pytest.raises(SignalError) as info:
        codec.encode("WHEEL_CMD_FL", CMD, counter=bad)  # type: ignore[arg-type]
    assert info.value.signal == "COUNTER"


def test_counter_rolls_per_message_and_forced_counter_continues(codec: CanCodec) -> None:
    counters = [codec.decode(codec.encode("WHEEL_CMD_FL", CMD)).counter for _ in range(35)]
    assert counters == [i % 16 for i in range(35)]
    # Another message has its own sequence.
    assert codec.decode(codec.encode("WHEEL_CMD_FR", CMD)).counter == 0
    assert codec.decode(codec.encode("WHEEL_CMD_FL", CMD, counter=9)).counter == 9
    assert codec.decode(codec.encode("WHEEL_CMD_FL", CMD)).counter == 10
    # A second codec (another process) has its own counters.
    assert CanCodec().next_counter("WHEEL_CMD_FL") == 0
    codec.reset_counters()
    assert codec.next_counter("WHEEL_CMD_FL") == 0


# --------------------------------------------------------------------------------------------------
# Round trip at resolution
# --------------------------------------------------------------------------------------------------

_CODEC = CanCodec()


def _value_strategy(message: str) -> st.SearchStrategy[dict[str, object]]:
    fields: dict[str, st.SearchStrategy[object]] = {}
    for name, spec in _CODEC.signal_specs(message).items():
        if spec.choices:
            fields[name] = st.sampled_from(sorted(spec.choices)) | st.sampled_from(
                sorted(spec.choices.values())
            )
        elif spec.integral or spec.is_int:
            fields[name] = st.integers(int(spec.minimum), int(spec.maximum))
        else:
            fields[name] = st.floats(spec.minimum, spec.maximum, allow_nan=False, allow_infinity=False)
    return st.fixed_dictionaries(fields)


@pytest.mark.parametrize("message", _CODEC.message_names)
@settings(max_examples=150, deadline=None)
@given(data=st.data())
def test_round_trip_at_resolution(message: str, data: st.DataObject) -> None:
    codec = CanCodec()
    values = data.draw(_value_strategy(message))
    counter = data.draw(st.integers(0, 15))
    msg = codec.encode(message, values, counter=counter, timestamp=12.5)
    out = codec.decode(msg)
    assert isinstance(out, DecodedFrame)
    assert (out.name, out.arbitration_id, out.counter, out.timestamp) == (
        message,
        msg.arbitration_id,
        counter,
        12.5,
    )
    assert set(out.signals) == set(values)
    for name, sent in values.items():
        spec = codec.signal_specs(message)[name]
        got = out[name]
        if spec.choices:
            expected = sent if isinstance(sent, str) else {v: k for k, v in spec.choices.items()}[sent]
            assert got == expected and type(got) is str
        elif spec.is_int:
            assert got == sent and type(got) is int
        else:
            assert type(got) is float
            assert abs(got - float(sent)) <= spec.resolution / 2 + 1e-9, (name, sent, got)  # type: ignore[arg-type]
            # The decoded value sits on the resolution grid, printed cleanly.
            assert got == round(got, 3)


def test_decode_without_choices_gives_raw_numbers(codec: CanCodec) -> None:
    out = codec.decode(codec.encode(VCU_STATUS, valid_values(VCU_STATUS)), decode_choices=False)
    assert out["MODE"] == 1 and type(out["MODE"]) is int


def test_decoded_frame_is_read_only(codec: CanCodec) -> None:
    out = codec.decode(codec.encode("WHEEL_FB_FL", FB))
    with pytest.raises(TypeError):
        out.signals["STEER_ANGLE"] = 0.0  # type: ignore[index]
    with pytest.raises(AttributeError):
        out.counter = 3  # type: ignore[misc]


# --------------------------------------------------------------------------------------------------
# Decode checks
# --------------------------------------------------------------------------------------------------


def test_unknown_id(codec: CanCodec) -> None:
    with pytest.raises(UnknownFrameError) as info:
        codec.decode(frame(0x7FF, bytes(8)))
    assert info.value.arbitration_id == 0x7FF
    good = codec.encode("WHEEL_CMD_FL", CMD)
    # Same number as an 11-bit DBC ID, but a 29-bit frame: not ours.
    with pytest.raises(UnknownFrameError):
        codec.decode(can.Message(arbitration_id=0x100, data=bytes(good.data), is_extended_id=True))
    with pytest.raises(UnknownFrameError):
        codec.decode(can.Message(arbitration_id=0x100, is_remote_frame=True, dlc=8, is_extended_id=False))


@pytest.mark.parametrize("length", [0, 1, 7])
def test_wrong_dlc(codec: CanCodec, length: int) -> None:
    good = codec.encode("WHEEL_FB_FR", FB)
    with pytest.raises(DlcError) as info:
        codec.decode(frame(good.arbitration_id, bytes(good.data)[:length]))
    assert (info.value.expected, info.value.got, info.value.message) == (8, length, "WHEEL_FB_FR")


def test_dlc_field_disagreeing_with_data(codec: CanCodec) -> None:
    good = codec.encode("WHEEL_FB_FR", FB)
    bad = can.Message(
        arbitration_id=good.arbitration_id, data=bytes(good.data), dlc=6, is_extended_id=False, check=False
    )
    with pytest.raises(DlcError):
        codec.decode(bad)


def test_decode_rejects_out_of_range_raw_values(codec: CanCodec) -> None:
    # Raw steer angle 18001 (180.01 deg) with a valid CRC: cantools would decode it happily.
    raw = 18001
    payload7 = raw.to_bytes(2, "little", signed=True) + bytes([0, 0, 0, 0, 0])
    with pytest.raises(SignalRangeError) as info:
        codec.decode(frame(0x110, seal(0x110, payload7)))
    assert (info.value.signal, info.value.value, info.value.limit) == ("STEER_ANGLE", 180.01, 180.0)
    # An undefined FAULT code (5) is refused the same way.
    with pytest.raises(SignalRangeError, match="FAULT"):
        codec.decode(frame(0x110, seal(0x110, bytes([0, 0, 0, 0, 5, 0, 0]))))
    assert codec.decode(frame(0x110, seal(0x110, payload7)), check_range=False)["STEER_ANGLE"] == 180.01


# --------------------------------------------------------------------------------------------------
# Receiver: counters, freshness, statistics
# --------------------------------------------------------------------------------------------------


def fb_frame(counter: int, angle: float = 10.0, name: str = "WHEEL_FB_FL") -> can.Message:
    """A valid feedback frame built by an independent sender codec."""
    return CanCodec().encode(name, {**FB, "STEER_ANGLE": angle}, counter=counter)


def test_in_sequence_frames_with_rollover_are_accepted() -> None:
    rx = FrameReceiver(CanCodec())
    tx = CanCodec()
    t = 0.0
    for i in range(40):  # 15 -> 0 rolls over twice
        out = rx.receive(tx.encode("WHEEL_FB_FL", FB), t)
        assert out is not None and out.counter == i % 16
        t += 0.02
    assert rx.stats.accepted == 40 and rx.stats.errors == 0


def test_first_frame_accepts_any_counter() -> None:
    rx = FrameReceiver(CanCodec())
    assert rx.receive(fb_frame(11), 0.0) is not None
    assert rx.receive(fb_frame(12), 0.02) is not None


def test_rollover_15_to_0() -> None:
    rx = FrameReceiver(CanCodec())
    rx.receive(fb_frame(15), 0.0)
    assert rx.receive(fb_frame(0), 0.02) is not None


def test_repeated_counter() -> None:
    rx = FrameReceiver(CanCodec())
    rx.receive(fb_frame(4, angle=1.0), 0.0)
    with pytest.raises(CounterError) as info:
        rx.receive(fb_frame(4, angle=2.0), 0.02)
    err = info.value
    assert (err.kind, err.expected, err.got, err.message) == (CounterErrorKind.REPEATED, 5, 4, "WHEEL_FB_FL")
    assert err.frame["STEER_ANGLE"] == 2.0  # the rejected frame is available for inspection ...
    assert rx.latest("WHEEL_FB_FL")["STEER_ANGLE"] == 1.0  # ... but not stored
    assert rx.last_rx_time("WHEEL_FB_FL") == 0.0
    assert rx.stats.counter_repeated == 1 and rx.stats.counter == 1
    # The sequence continues from the last good counter.
    assert rx.receive(fb_frame(5, angle=3.0), 0.04)["STEER_ANGLE"] == 3.0


def test_skipped_counter_then_resync() -> None:
    rx = FrameReceiver(CanCodec())
    rx.receive(fb_frame(4, angle=1.0), 0.0)
    with pytest.raises(CounterError) as info:
        rx.receive(fb_frame(6, angle=2.0), 0.02)
    assert (info.value.kind, info.value.expected, info.value.got) == (CounterErrorKind.SKIPPED, 5, 6)
    assert rx.latest("WHEEL_FB_FL")["STEER_ANGLE"] == 1.0
    assert rx.stats.counter_skipped == 1
    # One lost frame costs one more frame, not the whole stream.
    assert rx.receive(fb_frame(7, angle=3.0), 0.04)["STEER_ANGLE"] == 3.0
    # A jump backwards is a skip too.
    with pytest.raises(CounterError) as info:
        rx.receive(fb_frame(2), 0.06)
    assert (info.value.kind, info.value.expected, info.value.got) == (CounterErrorKind.SKIPPED, 8, 2)


def test_counters_are_per_message() -> None:
    rx = FrameReceiver(CanCodec())
    rx.receive(fb_frame(3, name="WHEEL_FB_FL"), 0.0)
    rx.receive(fb_frame(9, name="WHEEL_FB_FR"), 0.0)
    assert rx.receive(fb_frame(4, name="WHEEL_FB_FL"), 0.02) is not None
    assert rx.receive(fb_frame(10, name="WHEEL_FB_FR"), 0.02) is not None
    with pytest.raises(CounterError):
        rx.receive(fb_frame(4, name="WHEEL_FB_FR"), 0.04)


def test_counters_are_per_receiver() -> None:
    a, b = FrameReceiver(CanCodec()), FrameReceiver(CanCodec())
    a.receive(fb_frame(3), 0.0)
    assert b.receive(fb_frame(8), 0.0) is not None  # b has its own history: first frame, any counter


def test_bad_frames_never_update_stored_values() -> None:
    codec = CanCodec()
    rx = FrameReceiver(codec)
    good = rx.receive(fb_frame(0, angle=5.0), 0.0)
    assert good is not None
    nxt = fb_frame(1, angle=99.0)
    corrupted = bytearray(nxt.data)
    corrupted[0] ^= 0x01
    bad_frames = [
        frame(nxt.arbitration_id, bytes(corrupted)),  # CRC
        frame(nxt.arbitration_id, bytes(nxt.data)[:7]),  # DLC
        frame(
            nxt.arbitration_id, seal(nxt.arbitration_id, (20000).to_bytes(2, "little") + bytes(5))
        ),  # range
        fb_frame(0, angle=99.0),  # repeated counter
    ]
    for i, bad in enumerate(bad_frames):
        with pytest.raises(CodecError):
            rx.receive(bad, 0.01 + i * 0.001)
        assert rx.latest("WHEEL_FB_FL") == good
        assert rx.last_rx_time("WHEEL_FB_FL") == 0.0
    s = rx.stats
    assert (s.checksum, s.dlc, s.range, s.counter_repeated, s.accepted) == (1, 1, 1, 1, 1)
    # The corrupted frames did not disturb the sequence either.
    assert rx.receive(nxt, 0.02)["STEER_ANGLE"] == 99.0


def test_unknown_and_untracked_frames() -> None:
    codec = CanCodec()
    rx = FrameReceiver(codec, names=[WHEEL_FB[w] for w in WHEELS] + [ESTOP])
    assert set(rx.names) == {*WHEEL_FB.values(), ESTOP}
    with pytest.raises(UnknownFrameError):
        rx.receive(frame(0x555, bytes(8)), 0.0)
    with pytest.raises(UnknownFrameError):
        rx.receive(can.Message(arbitration_id=0x110, data=bytes(8), is_extended_id=True), 0.0)
    # Its own command frames are in the DBC but not tracked: ignored, not an error.
    assert rx.receive(codec.encode("WHEEL_CMD_FL", CMD), 0.0) is None
    s = rx.stats
    assert (s.unknown, s.ignored, s.errors, s.accepted) == (2, 1, 2, 0)
    with pytest.raises(UnknownMessageError):
        rx.stale("WHEEL_CMD_FL", 0.0)
    with pytest.raises(UnknownMessageError):
        FrameReceiver(codec, names=["NOPE"])


def test_staleness_after_ten_cycles_with_explicit_time() -> None:
    rx = FrameReceiver(CanCodec())
    assert rx.stale("WHEEL_FB_FL", 0.0)  # never received
    assert rx.stale_timeout_s("WHEEL_FB_FL") == pytest.approx(0.2)
    assert rx.stale_timeout_s(ESTOP) == pytest.approx(1.0)
    t0 = 100.0
    rx.receive(fb_frame(0), t0)
    assert not rx.stale("WHEEL_FB_FL", t0)
    assert not rx.stale("WHEEL_FB_FL", t0 + 0.199)
    assert rx.stale("WHEEL_FB_FL", t0 + 0.201)
    assert rx.stale("WHEEL_FB_FR", t0)  # other messages are independent
    assert rx.any_stale(t0) and not rx.any_stale(t0 + 0.1, ["WHEEL_FB_FL"])
    # Bad frames do not refresh: a stream of repeated counters goes stale ...
    for k in range(1, 10):
        with pytest.raises(CounterError):
            rx.receive(fb_frame(0), t0 + 0.02 * k)
    assert not rx.stale("WHEEL_FB_FL", t0 + 0.199)
    assert rx.stale("WHEEL_FB_FL", t0 + 0.201)
    assert rx.last_rx_time("WHEEL_FB_FL") == t0
    # ... and once stale, the next frame (any counter) is a restart and is accepted.
    assert rx.receive(fb_frame(0), t0 + 0.21) is not None


def test_first_frame_after_stale_accepts_any_counter() -> None:
    rx = FrameReceiver(CanCodec())
    rx.receive(fb_frame(3, angle=1.0), 0.0)
    # Same counter again, but after the timeout: the sender restarted; accepted.
    out = rx.receive(fb_frame(3, angle=2.0), 0.5)
    assert out is not None and out["STEER_ANGLE"] == 2.0
    assert not rx.stale("WHEEL_FB_FL", 0.5)
    with pytest.raises(CounterError):
        rx.receive(fb_frame(3), 0.52)


def test_stuck_counter_sender_is_never_valid() -> None:
    """A stuck counter: the first frame after each timeout is let in, but the message stays invalid."""
    rx = FrameReceiver(CanCodec())
    t = 0.0
    rx.receive(fb_frame(7), t)
    assert rx.valid("WHEEL_FB_FL", t)
    accepted = 0
    for _ in range(100):
        t += 0.02
        try:
            rx.receive(fb_frame(7), t)
            accepted += 1
        except CounterError:
            pass
        if t > 0.2:
            assert not rx.valid("WHEEL_FB_FL", t), t
    assert 5 <= accepted <= 12  # one "restart" per ~11 frames
    assert rx.counter_faults("WHEEL_FB_FL") == 5
    # A healthy sequence brings it back after a few good frames (hysteresis).
    good = []
    for c in range(8, 16):
        t += 0.02
        rx.receive(fb_frame(c), t)
        good.append(rx.valid("WHEEL_FB_FL", t))
    assert good[0] is False and good[-1] is True
    assert rx.counter_faults("WHEEL_FB_FL") == 0


def test_custom_stale_cycles_and_reset() -> None:
    rx = FrameReceiver(CanCodec(), stale_cycles=3)
    rx.receive(fb_frame(0), 0.0)
    assert not rx.stale("WHEEL_FB_FL", 0.059) and rx.stale("WHEEL_FB_FL", 0.061)
    assert [f.name for f in rx] == ["WHEEL_FB_FL"]
    rx.reset()
    assert rx.latest("WHEEL_FB_FL") is None and rx.stats.accepted == 0
    assert not rx.valid("WHEEL_FB_FL", 0.0)
    assert rx.stale("WHEEL_FB_FL", 0.0)


def test_estop_engage_with_bad_counter_is_still_visible() -> None:
    tx, rx = CanCodec(), FrameReceiver(CanCodec())
    rx.receive(tx.encode(ESTOP, {"REQUEST": "ENGAGE"}, counter=1), 0.0)
    with pytest.raises(CounterError) as info:
        rx.receive(tx.encode(ESTOP, {"REQUEST": "ENGAGE"}, counter=1), 0.1)
    assert info.value.frame["REQUEST"] == "ENGAGE"


def test_random_fault_injection_matches_the_stats() -> None:
    """A seeded stream of good and broken frames: every frame is accounted for exactly once."""
    rng = random.Random(1234)
    tx, rx = CanCodec(), FrameReceiver(CanCodec(), names=list(WHEEL_FB.values()))
    expected = dict.fromkeys(["accepted", "checksum", "dlc", "unknown", "counter_skipped"], 0)
    t = 0.0
    for _ in range(2000):
        t += 0.005
        name = WHEEL_FB[rng.choice(WHEELS)]
        msg = tx.encode(name, {**FB, "STEER_ANGLE": rng.uniform(-180, 180)})
        fault = rng.random()
        data = bytearray(msg.data)
        if fault < 0.1:
            data[rng.randrange(8)] ^= 1 << rng.randrange(8)
            kind = "checksum"
        elif fault < 0.15:
            data = data[: rng.randrange(8)]
            kind = "dlc"
        elif fault < 0.2:
            msg = frame(0x7F0, bytes(data))
            kind = "unknown"
        else:
            kind = "accepted"
        try:
            rx.receive(frame(msg.arbitration_id, bytes(data)), t)
        except CounterError as exc:
            assert exc.kind is CounterErrorKind.SKIPPED  # the frame after a dropped one
            kind = "counter_skipped"
        except CodecError:
            pass
        expected[kind] += 1
    s = rx.stats
    assert {k: getattr(s, k) for k in expected} == expected
