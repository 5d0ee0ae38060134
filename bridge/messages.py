"""JSON message schemas of the zenoh interface (DESIGN §4, a contract).

Every payload is a UTF-8 JSON object with ``"schema": "<name>/<version>"``, a sequence number
``seq`` (int ≥ 0, per publisher) and a timestamp ``stamp`` (s since the Unix epoch, the sender's
wall clock). Decoding validates types, ranges and finiteness; a bad payload raises
:class:`~bridge.errors.MessageError` with the reason. Subscribers use :class:`Inbox`, which counts
rejections and logs them once per burst, so a flood of bad messages is never fatal nor noisy.

JSON keeps every message readable with any zenoh tool and any language; the rates are low.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from bridge.errors import MessageError

log = logging.getLogger(__name__)

#: Bounds that no sane message exceeds; the VCU applies the vehicle's own, tighter limits.
MAX_SPEED = 100.0  # m/s
MAX_YAW_RATE = 100.0  # rad/s
MAX_COORD = 1.0e6  # m
MAX_PAYLOAD = 16 * 1024 * 1024  # bytes (a trajectory of thousands of knots fits)

MODES = ("INIT", "ACTIVE", "TIMEOUT", "ESTOP", "FAULT")
FOLLOWER_STATES = ("idle", "tracking", "arrived", "failed", "stopped")
METHODS = ("c-aws", "omni", "s-aws", "search")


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


_COMMON = {"seq": Field("int", lo=0, hi=2**63 - 1), "stamp": _num(0.0, 1.0e11)}
_POSE = {"x": _num(-MAX_COORD, MAX_COORD), "y": _num(-MAX_COORD, MAX_COORD), "yaw": _num(-1e3, 1e3)}
_TWIST = {
    "vx": _num(-MAX_SPEED, MAX_SPEED),
    "vy": _num(-MAX_SPEED, MAX_SPEED),
    "wz": _num(-MAX_YAW_RATE, MAX_YAW_RATE),
}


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
        "mode": Field("str", choices=MODES),
        "limits": Field("dict"),  # name → bool: steer_angle, steer_rate, wheel_speed, wheel_accel
        "faults": Field("dict"),  # name → bool: cmd_invalid, fb_crc, fb_counter, fb_stale, can_tx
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
    },
    "caws.trajectory/1": {
        "ok": Field("bool"),
        "method": Field("str", required=False),
        "vehicle": Field("str", required=False),
        "seq": Field("int", required=False, lo=0, hi=2**63 - 1),
        "stamp": _num(0.0, 1.0e11, required=False),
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


def _reject_constant(token: str) -> Any:
    raise ValueError(f"non-finite number {token} is not valid JSON")


def decode(schema: str, payload: bytes | bytearray | memoryview | str) -> dict[str, Any]:
    """Parse and validate one payload.

    :raises MessageError: not UTF-8, not JSON, not an object, or invalid for ``schema``.
    """
    if len(payload) > MAX_PAYLOAD:
        raise MessageError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    try:
        text = payload if isinstance(payload, str) else bytes(payload).decode("utf-8")
        obj = json.loads(text, parse_constant=_reject_constant)
    except (UnicodeDecodeError, ValueError) as exc:
        raise MessageError(f"not a UTF-8 JSON document: {exc}") from None
    return validate(schema, obj)


def encode(schema: str, obj: Mapping[str, Any]) -> bytes:
    """Validate and serialise a message (``schema`` is set from the argument).

    :raises MessageError: the message would be invalid (a bug in the sender: fail loudly).
    """
    doc = {"schema": schema, **{k: v for k, v in obj.items() if k != "schema"}}
    validate(schema, doc)
    return json.dumps(doc, allow_nan=False, separators=(",", ":")).encode("utf-8")


@dataclass
class Outbox:
    """Fills ``seq`` and ``stamp`` for one publisher of one schema."""

    schema: str
    clock: Callable[[], float] = time.time
    seq: int = 0

    def make(self, **fields: Any) -> bytes:
        """Encode the next message of this publisher."""
        doc = {"seq": self.seq, "stamp": self.clock(), **fields}
        payload = encode(self.schema, doc)
        self.seq += 1
        return payload


@dataclass
class Inbox:
    """Decodes one subscription's payloads, counting rejections and logging once per burst.

    Thread-safe (zenoh callbacks run on zenoh's threads). ``burst_s``: a rejection is logged
    at most once per this many seconds, with the number suppressed since.
    """

    schema: str
    name: str = ""
    burst_s: float = 5.0
    accepted: int = 0
    rejected: int = 0
    reasons: Counter[str] = field(default_factory=Counter)
    _last_log: float = field(default=-math.inf, repr=False)
    _suppressed: int = field(default=0, repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def decode(self, payload: bytes | bytearray | memoryview | str) -> dict[str, Any] | None:
        """The validated message, or None (counted and logged) when it is bad."""
        try:
            msg = decode(self.schema, payload)
        except MessageError as exc:
            self._reject(str(exc))
            return None
        with self._lock:
            self.accepted += 1
        return msg

    def _reject(self, reason: str) -> None:
        now = time.monotonic()
        with self._lock:
            self.rejected += 1
            self.reasons[reason.split(":")[0]] += 1
            if now - self._last_log < self.burst_s:
                self._suppressed += 1
                return
            suppressed, self._suppressed, self._last_log = self._suppressed, 0, now
        more = f" ({suppressed} more suppressed)" if suppressed else ""
        log.warning("rejected %s message on %s: %s%s", self.schema, self.name or "?", reason, more)
