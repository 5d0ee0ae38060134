"""What the stack derives from the DBC instead of writing it again: the codec's ``value_table`` and
``cycle_time_s`` accessors, and the VCU's modes, status flags and cycle built on them. The
expectations are read from the DBC text itself (``VAL_`` and ``BA_ "GenMsgCycleTime"`` lines),
independently of cantools."""

from __future__ import annotations

import re

import pytest

from bridge.can.codec import (
    VCU_STATUS,
    CanCodec,
    UnknownMessageError,
    UnknownSignalError,
    cycle_time_s,
    value_table,
)
from dbc import DBC_PATH

TEXT = DBC_PATH.read_text()
IDS = {name: int(i) for i, name in re.findall(r"^BO_ (\d+) (\w+):", TEXT, re.M)}


def dbc_val(message: str, signal: str) -> dict[str, int]:
    m = re.search(rf"^VAL_ {IDS[message]} {signal} (.*?);", TEXT, re.M)
    assert m, (message, signal)
    pairs = re.findall(r'(\d+) "(\w+)"', m.group(1))
    return {name: int(raw) for raw, name in pairs}


def dbc_cycle_s(message: str) -> float:
    m = re.search(rf'^BA_ "GenMsgCycleTime" BO_ {IDS[message]} (\d+);', TEXT, re.M)
    assert m, message
    return int(m.group(1)) / 1000.0


@pytest.mark.parametrize(("message", "signal"), [("VCU_STATUS", "MODE"), ("ESTOP", "REQUEST"),
                                                 ("WHEEL_FB_RR", "FAULT"), ("WHEEL_CMD_FL", "ENABLE")])
def test_value_table_is_the_dbc_val_table_in_raw_order(message: str, signal: str) -> None:
    expected = dbc_val(message, signal)
    table = value_table(message, signal)
    assert dict(table) == expected
    assert list(table.values()) == sorted(expected.values())
    assert dict(CanCodec().value_table(message, signal)) == expected
    with pytest.raises(TypeError):
        table["X"] = 9  # type: ignore[index]  # read-only


def test_value_table_of_a_signal_without_one_is_empty_and_bad_names_are_named() -> None:
    assert dict(value_table("WHEEL_CMD_FL", "STEER_ANGLE")) == {}
    with pytest.raises(UnknownSignalError, match=r"VCU_STATUS\.MOOD"):
        value_table(VCU_STATUS, "MOOD")
    with pytest.raises(UnknownMessageError, match="did you mean 'VCU_STATUS'"):
        value_table("VCU_STATU", "MODE")


@pytest.mark.parametrize("message", list(IDS))
def test_cycle_time_is_the_dbc_attribute(message: str) -> None:
    assert cycle_time_s(message) == pytest.approx(dbc_cycle_s(message))


def test_vcu_modes_flags_and_cycle_come_from_the_dbc() -> None:
    from vcu.core import DEFAULT_PERIOD_S, FAULT_NAMES, LIMIT_NAMES, Mode
    from vcu.interface import CAN_FAULT_FLAGS, CAN_LIMIT_FLAGS
    from vcu.node import DEFAULT_RATE_HZ

    assert {m.name: m.value for m in Mode} == dbc_val("VCU_STATUS", "MODE")
    flags = re.findall(r"^ SG_ ((?:LIMIT|FAULT)_\w+) :", TEXT.split(f"BO_ {IDS['VCU_STATUS']} ")[1].split("BO_")[0],
                       re.M)
    assert sorted(CAN_LIMIT_FLAGS) == sorted(f for f in flags if f.startswith("LIMIT_"))
    assert sorted(CAN_FAULT_FLAGS) == sorted(f for f in flags if f.startswith("FAULT_"))
    for flag, names in CAN_LIMIT_FLAGS.items():
        assert flag.removeprefix("LIMIT_").lower() == names[0]
        assert set(names) <= set(LIMIT_NAMES)
    assert set(CAN_FAULT_FLAGS.values()) <= set(FAULT_NAMES)
    # the names the zenoh status has beyond the CAN bits
    assert set(LIMIT_NAMES) - {n for v in CAN_LIMIT_FLAGS.values() for n in v} == set()
    assert set(FAULT_NAMES) - set(CAN_FAULT_FLAGS.values()) == {"fb_wheel_fault"}
    assert DEFAULT_PERIOD_S == dbc_cycle_s("VCU_STATUS") == dbc_cycle_s("WHEEL_CMD_FL")
    assert pytest.approx(1.0 / dbc_cycle_s("VCU_STATUS")) == DEFAULT_RATE_HZ
