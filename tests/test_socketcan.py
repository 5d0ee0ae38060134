"""The kernel SocketCAN path: python-can and the stack on a real vcan (``socketcan:vcan0``).

Runs only where vcan0 exists and is up; elsewhere every test skips with the reason (the dev and
CI machines have no CAN in the kernel: socket(AF_CAN) fails with errno 97). ``bash .ci/vcan-vm
OUT`` runs them in a qemu VM with Debian's kernel, with ``TEST_SOCKETCAN=1`` (python-can's
convention for "this host has vcan"): there a missing vcan0 fails instead of skipping. Create vcan0
to run them here: ``sudo modprobe vcan; sudo ip link add dev vcan0 type vcan; sudo ip link set up vcan0``.

The frames are read back independently of the stack where it matters: a raw ``AF_CAN`` socket
(``struct can_frame`` unpacked here), can-utils' ``candump``, and cantools on the DBC file.
Tests that change an interface (down, deleted, a qdisc) make their own private vcan and need root.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bridge.can.bus import BusUnavailableError, open_bus, socketcan_available
from tests.helpers import socketcan as _sc
from tests.helpers.socketcan import (
    CAN_EFF_FLAG,
    SLOW,
    VCU_STATUS_ID,
    WHEEL_CMD_IDS,
    RawCan,
    Rig,
    assert_clean_log,
    dbc,
    ip,
    launched,
    poll,
    raw_can,
    unavailable,
)

pytestmark = pytest.mark.socketcan


# the shared fixtures (defined in tests/helpers/socketcan.py)
vcan0 = _sc.vcan0
private_vcan = _sc.private_vcan



# ================================================================================================
# python-can on the kernel bus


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


def test_socketcan_filters_by_mask_and_id_kind(vcan0: str) -> None:
    """Kernel filters: a mask selects a range of IDs, and 11- and 29-bit IDs stay apart."""
    import can

    with open_bus(vcan0) as tx, open_bus(vcan0, can_filters=[
        {"can_id": 0x100, "can_mask": 0x7F0, "extended": False},  # 0x100..0x10F, standard only
    ]) as rx:
        for ident, ext in [(0x0FF, False), (0x100, False), (0x103, False), (0x110, False), (0x100, True),
                           (0x10F, False)]:
            tx.send(can.Message(arbitration_id=ident, is_extended_id=ext, data=bytes([ident & 0xFF])))
        got = []
        while (msg := rx.recv(timeout=1.0)) is not None:
            got.append((msg.arbitration_id, msg.is_extended_id))
        assert got == [(0x100, False), (0x103, False), (0x10F, False)]


def test_python_can_frames_read_by_a_raw_af_can_socket(vcan0: str) -> None:
    import can

    with raw_can("vcan0") as raw, open_bus(vcan0) as tx:
        tx.send(can.Message(arbitration_id=0x7E5, is_extended_id=False, data=b"\x11\x22\x33"))
        tx.send(can.Message(arbitration_id=0x12345, is_extended_id=True, data=b""))
        frames = raw.collect(lambda f: len(f) >= 2, 10, "two frames on the raw socket")
    assert frames[0] == (0x7E5, b"\x11\x22\x33")
    assert frames[1] == (0x12345 | CAN_EFF_FLAG, b"")


def test_cansend_frames_reach_python_can(vcan0: str) -> None:
    """can-utils' cansend writes with its own socket code; python-can reads it as sent."""
    if shutil.which("cansend") is None:
        unavailable("can-utils (cansend) is not installed")
    with open_bus(vcan0) as rx:
        subprocess.run(["cansend", "vcan0", "123#DEADBEEF"], check=True, timeout=30)
        subprocess.run(["cansend", "vcan0", "00ABCDEF#01"], check=True, timeout=30)
        a, b = rx.recv(timeout=10), rx.recv(timeout=10)
    assert a is not None and (a.arbitration_id, bytes(a.data), a.is_extended_id) == (0x123, b"\xde\xad\xbe\xef", False)
    assert b is not None and (b.arbitration_id, bytes(b.data), b.is_extended_id) == (0xABCDEF, b"\x01", True)


