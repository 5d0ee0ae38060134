"""Access control by role: the zenoh ``access_control`` section every router of a deployment uses,
and the count of what it denied.

Identities are certificate common names (``caws certs``): one per role (``follower``, ``vcu``,
``operator``, …) for processes, and ``host-<name>`` for routers. Each router checks what its
*own* clients send it (ingress), so a rule holds at the edge where a message enters the router
mesh; messages arriving from another router (a ``host-*`` name) were checked by that router and
are trusted, except on the CAN keys, which only a vehicle host's router may forward. The rules:

- everyone authenticated may declare, query, reply, hold liveliness tokens and put on the
  stack's keys, except:
- ``cmd/body_twist``: only ``follower`` (and routers) may put;
- ``cmd/estop/clear``: only ``operator`` (and routers) may put; ``cmd/estop`` (engage) stays
  open to everyone authenticated;
- ``can/**``: only ``vcu``, ``sim``, ``bridge`` and the vehicle hosts' routers may put.

A rule denies; zenoh lets a matching *deny* win over an *allow* (checked with 1.10.2), and with
``default_permission: deny`` anything not named (other key spaces, unknown names) is refused.

Zenoh has no API for its denials; it writes one TRACE line per denied message from the module
``zenoh::net::routing::interceptor::access_control``. :class:`DenialTap` reads the launcher's own
stdout and stderr (where the router it hosts writes) and counts those lines; the launcher publishes the
counts on ``caws/<robot>/net/acl/<host>`` and ``caws status`` shows them. (That module logs
every *allowed* message at TRACE too; the tap drops those lines unread beyond a byte search.) Counted: what *this*
host's router denied. Not counted: a client refused at the TLS handshake (it never becomes a
zenoh session), and denials at other hosts' routers (they publish their own).
"""

from __future__ import annotations

import logging
import os
import re
import threading
from collections import Counter
from collections.abc import Iterable, Mapping
from typing import Any, NamedTuple

log = logging.getLogger(__name__)
#: Lines of zenoh's access-control TRACE/DEBUG log that are not denials: dropped, not passed on.
_ACL_NOISE = (b"is authorized to", b"caching permissions", b"Access control is enabled")

ALL_MESSAGES = ("put", "delete", "declare_subscriber", "declare_queryable", "query", "reply",
                "liveliness_token", "declare_liveliness_subscriber", "liveliness_query")
#: role → the keys (under caws/*/) that only it (and the listed others) may put
TWIST_WRITERS = ("follower",)
ESTOP_CLEARERS = ("operator",)
CAN_WRITERS = ("vcu", "sim", "bridge")
#: every key of the stack lives under caws/; "@/**" is zenoh's admin space (the flush query)
STACK_KEYS = ("caws/**", "@/**")


def _subject(sid: str, names: Iterable[str]) -> dict[str, Any]:
    return {"id": sid, "cert_common_names": sorted(set(names))}


