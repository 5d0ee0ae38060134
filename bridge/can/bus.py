"""Open the stack's CAN bus from one short spec: ``socketcan:vcan0``, ``zenoh:vcan0``, ``virtual:x``.

Why a spec and not raw python-can arguments: every process and command of the stack takes the same
``--can SPEC`` option, and the launcher hands one spec to all of them. The three interfaces:

* ``socketcan:<ifname>`` (default ``socketcan:vcan0``) - the real thing on Linux hosts with vcan or
  a CAN adapter.
* ``zenoh:<channel>`` - the cross-process virtual bus of :mod:`bridge.can.zenoh_bus`, for hosts without
  SocketCAN (containers, WSL, CI); needs the stack's zenoh router.
* ``virtual:<channel>`` - python-can's in-process bus (unit tests, lockstep runs).

With no spec, python-can's own configuration decides when it names an interface (``can.rc``,
``CAN_INTERFACE`` / ``CAN_CHANNEL`` / ``CAN_CONFIG``, ``~/can.conf``, ``~/.canrc``, ...), so any
interface python-can supports (a USB adapter, say) can be used that way; otherwise
``socketcan:vcan0``. ``udp_multicast`` is refused in every path: it sends every frame to a LAN
multicast group (DESIGN §5).

A host without SocketCAN gets one clear error saying how to create vcan0 and how to use the zenoh
bus instead, rather than python-can's ``[Errno 97] Address family not supported by protocol``.
"""

from __future__ import annotations

import errno
import logging
import re
import socket
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import can.util

from bridge.errors import BusError, ConfigError, StackError

log = logging.getLogger(__name__)

__all__ = [
    "DEFAULT_SPEC",
    "INTERFACES",
    "BusSpec",
    "BusUnavailableError",
    "open_bus",
    "parse_bus_spec",
    "socketcan_available",
]

DEFAULT_CHANNEL = "vcan0"
DEFAULT_SPEC = f"socketcan:{DEFAULT_CHANNEL}"
#: Interfaces a spec may name.
INTERFACES = ("socketcan", "zenoh", "virtual")
ACCEPTED_FORMS = "socketcan:<ifname> (default socketcan:vcan0), zenoh:<channel> or virtual:<channel>"
_CHANNEL = re.compile(r"^[A-Za-z0-9_.\-]+$")
_IFNAMSIZ = 16  # Linux interface names are at most 15 characters

VCAN_HOWTO = "sudo modprobe vcan; sudo ip link add dev vcan0 type vcan; sudo ip link set up vcan0"
_MULTICAST_REFUSAL = (
    "python-can's udp_multicast interface is refused: it sends every frame to a multicast group on "
    "the LAN (DESIGN §5); use zenoh:<channel> for a cross-process bus that stays on this host"
)


class BusUnavailableError(BusError, ConfigError):
    """The requested bus does not exist on this host (no SocketCAN, no such interface).

    A :class:`BusError`; also a :class:`ConfigError` because the fix is a change of configuration
    (create the interface, or pick another ``--can``), so the CLI exits with 2 (bad input).
    """


@dataclass(frozen=True, slots=True)
class BusSpec:
    """A parsed ``<interface>:<channel>`` spec."""

    interface: str
    channel: str

    def __str__(self) -> str:
        return f"{self.interface}:{self.channel}"


