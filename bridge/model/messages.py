"""JSON message schemas of the zenoh interface (DESIGN §4, a contract).

Every payload is a UTF-8 JSON object with ``"schema": "<name>/<version>"``, a sequence number
``seq`` (int ≥ 0, per publisher) and a timestamp ``stamp`` (s since the Unix epoch, the sender's
wall clock), plus an optional publisher id ``src`` (:class:`Outbox` fills a random 64-bit hex id
per instance). Decoding checks the payload's size against its schema's limit *before* parsing
(:data:`POLICIES`), then validates types, ranges and finiteness; a bad payload raises
:class:`~bridge.errors.MessageError` with the reason. Subscribers use :class:`Inbox`, which also
enforces each schema's freshness and replay policy (stamp window on the wall clock, increasing
``seq`` per ``src``), counts rejections by short code and logs them once per burst, so a flood of
bad, oversized or replayed messages is never fatal nor noisy.

JSON keeps every message readable with any zenoh tool and any language; the rates are low.

Vocabularies come from their one home, not from lists here: the planning methods from the method
registry (:mod:`bridge.model.methods`), the VCU's mode names and status flags from the DBC's
``VCU_STATUS`` message through the CAN model (:func:`vcu_modes`, :func:`vcu_status_flags`; loaded on
first use, so a process that never sees a VCU status does not load the DBC).
"""

from __future__ import annotations

import json
import logging
import math
import secrets
import threading
import time
from collections import Counter, OrderedDict
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from functools import cache
from typing import TYPE_CHECKING, Any

from bridge.burst_log import BurstLog
from bridge.errors import MessageError
from bridge.model.methods import NAMES as METHODS

if TYPE_CHECKING:
    import zenoh


log = logging.getLogger(__name__)

#: Bounds that no sane message exceeds; the VCU applies the vehicle's own, tighter limits.
MAX_SPEED = 100.0  # m/s
MAX_YAW_RATE = 100.0  # rad/s
MAX_COORD = 1.0e6  # m
MAX_PAYLOAD = 16 * 1024 * 1024  # bytes (a trajectory of thousands of knots fits)
MAX_SRC_LEN = 64  # characters of a publisher id

FOLLOWER_STATES = ("idle", "tracking", "arrived", "failed", "stopped")


@cache
def vcu_modes() -> tuple[str, ...]:
    """The VCU's mode names in raw order: the DBC's ``VAL_`` table of ``VCU_STATUS.MODE``."""
    from bridge.can.dbc_model import VCU_STATUS, value_table

    return tuple(value_table(VCU_STATUS, "MODE"))


@cache
def vcu_status_flags() -> dict[str, tuple[str, ...]]:
    """The status flags of the DBC's ``VCU_STATUS``, by group: ``{"limits": (...), "faults": (...)}``,
    each the signal name after its ``LIMIT_`` / ``FAULT_`` prefix, lower case, in bit order (e.g.
    ``FAULT_FB_CRC`` → ``fb_crc``). A ``caws.vcu_status/1`` message carries at least these names in
    its ``limits`` and ``faults`` objects; the VCU may add finer ones that CAN reports on the
    nearest bit (``yaw_rate`` on ``LIMIT_WHEEL_SPEED``, ``vy_dropped`` on ``LIMIT_STEER_ANGLE``,
    ``fb_wheel_fault``)."""
    from bridge.can.dbc_model import VCU_STATUS, shipped_model

    names = tuple(shipped_model().signal_specs(VCU_STATUS))
    return {group: tuple(n[len(prefix):].lower() for n in names if n.startswith(prefix))
            for group, prefix in (("limits", "LIMIT_"), ("faults", "FAULT_"))}


@dataclass(frozen=True, slots=True)
class Field:
    """One field of a schema: type, whether required, numeric range or allowed values."""

    kind: str  # "float", "int", "bool", "str", "dict", "list", "any"
    required: bool = True
    lo: float | None = None
    hi: float | None = None
    choices: tuple[str, ...] | None = None
    nullable: bool = False
    check: Callable[[Any, str], None] | None = None


def _num(lo: float, hi: float, **kw: Any) -> Field:
    return Field("float", lo=lo, hi=hi, **kw)


