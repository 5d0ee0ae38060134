"""The VCU on a kernel vcan that misbehaves: interface down, transmit queue full, interface deleted,
and a second VCU on the same bus.

Each test makes its own vcan (``private_vcan``, root needed), so breaking it cannot disturb vcan0
or another test. The VCU runs as a real process (``--no-feedback``: no sim needed, so feedback
loss cannot be what stops it); what it does is read from its zenoh status (counters, faults, mode)
and from a raw AF_CAN socket. Skips where there is no SocketCAN, fails under ``TEST_SOCKETCAN=1``.

How a full transmit queue is provoked (found in the guest, Debian 6.1): a vcan has ``qdisc
noqueue``, so its transmit can never back up. A ``plug`` qdisc holds every frame until released;
once its byte limit is reached the qdisc drops and the kernel's ``can_send`` turns the drop into
``ENOBUFS`` for the sender — the error a real adapter's full queue gives.
"""

from __future__ import annotations

import errno

import pytest

from tests.helpers import socketcan as _sc
from tests.helpers.socketcan import (
    SLOW,
    WHEEL_CMD_IDS,
    Rig,
    ip,
    launched,
    poll,
    raw_can,
    tc,
)

pytestmark = pytest.mark.socketcan

# the shared fixtures (a module of this suite, not conftest.py: that file belongs to everyone)
vcan0 = _sc.vcan0
private_vcan = _sc.private_vcan

VCU_ARGS = {"vcu": ["--no-feedback"]}


def _cycles(rig: Rig) -> int:
    return rig.status.counter("cycles")


def _keeps_cycling(rig: Rig, what: str) -> None:
    """The VCU's own cycle counter advances by 25 cycles (0.5 s at 50 Hz) and it is still alive."""
    start = poll(lambda: _cycles(rig) if _cycles(rig) >= 0 else None, SLOW, "a VCU status") or 0
    poll(lambda: _cycles(rig) >= start + 25, SLOW, f"the VCU cycling {what}")
    assert rig.alive("vcu"), rig.output.text()[-3000:]


def _frames_flow(ifname: str, timeout: float = SLOW) -> None:
    with raw_can(ifname) as raw:
        raw.collect(lambda f: sum(1 for i, _ in f if i in WHEEL_CMD_IDS) >= 20, timeout,
                    f"WHEEL_CMD frames on {ifname}")


def test_raw_socket_gets_enobufs_when_a_plug_qdisc_is_full(private_vcan: str) -> None:
    """The provocation itself, without the stack: once the plug qdisc holds its limit, sends fail
    with ENOBUFS. Local receivers get exactly the accepted frames, at send time: the CAN core
    loops a frame back to local sockets only after the qdisc took it (vcan has no IFF_ECHO)."""
    tc("qdisc", "add", "dev", private_vcan, "root", "plug", "limit", "160")  # 10 frames of 16 bytes
    with raw_can(private_vcan) as tx, raw_can(private_vcan) as rx:
        results = []
        for n in range(30):
            try:
                tx.send(0x200, bytes([n]))
                results.append(0)
            except OSError as exc:
                results.append(exc.errno)
        assert results[:10] == [0] * 10, results
        assert set(results[10:]) == {errno.ENOBUFS}, results
        got = rx.collect(lambda f: len(f) >= 10, 30, "the 10 accepted frames")
        assert [d[0] for _i, d in got] == list(range(10))
        assert rx.recv() is None  # none of the 20 refused ones
        tc("qdisc", "change", "dev", private_vcan, "root", "plug", "release_indefinite")
        tx.send(0x201, b"\x01")  # the queue drains: sending works again
        assert rx.collect(lambda f: len(f) >= 1, 30, "a frame after the release") == [(0x201, b"\x01")]


