"""The CAN contract itself: ``dbc/caws.dbc`` (DESIGN §5).

Expectations here are written out from the design, not read back from the DBC, so a change of the
file that breaks the contract fails a test.
"""

from __future__ import annotations

import subprocess
import sys

import cantools
import pytest
from cantools.database.can import Database, Message, Signal

from dbc import DBC_PATH, load_database

WHEELS = ("FL", "FR", "RL", "RR")
WHEEL_CMD = [f"WHEEL_CMD_{w}" for w in WHEELS]
WHEEL_FB = [f"WHEEL_FB_{w}" for w in WHEELS]
ALL = [*WHEEL_CMD, *WHEEL_FB, "VCU_STATUS", "ESTOP"]
CYCLE_MS = {**dict.fromkeys(WHEEL_CMD, 20), **dict.fromkeys(WHEEL_FB, 20), "VCU_STATUS": 20, "ESTOP": 100}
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


@pytest.fixture(scope="module")
def db() -> Database:
    return load_database()


def msg(db: Database, name: str) -> Message:
    return db.get_message_by_name(name)


def sig(db: Database, message: str, signal: str) -> Signal:
    return msg(db, message).get_signal_by_name(signal)


def choices(s: Signal) -> dict[int, str]:
    """The VAL_ table as plain ``{raw: name}`` (cantools' NamedSignalValue is unhashable)."""
    return {int(raw): str(name) for raw, name in (s.choices or {}).items()}


def all_signals(db: Database) -> list[tuple[Message, Signal]]:
    return [(m, s) for m in db.messages for s in m.signals]


def test_loads_strict_directly_and_through_the_loader(db: Database) -> None:
    direct = cantools.database.load_file(str(DBC_PATH), strict=True)
    assert isinstance(direct, Database)
    assert sorted(m.name for m in direct.messages) == sorted(ALL)
    assert sorted(m.name for m in db.messages) == sorted(ALL)


def test_file_is_plain_ascii() -> None:
    # cantools reads DBC files as cp1252; ASCII keeps every tool (and every locale) happy.
    DBC_PATH.read_bytes().decode("ascii")


def test_nodes(db: Database) -> None:
    assert {n.name for n in db.nodes} >= {"VCU", "WM_FL", "WM_FR", "WM_RL", "WM_RR", "SUPERVISOR"}


def test_frames_are_classic_11_bit_8_byte_with_unique_ids(db: Database) -> None:
    ids = [m.frame_id for m in db.messages]
    assert len(set(ids)) == len(ids)
    for m in db.messages:
        assert not m.is_extended_frame, m.name
        assert not m.is_fd, m.name
        assert 0 <= m.frame_id <= 0x7FF, m.name
        assert m.length == 8, m.name


def test_estop_has_the_highest_priority(db: Database) -> None:
    estop = msg(db, "ESTOP").frame_id
    assert all(estop < m.frame_id for m in db.messages if m.name != "ESTOP")


@pytest.mark.parametrize("name", ALL)
def test_cycle_time_and_comment(db: Database, name: str) -> None:
    m = msg(db, name)
    assert m.cycle_time == CYCLE_MS[name]
    assert m.comment and len(m.comment) > 20
    for s in m.signals:
        assert s.comment and len(s.comment) > 10, f"{name}.{s.name} has no comment"


def test_senders_and_receivers(db: Database) -> None:
    for w in WHEELS:
        cmd = msg(db, f"WHEEL_CMD_{w}")
        assert cmd.senders == ["VCU"]
        assert all(f"WM_{w}" in s.receivers for s in cmd.signals)
        fb = msg(db, f"WHEEL_FB_{w}")
        assert fb.senders == [f"WM_{w}"]
        assert all("VCU" in s.receivers for s in fb.signals)
    assert msg(db, "VCU_STATUS").senders == ["VCU"]
    # Any node may request an E-stop.
    assert set(msg(db, "ESTOP").senders) >= {"VCU", "SUPERVISOR", "WM_FL", "WM_FR", "WM_RL", "WM_RR"}
    assert all("VCU" in s.receivers for s in msg(db, "ESTOP").signals)


def test_every_signal_is_intel_integer_with_a_range_that_fits_its_bits(db: Database) -> None:
    for m, s in all_signals(db):
        where = f"{m.name}.{s.name}"
        assert s.byte_order == "little_endian", where
        assert not s.is_float, where
        assert s.minimum is not None and s.maximum is not None and s.minimum < s.maximum, where
        raw_lo = round((s.minimum - s.offset) / s.scale)
        raw_hi = round((s.maximum - s.offset) / s.scale)
        if s.is_signed:
            assert -(2 ** (s.length - 1)) <= raw_lo and raw_hi <= 2 ** (s.length - 1) - 1, where
        else:
            assert raw_lo >= 0 and raw_hi <= 2**s.length - 1, where


@pytest.mark.parametrize("name", [*WHEEL_CMD, *WHEEL_FB])
def test_wheel_angle_and_speed_resolution_and_range(db: Database, name: str) -> None:
    angle = sig(db, name, "STEER_ANGLE")
    assert angle.unit == "deg"
    assert angle.is_signed
    assert angle.scale <= 0.01
    assert angle.offset == 0
    assert angle.minimum <= -180 and angle.maximum >= 180
    speed = sig(db, name, "WHEEL_SPEED")
    assert speed.unit == "m/s"
    assert speed.is_signed
    assert speed.scale <= 0.001
    assert speed.offset == 0
    assert speed.minimum <= -30 and speed.maximum >= 30
    # Sign conventions are written down where a DBC reader sees them.
    assert "counter-clockwise" in angle.comment and "+x" in angle.comment
    assert "signed" in speed.comment.lower()