def _check_src(value: Any, where: str) -> None:
    if not 0 < len(value) <= MAX_SRC_LEN:
        raise MessageError(f"{where}: publisher id must have 1..{MAX_SRC_LEN} characters")


#: Optional publisher id of every schema (a contract addition: Outbox fills it).
_SRC = {"src": Field("str", required=False, check=_check_src)}
_COMMON = {"seq": Field("int", lo=0, hi=2**63 - 1), "stamp": _num(0.0, 1.0e11), **_SRC}
_POSE = {"x": _num(-MAX_COORD, MAX_COORD), "y": _num(-MAX_COORD, MAX_COORD), "yaw": _num(-1e3, 1e3)}
_TWIST = {
    "vx": _num(-MAX_SPEED, MAX_SPEED),
    "vy": _num(-MAX_SPEED, MAX_SPEED),
    "wz": _num(-MAX_YAW_RATE, MAX_YAW_RATE),
}


def _check_mode(value: Any, where: str) -> None:
    modes = vcu_modes()
    if value not in modes:
        raise MessageError(f"{where}: must be one of {', '.join(modes)}, got {value!r}")


def _check_pose_obj(value: Any, where: str) -> None:
    if not isinstance(value, Mapping):
        raise MessageError(f"{where}: must be an object {{x, y, yaw}}")
    _validate_fields(value, _POSE, where + ".")


def _check_trajectory(doc: Any, where: str) -> None:
    """Deep check of a ``caws.trajectory/1`` document (ok true: knots; ok false: error)."""
    ok = doc.get("ok")
    if not isinstance(ok, bool):
        raise MessageError(f"{where}ok: must be true or false")
    if not ok:
        err = doc.get("error")
        if not isinstance(err, Mapping) or not isinstance(err.get("code"), str) or not isinstance(
            err.get("message"), str
        ):
            raise MessageError(f"{where}error: must be {{code: str, message: str}} when ok is false")
        return
    knots = doc.get("knots")
    if not isinstance(knots, list) or len(knots) < 2:
        raise MessageError(f"{where}knots: must be a list of at least 2 knots")
    spec = {
        "t": _num(0.0, 1.0e7),
        **_POSE,
        **_TWIST,
        "phase": Field("int", lo=0, hi=1_000_000),
        "wheels": Field("list"),
    }
    wheel_spec = {
        "name": Field("str"),
        "steer": _num(-2 * math.pi, 2 * math.pi),
        "speed": _num(-MAX_SPEED, MAX_SPEED),
        "direction": Field("int", required=False, lo=-1, hi=1),
    }
    n_wheels = None
    prev_t = -math.inf
    for i, knot in enumerate(knots):
        kw = f"{where}knots[{i}]."
        if not isinstance(knot, Mapping):
            raise MessageError(f"{kw[:-1]}: must be an object")
        _validate_fields(knot, spec, kw)
        if knot["t"] <= prev_t:
            raise MessageError(f"{kw}t: times must be strictly increasing")
        prev_t = knot["t"]
        wheels = knot["wheels"]
        if n_wheels is None:
            n_wheels = len(wheels)
            if n_wheels < 3:
                raise MessageError(f"{kw}wheels: at least 3 wheels expected")
        elif len(wheels) != n_wheels:
            raise MessageError(f"{kw}wheels: {len(wheels)} wheels, the first knot had {n_wheels}")
        for j, w in enumerate(wheels):
            if not isinstance(w, Mapping):
                raise MessageError(f"{kw}wheels[{j}]: must be an object")
            _validate_fields(w, wheel_spec, f"{kw}wheels[{j}].")
    timing = doc.get("timing")
    if not isinstance(timing, Mapping):
        raise MessageError(f"{where}timing: must be an object")
    _validate_fields(
        timing,
        {k: _num(0.0, 1.0e6) for k in ("search_s", "optimize_s", "headless_s")},
        f"{where}timing.",
    )