def acl_config(roles: Iterable[str], hosts: Iterable[str], vehicle_hosts: Iterable[str]) -> dict[str, Any]:
    """The ``access_control`` section for these role and host common names. Pure.

    :param roles: role common names (``follower``, ``vcu``, ...).
    :param hosts: every router's common name (``host-vehicle``, ...).
    :param vehicle_hosts: the routers whose side may write the CAN bus keys.
    """
    roles = sorted(set(roles))
    hosts = sorted(set(hosts))
    vehicle = set(vehicle_hosts)
    everyone = [*roles, *hosts]
    groups = {
        "not-twist-writers": [r for r in roles if r not in TWIST_WRITERS],
        "not-estop-clearers": [r for r in roles if r not in ESTOP_CLEARERS],
        "not-can-writers": [r for r in roles if r not in CAN_WRITERS] + [h for h in hosts if h not in vehicle],
    }
    rules = [
        {"id": "stack", "permission": "allow", "flows": ["ingress", "egress"], "messages": list(ALL_MESSAGES),
         "key_exprs": list(STACK_KEYS)},
        {"id": "twist", "permission": "deny", "flows": ["ingress"], "messages": ["put", "delete"],
         "key_exprs": ["caws/*/cmd/body_twist"]},
        {"id": "estop-clear", "permission": "deny", "flows": ["ingress"], "messages": ["put", "delete"],
         "key_exprs": ["caws/*/cmd/estop/clear"]},
        {"id": "can", "permission": "deny", "flows": ["ingress"], "messages": ["put", "delete"],
         "key_exprs": ["caws/*/can/**"]},
    ]
    subjects = [_subject("authenticated", everyone)]
    policies = [{"id": "authenticated", "rules": ["stack"], "subjects": ["authenticated"]}]
    for sid, rule in (("not-twist-writers", "twist"), ("not-estop-clearers", "estop-clear"),
                      ("not-can-writers", "can")):
        if groups[sid]:  # zenoh refuses a subject with no names
            subjects.append(_subject(sid, groups[sid]))
            policies.append({"id": sid, "rules": [rule], "subjects": [sid]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def acl_from_manifest(manifest: Mapping[str, Any]) -> dict[str, Any]:
    """:func:`acl_config` from a ``caws-pki.json`` (see :mod:`bridge.tools.certs`). Pure."""
    hosts = manifest.get("hosts", [])
    return acl_config(manifest.get("roles", []), [h["cn"] for h in hosts], [h["cn"] for h in hosts if h.get("vehicle")])


class Denial(NamedTuple):
    """One denied message: who (certificate name, or the zenoh id), what, on which key."""

    subject: str
    message: str
    flow: str
    key: str


_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_DENIAL = re.compile(r"\bon (?P<who>\S+) is unauthorized to (?P<msg>[A-Za-z]+) \((?P<flow>\w+)\) on (?P<key>\S+)")
_CN = re.compile(r"CertCommonName\(([^)]*)\)")
_USER = re.compile(r"Username\(([^)]*)\)")


def parse_denial(line: str) -> Denial | None:
    """The denial in one line of zenoh's access-control log, or None for any other line. Pure."""
    m = _DENIAL.search(_ANSI.sub("", line))
    if m is None:
        return None
    who = m.group("who")
    cn = _CN.search(who) or _USER.search(who)
    subject = cn.group(1) if cn else who.split("+", 1)[0]
    return Denial(subject, m.group("msg").lower(), m.group("flow").lower(), m.group("key"))


def robot_of(key: str) -> str | None:
    """``caws/r1/cmd/body_twist`` → ``r1``; None for a key outside ``caws/``. Pure."""
    parts = key.split("/")
    return parts[1] if len(parts) > 2 and parts[0] == "caws" else None


class DenialCounts:
    """Counts of denials, thread-safe; per robot and per (subject, message, key)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._by: Counter[Denial] = Counter()

    def add(self, d: Denial) -> None:
        with self._lock:
            self._by[d] += 1

    def snapshot(self, robot: str) -> dict[str, Any]:
        """``{"denied": n, "by": {"follower put caws/r1/…": n}}`` for one robot's keys (and non-stack keys)."""
        with self._lock:
            mine = {d: n for d, n in self._by.items() if robot_of(d.key) in (robot, None)}
        return {"denied": sum(mine.values()),
                "by": {f"{d.subject} {d.message} {d.key}": n for d, n in sorted(mine.items())}}


class DenialTap:
    """Counts zenoh's denial lines written to one file descriptor; passes every other line on.

    Why a file descriptor and not Python logging: the router is zenoh's Rust code, whose log
    writer writes to the process's stdout (fd 1) directly. The tap swaps the fd for a pipe and
    copies to the original from one thread, dropping the denial lines themselves (one per denied message: a flood would
    flood the terminal) in favour of the counts and a burst-limited log line.
    """

    def __init__(self, counts: DenialCounts, fd: int) -> None:
        self.counts = counts
        self.fd = fd
        self._saved: int | None = None
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        read_fd, write_fd = os.pipe()
        self._saved = os.dup(self.fd)
        os.dup2(write_fd, self.fd)
        os.close(write_fd)
        self._thread = threading.Thread(target=self._pump, args=(read_fd, self._saved), daemon=True,
                                        name="caws-acl-tap")
        self._thread.start()

    def _pump(self, read_fd: int, out_fd: int) -> None:
        from bridge.burst_log import BurstLog

        burst = BurstLog(log)
        buf = b""
        with os.fdopen(read_fd, "rb", buffering=0) as src:
            while True:
                chunk = src.read(65536)
                if not chunk:
                    break
                buf += chunk
                *lines, buf = buf.split(b"\n")
                keep = []
                for raw in lines:
                    if any(noise in raw for noise in _ACL_NOISE):  # the same module logs what it allows
                        continue
                    d = parse_denial(raw.decode("utf-8", "replace"))
                    if d is None:
                        keep.append(raw + b"\n")
                        continue
                    self.counts.add(d)
                    burst.log(logging.WARNING, "denied", "access control denied %s %s (%s) on %s", d.subject, d.message,
                                  d.flow, d.key)
                if keep:
                    try:
                        os.write(out_fd, b"".join(keep))
                    except OSError:
                        pass



_taps: list[DenialTap] = []
_tap_lock = threading.Lock()


def tap_denials(counts: DenialCounts) -> None:
    """Count this process's denials into ``counts`` from now on.

    One tap per process, never removed: zenoh's runtime threads go on logging for a while after
    a session's ``close()`` returns, and those lines must not reach the terminal either.
    """
    with _tap_lock:
        if not _taps:
            for fd in (1, 2):  # zenoh's log goes to stdout; stderr too, should a build differ
                tap = DenialTap(counts, fd)
                tap.start()
                _taps.append(tap)
        for tap in _taps:
            tap.counts = counts
