"""Zenoh stays on loopback: the configs of bridge.net.session, and the sockets a live session opens.

DESIGN §4: client mode to the stack's router on tcp/127.0.0.1:<port>, multicast scouting off;
``ZENOH_CONFIG`` overrides the defaults. The live check reads the kernel's socket tables
(/proc/self/net/{tcp,tcp6,udp,udp6}) for the sockets this process owns (/proc/self/fd) while a
router, a client session and a zenoh CAN bus are open, and requires every one of them to be bound
and connected to 127.0.0.1 only: no wildcard address, no IPv6 "::", no multicast group.
"""

from __future__ import annotations

import ipaddress
import os
import re
import socket
import struct
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import pytest

from bridge.can.zenoh_bus import ZenohCanBus
from bridge.errors import ConfigError
from bridge.net.session import client_config, effective_config, open_session, router_config

LOOPBACK = "127.0.0.1"


def _endpoints(section: dict[str, Any]) -> list[str]:
    """Endpoints of a connect/listen section: a list, or a dict per mode (router/peer/client)."""
    eps = section.get("endpoints") or []
    if isinstance(eps, dict):
        return [e for per_mode in eps.values() for e in (per_mode or [])]
    return list(eps)


def _host(endpoint: str) -> str:
    """``tcp/127.0.0.1:7447#meta`` -> ``127.0.0.1``; ``tcp/[::1]:7447`` -> ``::1``."""
    locator = endpoint.split("#", 1)[0].split("?", 1)[0]
    _proto, _, address = locator.partition("/")
    host = address.rsplit(":", 1)[0]
    return host.strip("[]")


def _assert_loopback_only(cfg: dict[str, Any]) -> None:
    assert cfg["scouting"]["multicast"]["enabled"] is False
    for section in ("connect", "listen"):
        for ep in _endpoints(cfg[section]):
            assert _host(ep) == LOOPBACK, f"{section} endpoint {ep} is not on {LOOPBACK}"


