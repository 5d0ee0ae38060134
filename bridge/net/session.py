"""The one place where zenoh sessions are configured.

Every process of the stack is a zenoh *client* of the stack's own router on
``tcp/127.0.0.1:<port>`` (default 7447) with multicast scouting off, so nothing is ever sent
beyond loopback. A standard ``ZENOH_CONFIG`` file, when set, is merged *over* these hardened
defaults: only the keys the file sets (those that differ from zenoh's own defaults) change, so a
minimal file cannot silently bring back zenoh's ``tcp/[::]:7447`` listener or multicast scouting.
A file that explicitly opens the stack up — a listen endpoint off loopback, multicast scouting on
— is refused with one line. ``CAWS_ZENOH_OPEN=1`` is the explicit opt-out: the file then replaces
the defaults as it stands (zenoh's own defaults fill the rest, as for any zenoh program), for
multi-host deployments; TLS and access control are the user's choice then. (A key set to exactly
zenoh's default value cannot be told from an unset one; without the opt-out it keeps the
hardened value, the safe direction.)

Across hosts (README "Across hosts"): the launcher's router can also listen on and connect to
other hosts' routers (:class:`RouterOptions`, ``caws launch --listen/--connect``). With a
certificate directory (``caws certs``, ``--tls DIR``) every link is mutual TLS: the router uses its
host certificate, every local process its *role* certificate (``CAWS_TLS_DIR`` + ``CAWS_TLS_ROLE``,
set by the launcher) on ``tls/127.0.0.1:<port>``, and the router enforces the role rules of
:mod:`bridge.net.acl`. Nothing changes without those options: loopback TCP, scouting off.

Zenoh sessions are not fork-safe: open them only in processes started with ``subprocess`` or the
``spawn`` start method, and always close them (``with open_session() as s:``).
"""

from __future__ import annotations

import json
import logging
import os
import re
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from bridge.errors import ConfigError

log = logging.getLogger(__name__)

DEFAULT_PORT = 7447
#: Environment variable with the router port every process of the stack uses.
PORT_ENV = "CAWS_ZENOH_PORT"
#: Standard zenoh environment variable naming a config file that overrides the defaults.
CONFIG_ENV = "ZENOH_CONFIG"
#: Set to 1 to let a ZENOH_CONFIG file listen beyond loopback or turn multicast scouting on.
OPEN_ENV = "CAWS_ZENOH_OPEN"
#: Certificate directory made by ``caws certs``: when set, a process authenticates with mutual TLS.
TLS_DIR_ENV = "CAWS_TLS_DIR"
#: The role certificate (``$CAWS_TLS_DIR/roles/<role>.crt``) this process presents.
TLS_ROLE_ENV = "CAWS_TLS_ROLE"
LOOPBACK = "127.0.0.1"
_LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")


def resolve_port(port: int | None = None) -> int:
    """Return the router port: the argument, else ``$CAWS_ZENOH_PORT``, else 7447.

    :raises ConfigError: the port is not an integer in 1..65535.
    """
    raw: Any = port if port is not None else os.environ.get(PORT_ENV, DEFAULT_PORT)
    try:
        value = int(raw)
    except (TypeError, ValueError):
        raise ConfigError(f"zenoh port {raw!r} is not an integer; set {PORT_ENV} to e.g. 7447") from None
    if not 1 <= value <= 65535:
        raise ConfigError(f"zenoh port {value} is outside 1..65535; set {PORT_ENV} to e.g. 7447")
    return value


def endpoint(port: int | None = None, *, tls: bool | None = None) -> str:
    """The router endpoint ``tcp/127.0.0.1:<port>`` (``tls/...`` when TLS is on, see :func:`identity_from_env`)."""
    if tls is None:
        tls = bool(os.environ.get(TLS_DIR_ENV))
    return f"{'tls' if tls else 'tcp'}/{LOOPBACK}:{resolve_port(port)}"


