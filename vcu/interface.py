"""What goes into and out of the VCU core, and the names it reports — derived from the DBC.

Inputs (:class:`CommandInput`, :class:`FeedbackInput` with :class:`RxFrame`), outputs
(:class:`StepOutput`: frames and a :class:`VcuStatus`), and the vocabulary they share:

* :class:`Mode` — ``VCU_STATUS.MODE``: the VCU names the modes it implements, their numbers come
  from the DBC's ``VAL_`` table (:func:`bridge.can.codec.value_table`); a DBC whose table names a
  mode the VCU does not implement (or lacks one it does) fails at import with one line saying so.
* :data:`LIMIT_NAMES` / :data:`FAULT_NAMES` — the keys of the zenoh status: one per ``LIMIT_*`` /
  ``FAULT_*`` flag of ``VCU_STATUS`` (lower case, prefix dropped), plus the few the CAN frame has no
  bit for (:data:`ZENOH_ONLY_LIMITS`, ``fb_wheel_fault``). :data:`CAN_LIMIT_FLAGS` /
  :data:`CAN_FAULT_FLAGS` map each CAN flag back to the names it reports.

Kept apart from :mod:`vcu.core` so the shells and the lockstep runner see the contract without the
machinery (``vcu.core`` re-exports every name here).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import IntEnum
from types import MappingProxyType

import can

from bridge.can.codec import ESTOP, VCU_STATUS, WHEEL_FB, WHEELS, DbcContractError, shipped_model, value_table

__all__ = [
    "CAN_FAULT_FLAGS",
    "CAN_LIMIT_FLAGS",
    "CMD_AGE_MAX_MS",
    "ESTOP_REQUESTS",
    "FAULT_NAMES",
    "LATCHED_FAULTS",
    "LIMIT_NAMES",
    "STATE_FAULTS",
    "WHEEL_FAULTS_STOPPING",
    "ZENOH_ONLY_LIMITS",
    "CommandInput",
    "EstopRequest",
    "FeedbackInput",
    "Mode",
    "RxFrame",
    "StepOutput",
    "TwistCommand",
    "VcuStatus",
    "WheelOutput",
]


def _require_choices(message: str, signal: str, names: frozenset[str], exact: bool = False) -> Mapping[str, int]:
    """The DBC's ``VAL_`` table of ``message.signal``, checked to name what the VCU relies on."""
    table = value_table(message, signal)
    missing = sorted(names - set(table))
    extra = sorted(set(table) - names) if exact else []
    if missing or extra:
        raise DbcContractError(
            f"{message}.{signal}: the DBC's VAL_ table {dict(table)} "
            + (f"lacks {missing} " if missing else "")
            + (f"has {extra} the VCU does not implement " if extra else "")
            + "(vcu/interface.py names the values the VCU uses: change both together)"
        )
    return table


_MODES = _require_choices(VCU_STATUS, "MODE", frozenset({"INIT", "ACTIVE", "TIMEOUT", "ESTOP", "FAULT"}), exact=True)


class Mode(IntEnum):
    """``VCU_STATUS.MODE``: the names are the VCU's, the numbers the DBC's ``VAL_`` table."""

    INIT = _MODES["INIT"]
    ACTIVE = _MODES["ACTIVE"]
    TIMEOUT = _MODES["TIMEOUT"]
    ESTOP = _MODES["ESTOP"]
    FAULT = _MODES["FAULT"]


#: WHEEL_FB FAULT values that stop the vehicle (the module itself says it cannot steer or drive).
#: CMD_TIMEOUT / CMD_INVALID are about our frames (expected at start-up) and are only counted.
WHEEL_FAULTS_STOPPING = frozenset({"STEER_FAULT", "DRIVE_FAULT"})
for _w in WHEELS:
    _require_choices(WHEEL_FB[_w], "FAULT", WHEEL_FAULTS_STOPPING)
#: ``ESTOP.REQUEST`` values the VCU acts on.
ESTOP_REQUESTS = frozenset({"ENGAGE", "CLEAR"})
_require_choices(ESTOP, "REQUEST", ESTOP_REQUESTS)