@pytest.fixture(autouse=True)
def _no_user_zenoh_config(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("ZENOH_CONFIG", raising=False)


def test_client_config_is_loopback_client_without_multicast() -> None:
    cfg = effective_config(client_config(7447))
    assert cfg["mode"] == "client"
    assert _endpoints(cfg["connect"]) == ["tcp/127.0.0.1:7447"]
    assert _endpoints(cfg["listen"]) == []  # a client listens nowhere (default would be tcp/[::]:0)
    assert cfg["scouting"]["gossip"]["enabled"] is False
    _assert_loopback_only(cfg)


def test_router_config_listens_on_loopback_only() -> None:
    cfg = effective_config(router_config(17447))
    assert cfg["mode"] == "router"
    assert _endpoints(cfg["listen"]) == ["tcp/127.0.0.1:17447"]
    assert _endpoints(cfg["connect"]) == []
    _assert_loopback_only(cfg)


def test_port_comes_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CAWS_ZENOH_PORT", "23456")
    assert _endpoints(effective_config(client_config())["connect"]) == ["tcp/127.0.0.1:23456"]
    assert _endpoints(effective_config(router_config())["listen"]) == ["tcp/127.0.0.1:23456"]
    monkeypatch.setenv("CAWS_ZENOH_PORT", "not-a-port")
    with pytest.raises(ConfigError, match="CAWS_ZENOH_PORT"):
        client_config()


def test_zenoh_config_file_overrides_the_defaults(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "zenoh.json5"
    path.write_text(
        """{
          // a user's multi-host deployment file (kept on loopback here)
          mode: "peer",
          connect: { endpoints: ["tcp/127.0.0.1:9"] },
          listen: { endpoints: ["tcp/127.0.0.1:0"] },
          scouting: { multicast: { enabled: false } },
        }"""
    )
    monkeypatch.setenv("ZENOH_CONFIG", str(path))
    client = effective_config(client_config(7447))
    assert client["mode"] == "peer"  # the file wins over the stack's client default
    assert _endpoints(client["connect"]) == ["tcp/127.0.0.1:9"]
    assert _endpoints(client["listen"]) == ["tcp/127.0.0.1:0"]
    router = effective_config(router_config(7447))
    assert router["mode"] == "router"  # hosting a router still means router mode
    assert _endpoints(router["connect"]) == ["tcp/127.0.0.1:9"]
    _assert_loopback_only(client)


def test_bad_zenoh_config_file_is_a_config_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ZENOH_CONFIG", str(tmp_path / "missing.json5"))
    with pytest.raises(ConfigError, match="ZENOH_CONFIG"):
        client_config()
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    monkeypatch.setenv("ZENOH_CONFIG", str(bad))
    with pytest.raises(ConfigError, match="cannot load zenoh config"):
        router_config()


# -- live sockets ----------------------------------------------------------------------------

_TCP_STATES = {"01": "ESTABLISHED", "0A": "LISTEN", "06": "TIME_WAIT", "07": "CLOSE", "08": "CLOSE_WAIT"}


@dataclass(frozen=True)
class InetSocket:
    table: str
    local: tuple[str, int]
    remote: tuple[str, int]
    state: str

    def __str__(self) -> str:
        return f"{self.table} {self.local[0]}:{self.local[1]} -> {self.remote[0]}:{self.remote[1]} [{self.state}]"


def _addr(hex_addr: str) -> tuple[str, int]:
    """Decode /proc/net's ``0100007F:1D27`` (IPv4) or 32-hex-digit IPv6 address and port."""
    host_hex, port_hex = hex_addr.split(":")
    raw = bytes.fromhex(host_hex)
    if len(raw) == 4:
        host = socket.inet_ntop(socket.AF_INET, raw[::-1])
    else:  # four 32-bit words, each in host (little-endian) byte order
        words = struct.unpack("<4I", raw)
        host = socket.inet_ntop(socket.AF_INET6, struct.pack(">4I", *words))
    return host, int(port_hex, 16)


def own_inet_sockets() -> list[InetSocket]:
    """Every TCP/UDP socket (v4 and v6) that this process holds open."""
    inodes = set()
    for fd in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        m = re.fullmatch(r"socket:\[(\d+)\]", target)
        if m:
            inodes.add(m.group(1))
    found = []
    for table in ("tcp", "tcp6", "udp", "udp6"):
        path = Path(f"/proc/self/net/{table}")
        if not path.exists():
            continue
        for line in path.read_text().splitlines()[1:]:
            f = line.split()
            if len(f) > 9 and f[9] in inodes:
                found.append(InetSocket(table, _addr(f[1]), _addr(f[2]), _TCP_STATES.get(f[3], f[3])))
    return found


def _is_loopback_v4(host: str) -> bool:
    return host == LOOPBACK or host == "::ffff:127.0.0.1"


def test_proc_parser_sees_a_known_socket() -> None:
    """Guard against a vacuous live check: the parser must find a socket we just made."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((LOOPBACK, 0))
        s.listen()
        port = s.getsockname()[1]
        mine = [x for x in own_inet_sockets() if x.local == (LOOPBACK, port)]
        assert len(mine) == 1 and mine[0].state == "LISTEN" and mine[0].table == "tcp"


@pytest.mark.integration
def test_live_sessions_use_loopback_sockets_only(router_port: int) -> None:
    with open_session() as session, ZenohCanBus(f"cfg{router_port}") as a, ZenohCanBus(f"cfg{router_port}") as b:
        # Exercise the data path so every lazily opened socket exists.
        assert a.wait_for_peers(10)
        a.send(can.Message(arbitration_id=0x1, is_extended_id=False))
        assert b.recv(timeout=10) is not None
        session.put("caws/robot0/test/ping", b"x")
        time.sleep(0.1)
        sockets = own_inet_sockets()

    assert sockets, "no inet sockets found: the check would be vacuous"
    listening = [s for s in sockets if s.state == "LISTEN"]
    assert [s.local for s in listening] == [(LOOPBACK, router_port)], [str(s) for s in sockets]
    # three client sessions (session, a, b), each seen from both ends of its TCP connection
    to_router = [s for s in sockets if s.state == "ESTABLISHED" and s.remote == (LOOPBACK, router_port)]
    assert len(to_router) >= 3, [str(s) for s in sockets]

    for s in sockets:
        local_host, _ = s.local
        remote_host, remote_port = s.remote
        assert _is_loopback_v4(local_host), f"bound beyond loopback: {s}"
        unconnected = remote_port == 0 and ipaddress.ip_address(remote_host).is_unspecified
        assert unconnected or _is_loopback_v4(remote_host), f"connected beyond loopback: {s}"
        if unconnected:
            assert s.state in ("LISTEN", "CLOSE"), f"unexpected unconnected socket: {s}"
        assert not ipaddress.ip_address(local_host).is_multicast, f"multicast socket: {s}"
        assert s.table in ("tcp", "udp") or local_host == "::ffff:127.0.0.1", f"IPv6 socket: {s}"
    assert not [s for s in sockets if s.table.startswith("udp")], "zenoh opened a UDP socket (scouting?)"


# -- a ZENOH_CONFIG file is merged over the hardened defaults (issue 10, item 11) -------------

MINIMAL_CLIENT = '{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:%d"] } }'


def test_minimal_zenoh_config_keeps_the_loopback_hardening(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "minimal.json5"
    path.write_text(MINIMAL_CLIENT % 7447)
    monkeypatch.setenv("ZENOH_CONFIG", str(path))
    monkeypatch.delenv("CAWS_ZENOH_OPEN", raising=False)
    router = effective_config(router_config(7447))
    assert router["mode"] == "router"
    assert _endpoints(router["listen"]) == ["tcp/127.0.0.1:7447"]  # not zenoh's tcp/[::]:7447
    assert _endpoints(router["connect"]) == []  # the router does not dial itself
    assert router["scouting"]["gossip"]["enabled"] is False
    _assert_loopback_only(router)
    client = effective_config(client_config(7447))
    assert client["mode"] == "client" and _endpoints(client["listen"]) == []
    _assert_loopback_only(client)


@pytest.mark.parametrize(
    "text",
    [
        '{ listen: { endpoints: ["tcp/0.0.0.0:7447"] } }',
        '{ listen: { endpoints: { router: ["tcp/192.168.1.5:7447"] } } }',
        "{ scouting: { multicast: { enabled: true } } }",
    ],
)
def test_opening_up_needs_the_explicit_opt_out(
    text: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "open.json5"
    path.write_text(text)
    monkeypatch.setenv("ZENOH_CONFIG", str(path))
    monkeypatch.delenv("CAWS_ZENOH_OPEN", raising=False)
    with pytest.raises(ConfigError, match="CAWS_ZENOH_OPEN=1") as info:
        router_config(7447)
    assert str(path) in str(info.value) and "\n" not in str(info.value)
    monkeypatch.setenv("CAWS_ZENOH_OPEN", "1")
    cfg = effective_config(router_config(7447))
    opened = cfg["scouting"]["multicast"]["enabled"] is True or any(
        _host(e) != LOOPBACK for e in _endpoints(cfg["listen"])
    )
    assert opened  # with the opt-out the file's choice is applied


def test_restating_zenohs_default_listener_keeps_loopback(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # equal to zenoh's default, so indistinguishable from unset: the safe, hardened value stays
    path = tmp_path / "default.json5"
    path.write_text('{ listen: { endpoints: { router: ["tcp/[::]:7447"] } } }')
    monkeypatch.setenv("ZENOH_CONFIG", str(path))
    monkeypatch.delenv("CAWS_ZENOH_OPEN", raising=False)
    assert _endpoints(effective_config(router_config(7447))["listen"]) == ["tcp/127.0.0.1:7447"]


def test_user_keys_beyond_the_hardening_are_applied(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "tuned.json5"
    path.write_text('{ queries_default_timeout: 1234, adminspace: { enabled: true } }')
    monkeypatch.setenv("ZENOH_CONFIG", str(path))
    cfg = effective_config(client_config(7447))
    assert cfg["queries_default_timeout"] == 1234 and cfg["adminspace"]["enabled"] is True
    assert _endpoints(cfg["connect"]) == ["tcp/127.0.0.1:7447"]
    _assert_loopback_only(cfg)


def test_proc_listener_parser() -> None:
    from bridge.net.session import parse_proc_listeners

    table = (
        "  sl  local_address rem_address   st tx_queue rx_queue tr tm->when retrnsmt   uid  timeout inode\n"
        "   0: 0100007F:1D17 00000000:0000 0A 00000000:00000000 00:00000000 00000000     0        0 111\n"
        "   1: 00000000:1D17 00000000:0000 0A 00000000:00000000 00:00000000 00000000     0        0 222\n"
        "   2: 0100007F:1D18 0100007F:9C40 01 00000000:00000000 00:00000000 00000000     0        0 111\n"
    )
    assert parse_proc_listeners(table, {"111"}) == ["tcp/127.0.0.1:7447"]
    assert parse_proc_listeners(table, {"111", "222"}) == ["tcp/127.0.0.1:7447", "tcp/0.0.0.0:7447"]


@pytest.mark.integration
def test_router_with_a_minimal_zenoh_config_binds_loopback_only(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from bridge.net.session import bound_tcp_listeners, host_router
    from bridge.pytest_plugin import free_loopback_port

    port = free_loopback_port()
    path = tmp_path / "minimal.json5"
    path.write_text(MINIMAL_CLIENT % port)
    monkeypatch.setenv("ZENOH_CONFIG", str(path))
    with host_router(port), open_session(port) as session:
        session.put("caws/robot0/test/ping", b"x")
        assert bound_tcp_listeners() == [f"tcp/127.0.0.1:{port}"]
        sockets = own_inet_sockets()
    assert not [s for s in sockets if s.table.startswith("udp")], "multicast scouting came back"
    assert [s.local for s in sockets if s.state == "LISTEN"] == [(LOOPBACK, port)]


def test_no_router_error_names_the_fix_without_rust_paths() -> None:
    from bridge.errors import ConfigError
    from bridge.net.session import open_session
    from bridge.pytest_plugin import free_loopback_port

    with pytest.raises(ConfigError) as info:
        open_session(free_loopback_port())
    text = str(info.value)
    assert "caws launch" in text and ".rs:" not in text and "caws router" not in text, text


# -- across hosts (issue 14): router options, TLS, role ACL, denial lines (pure; the netns tests run it live) --


def test_router_options_add_links_and_keep_the_loopback_listener() -> None:
    from bridge.net.session import RouterOptions

    opts = RouterOptions(listen=["tcp/10.9.0.1:7448"], connect=["tcp/10.9.0.2:7448"])
    cfg = effective_config(router_config(17447, opts))
    assert _endpoints(cfg["listen"]) == ["tcp/127.0.0.1:17447", "tcp/10.9.0.1:7448"]
    assert _endpoints(cfg["connect"]) == ["tcp/10.9.0.2:7448"]
    assert cfg["scouting"]["multicast"]["enabled"] is False


def test_tls_identity_makes_every_link_mutual_tls(tmp_path: Path) -> None:
    from bridge.net.session import Identity, RouterOptions

    for name in ("ca.crt", "hosts/a.crt", "hosts/a.key"):
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text("x")
    ident = Identity.from_dir(tmp_path, "hosts", "a")
    cfg = effective_config(router_config(17447, RouterOptions(listen=["tls/10.9.0.1:7448"], identity=ident)))
    assert _endpoints(cfg["listen"]) == ["tls/127.0.0.1:17447", "tls/10.9.0.1:7448"]
    tls = cfg["transport"]["link"]["tls"]
    assert tls["enable_mtls"] is True and tls["root_ca_certificate"] == str(tmp_path / "ca.crt")
    assert tls["connect_certificate"] == tls["listen_certificate"] == str(tmp_path / "hosts/a.crt")
    with pytest.raises(ConfigError, match="must be tls/"):
        RouterOptions(connect=["tcp/10.9.0.2:7448"], identity=ident)
    with pytest.raises(ConfigError, match="not found"):
        Identity.from_dir(tmp_path, "roles", "follower")


@pytest.mark.parametrize("bad", ["10.0.0.1:7448", "udp/10.0.0.1:7448", "tls/10.0.0.1", "tls/10.0.0.1:99999"])
def test_bad_remote_endpoint_is_one_line(bad: str) -> None:
    from bridge.net.session import RouterOptions

    with pytest.raises(ConfigError, match="give tls/HOST:PORT"):
        RouterOptions(listen=[bad])


def test_client_with_a_role_uses_tls_on_loopback(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    for name in ("ca.crt", "roles/vcu.crt", "roles/vcu.key"):
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text("x")
    monkeypatch.setenv("CAWS_TLS_DIR", str(tmp_path))
    monkeypatch.delenv("CAWS_TLS_ROLE", raising=False)
    with pytest.raises(ConfigError, match="CAWS_TLS_ROLE"):
        client_config(7447)
    monkeypatch.setenv("CAWS_TLS_ROLE", "vcu")
    cfg = effective_config(client_config(7447))
    assert _endpoints(cfg["connect"]) == ["tls/127.0.0.1:7447"]
    assert cfg["transport"]["link"]["tls"]["connect_private_key"] == str(tmp_path / "roles/vcu.key")


def test_acl_denies_twists_clears_and_can_writes_to_the_wrong_roles() -> None:
    from bridge.net.acl import acl_config

    acl = acl_config(["follower", "planner", "vcu", "sim", "operator"], ["host-a", "host-b"], ["host-a"])
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    subjects = {s["id"]: set(s["cert_common_names"]) for s in acl["subjects"]}
    rules = {p["subjects"][0]: p["rules"] for p in acl["policies"]}
    assert subjects["not-twist-writers"] == {"planner", "vcu", "sim", "operator"}
    assert subjects["not-estop-clearers"] == {"follower", "planner", "vcu", "sim"}
    assert subjects["not-can-writers"] == {"follower", "planner", "operator", "host-b"}
    assert rules["not-twist-writers"] == ["twist"] and rules["not-can-writers"] == ["can"]
    assert subjects["authenticated"] == {"follower", "planner", "vcu", "sim", "operator", "host-a", "host-b"}


def test_denial_lines_are_parsed_and_others_ignored() -> None:
    from bridge.net.acl import DenialCounts, parse_denial

    line = ("\x1b[2m2026\x1b[0m \x1b[35mTRACE\x1b[0m rx-1 zenoh::net::routing::interceptor::access_control: 3866 on "
            "Interface(lo)+CertCommonName(planner)+Transport(Tls)+3866 is unauthorized to Put (ingress) on "
            "caws/r1/cmd/body_twist")
    d = parse_denial(line)
    assert d is not None and (d.subject, d.message, d.flow, d.key) == ("planner", "put", "ingress",
                                                                       "caws/r1/cmd/body_twist")
    assert parse_denial(line.replace("is unauthorized", "is authorized")) is None
    counts = DenialCounts()
    for _ in range(3):
        counts.add(d)
    counts.add(d._replace(key="caws/r2/cmd/body_twist"))
    assert counts.snapshot("r1") == {"denied": 3, "by": {"planner put caws/r1/cmd/body_twist": 3}}


def test_certs_host_spec_is_checked() -> None:
    from bridge.tools.certs import parse_host

    h = parse_host("vehicle=10.0.0.1,10.0.0.9:vehicle")
    assert (h.name, h.addresses, h.vehicle, h.cn) == ("vehicle", ("10.0.0.1", "10.0.0.9"), True, "host-vehicle")
    for bad in ("Vehicle=10.0.0.1", "vehicle", "vehicle=10.0.0.300", "vehicle=10.0.0.1:robot"):
        with pytest.raises(ConfigError, match="--host"):
            parse_host(bad)