@dataclass(frozen=True)
class Identity:
    """A TLS identity: the CA that signs every peer, and this end's certificate and key."""

    ca: str
    cert: str
    key: str

    @classmethod
    def from_dir(cls, pki: str | Path, kind: str, name: str) -> Identity:
        """``kind`` is ``roles`` or ``hosts``; ``name`` the role or host.

        :raises ConfigError: a file is missing (one line naming it and how to make it).
        """
        base = Path(pki)
        ident = cls(str(base / "ca.crt"), str(base / kind / f"{name}.crt"), str(base / kind / f"{name}.key"))
        for f in (ident.ca, ident.cert, ident.key):
            if not Path(f).is_file():
                what = "role" if kind == "roles" else "host"
                raise ConfigError(f"TLS: {f} not found; make it with `caws certs {pki} ...` (is {name!r} a known "
                                  f"{what}?)")
        return ident


def identity_from_env() -> Identity | None:
    """This process's role identity from ``CAWS_TLS_DIR`` / ``CAWS_TLS_ROLE`` (None: plain TCP).

    :raises ConfigError: the directory is set but the role is not, or its files are missing.
    """
    pki = os.environ.get(TLS_DIR_ENV)
    if not pki:
        return None
    role = os.environ.get(TLS_ROLE_ENV)
    if not role:
        raise ConfigError(f"{TLS_DIR_ENV} is set but {TLS_ROLE_ENV} is not; set it to your role, "
                          f"e.g. {TLS_ROLE_ENV}=operator")
    return Identity.from_dir(pki, "roles", role)


def apply_tls(cfg: zenoh.Config, ident: Identity) -> None:
    """Mutual TLS with ``ident`` for both directions (listening and connecting)."""
    for key, value in (("root_ca_certificate", ident.ca), ("enable_mtls", True),
                       ("listen_certificate", ident.cert), ("listen_private_key", ident.key),
                       ("connect_certificate", ident.cert), ("connect_private_key", ident.key),
                       ("verify_name_on_connect", True)):
        _insert(cfg, f"transport/link/tls/{key}", value)


_REMOTE_EP = re.compile(r"^(tcp|tls)/(\[[0-9a-fA-F:]+\]|[A-Za-z0-9.\-]+):(\d{1,5})$")


def check_remote_endpoint(ep: str, what: str) -> str:
    """Validate a ``--listen``/``--connect`` endpoint: ``tcp/HOST:PORT`` or ``tls/HOST:PORT``.

    :raises ConfigError: anything else (one line with the expected form).
    """
    m = _REMOTE_EP.match(ep.strip())
    if not m or not 1 <= int(m.group(3)) <= 65535:
        raise ConfigError(f"{what} {ep!r}: give tls/HOST:PORT (or tcp/HOST:PORT without TLS), e.g. tls/10.0.0.1:7448")
    return ep.strip()


@dataclass(frozen=True)
class RouterOptions:
    """What a router does beyond its loopback listener (all empty: the loopback-only default)."""

    listen: Sequence[str] = ()
    connect: Sequence[str] = ()
    identity: Identity | None = None
    #: zenoh ``access_control`` section (see :func:`bridge.net.acl.acl_config`), or None
    acl: dict[str, Any] | None = None
    #: route zenoh's access-control denials to stderr (TRACE of one module) so they can be counted
    log_denials: bool = False
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for ep in self.listen:
            check_remote_endpoint(ep, "--listen")
        for ep in self.connect:
            check_remote_endpoint(ep, "--connect")
        if self.identity is not None:
            plain = [e for e in (*self.listen, *self.connect) if e.startswith("tcp/")]
            if plain:
                raise ConfigError(f"{', '.join(plain)}: with TLS on, every endpoint must be tls/HOST:PORT")


def _insert(cfg: zenoh.Config, key: str, value: Any) -> None:
    cfg.insert_json5(key, json.dumps(value))


def _loopback_only(cfg: zenoh.Config) -> None:
    # Multicast scouting (224.0.0.224) is zenoh's default; gossip is harmless on loopback but
    # off keeps the topology exactly "everyone talks to the router".
    _insert(cfg, "scouting/multicast/enabled", False)
    _insert(cfg, "scouting/gossip/enabled", False)
    # The admin space and plugins are not needed and would widen the surface.
    _insert(cfg, "adminspace/enabled", False)
    _insert(cfg, "plugins_loading/enabled", False)


