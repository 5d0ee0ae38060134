"""The independent bus checker never crashes on a malformed frame: it reports it."""

from __future__ import annotations

import random

import can

from bridge.can.codec import CanCodec
from bridge.can.crc import crc8_j1850
from sim.bus_check import LimitChecker, _crc8_bitwise, crc8_sae_j1850


def test_short_and_empty_wheel_frames_are_dlc_violations_not_exceptions() -> None:
    checker = LimitChecker("baggage_carrier")
    good = CanCodec().encode("WHEEL_CMD_FL", {"STEER_ANGLE": 0.0, "WHEEL_SPEED": 0.0, "ENABLE": 0})
    checker.add(good)
    checker.add(can.Message(arbitration_id=good.arbitration_id, data=b"", is_extended_id=False))
    checker.add(can.Message(arbitration_id=good.arbitration_id, data=bytes(good.data[:5]), is_extended_id=False))
    report = checker.report()
    assert [v.kind for v in report.violations] == ["dlc", "dlc"] and not report.ok


def test_the_checkers_table_crc_is_its_bitwise_definition_and_the_standard_check_value() -> None:
    rng = random.Random(11)
    for n in range(400):
        data = bytes(rng.randrange(256) for _ in range(n % 17))
        assert crc8_sae_j1850(data) == _crc8_bitwise(data) == crc8_j1850(data), data.hex()
    assert crc8_sae_j1850(b"123456789") == 0x4B  # CRC-8/SAE-J1850's published check value