#: schema name → field specification (besides "schema" itself).
SCHEMAS: dict[str, dict[str, Field]] = {
    # optional "align": point the wheels as this twist needs, at zero wheel speed (pre-steer at rest)
    "caws.body_twist/1": {**_COMMON, **_TWIST, "align": Field("bool", required=False)},
    "caws.pose/1": {
        **_COMMON, **_POSE, **_TWIST,
        # optional, from the simulator: footprint hits an occupied cell; largest wheel slip (m/s)
        "collision": Field("bool", required=False),
        "max_lateral_slip": _num(0.0, MAX_SPEED, required=False),
    },
    "caws.goal/1": {**_COMMON, **_POSE, "method": Field("str", required=False, choices=METHODS)},
    "caws.estop/1": {**_COMMON, "engage": Field("bool"), "source": Field("str", required=False)},
    "caws.sim_reset/1": {**_COMMON, **_POSE},
    "caws.vcu_status/1": {
        **_COMMON,
        "mode": Field("str", check=_check_mode),  # vcu_modes(): the DBC's VCU_STATUS.MODE names
        "limits": Field("dict"),  # name → bool: vcu_status_flags()["limits"] (+ the VCU's finer ones)
        "faults": Field("dict"),  # name → bool: vcu_status_flags()["faults"] (+ the VCU's finer ones)
        "cmd_age_s": _num(0.0, 1.0e9, nullable=True),
        "counters": Field("dict"),  # name → int: rejected commands, bad frames, tx errors ...
        "wheels": Field("list", required=False),  # [{name, steer, speed}] as last sent
    },
    "caws.follower_status/1": {
        **_COMMON,
        "state": Field("str", choices=FOLLOWER_STATES),
        "progress": _num(0.0, 1.0),
        "tracking_error_m": _num(0.0, 1.0e6, nullable=True),
        "heading_error_rad": _num(0.0, 10.0, nullable=True),
        "reason": Field("str", required=False),
        "solve_ms": _num(0.0, 1.0e6, required=False, nullable=True),
    },
    "caws.can_signals/1": {**_COMMON, "message": Field("str"), "signals": Field("dict")},
    "caws.plan_request/1": {
        **{k: v for k, v in _COMMON.items()},
        "start": Field("dict", check=_check_pose_obj),
        "goal": Field("dict", check=_check_pose_obj),
        "method": Field("str", required=False, choices=METHODS),
        "vehicle": Field("str", required=False),
        # s the requester waits at most (the service answers `deadline` then); default 8 s
        "deadline_s": _num(0.0, 120.0, required=False),
    },
    "caws.trajectory/1": {
        "ok": Field("bool"),
        "method": Field("str", required=False),
        "vehicle": Field("str", required=False),
        "seq": Field("int", required=False, lo=0, hi=2**63 - 1),
        "stamp": _num(0.0, 1.0e11, required=False),
        **_SRC,
    },
}
#: Deep checks that go beyond flat fields.
_DEEP: dict[str, Callable[[Any, str], None]] = {"caws.trajectory/1": _check_trajectory}


def _validate_fields(obj: Mapping[str, Any], spec: Mapping[str, Field], where: str = "") -> None:
    for name, f in spec.items():
        key = where + name
        if name not in obj:
            if f.required:
                raise MessageError(f"{key}: missing")
            continue
        value = obj[name]
        if value is None:
            if f.nullable:
                continue
            raise MessageError(f"{key}: must not be null")
        if f.kind == "float":
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise MessageError(f"{key}: must be a number, got {type(value).__name__}")
            if not math.isfinite(value):
                raise MessageError(f"{key}: must be finite, got {value!r}")
        elif f.kind == "int":
            if isinstance(value, bool) or not isinstance(value, int):
                raise MessageError(f"{key}: must be an integer, got {value!r}")
        elif f.kind == "bool":
            if not isinstance(value, bool):
                raise MessageError(f"{key}: must be true or false, got {value!r}")
        elif f.kind == "str":
            if not isinstance(value, str):
                raise MessageError(f"{key}: must be a string, got {type(value).__name__}")
            if f.choices is not None and value not in f.choices:
                raise MessageError(f"{key}: must be one of {', '.join(f.choices)}, got {value!r}")
        elif f.kind == "dict":
            if not isinstance(value, Mapping):
                raise MessageError(f"{key}: must be an object")
        elif f.kind == "list" and not isinstance(value, list):
            raise MessageError(f"{key}: must be a list")
        if f.lo is not None and value < f.lo:
            raise MessageError(f"{key}: {value!r} is below the minimum {f.lo}")
        if f.hi is not None and value > f.hi:
            raise MessageError(f"{key}: {value!r} is above the maximum {f.hi}")
        if f.check is not None:
            f.check(value, key)