#: ``CMD_AGE`` saturates here (ms); it also means "never received" (the DBC maximum).
CMD_AGE_MAX_MS = int(shipped_model().signal_specs(VCU_STATUS)["CMD_AGE"].maximum)

_STATUS_SIGNALS = tuple(shipped_model().signal_specs(VCU_STATUS))
_CAN_LIMITS = tuple(s.removeprefix("LIMIT_").lower() for s in _STATUS_SIGNALS if s.startswith("LIMIT_"))
_CAN_FAULTS = tuple(s.removeprefix("FAULT_").lower() for s in _STATUS_SIGNALS if s.startswith("FAULT_"))

#: Limits the zenoh status reports that CAN has no bit for → the CAN limit whose bit carries them:
#: S-AWS's dropped vy is a steering-geometry limit and the yaw-rate limit slows the wheels, so
#: they are reported on the nearest bit rather than hidden from CAN listeners.
ZENOH_ONLY_LIMITS: Mapping[str, str] = MappingProxyType({"yaw_rate": "wheel_speed", "vy_dropped": "steer_angle"})
#: Keys of :attr:`VcuStatus.limits` (zenoh status): one per ``LIMIT_*`` of VCU_STATUS, then
#: :data:`ZENOH_ONLY_LIMITS`.
LIMIT_NAMES: tuple[str, ...] = (*_CAN_LIMITS, *ZENOH_ONLY_LIMITS)
#: Keys of :attr:`VcuStatus.faults`: one per ``FAULT_*`` of VCU_STATUS, and ``fb_wheel_fault`` (a
#: wheel module's STEER/DRIVE fault: it stops the VCU as MODE FAULT, CAN listeners read it from
#: the WHEEL_FB frames themselves), kept with the other feedback faults.
FAULT_NAMES: tuple[str, ...] = tuple(
    name for f in _CAN_FAULTS for name in ((f, "fb_wheel_fault") if f == "fb_stale" else (f,))
)
#: ``LIMIT_*`` signal of VCU_STATUS → the :data:`LIMIT_NAMES` it reports (any of them set sets it).
CAN_LIMIT_FLAGS: Mapping[str, tuple[str, ...]] = MappingProxyType({
    f"LIMIT_{n.upper()}": (n, *(z for z, on in ZENOH_ONLY_LIMITS.items() if on == n)) for n in _CAN_LIMITS
})
#: ``FAULT_*`` signal of VCU_STATUS → the :data:`FAULT_NAMES` entry it reports.
CAN_FAULT_FLAGS: Mapping[str, str] = MappingProxyType({f"FAULT_{n.upper()}": n for n in _CAN_FAULTS})
#: Faults that describe a state (reported as they are now); the others are events since the last
#: report ("since the last VCU_STATUS", DBC comments).
STATE_FAULTS = frozenset({"cmd_invalid", "fb_stale", "fb_wheel_fault", "foreign_cmd", "fb_mismatch"})
#: Faults that latch MODE FAULT until an E-stop CLEAR (a reset an operator gives on purpose): the
#: bus itself is not trustworthy (:attr:`VcuConfig.foreign_quiet_s`) or a wheel does not do what it
#: is told (:attr:`VcuConfig.mismatch_time_s`) — neither heals by waiting.
LATCHED_FAULTS = ("foreign_cmd", "fb_mismatch")
for _name in (*STATE_FAULTS, *LATCHED_FAULTS):
    if _name not in FAULT_NAMES:
        raise DbcContractError(f"VCU_STATUS has no FAULT_{_name.upper()} flag, which the VCU reports")


@dataclass(frozen=True, slots=True)
class TwistCommand:
    """A body-twist command as received (not yet validated: may be NaN or absurd)."""

    vx: float  #: m/s, body frame, forward +
    vy: float  #: m/s, body frame, left +
    wz: float  #: rad/s, counter-clockwise +
    t: float  #: s, receive time (core time base)
    #: steer only: turn the wheels to this twist's angles (its direction; the magnitude does not
    #: matter) and hold them there at zero wheel speed — pre-steering at rest without scrubbing
    align: bool = False
    #: s, when the publisher sent it (its ``stamp``) in the core time base; None = ``t``. A twist
    #: is obeyed only if it was *sent* after the VCU started and after the last E-stop clear or
    #: fault recovery: one in flight across a restart or a clear must not resume a drive.
    sent_t: float | None = None

    @property
    def issued_t(self) -> float:
        """When the command was issued (``sent_t``, else the receive time)."""
        return self.t if self.sent_t is None else min(self.sent_t, self.t)