def _leaf_diff(user: Any, base: Any, path: str = "") -> list[tuple[str, Any]]:
    """``(path, value)`` of every leaf where ``user`` differs from ``base`` (lists are leaves)."""
    if isinstance(user, dict) and isinstance(base, dict):
        out: list[tuple[str, Any]] = []
        for key, value in user.items():
            out += _leaf_diff(value, base.get(key), f"{path}/{key}" if path else key)
        return out
    if user == base or user is None:
        return []
    return [(path, user)]


def _endpoint_host(ep: str) -> str:
    """``tcp/127.0.0.1:7447#x`` → ``127.0.0.1``; ``tcp/[::1]:1`` → ``::1``; ``unixsock-stream/p`` → ``""``."""
    locator = ep.split("#", 1)[0].split("?", 1)[0]
    proto, _, address = locator.partition("/")
    if proto.startswith("unixsock") or proto == "vsock":
        return ""  # local by construction
    return address.rsplit(":", 1)[0].strip("[]")


def _all_endpoints(value: Any) -> list[str]:
    """Endpoints of a list or of a per-mode dict ``{router: [...], peer: [...]}``."""
    if isinstance(value, dict):
        return [e for v in value.values() for e in (v or []) if isinstance(e, str)]
    return [e for e in (value or []) if isinstance(e, str)]


def _user_settings(path: str) -> list[tuple[str, Any]]:
    """The keys a ``ZENOH_CONFIG`` file sets: its effective config minus zenoh's defaults."""
    try:
        user = zenoh.Config.from_file(path)
    except Exception as exc:  # zenoh raises ZError with the parser's message
        raise ConfigError(f"cannot load zenoh config: {exc}", source=path, field=CONFIG_ENV) from None
    return _leaf_diff(json.loads(str(user)), json.loads(str(zenoh.Config())))


def _check_opening(path: str, settings: list[tuple[str, Any]]) -> None:
    """Refuse settings that leave loopback (the caller handles ``CAWS_ZENOH_OPEN=1``)."""
    for key, value in settings:
        if key == "scouting/multicast/enabled" and value is True:
            raise ConfigError(
                f"it turns multicast scouting on, which announces this host on the LAN; "
                f"remove it or set {OPEN_ENV}=1 to allow it", source=path, field=CONFIG_ENV,
            )
        if key.startswith("listen/endpoints"):
            off = [e for e in _all_endpoints(value) if _endpoint_host(e) not in ("", *_LOOPBACK_HOSTS)]
            if off:
                raise ConfigError(
                    f"it listens beyond loopback ({', '.join(off)}); use tcp/127.0.0.1:<port> or "
                    f"set {OPEN_ENV}=1 to allow it", source=path, field=CONFIG_ENV,
                )


def _merge_env_file(cfg: zenoh.Config, *, router: bool, own_endpoint: str) -> zenoh.Config:
    """Apply the keys of ``$ZENOH_CONFIG`` (if set) over the hardened ``cfg``."""
    path = os.environ.get(CONFIG_ENV)
    if not path:
        return cfg
    if os.environ.get(OPEN_ENV, "") == "1":
        log.warning("zenoh config: %s=%s replaces the loopback defaults (%s=1)", CONFIG_ENV, path, OPEN_ENV)
        try:
            user = zenoh.Config.from_file(path)
        except Exception as exc:
            raise ConfigError(f"cannot load zenoh config: {exc}", source=path, field=CONFIG_ENV) from None
        if router:
            _insert(user, "mode", "router")
        return user
    settings = _user_settings(path)
    _check_opening(path, settings)
    applied = []
    for key, value in settings:
        if router and key == "mode":
            continue  # hosting the router means router mode
        if router and key.startswith("connect/endpoints"):
            # a client file names the stack's router: the router must not dial itself
            value = [e for e in _all_endpoints(value) if e != own_endpoint]
        try:
            _insert(cfg, key, value)
        except Exception as exc:
            raise ConfigError(f"cannot apply {key}={value!r}: {exc}", source=path, field=CONFIG_ENV) from None
        applied.append(key)
    log.info("zenoh config: %s=%s merged over the loopback defaults (%s)", CONFIG_ENV, path,
             ", ".join(applied) or "nothing changed")
    return cfg