def validate(schema: str, obj: Any) -> dict[str, Any]:
    """Validate a decoded JSON object against ``schema``; returns it (a dict).

    :raises MessageError: naming the field and what is wrong with it.
    """
    if schema not in SCHEMAS:
        raise MessageError(f"unknown schema {schema!r}")
    if not isinstance(obj, dict):
        raise MessageError(f"payload must be a JSON object, got {type(obj).__name__}")
    got = obj.get("schema")
    if got != schema:
        raise MessageError(f"schema: expected {schema!r}, got {got!r}")
    _validate_fields(obj, SCHEMAS[schema])
    deep = _DEEP.get(schema)
    if deep is not None:
        deep(obj, "")
    return obj


@dataclass(frozen=True, slots=True)
class Policy:
    """What a subscriber of one schema accepts beyond the schema's fields.

    ``max_bytes`` is checked before anything is copied or parsed, so an oversized payload costs
    no parse time in the receiver's callback. ``max_age_s`` / ``max_ahead_s`` bound the message's
    ``stamp`` against the receiver's wall clock (None: no check) — which is why hosts of a
    multi-host stack need synchronised clocks (NTP/PTP). ``increasing_seq``: a message whose
    ``seq`` is not above the last one accepted from the same publisher (``src``; no ``src`` is
    one anonymous publisher) is a replay. Only :class:`Inbox` applies the stamp and seq checks;
    :func:`decode` is stateless and applies the size limit only.
    """

    max_bytes: int
    max_age_s: float | None = None
    max_ahead_s: float | None = None
    increasing_seq: bool = False


_SMALL = 2 * 1024  # a twist, E-stop, goal or pose is ~200 bytes
#: Per-schema policy (documented in the README's "Zenoh interface" section).
POLICIES: dict[str, Policy] = {
    # a command drives the robot: it must be recent and in order
    "caws.body_twist/1": Policy(_SMALL, max_age_s=0.5, max_ahead_s=0.25, increasing_seq=True),
    # an ENGAGE is always accepted (see Inbox); a CLEAR must be fresh and in order
    "caws.estop/1": Policy(_SMALL, max_age_s=1.0, max_ahead_s=0.25, increasing_seq=True),
    # a goal or reset that has waited somewhere for more than 10 s must not start a drive
    "caws.goal/1": Policy(_SMALL, max_age_s=10.0, max_ahead_s=1.0, increasing_seq=True),
    "caws.plan_request/1": Policy(4 * 1024, max_age_s=10.0, max_ahead_s=1.0, increasing_seq=True),
    "caws.sim_reset/1": Policy(_SMALL, max_age_s=10.0, max_ahead_s=1.0, increasing_seq=True),
    # state and status: the latest wins anyway; sizes only
    "caws.pose/1": Policy(_SMALL),
    "caws.vcu_status/1": Policy(64 * 1024),
    "caws.follower_status/1": Policy(8 * 1024),
    "caws.can_signals/1": Policy(16 * 1024),
    "caws.trajectory/1": Policy(MAX_PAYLOAD),
}
#: How many publishers an Inbox remembers the last seq of (least recently heard forgotten first).
MAX_PUBLISHERS = 64


class Rejected(MessageError):
    """A payload rejected before or beyond schema validation; ``code`` is a short reason.

    Codes: ``too_large``, ``too_deep``, ``not_json``, ``stale``, ``future``, ``replay``,
    ``error`` (anything unexpected while decoding). Plain :class:`MessageError` is ``schema``.
    """

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code


def policy(schema: str) -> Policy:
    """The policy of ``schema`` (an unknown schema gets the global size limit only)."""
    return POLICIES.get(schema) or Policy(MAX_PAYLOAD)


def payload_size(payload: Any) -> int:
    """Length in bytes of a payload: bytes-like, str (UTF-8 length bound) or zenoh ``ZBytes``.

    ``len(ZBytes)`` reads the buffer's length without copying it (zenoh-python 1.x), so the size
    check happens before ``to_bytes()`` copies megabytes in a zenoh callback.
    """
    if isinstance(payload, memoryview):
        return payload.nbytes
    return len(payload)


