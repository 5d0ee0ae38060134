"""A real SocketCAN round trip through open_bus("socketcan:vcan0").

Runs only where vcan0 exists and is up. Elsewhere it skips with the reason: the dev and CI
machines have no CAN in the kernel (socket(AF_CAN) fails with errno 97). With ``TEST_SOCKETCAN=1``
(python-can's convention for "this host has vcan") a missing vcan0 fails instead of skipping.
Create vcan0 to run it: ``sudo modprobe vcan; sudo ip link add dev vcan0 type vcan;
sudo ip link set up vcan0``.
"""

from __future__ import annotations

import os

import pytest

from bridge.canbus import open_bus, socketcan_available

pytestmark = pytest.mark.socketcan

_OK, _REASON = socketcan_available("vcan0")


@pytest.fixture
def vcan0() -> str:
    if not _OK:
        if os.environ.get("TEST_SOCKETCAN", "").lower() in ("1", "true", "yes"):
            pytest.fail(f"TEST_SOCKETCAN is set but {_REASON}")  # a vcan CI host must not skip
        pytest.skip(f"{_REASON}; create vcan0 to run")
    return "socketcan:vcan0"


def test_socketcan_round_trip(vcan0: str) -> None:
    import can

    with open_bus(vcan0) as tx, open_bus(vcan0) as rx:
        assert tx.channel_info and rx.protocol in (can.CanProtocol.CAN_20, can.CanProtocol.CAN_FD)
        rx.set_filters([{"can_id": 0x5A5, "can_mask": 0x7FF, "extended": False}])
        tx.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\x00"))  # filtered out
        sent = can.Message(arbitration_id=0x5A5, is_extended_id=False, data=b"\xca\xfe\x00\x01")
        tx.send(sent)
        got = rx.recv(timeout=5)
        assert got is not None, "nothing arrived on vcan0"
        assert got.arbitration_id == 0x5A5 and bytes(got.data) == b"\xca\xfe\x00\x01"
        assert got.channel == "vcan0" and not got.is_extended_id
        assert rx.recv(timeout=0.1) is None
        assert tx.recv(timeout=0.1) is None  # no echo to the sending socket by default


def test_socketcan_receive_own_messages(vcan0: str) -> None:
    import can

    with open_bus(vcan0, receive_own_messages=True) as bus:
        bus.send(can.Message(arbitration_id=0x1ABCDEF, is_extended_id=True, data=b"\x01"))
        got = bus.recv(timeout=5)
        assert got is not None and got.arbitration_id == 0x1ABCDEF and got.is_extended_id