def client_config(port: int | None = None) -> zenoh.Config:
    """Config of a stack process: client of the router on ``tcp/127.0.0.1:<port>``.

    :raises ConfigError: a bad port, or a ``ZENOH_CONFIG`` file that cannot be loaded or opens
        the stack beyond loopback without ``CAWS_ZENOH_OPEN=1``.
    """
    ident = identity_from_env()
    cfg = zenoh.Config()
    _insert(cfg, "mode", "client")
    _insert(cfg, "connect/endpoints", [endpoint(port, tls=ident is not None)])
    # A client listens nowhere; the default would bind tcp/[::]:0 on every interface.
    _insert(cfg, "listen/endpoints", [])
    _loopback_only(cfg)
    if ident is not None:
        apply_tls(cfg, ident)
    return _merge_env_file(cfg, router=False, own_endpoint=endpoint(port, tls=ident is not None))


def router_config(port: int | None = None, options: RouterOptions | None = None) -> zenoh.Config:
    """Config of the stack's router: listens on ``tcp/127.0.0.1:<port>`` only (see :func:`client_config`).

    ``options`` adds the other hosts' links: more listen endpoints, routers to connect to, mutual
    TLS (then the loopback listener is ``tls/127.0.0.1:<port>`` too, so an uncertified local
    process cannot join either) and access control.
    """
    opts = options or RouterOptions()
    tls = opts.identity is not None
    own = endpoint(port, tls=tls)
    cfg = zenoh.Config()
    _insert(cfg, "mode", "router")
    _insert(cfg, "listen/endpoints", [own, *opts.listen])
    _insert(cfg, "connect/endpoints", list(opts.connect))
    _loopback_only(cfg)
    # (zenoh's router defaults already retry a peer router that is not up yet, or whose link
    # was cut, in the background; open() does not wait for it)
    if opts.identity is not None:
        apply_tls(cfg, opts.identity)
    if opts.acl is not None:
        _insert(cfg, "access_control", opts.acl)
    for key, value in opts.extra.items():
        _insert(cfg, key, value)
    return _merge_env_file(cfg, router=True, own_endpoint=own)


def listen_endpoints(cfg: zenoh.Config) -> list[str]:
    """The endpoints a config makes a router listen on (read back from the effective config)."""
    eff = effective_config(cfg)
    eps = eff.get("listen", {}).get("endpoints")
    if isinstance(eps, dict):
        mode = eff.get("mode") or "peer"
        return list(eps.get(mode) or [])
    return list(eps or [])


def parse_proc_listeners(table: str, inodes: set[str], v6: bool = False) -> list[str]:
    """``tcp/<host>:<port>`` of the LISTEN sockets in a /proc/net/tcp{,6} text owned by ``inodes``."""
    import ipaddress

    out = []
    for line in table.splitlines()[1:]:
        f = line.split()
        if len(f) <= 9 or f[3] != "0A" or f[9] not in inodes:
            continue
        host_hex, port_hex = f[1].split(":")
        raw = bytes.fromhex(host_hex)
        if v6:
            words = [raw[i:i + 4][::-1] for i in range(0, 16, 4)]
            host = f"[{ipaddress.IPv6Address(b''.join(words))}]"
        else:
            host = str(ipaddress.IPv4Address(raw[::-1]))
        out.append(f"tcp/{host}:{int(port_hex, 16)}")
    return out


def bound_tcp_listeners() -> list[str] | None:
    """The TCP sockets this process listens on, read from the kernel (None where /proc is absent).

    Why: what a router really bound is the kernel's word, not the config's (a merged or
    mistaken config would otherwise be reported as what it was meant to be).
    """
    try:
        inodes = set()
        for fd in os.listdir("/proc/self/fd"):
            try:
                target = os.readlink(f"/proc/self/fd/{fd}")
            except OSError:
                continue
            if target.startswith("socket:["):
                inodes.add(target[8:-1])
        found: list[str] = []
        for name, v6 in (("tcp", False), ("tcp6", True)):
            try:
                with open(f"/proc/self/net/{name}", encoding="ascii") as fh:
                    found += parse_proc_listeners(fh.read(), inodes, v6)
            except FileNotFoundError:
                continue
        return found
    except OSError:
        return None