def _reject_constant(token: str) -> Any:
    raise ValueError(f"non-finite number {token} is not valid JSON")


def decode(schema: str, payload: Any) -> dict[str, Any]:
    """Parse and validate one payload (bytes-like, str or zenoh ``ZBytes``).

    The size limit of the schema's :class:`Policy` is checked first, before any copy or parse.

    :raises MessageError: too large (:class:`Rejected` ``too_large``), too deeply nested
        (``too_deep``), not UTF-8 JSON (``not_json``), not an object, or invalid for ``schema``.
    """
    limit = policy(schema).max_bytes
    size = payload_size(payload)
    if size > limit:
        raise Rejected("too_large", f"payload of {size} bytes exceeds the {limit} bytes of {schema}")
    try:
        if isinstance(payload, str):
            text = payload
            if len(text.encode("utf-8")) > limit:
                raise Rejected("too_large", f"payload exceeds the {limit} bytes of {schema}")
        else:
            raw = payload.to_bytes() if hasattr(payload, "to_bytes") else bytes(payload)
            text = raw.decode("utf-8")
        obj = json.loads(text, parse_constant=_reject_constant)
    except RecursionError:
        raise Rejected("too_deep", "payload nests too deeply to parse") from None
    except (UnicodeDecodeError, ValueError) as exc:
        raise Rejected("not_json", f"not a UTF-8 JSON document: {exc}") from None
    return validate(schema, obj)


def encode(schema: str, obj: Mapping[str, Any]) -> bytes:
    """Validate and serialise a message (``schema`` is set from the argument).

    :raises MessageError: the message would be invalid (a bug in the sender: fail loudly).
    """
    doc = {"schema": schema, **{k: v for k, v in obj.items() if k != "schema"}}
    validate(schema, doc)
    return json.dumps(doc, allow_nan=False, separators=(",", ":")).encode("utf-8")


def new_src() -> str:
    """A random 64-bit publisher id (16 hex digits)."""
    return secrets.token_hex(8)


@dataclass
class Outbox:
    """Fills ``seq``, ``stamp`` and ``src`` for one publisher of one schema.

    ``src`` is random per instance (zenoh-python 1.x leaves ``Sample.source_info`` empty unless the
    sender sets it, so the payload carries the id): a restarted publisher is a new publisher, and
    its ``seq`` may start again at 0 without being taken for a replay.
    """

    schema: str
    clock: Callable[[], float] = time.time
    seq: int = 0
    src: str = field(default_factory=new_src)

    def make(self, **fields: Any) -> bytes:
        """Encode the next message of this publisher."""
        doc = {"seq": self.seq, "stamp": self.clock(), "src": self.src, **fields}
        payload = encode(self.schema, doc)
        self.seq += 1
        return payload


