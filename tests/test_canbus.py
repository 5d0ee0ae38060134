"""open_bus / parse_bus_spec / socketcan_available, and ``caws dump`` end to end.

python-can's configuration sources (``can.rc``, ``CAN_*`` variables, ``~/.canrc``...) are isolated
per test (``clean_can_config``) so the host's own files cannot change the outcome.
"""

from __future__ import annotations

import io
import os
import select
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import can
import cantools
import pytest
from can.interfaces.virtual import VirtualBus
from cantools.logreader import Parser

from bridge.can.bus import (
    DEFAULT_SPEC,
    BusSpec,
    BusUnavailableError,
    open_bus,
    parse_bus_spec,
    socketcan_available,
)
from bridge.can.candump import format_candump
from bridge.can.zenoh_bus import ZenohCanBus
from bridge.errors import BusError, ConfigError
from bridge.tools.dump import decode_lines
from tests.helpers.net import free_port

SOCKETCAN_OK, SOCKETCAN_REASON = socketcan_available("vcan0")
needs_no_socketcan = pytest.mark.skipif(
    SOCKETCAN_OK, reason="vcan0 exists on this host: the missing-SocketCAN message cannot be provoked"
)

TEST_DBC = """VERSION ""

NS_ :

BS_:

BU_: TESTER

BO_ 291 TEST_MSG: 2 TESTER
 SG_ SPEED : 0|16@1- (0.01,0) [-300|300] "m/s" Vector__XXX

BO_ 2147483904 EXT_MSG: 1 TESTER
 SG_ FLAG : 0|1@1+ (1,0) [0|1] "" Vector__XXX

"""


@pytest.fixture
def clean_can_config(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Path:
    """No python-can configuration at all; returns the fake home directory."""
    if Path("/etc/can.conf").exists():
        pytest.skip("/etc/can.conf exists on this host and would configure python-can")
    for name in list(os.environ):
        if name.startswith(("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG")):
            monkeypatch.delenv(name)
    home = tmp_path / "home"
    home.mkdir()
    monkeypatch.setenv("HOME", str(home))
    monkeypatch.setattr(can, "rc", {})
    return home


@pytest.fixture
def test_dbc(tmp_path: Path) -> Path:
    path = tmp_path / "test.dbc"
    path.write_text(TEST_DBC)
    return path


# -- parse_bus_spec --------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("spec", "expected"),
    [
        ("socketcan:vcan0", BusSpec("socketcan", "vcan0")),
        ("zenoh:vcan0", BusSpec("zenoh", "vcan0")),
        ("virtual:bus-0.a_b", BusSpec("virtual", "bus-0.a_b")),
        ("  ZENOH:can1 ", BusSpec("zenoh", "can1")),
        ("zenoh", BusSpec("zenoh", "vcan0")),
        ("socketcan", BusSpec("socketcan", "vcan0")),
    ],
)
def test_parse_good_specs(spec: str, expected: BusSpec) -> None:
    assert parse_bus_spec(spec) == expected
    assert str(parse_bus_spec(str(expected))) == str(expected)


@pytest.mark.parametrize(
    ("spec", "hint"),
    [
        ("", "not valid"),
        (":vcan0", "not valid"),
        ("bogus:vcan0", "not valid"),
        ("vcan0", "did you mean socketcan:vcan0"),
        ("pcan:PCAN_USBBUS1", "python-can's own config"),
        ("zenoh:", "channel ''"),
        ("zenoh:a/b", "channel 'a/b'"),
        ("zenoh:**", "channel '\\*\\*'"),
        ("virtual:two words", "channel 'two words'"),
        ("socketcan:averyveryverylongname", "at most 15"),
    ],
)
def test_parse_bad_specs_name_the_spec_and_the_accepted_forms(spec: str, hint: str) -> None:
    with pytest.raises(ConfigError, match=hint) as info:
        parse_bus_spec(spec)
    text = str(info.value)
    assert repr(spec) in text
    if "at most" not in text:
        assert "socketcan:<ifname>" in text and "zenoh:<channel>" in text and "virtual:<channel>" in text


def test_parse_rejects_non_strings() -> None:
    with pytest.raises(ConfigError, match="not a string"):
        parse_bus_spec(123)  # type: ignore[arg-type]


