"""An independent checker of recorded CAN frames against a vehicle file (used by tests and the benchmark).

Independent on purpose: it shares no code with the VCU or with ``bridge``'s codec and vehicle
loader. It reads the vehicle TOML itself (``tomllib``), decodes frames with cantools straight from
the DBC, and checks the CRC with its own bit-by-bit CRC-8 — so a bug in the stack's shared code
cannot hide in both the thing tested and the test.

What it checks, per wheel, over the ``WHEEL_CMD_<wheel>`` frames in the order recorded:

* **angle**: ``steer_min ≤ STEER_ANGLE ≤ steer_max`` of the wheel;
* **speed**: ``|WHEEL_SPEED| ≤ wheel_speed``;
* **rate**: ``|ΔSTEER_ANGLE| ≤ steer_rate · min(period, Δt + time_tolerance)`` between consecutive
  frames of the wheel;
* **accel**: ``|ΔWHEEL_SPEED| ≤ wheel_accel · min(period, Δt + time_tolerance)``;
* optionally (``integrity=True``) **checksum** (CRC-8 SAE J1850 over ID + payload) and **counter**
  (+1 mod 16 between consecutive frames of a message).

The time term: ``period`` (the DBC's cycle time unless given) caps what one frame may change — the
contract a wheel module sees; ``Δt`` is the frames' timestamp difference, which catches bursts.
``time_tolerance`` absorbs the send-time jitter of a real-time sender (0 for lockstep runs,
whose timestamps are exact). Angles are plain numbers (servos have stops): no wrapping.

It also tallies the ``VCU_STATUS`` frames it sees (modes, flags), so a test can ask whether a LIMIT
flag was raised. Usage::

    checker = LimitChecker("baggage_carrier")
    for msg in frames:
        checker.add(msg)
    report = checker.report()
    assert report.ok, report.summary()
"""

from __future__ import annotations

import math
import sys
from collections import Counter
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from importlib.resources import files
from pathlib import Path
from typing import Any

import can
import cantools

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = ["LimitChecker", "Report", "VehicleLimits", "Violation", "crc8_sae_j1850"]

#: Float slack of the comparisons (far below one DBC unit: 0.01° and 0.001 m/s).
ANGLE_TOL_DEG = 1e-6
SPEED_TOL = 1e-7


def _default_dbc() -> Path:
    """The bus's DBC: ``$CAWS_DBC`` or the shipped one (the path only; the checker parses it itself)."""
    from dbc import active_path

    return active_path()


def _preset(name: str) -> Path:
    return Path(str(files("bridge").joinpath("vehicles", f"{name}.toml")))


def _crc8_bitwise(data: bytes) -> int:
    """CRC-8 SAE J1850 (poly 0x1D, init 0xFF, no reflection, xorout 0xFF), bit by bit: the
    definition, written here independently of :mod:`bridge.can.crc` (the checker trusts no code
    of the stack it checks)."""
    crc = 0xFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


def _register_table() -> tuple[int, ...]:
    """Each register value's successor after one byte, from the bitwise definition above: feeding
    the byte ``r`` into a register holding 0 runs the same eight steps (the register is ``r`` after
    the XOR either way); undo the init and the final XOR of :func:`_crc8_bitwise` around it."""
    return tuple(_crc8_bitwise(bytes([r ^ 0xFF])) ^ 0xFF for r in range(256))


_TABLE = _register_table()


def crc8_sae_j1850(data: bytes) -> int:
    """CRC-8 SAE J1850 of ``data``: :func:`_crc8_bitwise`'s value, one table look-up per byte (the
    checker computes one per frame it sees: bit by bit it was ~3 % of a lockstep trial)."""
    crc = 0xFF
    table = _TABLE
    for byte in data:
        crc = table[crc ^ byte]
    return crc ^ 0xFF