def test_vcu_counts_enobufs_and_keeps_cycling(private_vcan: str) -> None:
    with launched(("vcu",), f"socketcan:{private_vcan}", VCU_ARGS) as rig:
        rig.drive(0.3)
        _frames_flow(private_vcan)
        tc("qdisc", "add", "dev", private_vcan, "root", "plug", "limit", "320")
        before = rig.status.counter("tx_errors")
        poll(lambda: rig.status.counter("tx_errors") > before + 20, SLOW, "the VCU counting ENOBUFS send errors")
        _keeps_cycling(rig, "with a full transmit queue")
        assert rig.status.latest()["faults"]["can_tx"] is True
        tc("qdisc", "del", "dev", private_vcan, "root")  # back to noqueue: sends succeed again
        _frames_flow(private_vcan)
        poll(lambda: rig.status.latest()["faults"]["can_tx"] is False, SLOW, "FAULT_CAN_TX clearing")
        assert "No buffer space available" in rig.output.text() or "ENOBUFS" in rig.output.text()
        assert "Traceback" not in rig.output.text()


def test_vcu_survives_the_interface_going_down_and_resumes_on_up(private_vcan: str) -> None:
    with launched(("vcu",), f"socketcan:{private_vcan}", VCU_ARGS) as rig:
        rig.drive(0.3)
        _frames_flow(private_vcan)
        ip("link", "set", "down", private_vcan)
        before = rig.status.counter("tx_errors")
        poll(lambda: rig.status.counter("tx_errors") > before + 20, SLOW, "send errors counted while down")
        _keeps_cycling(rig, "with the interface down")
        ip("link", "set", "up", private_vcan)
        _frames_flow(private_vcan)
        errors_up = rig.status.counter("tx_errors")
        _keeps_cycling(rig, "after the interface came back")
        assert rig.status.counter("tx_errors") - errors_up <= 5  # sends work again (a status in flight)
        assert "Traceback" not in rig.output.text()


def test_vcu_survives_its_interface_being_deleted(private_vcan: str) -> None:
    with launched(("vcu",), f"socketcan:{private_vcan}", VCU_ARGS) as rig:
        rig.drive(0.3)
        _frames_flow(private_vcan)
        ip("link", "del", private_vcan)
        before = rig.status.counter("tx_errors")
        poll(lambda: rig.status.counter("tx_errors") > before + 20, SLOW, "send errors counted after the delete")
        _keeps_cycling(rig, "without its interface")
        assert rig.status.latest()["faults"]["can_tx"] is True
        assert "Traceback" not in rig.output.text()
        vcu = rig.launcher.children["vcu"]
    # stopping still works (the launcher stopped it at the end of the block)
    assert vcu.proc.returncode is not None


def test_a_second_vcu_on_the_same_bus_is_detected(private_vcan: str) -> None:
    """Two VCUs (two stacks, two routers) on one kernel bus: each sees WHEEL_CMD frames it did not
    send, raises FAULT_FOREIGN_CMD and goes to FAULT (DESIGN §6).

    Fails at 71781da's VCU: python-can's socketcan marks every frame created on the local host
    ``is_rx=False`` (MSG_DONTROUTE), and the core takes ``is_rx=False`` for a copy of its own send,
    so a second VCU (or cansend) on the same host is never seen. The VCU does not ask for its own
    frames (receive_own_messages is off), so every frame on its IDs that it receives is foreign."""
    bus = f"socketcan:{private_vcan}"
    with launched(("vcu",), bus, VCU_ARGS) as first:
        first.drive(0.3)
        _frames_flow(private_vcan)
        assert not first.status.latest()["faults"].get("foreign_cmd", False)
        with launched(("vcu",), bus, VCU_ARGS) as second:
            poll(lambda: (s := first.status.latest()) and s["faults"].get("foreign_cmd") and s["mode"] == "FAULT",
                 SLOW, "the first VCU reporting foreign_cmd and FAULT")
            poll(lambda: (s := second.status.latest()) and s["faults"].get("foreign_cmd"), SLOW,
                 "the second VCU reporting foreign_cmd")
        assert "Traceback" not in first.output.text()