def effective_config(cfg: zenoh.Config) -> dict[str, Any]:
    """The full effective config as a dict (zenoh fills in every default), for inspection."""
    return json.loads(str(cfg))


_logging_ready = False


#: zenoh's log filter that makes the router write one line per access-control denial
DENIAL_LOG_FILTER = "error,zenoh::net::routing::interceptor::access_control=trace"


def _init_zenoh_logging(level: str = "error") -> None:
    global _logging_ready
    if not _logging_ready:
        # zenoh's own (Rust) logs go to stderr; errors only, unless RUST_LOG says otherwise.
        try:
            zenoh.init_log_from_env_or(level)
        except Exception:  # pragma: no cover - older zenoh-python without the helper
            pass
        _logging_ready = True


def _plain(exc: BaseException) -> str:
    """zenoh's error text without its Rust source location (`... at /root/.cargo/.../x.rs:447.`)."""
    text = str(exc).strip()
    text = re.sub(r"\s+at\s+\S+\.rs:\d+\.?$", "", text).rstrip(". ")
    return text or type(exc).__name__


def open_session(port: int | None = None) -> zenoh.Session:
    """Open a client session to the stack's router. Use it as a context manager.

    :raises ConfigError: the router is not reachable (with how to start one).
    """
    _init_zenoh_logging()
    cfg = client_config(port)
    try:
        return zenoh.open(cfg)
    except Exception as exc:
        tls = " with the role certificate of $CAWS_TLS_ROLE (is it signed by the router's CA?)" \
            if os.environ.get(TLS_DIR_ENV) else \
            " (if the stack runs with `caws launch --tls`, set CAWS_TLS_DIR and CAWS_TLS_ROLE)"
        raise ConfigError(
            f"cannot reach the zenoh router at {endpoint(port)}{tls} ({_plain(exc)}): start the stack first "
            f"(`caws launch`, which hosts the router), or point at its port with {PORT_ENV} / --zenoh-port"
        ) from None


def host_router(port: int | None = None, options: RouterOptions | None = None) -> zenoh.Session:
    """Host the stack's router in this process (zenoh's own router mode). Close it to stop.

    :raises ConfigError: the port is taken or cannot be bound.
    """
    opts = options or RouterOptions()
    _init_zenoh_logging(DENIAL_LOG_FILTER if opts.log_denials else "error")
    cfg = router_config(port, opts)
    try:
        return zenoh.open(cfg)
    except Exception as exc:
        where = ", ".join([endpoint(port, tls=opts.identity is not None), *opts.listen])
        raise ConfigError(
            f"cannot host the zenoh router on {where} ({_plain(exc)}); is another stack running, or is an "
            f"address not on this host? pick another port with {PORT_ENV} or --zenoh-port"
        ) from None


def flush_to_router(session: zenoh.Session, timeout: float = 10.0) -> bool:
    """Wait until the router has taken every message this session sent before the call.

    Why: closing a session drops whatever is still queued on its link (measured: a sender that
    put 100,000 CAN frames at a slow receiver and closed at once lost half of them, silently).
    A query to the router travels behind those messages on the same reliable link and priority
    lane, and the router answers only after routing everything in front of it; from then on
    the messages sit in the router's queues towards their subscribers, which outlive this
    session. The router's admin space need not be enabled: with no queryable the router still
    sends the final response, in order.

    :returns: True if the router answered within ``timeout`` (or there is no router to wait
        for, e.g. a peer-mode ``ZENOH_CONFIG``), False on timeout.
    """
    try:
        routers = list(session.info.routers_zid())
    except Exception as exc:  # a closed or broken session: nothing can be flushed any more
        log.debug("flush: no session info (%s)", exc)
        return False
    if not routers:
        return True
    deadline = time.monotonic() + timeout
    try:
        replies = session.get(
            f"@/{routers[0]}/router",
            timeout=timeout,
            congestion_control=zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.DATA,
        )
        for _ in replies:  # the iterator ends at the router's final response or the timeout
            pass
    except Exception as exc:
        log.debug("flush: query to the router failed (%s)", exc)
        return False
    return time.monotonic() < deadline