@dataclass
class Inbox:
    """Decodes one subscription's payloads, counting rejections and logging once per burst.

    Thread-safe (zenoh callbacks run on zenoh's threads). ``burst_s``: a rejection is logged
    at most once per this many seconds, with the number suppressed since. ``policy`` defaults to
    the schema's entry in :data:`POLICIES`; ``wall`` is the clock stamps are compared with and
    ``clock`` the monotonic one that ages out publishers' seq memory.

    Counters: ``accepted``, ``rejected`` (total), ``reasons`` (short code → count: ``too_large``,
    ``too_deep``, ``not_json``, ``schema``, ``stale``, ``future``, ``replay``, ``error``) and
    ``last_reason`` (the full text of the latest rejection).

    Seq memory: the last accepted ``seq`` per publisher is forgotten after ``seq_memory_s`` of
    silence from it (default: the stamp window plus 1 s; replays heard count as not silent), so
    an anonymous publisher that restarts from 0 is accepted again — a replay of its old messages
    is stale by then. (A sender that forges a fresh stamp and a new ``src`` is not a replay this
    can catch: that needs authentication, e.g. zenoh's TLS and access control.)
    """

    schema: str
    name: str = ""
    burst_s: float = 5.0
    policy: Policy | None = None
    wall: Callable[[], float] = time.time
    clock: Callable[[], float] = time.monotonic
    seq_memory_s: float | None = None
    accepted: int = 0
    rejected: int = 0
    reasons: Counter[str] = field(default_factory=Counter)
    last_reason: str = ""
    _burst: BurstLog | None = field(default=None, repr=False)
    _seen: OrderedDict[str, tuple[int, float]] = field(default_factory=OrderedDict, repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def __post_init__(self) -> None:
        if self.policy is None:
            self.policy = policy(self.schema)
        if self.seq_memory_s is None:
            p = self.policy
            self.seq_memory_s = (p.max_age_s or 0.0) + (p.max_ahead_s or 0.0) + 1.0

    def decode(self, payload: Any) -> dict[str, Any] | None:
        """The validated message, or None (counted and logged) when it is bad.

        ``payload``: bytes-like, str or zenoh ``ZBytes`` (its size is checked before a copy).
        Never raises: any failure while decoding is a counted rejection.
        """
        try:
            msg = decode(self.schema, payload)
            self._admit(msg)
        except MessageError as exc:
            self._reject(getattr(exc, "code", "schema"), str(exc))
            return None
        except RecursionError:
            self._reject("too_deep", "payload nests too deeply")
            return None
        except Exception as exc:  # a decoder must never take its caller's thread down
            self._reject("error", f"{type(exc).__name__}: {exc}")
            return None
        with self._lock:
            self.accepted += 1
        return msg

    def decode_sample(self, sample: zenoh.Sample) -> dict[str, Any] | None:
        """:meth:`decode` of a zenoh sample's payload without copying an oversized one first."""
        try:
            payload = sample.payload
        except Exception as exc:
            self._reject("error", f"sample without a payload: {exc}")
            return None
        return self.decode(payload)

    def _admit(self, msg: dict[str, Any]) -> None:
        """Apply the stamp window and the seq order; raises :class:`Rejected`."""
        p = self.policy
        assert p is not None
        if self.schema == "caws.estop/1" and msg.get("engage") is True:
            # Engaging is always safe, even as a replay: never refuse it. Its seq still counts,
            # so a CLEAR replayed from before it is out of order.
            self._check_seq(msg, enforce=False)
            return
        stamp = msg.get("stamp")
        if stamp is not None and (p.max_age_s is not None or p.max_ahead_s is not None):
            now = self.wall()
            if p.max_age_s is not None and stamp < now - p.max_age_s:
                raise Rejected("stale", f"stamp {now - stamp:.3f} s old (limit {p.max_age_s:g} s; "
                                        "are the hosts' clocks synchronised?)")
            if p.max_ahead_s is not None and stamp > now + p.max_ahead_s:
                raise Rejected("future", f"stamp {stamp - now:.3f} s ahead of this host's clock "
                                         f"(limit {p.max_ahead_s:g} s; are the clocks synchronised?)")
        if p.increasing_seq:
            self._check_seq(msg, enforce=True)

    def _check_seq(self, msg: dict[str, Any], *, enforce: bool) -> None:
        seq = msg.get("seq")
        if not isinstance(seq, int):
            return
        src = msg.get("src") or ""
        now = self.clock()
        with self._lock:
            last = self._seen.get(src)
            if last is not None and now - last[1] > (self.seq_memory_s or 0.0):
                last = None  # forgotten: anything it could replay is stale by now
            if last is not None and seq <= last[0]:
                # a publisher heard replaying is not silent: keep remembering its last seq
                self._seen[src] = (last[0], now)
                if enforce:
                    raise Rejected("replay", f"seq {seq} is not above {last[0]}, the last one from "
                                             f"publisher {src or '(anonymous)'}")
                return
            self._seen[src] = (seq, now)
            self._seen.move_to_end(src)
            while len(self._seen) > MAX_PUBLISHERS:
                self._seen.popitem(last=False)

    def _reject(self, code: str, reason: str) -> None:
        with self._lock:
            self.rejected += 1
            self.reasons[code] += 1
            self.last_reason = reason
            if self._burst is None:
                self._burst = BurstLog(log, self.burst_s)
        # one key per inbox: a flood of any rejection on this key expression logs once per burst
        self._burst.warning("rejected", "rejected %s message on %s [%s]: %s", self.schema, self.name or "?", code,
                            reason)