@dataclass(frozen=True)
class VehicleLimits:
    """The limits of a vehicle file, read with tomllib (degrees for angles)."""

    name: str
    wheel_speed: float  #: m/s
    wheel_accel: float  #: m/s²
    steer_rate_deg: float  #: deg/s
    steer_min_deg: Mapping[str, float]
    steer_max_deg: Mapping[str, float]

    @classmethod
    def load(cls, vehicle: str | Path) -> VehicleLimits:
        """A preset name (``baggage_carrier``) or a path of a vehicle TOML file."""
        path = Path(vehicle)
        if not path.exists() and not str(vehicle).endswith(".toml"):
            path = _preset(str(vehicle))
        data = tomllib.loads(path.read_text(encoding="utf-8"))
        lim = data["limits"]

        def angle(table: Mapping[str, Any], stem: str) -> float:
            if f"{stem}_deg" in table:
                return float(table[f"{stem}_deg"])
            return math.degrees(float(table[f"{stem}_rad"]))

        if "steer_rate_degps" in lim:
            rate = float(lim["steer_rate_degps"])
        else:
            rate = math.degrees(float(lim["steer_rate_radps"]))
        return cls(
            name=str(data["name"]),
            wheel_speed=float(lim["wheel_speed_mps"]),
            wheel_accel=float(lim["wheel_accel_mps2"]),
            steer_rate_deg=rate,
            steer_min_deg={w["name"]: angle(w, "steer_min") for w in data["wheels"]},
            steer_max_deg={w["name"]: angle(w, "steer_max") for w in data["wheels"]},
        )


@dataclass(frozen=True)
class Violation:
    """One broken limit."""

    kind: str  #: angle, speed, rate, accel, dlc, checksum, counter, decode
    wheel: str
    index: int  #: position of the frame in the recording
    t: float  #: the frame's time
    value: float
    limit: float

    def __str__(self) -> str:
        return f"{self.kind} wheel {self.wheel} frame #{self.index} t={self.t:.4f}: {self.value!r} > {self.limit!r}"


@dataclass
class Report:
    """Result of a check."""

    violations: list[Violation] = field(default_factory=list)
    frames: Counter[str] = field(default_factory=Counter)  #: WHEEL_CMD frames per wheel
    #: largest fraction of each allowance used (1.0 = exactly at the limit)
    peak: dict[str, float] = field(default_factory=lambda: dict.fromkeys(("angle", "speed", "rate", "accel"), 0.0))
    modes: Counter[str] = field(default_factory=Counter)  #: VCU_STATUS MODE values seen
    flags: Counter[str] = field(default_factory=Counter)  #: VCU_STATUS flags seen set (frame count)
    status_frames: int = 0

    @property
    def ok(self) -> bool:
        return not self.violations

    def summary(self, limit: int = 10) -> str:
        head = (
            f"{sum(self.frames.values())} wheel frames {dict(self.frames)}, {len(self.violations)} violations; "
            f"peak use {', '.join(f'{k} {v:.3f}' for k, v in self.peak.items())}"
        )
        return "\n".join([head, *(str(v) for v in self.violations[:limit])])


@dataclass
class _Last:
    angle: float
    speed: float
    t: float


