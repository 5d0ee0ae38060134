"""The independent bus checker never crashes on a malformed frame: it reports it."""

from __future__ import annotations

import can

from bridge.can.codec import CanCodec
from sim.bus_check import LimitChecker


def test_short_and_empty_wheel_frames_are_dlc_violations_not_exceptions() -> None:
    checker = LimitChecker("baggage_carrier")
    good = CanCodec().encode("WHEEL_CMD_FL", {"STEER_ANGLE": 0.0, "WHEEL_SPEED": 0.0, "ENABLE": 0})
    checker.add(good)
    checker.add(can.Message(arbitration_id=good.arbitration_id, data=b"", is_extended_id=False))
    checker.add(can.Message(arbitration_id=good.arbitration_id, data=bytes(good.data[:5]), is_extended_id=False))
    report = checker.report()
    assert [v.kind for v in report.violations] == ["dlc", "dlc"] and not report.ok