def parse_bus_spec(spec: str) -> BusSpec:
    """Parse ``socketcan:vcan0``, ``zenoh:vcan0``, ``virtual:bus0``; a bare interface means vcan0.

    :raises ConfigError: the spec is malformed (the message names it and the accepted forms).
    """
    if not isinstance(spec, str):
        raise ConfigError(f"CAN bus spec {spec!r} is not a string; use {ACCEPTED_FORMS}")
    text = spec.strip()
    interface, sep, channel = text.partition(":")
    interface = interface.strip().lower()
    channel = channel.strip() if sep else DEFAULT_CHANNEL
    if interface == "udp_multicast":
        raise ConfigError(f"CAN bus spec {spec!r}: {_MULTICAST_REFUSAL}")
    if interface not in INTERFACES:
        hint = ""
        if interface and _CHANNEL.match(interface) and not sep:
            hint = f" (did you mean socketcan:{text} or zenoh:{text}?)"
        elif interface in can.VALID_INTERFACES:
            hint = (f" ({interface} is a python-can interface: select it with python-can's own config, "
                    "CAN_INTERFACE/CAN_CHANNEL or ~/.canrc, and no --can)")
        raise ConfigError(f"CAN bus spec {spec!r} is not valid{hint}; use {ACCEPTED_FORMS}")
    if not channel or not _CHANNEL.match(channel):
        raise ConfigError(
            f"CAN bus spec {spec!r}: channel {channel!r} must be letters, digits, '_', '-' or '.'; "
            f"use {ACCEPTED_FORMS}"
        )
    if interface == "socketcan" and len(channel) >= _IFNAMSIZ:
        raise ConfigError(
            f"CAN bus spec {spec!r}: a network interface name has at most {_IFNAMSIZ - 1} characters"
        )
    return BusSpec(interface, channel)


def socketcan_available(channel: str = DEFAULT_CHANNEL) -> tuple[bool, str]:
    """Whether a SocketCAN interface ``channel`` can be opened here, and why not.

    Checks, in order: Linux, ``AF_CAN`` in Python, the kernel's CAN protocol family (errno 97 when
    missing), the interface itself (``ENODEV``), and that it is up.
    """
    if not sys.platform.startswith("linux"):
        return False, f"SocketCAN exists only on Linux (this is {sys.platform})"
    if not hasattr(socket, "AF_CAN"):
        return False, "this Python has no AF_CAN support"
    try:
        sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        if exc.errno == errno.EAFNOSUPPORT:
            return False, f"no SocketCAN on this host: AF_CAN unsupported by the kernel (errno {exc.errno})"
        return False, f"cannot create a CAN socket: {exc.strerror or exc} (errno {exc.errno})"
    with sock:
        try:
            sock.bind((channel,))
        except OSError as exc:
            if exc.errno == errno.ENODEV:
                return False, f"no CAN interface {channel!r} on this host"
            detail = f"{exc.strerror or exc} (errno {exc.errno})"
            return False, f"cannot bind a CAN socket to {channel!r}: {detail}"
    flags = Path(f"/sys/class/net/{channel}/flags")
    try:
        if not int(flags.read_text().strip(), 16) & 0x1:  # IFF_UP
            return False, f"CAN interface {channel!r} exists but is down (sudo ip link set up {channel})"
    except (OSError, ValueError):
        pass  # no sysfs (unusual namespace): the bind above is the best evidence we have
    return True, f"SocketCAN interface {channel!r} is available"


def _socketcan_unavailable(channel: str, reason: str) -> BusUnavailableError:
    how = VCAN_HOWTO if channel == DEFAULT_CHANNEL else VCAN_HOWTO.replace("vcan0", channel)
    return BusUnavailableError(
        f"cannot open socketcan:{channel}: {reason}. Create {channel} with `{how}`, or use the zenoh-carried "
        f"virtual bus instead: `--can zenoh:{channel}` (needs the stack's zenoh router)"
    )


def _open_socketcan(channel: str, kwargs: dict[str, Any]) -> can.BusABC:
    ok, reason = socketcan_available(channel)
    if not ok:
        raise _socketcan_unavailable(channel, reason)
    try:
        return can.Bus(interface="socketcan", channel=channel, **kwargs)
    except (can.CanError, OSError, ValueError) as exc:
        raise _socketcan_unavailable(channel, str(exc)) from exc


def _open_zenoh(channel: str, kwargs: dict[str, Any]) -> can.BusABC:
    from bridge.can.zenoh_bus import ZenohCanBus  # imports zenoh: only when asked for

    try:
        return ZenohCanBus(channel, **kwargs)
    except (can.CanError, ValueError) as exc:
        cause = exc.__cause__
        if isinstance(cause, StackError):  # no router, bad port or robot: keep its own message
            raise cause from None
        raise BusError(f"cannot open zenoh:{channel}: {exc}") from exc