class LimitChecker:
    """Feed frames with :meth:`add`; :meth:`report` says what broke.

    :param vehicle: preset name or TOML path.
    :param dbc: DBC path (default: the shipped ``caws.dbc``).
    :param period_s: the cap of one frame's change; default the DBC cycle time of WHEEL_CMD.
    :param time_tolerance_s: added to each frame interval (send-time jitter of a real-time sender).
    :param integrity: also check CHECKSUM and COUNTER of every DBC frame added.
    """

    def __init__(
        self,
        vehicle: str | Path,
        *,
        dbc: str | Path | None = None,
        period_s: float | None = None,
        time_tolerance_s: float = 0.0,
        integrity: bool = True,
    ) -> None:
        self.vehicle = VehicleLimits.load(vehicle)
        db = cantools.database.load_file(str(dbc or _default_dbc()), strict=True)
        if not isinstance(db, cantools.database.can.Database):
            raise ValueError(f"{dbc or _default_dbc()}: not a CAN database (DBC)")
        self.db = db
        self._wheel_of_id: dict[int, str] = {}
        for w in self.vehicle.steer_min_deg:
            m = self.db.get_message_by_name(f"WHEEL_CMD_{w}")
            self._wheel_of_id[m.frame_id] = w
            if period_s is None and m.cycle_time:
                period_s = m.cycle_time / 1000.0
        if period_s is None:
            raise ValueError("no period_s given and the DBC has no cycle time for WHEEL_CMD")
        self.period_s = period_s
        self.time_tolerance_s = time_tolerance_s
        self.integrity = integrity
        self._status_id = self.db.get_message_by_name("VCU_STATUS").frame_id
        self._last: dict[str, _Last] = {}
        self._counters: dict[int, int] = {}
        self._index = 0
        self._report = Report()

    def _decode(self, msg: can.Message, *, choices: bool) -> dict[str, Any]:
        """The frame's signals (plain numbers; choice names for ``choices``); every DBC message is flat."""
        sig = self.db.decode_message(msg.arbitration_id, bytes(msg.data), decode_choices=choices)
        if not isinstance(sig, dict):
            raise TypeError(f"frame 0x{msg.arbitration_id:X}: not a flat message")
        return sig

    def _fail(self, kind: str, wheel: str, t: float, value: float, limit: float) -> None:
        self._report.violations.append(Violation(kind, wheel, self._index, t, value, limit))

    def _check_integrity(self, msg: can.Message, t: float, who: str) -> bool:
        data = bytes(msg.data)
        if len(data) != 8:  # every message of the DBC is 8 bytes: a short frame fails, never crashes
            self._fail("dlc", who, t, float(len(data)), 8.0)
            return False
        crc = crc8_sae_j1850(msg.arbitration_id.to_bytes(2, "big") + data[:-1])
        if crc != data[-1]:
            self._fail("checksum", who, t, float(data[-1]), float(crc))
            return False
        counter = data[6] & 0x0F  # COUNTER: bits 48..51 in every message of the DBC
        last = self._counters.get(msg.arbitration_id)
        if last is not None and counter != (last + 1) % 16:
            self._fail("counter", who, t, float(counter), float((last + 1) % 16))
        self._counters[msg.arbitration_id] = counter
        return True

    def add(self, msg: can.Message, t: float | None = None) -> None:
        """Check one frame (frames of other IDs than WHEEL_CMD_* / VCU_STATUS are skipped).

        :param t: the frame's time (s); default ``msg.timestamp``.
        """
        t = msg.timestamp if t is None else t
        rep = self._report
        try:
            if msg.arbitration_id == self._status_id:
                self._add_status(msg, t)
                return
            wheel = self._wheel_of_id.get(msg.arbitration_id)
            if wheel is None:
                return
            if self.integrity and not self._check_integrity(msg, t, wheel):
                return
            try:
                sig = self._decode(msg, choices=False)
            except Exception:  # a frame that does not decode is a violation too
                self._fail("decode", wheel, t, float("nan"), float("nan"))
                return
            angle, speed = float(sig["STEER_ANGLE"]), float(sig["WHEEL_SPEED"])
            rep.frames[wheel] += 1
            v = self.vehicle
            lo, hi = v.steer_min_deg[wheel], v.steer_max_deg[wheel]
            if angle > hi + ANGLE_TOL_DEG:
                self._fail("angle", wheel, t, angle, hi)
            if angle < lo - ANGLE_TOL_DEG:
                self._fail("angle", wheel, t, angle, lo)
            span = max(abs(lo), abs(hi))
            rep.peak["angle"] = max(rep.peak["angle"], abs(angle) / span if span else 0.0)
            if abs(speed) > v.wheel_speed + SPEED_TOL:
                self._fail("speed", wheel, t, abs(speed), v.wheel_speed)
            rep.peak["speed"] = max(rep.peak["speed"], abs(speed) / v.wheel_speed)
            last = self._last.get(wheel)
            if last is not None:
                dt = min(self.period_s, max(0.0, t - last.t) + self.time_tolerance_s)
                d_angle, d_speed = abs(angle - last.angle), abs(speed - last.speed)
                allow_angle, allow_speed = v.steer_rate_deg * dt, v.wheel_accel * dt
                if d_angle > allow_angle + ANGLE_TOL_DEG:
                    self._fail("rate", wheel, t, d_angle, allow_angle)
                if d_speed > allow_speed + SPEED_TOL:
                    self._fail("accel", wheel, t, d_speed, allow_speed)
                per_frame_a = v.steer_rate_deg * self.period_s
                per_frame_s = v.wheel_accel * self.period_s
                rep.peak["rate"] = max(rep.peak["rate"], d_angle / per_frame_a)
                rep.peak["accel"] = max(rep.peak["accel"], d_speed / per_frame_s)
            self._last[wheel] = _Last(angle, speed, t)
        finally:
            self._index += 1

    def _add_status(self, msg: can.Message, t: float) -> None:
        if self.integrity and not self._check_integrity(msg, t, "VCU_STATUS"):
            return
        sig = self._decode(msg, choices=True)
        rep = self._report
        rep.status_frames += 1
        rep.modes[str(sig["MODE"])] += 1
        for name, value in sig.items():
            if (name.startswith("LIMIT_") or name.startswith("FAULT_")) and int(value):
                rep.flags[name] += 1

    def extend(self, frames: Iterable[can.Message | tuple[can.Message, float]]) -> LimitChecker:
        """Add many frames (messages, or (message, time) pairs); returns self."""
        for item in frames:
            if isinstance(item, tuple):
                self.add(item[0], item[1])
            else:
                self.add(item)
        return self

    def report(self) -> Report:
        """The result so far."""
        return self._report