@dataclass(frozen=True, slots=True)
class EstopRequest:
    """An E-stop request from zenoh (``caws.estop/1``); CAN ``ESTOP`` frames come as raw frames."""

    engage: bool  #: True = engage (latch), False = clear
    t: float  #: s, receive time
    source: str = "zenoh"


@dataclass(frozen=True, slots=True)
class CommandInput:
    """Commands received since the previous step, oldest first."""

    twists: tuple[TwistCommand, ...] = ()
    estops: tuple[EstopRequest, ...] = ()
    #: twist payloads the shell rejected since the last step (malformed, oversized, stale, from
    #: the future, replayed): they raise ``cmd_invalid`` like an invalid twist, unless a valid one
    #: arrived too
    rejected: int = 0


@dataclass(frozen=True, slots=True)
class RxFrame:
    """A CAN frame as received from the bus, with its receive time (core time base)."""

    msg: can.Message
    t: float


@dataclass(frozen=True, slots=True)
class FeedbackInput:
    """What came back from the bus since the previous step.

    :ivar frames: received frames, oldest first (WHEEL_FB_*, ESTOP; anything else is counted).
    :ivar tx_failed: names of frames returned by the *previous* step that could not be sent.
    :ivar tx_times: name → when each frame of the previous step actually left (after ``bus.send``
        returned, core time base). The limits of the next frame count from there, not from the
        step time: a send that was late must not let the next frame follow it closely with a full
        period's change (the limits hold between frames *as timed on the bus*).
    """

    frames: tuple[RxFrame, ...] = ()
    tx_failed: frozenset[str] = frozenset()
    tx_times: Mapping[str, float] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class WheelOutput:
    """One wheel's set-point as put in its frame."""

    name: str  #: wheel name (FL, FR, RL, RR)
    steer: float  #: rad
    speed: float  #: m/s, signed contact speed along the heading
    enable: bool
    steer_raw: int  #: STEER_ANGLE in raw DBC units (0.01°)
    speed_raw: int  #: WHEEL_SPEED in raw DBC units (0.001 m/s)


@dataclass(frozen=True, slots=True)
class VcuStatus:
    """The VCU's state after one step (what ``caws/<robot>/vcu/status`` publishes).

    :ivar mode: the mode this step ran in.
    :ivar limits: :data:`LIMIT_NAMES` → whether the limit acted *this step*.
    :ivar faults: :data:`FAULT_NAMES` → state faults as they are now, event faults if they
        happened this step.
    :ivar cmd_age_s: s since the last accepted twist was received; None if none ever was.
    :ivar counters: cumulative counts (commands, frames, errors).
    :ivar wheels: the set-points of this step's frames (vehicle order); the last sent values
        when this step sent no wheel frame.
    :ivar t: s, the step time.
    """

    mode: Mode
    limits: Mapping[str, bool]
    faults: Mapping[str, bool]
    cmd_age_s: float | None
    counters: Mapping[str, int]
    wheels: tuple[WheelOutput, ...]
    t: float

    def to_message(self) -> dict[str, object]:
        """The fields of a ``caws.vcu_status/1`` message (``Outbox.make(**status.to_message())``)."""
        return {
            "mode": self.mode.name,
            "limits": dict(self.limits),
            "faults": dict(self.faults),
            "cmd_age_s": self.cmd_age_s,
            "counters": dict(self.counters),
            "wheels": [
                {"name": w.name, "steer": w.steer, "speed": w.speed, "enable": w.enable} for w in self.wheels
            ],
        }


@dataclass(frozen=True, slots=True)
class StepOutput:
    """Frames to send this cycle (WHEEL_CMD FL, FR, RL, RR, then VCU_STATUS) and the status."""

    frames: tuple[can.Message, ...]
    status: VcuStatus