def _open(interface: str, channel: str, kwargs: dict[str, Any]) -> can.BusABC:
    if interface == "udp_multicast":
        raise ConfigError(_MULTICAST_REFUSAL)
    if interface == "socketcan":
        return _open_socketcan(channel, {"ignore_config": True, **kwargs})
    if interface == "zenoh":
        return _open_zenoh(channel, kwargs)
    try:
        return can.Bus(interface=interface, channel=channel, **{"ignore_config": True, **kwargs})
    except (can.CanError, NotImplementedError, OSError, ValueError) as exc:
        raise BusError(f"cannot open {interface}:{channel}: {exc}") from exc


def _configured_interface(context: str | None) -> tuple[str | None, str]:
    """The interface python-can's config names, and where it came from; (None, '') if none."""
    sources: list[tuple[str, Any]] = [
        ("can.rc", lambda: can.rc),
        ("environment (CAN_INTERFACE / CAN_CONFIG)", lambda: can.util.load_environment_config(context)),
        ("environment (CAN_INTERFACE / CAN_CONFIG)", lambda: can.util.load_environment_config()),
        ("config file (~/can.conf, /etc/can.conf, ~/.can, ~/.canrc)",
         lambda: can.util.load_file_config(section=context or "default")),
        ("config file (~/can.conf, /etc/can.conf, ~/.can, ~/.canrc)", lambda: can.util.load_file_config()),
    ]
    for origin, load in sources:
        try:
            cfg = load()
        except Exception as exc:  # a broken JSON in CAN_CONFIG, an unreadable file
            raise ConfigError(f"cannot read python-can's configuration: {exc}", source=origin) from None
        value = cfg.get("interface") or cfg.get("bustype")
        if value:
            return str(value), origin
    return None, ""


def _open_from_python_can_config(context: str | None, kwargs: dict[str, Any]) -> can.BusABC:
    interface, origin = _configured_interface(context)
    if interface is None:
        log.debug("no python-can config names an interface: using %s", DEFAULT_SPEC)
        return _open("socketcan", DEFAULT_CHANNEL, kwargs)
    if interface == "udp_multicast":
        raise ConfigError(_MULTICAST_REFUSAL, source=origin)
    try:
        config = dict(can.util.load_config(context=context))
    except Exception as exc:  # unknown interface name, bad bitrate, ...
        raise ConfigError(f"python-can configuration is invalid: {exc}", source=origin) from None
    config.pop("interface", None)
    channel = config.pop("channel", None)
    channel = DEFAULT_CHANNEL if channel is None else channel
    config = {k: v for k, v in config.items() if v is not None}
    config.update(kwargs)
    log.info("CAN bus from python-can config (%s): %s:%s", origin, interface, channel)
    if interface in INTERFACES:
        return _open(interface, str(channel), config)
    try:
        return can.Bus(interface=interface, channel=channel, ignore_config=True, **config)
    except Exception as exc:
        raise BusError(f"cannot open python-can interface {interface}:{channel} ({origin}): {exc}") from exc


def open_bus(spec: str | None = None, *, config_context: str | None = None, **kwargs: Any) -> can.BusABC:
    """Open the CAN bus named by ``spec`` (see the module doc); ``kwargs`` go to the bus class.

    With an explicit spec, python-can's configuration files and variables are ignored so the spec
    means exactly one bus. With ``spec=None`` they are honoured (``config_context`` selects a
    section), falling back to ``socketcan:vcan0``.

    :raises ConfigError: a malformed spec or python-can configuration, or ``udp_multicast``.
    :raises BusUnavailableError: SocketCAN or the interface is missing on this host.
    :raises BusError: the bus exists but could not be opened.
    """
    if spec is None:
        return _open_from_python_can_config(config_context, kwargs)
    parsed = parse_bus_spec(spec)
    return _open(parsed.interface, parsed.channel, kwargs)