def test_smallest_sensible_widths(db: Database) -> None:
    # 16 bits is the minimum for ±180° at 0.01° (36001 steps) and ±30 m/s at 0.001 m/s (60001).
    for name in [*WHEEL_CMD, *WHEEL_FB]:
        assert sig(db, name, "STEER_ANGLE").length == 16
        assert sig(db, name, "WHEEL_SPEED").length == 16
    for name in WHEEL_CMD:
        assert sig(db, name, "ENABLE").length == 1
    for flag in STATUS_FLAGS:
        assert sig(db, "VCU_STATUS", flag).length == 1


@pytest.mark.parametrize("name", ALL)
def test_counter_and_checksum_layout(db: Database, name: str) -> None:
    counter = sig(db, name, "COUNTER")
    assert (counter.length, counter.is_signed, counter.scale, counter.offset) == (4, False, 1, 0)
    assert (counter.minimum, counter.maximum) == (0, 15)
    checksum = sig(db, name, "CHECKSUM")
    assert (checksum.start, checksum.length, checksum.is_signed) == (56, 8, False)  # the last byte


def test_value_tables(db: Database) -> None:
    for name in WHEEL_CMD:
        assert choices(sig(db, name, "ENABLE")) == {0: "DISABLED", 1: "ENABLED"}
    for name in WHEEL_FB:
        fault = choices(sig(db, name, "FAULT"))
        assert fault[0] == "NONE"
        assert {"STEER_FAULT", "DRIVE_FAULT", "CMD_TIMEOUT"} <= set(fault.values())
    mode = sig(db, "VCU_STATUS", "MODE")
    assert choices(mode) == {0: "INIT", 1: "ACTIVE", 2: "TIMEOUT", 3: "ESTOP", 4: "FAULT"}
    request = sig(db, "ESTOP", "REQUEST")
    assert choices(request) == {0: "NONE", 1: "ENGAGE", 2: "CLEAR"}
    # Every named value is inside the signal's range (cantools would skip the range check for it).
    for m, s in all_signals(db):
        for raw in s.choices or {}:
            assert s.minimum <= raw * s.scale + s.offset <= s.maximum, f"{m.name}.{s.name}={raw}"


def test_vcu_status_flags_and_command_age(db: Database) -> None:
    for flag in STATUS_FLAGS:
        s = sig(db, "VCU_STATUS", flag)
        assert (s.minimum, s.maximum, s.is_signed) == (0, 1, False)
    age = sig(db, "VCU_STATUS", "CMD_AGE")
    assert age.unit == "ms"
    assert age.minimum == 0 and age.maximum >= 10000
    assert "saturat" in age.comment


def test_signals_do_not_overlap(db: Database) -> None:
    # strict loading already refuses overlaps; this states it independently of cantools.
    for m in db.messages:
        used: set[int] = set()
        for s in m.signals:
            bits = set(range(s.start, s.start + s.length))
            assert not bits & used, f"{m.name}.{s.name} overlaps"
            used |= bits


def _candump_line(frame_id: int, data: bytes) -> str:
    return f"  vcan0  {frame_id:03X}   [{len(data)}]  " + " ".join(f"{b:02X}" for b in data)


def test_candump_output_decodes_readably_with_the_cantools_cli(db: Database) -> None:
    cmd = msg(db, "WHEEL_CMD_FL")
    fb = msg(db, "WHEEL_FB_RR")
    status = msg(db, "VCU_STATUS")
    lines = [
        _candump_line(
            cmd.frame_id,
            cmd.encode({"STEER_ANGLE": -45.5, "WHEEL_SPEED": 1.25, "ENABLE": 1, "COUNTER": 3, "CHECKSUM": 0}),
        ),
        _candump_line(
            fb.frame_id,
            fb.encode({"STEER_ANGLE": 12.34, "WHEEL_SPEED": -0.5, "FAULT": 0, "COUNTER": 0, "CHECKSUM": 0}),
        ),
        _candump_line(
            status.frame_id,
            status.encode(
                {
                    "MODE": 3,
                    **dict.fromkeys(STATUS_FLAGS, 0),
                    "CMD_AGE": 120,
                    "COUNTER": 1,
                    "CHECKSUM": 0,
                }
            ),
        ),
    ]
    out = subprocess.run(
        [sys.executable, "-m", "cantools", "decode", "--single-line", str(DBC_PATH)],
        input="\n".join(lines) + "\n",
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    ).stdout
    assert "WHEEL_CMD_FL(" in out
    assert "STEER_ANGLE: -45.5 deg" in out
    assert "WHEEL_SPEED: 1.25 m/s" in out
    assert "ENABLE: ENABLED" in out
    assert "WHEEL_FB_RR(" in out and "FAULT: NONE" in out
    assert "VCU_STATUS(" in out and "MODE: ESTOP" in out and "CMD_AGE: 120 ms" in out