def test_missing_and_down_interfaces_are_one_clear_error(private_vcan: str) -> None:
    with pytest.raises(BusUnavailableError) as missing:
        open_bus("socketcan:nosuchcan9")
    assert "no CAN interface 'nosuchcan9'" in str(missing.value) and "ip link add" in str(missing.value)
    ip("link", "set", "down", private_vcan)
    ok, reason = socketcan_available(private_vcan)
    assert not ok and "is down" in reason and f"ip link set up {private_vcan}" in reason
    with pytest.raises(BusUnavailableError, match="is down"):
        open_bus(f"socketcan:{private_vcan}")


# ================================================================================================
# the stack on the kernel bus


def _drive_until_moving(rig: Rig, raw: RawCan, speed: float = 0.45) -> dict[str, dict[str, float]]:
    """Drive straight at 0.5 m/s until every WHEEL_CMD read on ``raw`` is above ``speed``."""
    db = dbc()
    latest: dict[str, dict[str, float]] = {}

    def moving(frames: list[tuple[int, bytes]]) -> bool:
        while frames:
            ident, data = frames.pop()
            if ident in WHEEL_CMD_IDS:
                latest[WHEEL_CMD_IDS[ident]] = db.decode_message(ident, data)
        return len(latest) == 4 and all(s["WHEEL_SPEED"] > speed for s in latest.values())

    rig.drive(0.5)
    raw.collect(moving, SLOW, "every WHEEL_CMD at > 0.45 m/s on the raw socket")
    return latest


def test_vcu_frames_on_vcan0_read_by_a_raw_socket(vcan0: str) -> None:
    with raw_can("vcan0") as raw, launched(("vcu", "sim"), vcan0) as rig:
        wheels = _drive_until_moving(rig, raw)
        assert all(abs(s["STEER_ANGLE"]) < 0.02 for s in wheels.values()), wheels
        assert_clean_log(rig.output.text())


def test_vcu_frames_on_vcan0_read_by_candump(vcan0: str) -> None:
    if shutil.which("candump") is None:
        unavailable("can-utils (candump) is not installed")
    with launched(("vcu", "sim"), vcan0) as rig:
        rig.drive(0.5)
        dump = subprocess.run(["candump", "-L", "-n", "200", "vcan0"], capture_output=True, text=True, timeout=SLOW)
    assert dump.returncode == 0, dump.stderr
    lines = dump.stdout.splitlines()
    assert len(lines) == 200
    pattern = re.compile(r"^\((\d+\.\d{6})\) vcan0 ([0-9A-F]{3})#([0-9A-F]{16})$")
    parsed = [pattern.match(line) for line in lines]
    assert all(parsed), [line for line, m in zip(lines, parsed, strict=True) if not m][:3]
    stamps = [float(m[1]) for m in parsed if m]
    assert stamps == sorted(stamps)
    ids = {int(m[2], 16) for m in parsed if m}
    assert set(WHEEL_CMD_IDS) | {VCU_STATUS_ID} <= ids  # the VCU's frames; the sim's feedback too
    assert {0x110, 0x111, 0x112, 0x113} <= ids


def test_caws_dump_on_socketcan_decodes_wheel_frames(vcan0: str) -> None:
    with launched(("vcu", "sim"), vcan0) as rig:
        rig.drive(0.3)
        dump = subprocess.run(
            [sys.executable, "-m", "bridge.cli", "dump", "--can", vcan0, "--decode", "-n", "60",
             "--timeout", str(SLOW)],
            capture_output=True, text=True, timeout=SLOW + 60,
        )
    assert dump.returncode == 0, dump.stderr[-2000:]
    frames = re.findall(r"^\(\d+\.\d+\) vcan0 ([0-9A-F]{3})#[0-9A-F]+$", dump.stdout, re.M)
    assert len(frames) == 60
    assert "WHEEL_CMD_FL" in dump.stdout and "STEER_ANGLE" in dump.stdout and "WHEEL_SPEED" in dump.stdout
    assert "Traceback" not in dump.stderr


