"""The one place where zenoh sessions are configured.

Every process of the stack is a zenoh *client* of the stack's own router on
``tcp/127.0.0.1:<port>`` (default 7447) with multicast scouting off, so nothing is ever sent
beyond loopback. A standard ``ZENOH_CONFIG`` file, when set, replaces these defaults entirely
(multi-host deployments, TLS, access control are the user's choice then).

Zenoh sessions are not fork-safe: open them only in processes started with ``subprocess`` or the
``spawn`` start method, and always close them (``with open_session() as s:``).
"""

from __future__ import annotations

import json
import logging
import os
import time
from typing import Any

import zenoh

from bridge.errors import ConfigError

log = logging.getLogger(__name__)

DEFAULT_PORT = 7447
#: Environment variable with the router port every process of the stack uses.
PORT_ENV = "CAWS_ZENOH_PORT"
#: Standard zenoh environment variable naming a config file that overrides the defaults.
CONFIG_ENV = "ZENOH_CONFIG"
LOOPBACK = "127.0.0.1"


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


def endpoint(port: int | None = None) -> str:
    """The router endpoint ``tcp/127.0.0.1:<port>``."""
    return f"tcp/{LOOPBACK}:{resolve_port(port)}"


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


def _from_env_file() -> zenoh.Config | None:
    path = os.environ.get(CONFIG_ENV)
    if not path:
        return None
    try:
        log.info("zenoh config from %s=%s (overrides the stack's loopback defaults)", CONFIG_ENV, path)
        return zenoh.Config.from_file(path)
    except Exception as exc:  # zenoh raises ZError with the parser's message
        raise ConfigError(f"cannot load zenoh config: {exc}", source=path, field=CONFIG_ENV) from None


def client_config(port: int | None = None) -> zenoh.Config:
    """Config of a stack process: client of the router on ``tcp/127.0.0.1:<port>``."""
    cfg = _from_env_file()
    if cfg is not None:
        return cfg
    cfg = zenoh.Config()
    _insert(cfg, "mode", "client")
    _insert(cfg, "connect/endpoints", [endpoint(port)])
    # A client listens nowhere; the default would bind tcp/[::]:0 on every interface.
    _insert(cfg, "listen/endpoints", [])
    _loopback_only(cfg)
    return cfg


def router_config(port: int | None = None) -> zenoh.Config:
    """Config of the stack's router: listens on ``tcp/127.0.0.1:<port>`` only."""
    cfg = _from_env_file()
    if cfg is not None:
        _insert(cfg, "mode", "router")
        return cfg
    cfg = zenoh.Config()
    _insert(cfg, "mode", "router")
    _insert(cfg, "listen/endpoints", [endpoint(port)])
    _insert(cfg, "connect/endpoints", [])
    _loopback_only(cfg)
    return cfg


def effective_config(cfg: zenoh.Config) -> dict[str, Any]:
    """The full effective config as a dict (zenoh fills in every default), for inspection."""
    return json.loads(str(cfg))


_logging_ready = False


def _init_zenoh_logging() -> None:
    global _logging_ready
    if not _logging_ready:
        # Route zenoh's own (Rust) logs through Python logging at warning level.
        try:
            zenoh.init_log_from_env_or("error")
        except Exception:  # pragma: no cover - older zenoh-python without the helper
            pass
        _logging_ready = True


def open_session(port: int | None = None) -> zenoh.Session:
    """Open a client session to the stack's router. Use it as a context manager.

    :raises ConfigError: the router is not reachable (with how to start one).
    """
    _init_zenoh_logging()
    cfg = client_config(port)
    try:
        return zenoh.open(cfg)
    except Exception as exc:
        raise ConfigError(
            f"cannot reach the zenoh router at {endpoint(port)} ({exc}); start the stack with "
            f"`caws launch` or a router with `caws router`, or set {PORT_ENV}/{CONFIG_ENV}"
        ) from None


def host_router(port: int | None = None) -> zenoh.Session:
    """Host the stack's router in this process (zenoh's own router mode). Close it to stop.

    :raises ConfigError: the port is taken or cannot be bound.
    """
    _init_zenoh_logging()
    try:
        return zenoh.open(router_config(port))
    except Exception as exc:
        raise ConfigError(
            f"cannot host the zenoh router on {endpoint(port)} ({exc}); is another stack running? "
            f"pick another port with {PORT_ENV} or --zenoh-port"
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