def test_udp_multicast_is_refused_everywhere(clean_can_config: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(ConfigError, match="multicast group on the LAN"):
        parse_bus_spec("udp_multicast:239.74.163.2")
    with pytest.raises(ConfigError, match="multicast group on the LAN"):
        open_bus("udp_multicast")
    monkeypatch.setenv("CAN_INTERFACE", "udp_multicast")
    with pytest.raises(ConfigError, match="multicast group on the LAN"):
        open_bus()


# -- open_bus --------------------------------------------------------------------------------


def test_virtual_bus_in_process() -> None:
    name = f"v{uuid.uuid4().hex[:8]}"
    with open_bus(f"virtual:{name}") as a, open_bus(f"virtual:{name}") as b:
        assert isinstance(a, VirtualBus)
        a.send(can.Message(arbitration_id=0x42, is_extended_id=False, data=b"\x01"))
        got = b.recv(timeout=2)
        assert got is not None and got.arbitration_id == 0x42 and bytes(got.data) == b"\x01"
        assert a.recv(timeout=0) is None  # python-can semantics: no echo to the sender


def test_zenoh_bus_via_open_bus(router_port: int) -> None:
    name = f"z{uuid.uuid4().hex[:8]}"
    with open_bus(f"zenoh:{name}") as a, open_bus(f"zenoh:{name}", receive_own_messages=True) as b:
        assert isinstance(a, ZenohCanBus) and isinstance(b, ZenohCanBus)
        assert b.receive_own_messages and a.channel == name
        assert a.wait_for_peers(10)
        a.send(can.Message(arbitration_id=0x43, is_extended_id=False))
        got = b.recv(timeout=10)
        assert got is not None and got.arbitration_id == 0x43


def test_zenoh_without_router_is_one_clear_config_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CAWS_ZENOH_PORT", str(free_port()))
    monkeypatch.delenv("ZENOH_CONFIG", raising=False)
    with pytest.raises(ConfigError, match="cannot reach the zenoh router") as info:
        open_bus("zenoh:vcan0")
    assert "\n" not in str(info.value)


def test_socketcan_available_gives_a_reason() -> None:
    ok, reason = socketcan_available("vcan0")
    assert isinstance(ok, bool) and reason
    ok_missing, reason_missing = socketcan_available("nosuchcan9")
    assert not ok_missing and reason_missing


@needs_no_socketcan
def test_missing_socketcan_is_one_clear_message() -> None:
    with pytest.raises(BusError) as info:
        open_bus("socketcan:vcan0")
    text = str(info.value)
    assert isinstance(info.value, BusUnavailableError) and isinstance(info.value, ConfigError)
    assert "\n" not in text
    assert SOCKETCAN_REASON in text
    assert "sudo modprobe vcan; sudo ip link add dev vcan0 type vcan; sudo ip link set up vcan0" in text
    assert "--can zenoh:vcan0" in text


@needs_no_socketcan
def test_missing_socketcan_reason_names_errno_97_when_af_can_is_absent() -> None:
    import errno
    import socket

    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError as exc:
        if exc.errno != errno.EAFNOSUPPORT:
            pytest.skip(f"AF_CAN fails differently here: {exc}")
    else:
        pytest.skip("AF_CAN works here (only vcan0 is missing)")
    assert "errno 97" in SOCKETCAN_REASON


@needs_no_socketcan
def test_default_without_config_is_socketcan_vcan0(clean_can_config: Path) -> None:
    assert DEFAULT_SPEC == "socketcan:vcan0"
    with pytest.raises(BusUnavailableError, match="socketcan:vcan0"):
        open_bus()


def _assert_virtual_roundtrip(bus: can.BusABC, name: str) -> None:
    assert isinstance(bus, VirtualBus) and bus.channel_id == name
    with open_bus(f"virtual:{name}") as other:
        other.send(can.Message(arbitration_id=0x77, is_extended_id=False))
        got = bus.recv(timeout=2)
        assert got is not None and got.arbitration_id == 0x77


def test_env_config_interface_and_channel(clean_can_config: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "envbus")
    with open_bus() as bus:
        _assert_virtual_roundtrip(bus, "envbus")


def test_env_can_config_json(clean_can_config: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CAN_CONFIG", '{"interface": "virtual", "channel": "jsonbus", "bitrate": 500000}')
    with open_bus() as bus:
        _assert_virtual_roundtrip(bus, "jsonbus")


def test_canrc_file_config(clean_can_config: Path) -> None:
    (clean_can_config / ".canrc").write_text("[default]\ninterface = virtual\nchannel = filebus\n")
    with open_bus() as bus:
        _assert_virtual_roundtrip(bus, "filebus")


def test_config_context_section(clean_can_config: Path) -> None:
    (clean_can_config / ".canrc").write_text(
        "[default]\ninterface = virtual\nchannel = dflt\n\n[HS]\ninterface = virtual\nchannel = hsbus\n"
    )
    with open_bus(config_context="HS") as bus:
        _assert_virtual_roundtrip(bus, "hsbus")


def test_can_rc_in_code(clean_can_config: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(can, "rc", {"interface": "virtual", "channel": "rcbus"})
    with open_bus() as bus:
        _assert_virtual_roundtrip(bus, "rcbus")


def test_env_config_zenoh(clean_can_config: Path, router_port: int, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CAN_INTERFACE", "zenoh")
    monkeypatch.setenv("CAN_CHANNEL", "cfgz")
    with open_bus() as bus:
        assert isinstance(bus, ZenohCanBus) and bus.channel == "cfgz"


def test_env_config_unknown_interface(clean_can_config: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CAN_INTERFACE", "nosuchiface")
    with pytest.raises(ConfigError, match="nosuchiface"):
        open_bus()


def test_explicit_spec_ignores_python_can_config(clean_can_config: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CAN_INTERFACE", "socketcan")
    monkeypatch.setenv("CAN_CHANNEL", "can7")
    name = f"v{uuid.uuid4().hex[:8]}"
    with open_bus(f"virtual:{name}") as bus:
        assert isinstance(bus, VirtualBus) and bus.channel_id == name


# -- candump lines ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("msg", "line"),
    [
        (can.Message(timestamp=1700000000.123456, arbitration_id=0x123, is_extended_id=False,
                     data=b"\xde\xad\xbe\xef"), "(1700000000.123456) vcan0 123#DEADBEEF"),
        (can.Message(timestamp=1.5, arbitration_id=0x1ABCDEF, is_extended_id=True, data=b"\x01"),
         "(1.500000) vcan0 01ABCDEF#01"),
        (can.Message(timestamp=2.0, arbitration_id=0x7, is_extended_id=False, data=b""),
         "(2.000000) vcan0 007#"),
        (can.Message(timestamp=3.0, arbitration_id=0x321, is_extended_id=False, is_remote_frame=True, dlc=4),
         "(3.000000) vcan0 321#R4"),
        (can.Message(timestamp=4.0, arbitration_id=0x456, is_extended_id=False, is_fd=True,
                     bitrate_switch=True, data=bytes(range(12))),
         "(4.000000) vcan0 456##1000102030405060708090A0B"),
        (can.Message(timestamp=5.0, is_error_frame=True, data=bytes(8)),
         "(5.000000) vcan0 20000080#0000000000000000"),
    ],
    ids=["std", "ext", "empty", "remote", "fd", "error"],
)
def test_format_candump(msg: can.Message, line: str, tmp_path: Path) -> None:
    assert format_candump(msg, "vcan0") == line
    # python-can's candump -L reader (what can.player uses) reads it back to the same frame.
    log = tmp_path / "one.log"
    log.write_text(line + "\n")
    (back,) = list(can.io.canutils.CanutilsLogReader(str(log)))
    assert back.timestamp == pytest.approx(msg.timestamp)
    if msg.is_error_frame:
        assert back.is_error_frame
        return
    for attr in ("arbitration_id", "is_extended_id", "is_remote_frame", "is_fd", "bitrate_switch", "dlc"):
        assert getattr(back, attr) == getattr(msg, attr), attr
    assert bytes(back.data) == bytes(msg.data)


def test_cantools_parses_the_lines() -> None:
    lines = [
        format_candump(can.Message(timestamp=10.0, arbitration_id=0x123, is_extended_id=False, data=b"\x01\x02"),
                       "vcan0"),
        format_candump(can.Message(timestamp=11.0, arbitration_id=0x1ABCDEF, data=b"\xff"), "vcan0"),
    ]
    frames = [f for _, f in Parser(io.StringIO("\n".join(lines) + "\n")).iterlines(keep_unknowns=True)]
    assert [(f.frame_id, f.data, f.is_extended_frame) for f in frames] == [
        (0x123, b"\x01\x02", False), (0x1ABCDEF, b"\xff", True),
    ]


def test_decode_lines(test_dbc: Path) -> None:
    db = cantools.database.load_file(str(test_dbc), strict=True)
    data = db.get_message_by_name("TEST_MSG").encode({"SPEED": 1.23})
    lines = decode_lines(db, can.Message(arbitration_id=0x123, is_extended_id=False, data=data))
    assert lines == ["    TEST_MSG:", "        SPEED: 1.23 m/s"]
    assert decode_lines(db, can.Message(arbitration_id=0x555, is_extended_id=False, data=b"")) == []
    bad = decode_lines(db, can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\x01"))
    assert len(bad) == 1 and "cannot decode" in bad[0]


# -- caws dump as a process ------------------------------------------------------------------


class Dump:
    """``python -m bridge.cli dump ...`` as a child process; always reaped."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen[bytes]] = []

    def start(self, *args: str) -> subprocess.Popen[bytes]:
        proc = subprocess.Popen(
            [sys.executable, "-m", "bridge.cli", "dump", *args],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=dict(os.environ),
        )
        self.procs.append(proc)
        return proc

    def run(self, *args: str, timeout: float = 60) -> tuple[int, str, str]:
        proc = self.start(*args)
        out, err = proc.communicate(timeout=timeout)
        return proc.returncode, out.decode(), err.decode()

    def close(self) -> None:
        for proc in self.procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=10)
            for stream in (proc.stdout, proc.stderr):
                if stream is not None:
                    stream.close()


@pytest.fixture
def dump() -> Iterator[Dump]:
    d = Dump()
    try:
        yield d
    finally:
        d.close()


def _wait_subscribed(bus: ZenohCanBus, proc: subprocess.Popen[bytes]) -> None:
    deadline = time.monotonic() + 30
    while not bus.has_peers():
        assert proc.poll() is None, f"caws dump exited early: {proc.communicate()}"
        assert time.monotonic() < deadline, "caws dump never subscribed"
        time.sleep(0.01)


@pytest.mark.integration
def test_caws_dump_end_to_end(router_port: int, dump: Dump, tmp_path: Path, test_dbc: Path) -> None:
    name = f"d{uuid.uuid4().hex[:8]}"
    log_file = tmp_path / "dump.log"
    proc = dump.start("--can", f"zenoh:{name}", "-n", "5", "--timeout", "60", "--log", str(log_file))
    frames = [
        can.Message(arbitration_id=0x123, is_extended_id=False, data=(123).to_bytes(2, "little", signed=True)),
        can.Message(arbitration_id=0x100, is_extended_id=True, data=b"\x01"),
        can.Message(arbitration_id=0x7FF, is_extended_id=False, data=b""),
        can.Message(arbitration_id=0x001, is_extended_id=False, data=bytes(range(8))),
        can.Message(arbitration_id=0x123, is_extended_id=False, data=(-250).to_bytes(2, "little", signed=True)),
    ]
    with ZenohCanBus(name) as bus:
        _wait_subscribed(bus, proc)
        for msg in frames:
            bus.send(msg)
        out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err.decode()
    lines = out.decode().splitlines()
    assert len(lines) == 5, lines
    parsed = [f for _, f in Parser(io.StringIO(out.decode())).iterlines(keep_unknowns=True)]
    assert all(f is not None for f in parsed), lines
    assert [(f.frame_id, f.data, f.is_extended_frame) for f in parsed] == [
        (m.arbitration_id, bytes(m.data), m.is_extended_id) for m in frames
    ]
    assert all(f" {name} " in ln for ln in lines)
    # The --log file has the same lines, and python-can's reader (can.player's) accepts it.
    assert log_file.read_text().splitlines() == lines
    replay = list(can.io.canutils.CanutilsLogReader(str(log_file)))
    assert [(m.arbitration_id, bytes(m.data)) for m in replay] == [(m.arbitration_id, bytes(m.data)) for m in frames]
    # `python -m cantools decode` reads the output and decodes the DBC's frames.
    dec = subprocess.run(
        [sys.executable, "-m", "cantools", "decode", "--single-line", str(test_dbc)],
        input=out.decode(), capture_output=True, text=True, timeout=60, check=True,
    )
    assert "TEST_MSG(SPEED: 1.23 m/s)" in dec.stdout and "TEST_MSG(SPEED: -2.5 m/s)" in dec.stdout


@pytest.mark.integration
def test_caws_dump_decode(router_port: int, dump: Dump, test_dbc: Path) -> None:
    name = f"d{uuid.uuid4().hex[:8]}"
    proc = dump.start("--can", f"zenoh:{name}", "-n", "2", "--timeout", "60", "--decode", "--dbc", str(test_dbc))
    db = cantools.database.load_file(str(test_dbc))
    with ZenohCanBus(name) as bus:
        _wait_subscribed(bus, proc)
        bus.send(can.Message(arbitration_id=0x123, is_extended_id=False,
                             data=db.get_message_by_name("TEST_MSG").encode({"SPEED": 4.5})))
        bus.send(can.Message(arbitration_id=0x555, is_extended_id=False, data=b"\x00"))
        out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err.decode()
    lines = out.decode().splitlines()
    assert lines[0].endswith(f" {name} 123#C201")
    assert lines[1:3] == ["    TEST_MSG:", "        SPEED: 4.5 m/s"]
    assert lines[3].endswith(f" {name} 555#00") and len(lines) == 4


def test_caws_dump_default_dbc_loads_when_shipped(dump: Dump, router_port: int) -> None:
    from dbc import DBC_PATH

    if not DBC_PATH.is_file():
        pytest.skip(f"{DBC_PATH} is not there yet")
    rc, out, err = dump.run("--can", "zenoh:vcan0", "--decode", "--timeout", "0.3")
    assert rc == 0, err
    assert out == ""


def _one_error_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("caws dump: error: ")
    return lines[0]


def test_caws_dump_bad_spec_exits_2(dump: Dump) -> None:
    rc, out, err = dump.run("--can", "bogus:vcan0")
    assert rc == 2 and out == ""
    line = _one_error_line(err)
    assert "'bogus:vcan0'" in line and "zenoh:<channel>" in line


@needs_no_socketcan
def test_caws_dump_without_socketcan_exits_2(dump: Dump) -> None:
    rc, out, err = dump.run("--can", "socketcan:vcan0")
    assert rc == 2 and out == ""
    line = _one_error_line(err)
    assert "sudo modprobe vcan" in line and "--can zenoh:vcan0" in line


def test_caws_dump_without_router_exits_2(dump: Dump, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CAWS_ZENOH_PORT", str(free_port()))
    monkeypatch.delenv("ZENOH_CONFIG", raising=False)
    rc, _, err = dump.run("--can", "zenoh:vcan0")
    assert rc == 2
    assert "cannot reach the zenoh router" in _one_error_line(err)


def test_caws_dump_bad_arguments_exit_2(dump: Dump, tmp_path: Path) -> None:
    rc, _, err = dump.run("--can", "virtual:x", "-n", "0")
    assert rc == 2 and "--count" in _one_error_line(err)
    rc, _, err = dump.run("--can", "virtual:x", "--decode", "--dbc", str(tmp_path / "missing.dbc"))
    assert rc == 2 and "DBC file not found" in _one_error_line(err)


def test_caws_dump_timeout(dump: Dump) -> None:
    t0 = time.monotonic()
    rc, out, err = dump.run("--can", "virtual:quiet", "--timeout", "0.5")
    assert rc == 0 and out == "" and err == ""
    assert 0.4 < time.monotonic() - t0 < 30
    rc, out, err = dump.run("--can", "virtual:quiet", "-n", "3", "--timeout", "0.3")
    assert rc == 1 and "0 of 3 frames" in err


@pytest.mark.integration
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_caws_dump_stops_cleanly_on_signals(router_port: int, dump: Dump, sig: signal.Signals) -> None:
    name = f"d{uuid.uuid4().hex[:8]}"
    proc = dump.start("--can", f"zenoh:{name}")
    with ZenohCanBus(name) as bus:
        _wait_subscribed(bus, proc)
        bus.send(can.Message(arbitration_id=0x1, is_extended_id=False))
        assert proc.stdout is not None
        ready, _, _ = select.select([proc.stdout], [], [], 30)
        assert ready, "the frame never showed up"
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=30)
    assert proc.returncode == 130
    assert "Traceback" not in err.decode()
    assert out.decode().splitlines()[0].endswith(f" {name} 001#")


def test_caws_console_script_lists_dump() -> None:
    script = Path(sys.executable).with_name("caws")
    if not script.exists():
        pytest.skip("the caws console script is not installed in this environment")
    res = subprocess.run([str(script), "dump", "--help"], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0 and "--can SPEC" in res.stdout and "--decode" in res.stdout