def test_bridge_mirrors_vcan0_onto_zenoh(vcan0: str) -> None:
    """A zenoh-side python-can tool sees the kernel bus through ``caws bridge``: the VCU's frames
    and a frame from a sender outside the stack."""
    with raw_can("vcan0") as raw, launched(("vcu", "bridge"), vcan0, {"vcu": ["--no-feedback"]}) as rig, \
            open_bus("zenoh:vcan0", zenoh_port=rig.launcher.port, robot=rig.launcher.keys.robot) as zbus:
        rig.drive(0.4)
        seen: dict[int, bytes] = {}
        want = set(WHEEL_CMD_IDS) | {VCU_STATUS_ID, 0x7A0}
        deadline = time.monotonic() + SLOW
        next_send = 0.0
        while not want <= set(seen) and time.monotonic() < deadline:
            if time.monotonic() >= next_send:  # until the mirror has carried one
                raw.send(0x7A0, b"\x42\x43\x44")
                next_send = time.monotonic() + 0.5
            msg = zbus.recv(timeout=0.2)
            if msg is not None:
                seen[msg.arbitration_id] = bytes(msg.data)
        assert want <= set(seen), f"missing on the zenoh side: {sorted(want - set(seen))}"
        assert seen[0x7A0] == b"\x42\x43\x44"
        assert_clean_log(rig.output.text())


def _zenoh_write_reaches_kernel(rig: Rig, raw: RawCan, ident: int, window_s: float) -> bool:
    """Send ``ident`` from the zenoh side repeatedly for ``window_s``; True if vcan0 showed it."""
    import can

    with open_bus("zenoh:vcan0", zenoh_port=rig.launcher.port, robot=rig.launcher.keys.robot) as zbus:
        deadline = time.monotonic() + window_s
        next_send = 0.0
        while time.monotonic() < deadline:
            if time.monotonic() >= next_send:
                zbus.send(can.Message(arbitration_id=ident, is_extended_id=False, data=bytes([1, 0, 0, 0, 0, 0, 0, 0])))
                next_send = time.monotonic() + 0.2
            got = raw.recv()
            if got is not None and got[0] == ident:
                return True
    return False


def test_bridge_refuses_zenoh_writes_onto_vcan0_by_default(vcan0: str) -> None:
    with raw_can("vcan0") as raw, launched(("bridge",), vcan0) as rig:
        # the mirror runs both ways (a kernel frame reaches zenoh), yet a zenoh ESTOP never reaches vcan0
        with open_bus("zenoh:vcan0", zenoh_port=rig.launcher.port, robot=rig.launcher.keys.robot) as zbus:
            poll(lambda: (raw.send(0x7A2, b"\x01"), (m := zbus.recv(timeout=0.5)) is not None
                          and m.arbitration_id == 0x7A2)[1], SLOW, "the mirror carrying vcan0 to zenoh", every=0.0)
        assert not _zenoh_write_reaches_kernel(rig, raw, 0x080, window_s=10.0)


def test_bridge_writes_only_the_allowed_messages(vcan0: str) -> None:
    with raw_can("vcan0") as raw, launched(("bridge",), vcan0, {"bridge": ["--allow-write", "ESTOP"]}) as rig:
        assert _zenoh_write_reaches_kernel(rig, raw, 0x080, window_s=SLOW)  # ESTOP: allowed
        assert not _zenoh_write_reaches_kernel(rig, raw, 0x100, window_s=5.0)  # WHEEL_CMD_FL: refused


def _emulated_cpu() -> bool:
    try:
        return "QEMU TCG CPU" in Path("/proc/cpuinfo").read_text()
    except OSError:
        return False


@pytest.mark.xfail(_emulated_cpu(), strict=False, reason=(
    "measured in the TCG guest of .ci/vcan-vm (~10x slower than the host): `caws demo --scenario short` "
    "there ends with 'no trajectory within the time budget of 10 s (0 expansions)', the search's "
    "wall-clock budget, which caws demo has no option to raise; earlier runs: planner workers 70-72 s "
    "to be ready, beyond the demo's 120 s node-ready bound, four nodes on 2 emulated CPUs"))
def test_caws_demo_on_socketcan_arrives_with_a_clean_log(vcan0: str, tmp_path: Path) -> None:
    demo = subprocess.run(
        [sys.executable, "-m", "bridge.cli", "demo", "--can", vcan0, "--scenario", "short"],
        cwd=tmp_path, capture_output=True, text=True, timeout=900,
    )
    text = demo.stdout + demo.stderr
    assert demo.returncode == 0, text[-4000:]
    assert "socketcan:vcan0" in text
    assert "Traceback" not in text and not re.search(r"^\[\w+\] E ", text, re.M), text[-4000:]
    summary = json.loads((tmp_path / "caws-demo" / "summary.json").read_text())
    assert summary, summary
    log = (tmp_path / "caws-demo" / "candump.log").read_text().splitlines()
    assert any(" vcan0 100#" in line for line in log)
