"""DBC codec of the C-AWS CAN bus: validation, counters and checksums around cantools.

The DBC (:mod:`dbc`) says *where* the bits are; this module adds what a DBC cannot say and what a
safety-relevant bus needs (opendbc-style: counter and checksum handling live in the codec, keyed by
the signal names ``COUNTER`` and ``CHECKSUM``, never in application code):

* :class:`CanCodec` resolves every message and signal once, at start-up, and raises
  :class:`DbcContractError` if the DBC lacks something the stack relies on, so a bad DBC fails at
  launch, not on the first frame of a manoeuvre.
* :meth:`CanCodec.encode` validates *before* cantools sees the values: cantools lets NaN through its
  range checks (and crashes on it with a bare ``ValueError``), and with ``strict=False`` it encodes
  out-of-range values silently. Every rejection is a typed :class:`SignalError` naming message,
  signal, value and limit. It then fills the rolling ``COUNTER`` and the CRC-8 ``CHECKSUM``.
* :meth:`CanCodec.decode` is stateless: ID, DLC, CRC and range checks, then plain Python values.
* :class:`FrameReceiver` is the stateful receive side, one per receiving node: counter sequence
  (repeated / skipped), freshness (:meth:`FrameReceiver.stale` after 10 cycle times) and error
  statistics. Time is always passed in (no clock reads), so it runs in lockstep simulations and
  tests deterministically.

Frame CRC: CRC-8 SAE J1850 (:mod:`bridge.can.crc`) over the 11-bit ID as 2 bytes big-endian followed by
every payload byte except the CHECKSUM byte (the last one).
"""

from __future__ import annotations

import difflib
import logging
import math
import numbers
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from decimal import Decimal
from enum import Enum
from types import MappingProxyType

import can
import cantools
from cantools.database.can import Database, Message, Signal

from bridge.can.crc import CRC8_J1850_INIT, CRC8_J1850_TABLE, CRC8_J1850_XOROUT, crc8_j1850_update, id_bytes
from bridge.errors import CodecError

__all__ = [
    "CHECKSUM",
    "COUNTER",
    "ESTOP",
    "EXPECTED_SIGNALS",
    "MAX_COUNTER_FAULTS",
    "STALE_CYCLES",
    "VCU_STATUS",
    "WHEELS",
    "WHEEL_CMD",
    "WHEEL_FB",
    "CanCodec",
    "ChecksumError",
    "CounterError",
    "CounterErrorKind",
    "DbcContractError",
    "DecodedFrame",
    "DlcError",
    "FrameError",
    "FrameReceiver",
    "MissingSignalError",
    "NonFiniteSignalError",
    "RxStats",
    "SignalError",
    "SignalRangeError",
    "SignalSpec",
    "SignalTypeError",
    "UnknownFrameError",
    "UnknownMessageError",
    "UnknownSignalError",
]

logger = logging.getLogger(__name__)

#: Signal names the codec owns (opendbc convention: recognised by name).
COUNTER = "COUNTER"
CHECKSUM = "CHECKSUM"

#: Wheel order of the whole stack (DESIGN §3): front left, front right, rear left, rear right.
WHEELS: tuple[str, ...] = ("FL", "FR", "RL", "RR")
#: Wheel name → name of its command message (VCU → wheel module).
WHEEL_CMD: Mapping[str, str] = MappingProxyType({w: f"WHEEL_CMD_{w}" for w in WHEELS})
#: Wheel name → name of its feedback message (wheel module → VCU).
WHEEL_FB: Mapping[str, str] = MappingProxyType({w: f"WHEEL_FB_{w}" for w in WHEELS})
VCU_STATUS = "VCU_STATUS"
ESTOP = "ESTOP"

_WHEEL_CMD_SIGNALS = frozenset({"STEER_ANGLE", "WHEEL_SPEED", "ENABLE"})
_WHEEL_FB_SIGNALS = frozenset({"STEER_ANGLE", "WHEEL_SPEED", "FAULT"})

#: What the stack relies on (DESIGN §5): message → application signals (COUNTER and CHECKSUM are
#: required in every message on top of these). :class:`CanCodec` refuses a DBC that lacks any.
EXPECTED_SIGNALS: Mapping[str, frozenset[str]] = MappingProxyType(
    {
        **{WHEEL_CMD[w]: _WHEEL_CMD_SIGNALS for w in WHEELS},
        **{WHEEL_FB[w]: _WHEEL_FB_SIGNALS for w in WHEELS},
        VCU_STATUS: frozenset(
            {
                "MODE",
                "LIMIT_STEER_ANGLE",
                "LIMIT_STEER_RATE",
                "LIMIT_WHEEL_SPEED",
                "LIMIT_WHEEL_ACCEL",
                "FAULT_CMD_INVALID",
                "FAULT_FB_CRC",
                "FAULT_FB_COUNTER",
                "FAULT_FB_STALE",
                "FAULT_CAN_TX",
                "FAULT_FOREIGN_CMD",
                "FAULT_FB_MISMATCH",
                "CMD_AGE",
            }
        ),
        ESTOP: frozenset({"REQUEST"}),
    }
)

#: A message is stale after this many cycle times without a valid frame (opendbc / panda use 10).
STALE_CYCLES = 10.0

#: Counter-fault hysteresis of :meth:`FrameReceiver.valid`: +1 per COUNTER error, -1 per frame
#: received in sequence; the message is not valid while the score is at this value (opendbc's
#: ``MAX_BAD_COUNTER``). It keeps a sender with a stuck or erratic counter out, even though each
#: time it goes stale one of its frames is accepted as a "restart".
MAX_COUNTER_FAULTS = 5

#: What an application signal value may be on encode, and is on decode.
SignalValue = float | int | str


# --------------------------------------------------------------------------------------------------
# Errors
# --------------------------------------------------------------------------------------------------


class DbcContractError(CodecError):
    """The DBC lacks a message or signal the stack relies on, or breaks a codec rule.

    Raised by :class:`CanCodec` at construction, so a wrong DBC stops the process at start-up.
    """


class UnknownMessageError(CodecError):
    """A message *name* is not in the DBC (a programming error in the caller)."""

    def __init__(self, name: str, known: Iterable[str]) -> None:
        hint = difflib.get_close_matches(name, list(known), n=1)
        super().__init__(f"unknown CAN message {name!r}" + (f" (did you mean {hint[0]!r}?)" if hint else ""))
        self.name = name


class SignalError(CodecError):
    """A signal value was rejected (base of the per-signal errors).

    :param reason: what is wrong.
    :param message: the CAN message name.
    :param signal: the signal name.
    :param value: the offending value (``None`` when the signal is missing).
    :param limit: the violated bound, if any.
    """

    def __init__(
        self,
        reason: str,
        *,
        message: str,
        signal: str,
        value: object = None,
        limit: float | None = None,
    ) -> None:
        super().__init__(f"{message}.{signal}: {reason}")
        self.message = message
        self.signal = signal
        self.value = value
        self.limit = limit
        self.reason = reason


class MissingSignalError(SignalError):
    """A signal of the message was not given (every application signal is required)."""


class UnknownSignalError(SignalError):
    """A signal name is not in the message, or is one the codec fills itself."""


class SignalTypeError(SignalError):
    """A value is not a number, an unknown choice name, or not integral for an enum / flag."""


class NonFiniteSignalError(SignalError):
    """A value is NaN or infinite."""


class SignalRangeError(SignalError):
    """A value is outside the DBC ``[min|max]`` of its signal (``limit`` is the violated bound)."""


class FrameError(CodecError):
    """A received frame failed a check (base of the receive errors).

    :param reason: what is wrong.
    :param arbitration_id: the frame's ID.
    :param message: the message name, when the ID is known.
    """

    def __init__(self, reason: str, *, arbitration_id: int, message: str | None = None) -> None:
        where = message or f"0x{arbitration_id:03X}"
        super().__init__(f"{where}: {reason}")
        self.arbitration_id = arbitration_id
        self.message = message
        self.reason = reason


class UnknownFrameError(FrameError):
    """The ID is not in the DBC, or the frame is not a classic 11-bit data frame."""


class DlcError(FrameError):
    """The frame's length differs from the DBC's."""

    def __init__(self, *, arbitration_id: int, message: str, expected: int, got: int) -> None:
        super().__init__(f"DLC {got}, expected {expected}", arbitration_id=arbitration_id, message=message)
        self.expected = expected
        self.got = got


class ChecksumError(FrameError):
    """The CHECKSUM byte does not match the CRC of the ID and payload."""

    def __init__(self, *, arbitration_id: int, message: str, expected: int, got: int) -> None:
        super().__init__(
            f"CHECKSUM 0x{got:02X}, expected 0x{expected:02X}", arbitration_id=arbitration_id, message=message
        )
        self.expected = expected
        self.got = got


class CounterErrorKind(str, Enum):
    """Why a COUNTER was rejected."""

    #: Same value as the last frame: a stuck sender or a replayed frame.
    REPEATED = "repeated"
    #: Not last + 1: frames were lost (or inserted / reordered).
    SKIPPED = "skipped"


class CounterError(FrameError):
    """The COUNTER is not the previous one + 1 (mod 16).

    The frame itself passed every other check; it is attached as :attr:`frame` so a caller may still
    look at it (e.g. a VCU may choose to honour an E-stop ENGAGE whatever its counter), but the
    receiver does not store it.
    """

    def __init__(
        self,
        *,
        arbitration_id: int,
        message: str,
        kind: CounterErrorKind,
        expected: int,
        got: int,
        frame: DecodedFrame,
    ) -> None:
        super().__init__(
            f"COUNTER {kind.value}: expected {expected}, got {got}",
            arbitration_id=arbitration_id,
            message=message,
        )
        self.kind = kind
        self.expected = expected
        self.got = got
        self.frame = frame


# --------------------------------------------------------------------------------------------------
# Specs and results
# --------------------------------------------------------------------------------------------------


def _decimals(x: float) -> int:
    """Decimal places needed to print ``x`` exactly as written in the DBC (0.01 → 2, 0.25 → 2)."""
    exponent = Decimal(repr(float(x))).normalize().as_tuple().exponent
    return max(0, -int(exponent))


@dataclass(frozen=True, slots=True)
class SignalSpec:
    """One application signal, as the codec uses it (all derived once from the DBC).

    :ivar name: signal name.
    :ivar minimum: DBC minimum, physical units (the VCU clamps to it).
    :ivar maximum: DBC maximum, physical units.
    :ivar resolution: physical value of one raw step (the DBC factor).
    :ivar offset: DBC offset.
    :ivar unit: DBC unit ("" when none).
    :ivar choices: ``VAL_`` table, choice name → raw value (empty when none).
    :ivar integral: the value must be a whole number (enums and one-bit flags): 0.5 is a bug,
        not something to round.
    :ivar raw_min: ``minimum`` in raw units (range check on decode works on exact integers).
    :ivar raw_max: ``maximum`` in raw units.
    :ivar decimals: decimal places of the physical value (decoded floats are rounded to them, so
        raw 1234 at 0.01 decodes to 12.34, not 12.340000000000002).
    :ivar is_int: the physical value is the raw integer (factor 1, offset 0): decoded as ``int``.
    """

    name: str
    minimum: float
    maximum: float
    resolution: float
    offset: float
    unit: str
    choices: Mapping[str, int]
    integral: bool
    raw_min: int
    raw_max: int
    decimals: int
    is_int: bool
    #: raw value → choice name (the inverse of ``choices``).
    choice_names: Mapping[int, str]

    @classmethod
    def from_signal(cls, message: str, sig: Signal) -> SignalSpec:
        """Build the spec, refusing signals the codec cannot handle safely.

        :raises DbcContractError: if the signal is a float, has no ``[min|max]``, or its range does
            not fit its raw bit width (cantools' strict load does not check the latter).
        """
        where = f"{message}.{sig.name}"
        if sig.is_float:
            raise DbcContractError(f"{where}: IEEE float signals are not supported")
        if sig.minimum is None or sig.maximum is None or sig.minimum > sig.maximum:
            raise DbcContractError(f"{where}: needs a [min|max] range in the DBC")
        scale, offset = float(sig.scale), float(sig.offset)
        if scale <= 0:
            raise DbcContractError(f"{where}: factor must be positive, got {scale}")
        raw_min = round((sig.minimum - offset) / scale)
        raw_max = round((sig.maximum - offset) / scale)
        lo, hi = (
            (-(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1)
            if sig.is_signed
            else (0, (1 << sig.length) - 1)
        )
        if raw_min < lo or raw_max > hi:
            raise DbcContractError(
                f"{where}: range [{sig.minimum}|{sig.maximum}] needs raw [{raw_min}|{raw_max}], "
                f"which does not fit {sig.length} {'signed' if sig.is_signed else 'unsigned'} bits"
            )
        choice_names = {int(raw): str(name) for raw, name in (sig.choices or {}).items()}
        return cls(
            name=sig.name,
            minimum=float(sig.minimum),
            maximum=float(sig.maximum),
            resolution=scale,
            offset=offset,
            unit=sig.unit or "",
            choices=MappingProxyType({name: raw for raw, name in choice_names.items()}),
            integral=bool(choice_names) or sig.length == 1,
            raw_min=raw_min,
            raw_max=raw_max,
            decimals=max(_decimals(scale), _decimals(offset)),
            is_int=scale == 1.0 and offset == 0.0,
            choice_names=MappingProxyType(choice_names),
        )


@dataclass(frozen=True, slots=True)
class DecodedFrame:
    """A frame that passed the codec's checks, with plain Python values.

    :ivar name: message name.
    :ivar arbitration_id: frame ID.
    :ivar signals: application signals (COUNTER and CHECKSUM excluded): ``float`` for scaled
        signals, ``int`` for unscaled ones, ``str`` for values named in a ``VAL_`` table.
        Read-only.
    :ivar counter: the frame's COUNTER.
    :ivar timestamp: the frame's own timestamp (``can.Message.timestamp``, the bus clock).
    """

    name: str
    arbitration_id: int
    signals: Mapping[str, SignalValue]
    counter: int
    timestamp: float

    def __getitem__(self, signal: str) -> SignalValue:
        """Shorthand for ``frame.signals[signal]``."""
        return self.signals[signal]


class _MessageSpec:
    """Everything about one message the hot paths need, resolved once."""

    __slots__ = (
        "checksum_index",
        "counter_mask",
        "crc_init",
        "cycle_time_s",
        "frame_id",
        "length",
        "message",
        "name",
        "required",
        "signals",
    )

    def __init__(self, message: Message) -> None:
        name = message.name
        self.name = name
        self.message = message
        self.frame_id = int(message.frame_id)
        self.length = int(message.length)
        if message.is_extended_frame or message.is_fd or self.frame_id > 0x7FF:
            raise DbcContractError(f"{name}: must be a classic CAN frame with an 11-bit ID")
        if message.is_multiplexed() or message.is_container:
            raise DbcContractError(f"{name}: multiplexed and container messages are not supported")
        if not message.cycle_time or message.cycle_time <= 0:
            raise DbcContractError(f"{name}: needs a GenMsgCycleTime attribute > 0")
        self.cycle_time_s = message.cycle_time / 1000.0
        by_name = {s.name: s for s in message.signals}

        counter = by_name.get(COUNTER)
        if counter is None or counter.is_signed or counter.scale != 1 or counter.offset != 0:
            raise DbcContractError(f"{name}: needs an unsigned, unscaled {COUNTER} signal")
        self.counter_mask = (1 << counter.length) - 1

        checksum = by_name.get(CHECKSUM)
        last_byte_start = 8 * (self.length - 1)
        if (
            checksum is None
            or checksum.length != 8
            or checksum.is_signed
            or checksum.scale != 1
            or checksum.offset != 0
            or checksum.start != last_byte_start
            or checksum.byte_order != "little_endian"
        ):
            raise DbcContractError(
                f"{name}: needs an unsigned 8-bit {CHECKSUM} in the last byte (bit {last_byte_start}, Intel)"
            )
        self.checksum_index = self.length - 1
        # CRC register after the two ID bytes: constant per message, so computed once.
        self.crc_init = crc8_j1850_update(CRC8_J1850_INIT, id_bytes(self.frame_id))

        self.signals: Mapping[str, SignalSpec] = MappingProxyType(
            {
                s.name: SignalSpec.from_signal(name, s)
                for s in message.signals
                if s.name not in (COUNTER, CHECKSUM)
            }
        )
        self.required = frozenset(self.signals)

    def crc(self, data: bytes | bytearray) -> int:
        """CRC of this message's ID and ``data`` without its CHECKSUM byte (the last one)."""
        table = CRC8_J1850_TABLE
        state = self.crc_init
        for i in range(self.checksum_index):
            state = table[state ^ data[i]]
        return state ^ CRC8_J1850_XOROUT


# --------------------------------------------------------------------------------------------------
# Codec
# --------------------------------------------------------------------------------------------------


class CanCodec:
    """Encoder and stateless decoder for the frames of one DBC.

    The encoder keeps one rolling COUNTER per message, so use one codec per transmitting process
    (the VCU, the simulated wheel modules, an E-stop node).

    :param db: the cantools database; default :func:`dbc.load_database` (the shipped DBC, strict).
    :param expected: message → application signals that must exist; default
        :data:`EXPECTED_SIGNALS` (the stack's contract). Pass ``{}`` to use an unrelated DBC.
    :raises DbcContractError: if an expected message or signal is missing, or a message breaks a
        codec rule (11-bit classic frame, ``GenMsgCycleTime`` > 0, COUNTER, CHECKSUM in the last
        byte, integer signals with a ``[min|max]`` that fits their bits).
    """

    def __init__(
        self,
        db: Database | None = None,
        *,
        expected: Mapping[str, Iterable[str]] = EXPECTED_SIGNALS,
    ) -> None:
        if db is None:
            from dbc import load_database

            db = load_database()
        specs = [_MessageSpec(m) for m in db.messages]
        self._by_name: dict[str, _MessageSpec] = {s.name: s for s in specs}
        self._by_id: dict[int, _MessageSpec] = {s.frame_id: s for s in specs}
        if len(self._by_id) != len(specs):
            raise DbcContractError("two messages share an arbitration ID")
        for msg_name, sig_names in expected.items():
            spec = self._by_name.get(msg_name)
            if spec is None:
                raise DbcContractError(f"the DBC has no message {msg_name!r}")
            missing = sorted(set(sig_names) - set(spec.signals))
            if missing:
                raise DbcContractError(f"{msg_name}: the DBC lacks signal(s) {', '.join(missing)}")
        self._tx_counter: dict[str, int] = dict.fromkeys(self._by_name, 0)
        logger.debug("CAN codec ready: %s", ", ".join(f"{s.name}=0x{s.frame_id:03X}" for s in specs))

    # ---- look-ups ------------------------------------------------------------------------------

    @property
    def message_names(self) -> tuple[str, ...]:
        """Names of every message of the DBC, in file order."""
        return tuple(self._by_name)

    def _spec(self, name: str) -> _MessageSpec:
        spec = self._by_name.get(name)
        if spec is None:
            raise UnknownMessageError(name, self._by_name)
        return spec

    def message_id(self, name: str) -> int:
        """Arbitration ID of message ``name``.

        :raises UnknownMessageError: if there is no such message.
        """
        return self._spec(name).frame_id

    def message_name(self, arbitration_id: int) -> str | None:
        """Name of the message with this ID, or ``None``."""
        spec = self._by_id.get(arbitration_id)
        return spec.name if spec else None

    def cycle_time_s(self, name: str) -> float:
        """Nominal period of message ``name`` in seconds (``GenMsgCycleTime``).

        :raises UnknownMessageError: if there is no such message.
        """
        return self._spec(name).cycle_time_s

    def dlc(self, name: str) -> int:
        """Payload length of message ``name`` in bytes."""
        return self._spec(name).length

    def signal_specs(self, name: str) -> Mapping[str, SignalSpec]:
        """Application signals of message ``name`` (without COUNTER and CHECKSUM), read-only."""
        return self._spec(name).signals

    def limits(self, name: str) -> dict[str, tuple[float, float]]:
        """``{signal: (min, max)}`` of message ``name`` in physical units: what the VCU clamps to."""
        return {s.name: (s.minimum, s.maximum) for s in self._spec(name).signals.values()}

    def is_known(self, msg: can.Message) -> bool:
        """Whether ``msg`` is a classic 11-bit data frame with an ID of the DBC."""
        return (
            msg.arbitration_id in self._by_id
            and not msg.is_extended_id
            and not msg.is_remote_frame
            and not msg.is_error_frame
            and not msg.is_fd
        )

    # ---- transmit ------------------------------------------------------------------------------

    def next_counter(self, name: str) -> int:
        """The COUNTER the next :meth:`encode` of ``name`` will use when none is given."""
        return self._tx_counter[self._spec(name).name]

    def reset_counters(self) -> None:
        """Restart every transmit COUNTER at 0 (a restarted node)."""
        for name in self._tx_counter:
            self._tx_counter[name] = 0

    def _validate(self, spec: _MessageSpec, signals: Mapping[str, SignalValue]) -> dict[str, float | int]:
        """Check every value against the DBC; return numbers cantools can encode strictly.

        :raises SignalError: the first problem found, unknown names first (a typo also shows up as a
            missing signal, and the unknown name is the more useful message).
        """
        msg_name = spec.name
        out: dict[str, float | int] = {}
        for key, value in signals.items():
            sig = spec.signals.get(key)
            if sig is None:
                if key in (COUNTER, CHECKSUM):
                    reason = "is filled by the codec" + (" (use counter=)" if key == COUNTER else "")
                else:
                    hint = difflib.get_close_matches(str(key), list(spec.signals), n=1)
                    reason = "no such signal" + (f" (did you mean {hint[0]!r}?)" if hint else "")
                raise UnknownSignalError(reason, message=msg_name, signal=str(key), value=value)
            kind = type(value)
            if kind is float or kind is int:
                number: float | int = value  # type: ignore[assignment]
            elif kind is str:
                raw = sig.choices.get(value)  # type: ignore[arg-type]
                if raw is None:
                    choices = ", ".join(sig.choices) or "none: give a number"
                    raise SignalTypeError(
                        f"unknown choice {value!r} (choices: {choices})",
                        message=msg_name,
                        signal=key,
                        value=value,
                    )
                number = raw * sig.resolution + sig.offset
            elif isinstance(value, numbers.Integral):  # bool, numpy integers
                number = int(value)
            elif isinstance(value, numbers.Real):
                number = float(value)
            else:
                raise SignalTypeError(
                    f"{kind.__name__} is not a number", message=msg_name, signal=key, value=value
                )
            if not math.isfinite(number):
                raise NonFiniteSignalError(
                    f"{number} is not finite", message=msg_name, signal=key, value=value
                )
            if number < sig.minimum:
                raise SignalRangeError(
                    f"{number} is below the minimum {sig.minimum}",
                    message=msg_name,
                    signal=key,
                    value=value,
                    limit=sig.minimum,
                )
            if number > sig.maximum:
                raise SignalRangeError(
                    f"{number} is above the maximum {sig.maximum}",
                    message=msg_name,
                    signal=key,
                    value=value,
                    limit=sig.maximum,
                )
            if sig.integral and number != int(number):
                raise SignalTypeError(
                    f"{number} is not a whole number (enum / flag)", message=msg_name, signal=key, value=value
                )
            out[key] = number
        if len(out) != len(spec.required):
            missing = sorted(spec.required - out.keys())
            raise MissingSignalError(
                f"missing (required: {', '.join(sorted(spec.required))})", message=msg_name, signal=missing[0]
            )
        return out

    def encode(
        self,
        name: str,
        signals: Mapping[str, SignalValue],
        *,
        counter: int | None = None,
        timestamp: float = 0.0,
    ) -> can.Message:
        """Validate, encode and seal one frame.

        :param name: message name.
        :param signals: every application signal of the message (not COUNTER / CHECKSUM): numbers
            in physical units, or choice names of a ``VAL_`` table.
        :param counter: force this COUNTER (tests, fault injection, a resent frame); the rolling
            counter then continues from it. Default: the message's rolling counter.
        :param timestamp: stored in the returned message (a lockstep simulation sets its own time).
        :returns: a classic 11-bit data frame with COUNTER and CHECKSUM filled.
        :raises UnknownMessageError: ``name`` is not in the DBC.
        :raises SignalError: a signal is unknown, missing, non-numeric, non-finite or out of range;
            nothing is transmitted-ready and the rolling counter does not advance.
        :raises CodecError: cantools refused the values anyway (should not happen after validation).
        """
        spec = self._spec(name)
        values = self._validate(spec, signals)
        if counter is None:
            counter = self._tx_counter[name]
        elif type(counter) is not int or not 0 <= counter <= spec.counter_mask:
            raise SignalRangeError(
                f"{counter!r} is not an integer in 0..{spec.counter_mask}",
                message=name,
                signal=COUNTER,
                value=counter,
                limit=spec.counter_mask,
            )
        values[COUNTER] = counter
        values[CHECKSUM] = 0
        try:
            # strict=False: _validate has already checked presence, type, finiteness and the DBC
            # range of every signal (cantools' strict re-check doubled the encode time); a value
            # that would still overflow its bits raises OverflowError below.
            data = bytearray(spec.message.encode(values, scaling=True, padding=False, strict=False))
        except (cantools.database.EncodeError, ValueError, KeyError, OverflowError) as exc:
            raise CodecError(f"{name}: cantools could not encode {values}: {exc}") from exc
        data[spec.checksum_index] = spec.crc(data)
        self._tx_counter[name] = (counter + 1) & spec.counter_mask
        return can.Message(
            arbitration_id=spec.frame_id,
            is_extended_id=False,
            dlc=spec.length,
            data=data,
            timestamp=timestamp,
        )

    # ---- receive (stateless) -------------------------------------------------------------------

    def _resolve(self, msg: can.Message) -> _MessageSpec:
        spec = self._by_id.get(msg.arbitration_id)
        if spec is None or msg.is_extended_id:
            raise UnknownFrameError("ID not in the DBC", arbitration_id=msg.arbitration_id)
        if msg.is_remote_frame or msg.is_error_frame or msg.is_fd:
            raise UnknownFrameError(
                "not a classic data frame", arbitration_id=msg.arbitration_id, message=spec.name
            )
        return spec

    def _decode(
        self, spec: _MessageSpec, msg: can.Message, check_range: bool, decode_choices: bool
    ) -> DecodedFrame:
        data = msg.data
        if msg.dlc != spec.length or len(data) != spec.length:
            got = msg.dlc if msg.dlc != spec.length else len(data)
            raise DlcError(arbitration_id=spec.frame_id, message=spec.name, expected=spec.length, got=got)
        expected_crc = spec.crc(data)
        got_crc = data[spec.checksum_index]
        if expected_crc != got_crc:
            raise ChecksumError(
                arbitration_id=spec.frame_id, message=spec.name, expected=expected_crc, got=got_crc
            )
        raw = spec.message.decode_simple(bytes(data), decode_choices=False, scaling=False)
        values: dict[str, SignalValue] = {}
        for sig in spec.signals.values():
            r = int(raw[sig.name])  # type: ignore[arg-type]
            if check_range and not sig.raw_min <= r <= sig.raw_max:
                physical = r if sig.is_int else round(r * sig.resolution + sig.offset, sig.decimals)
                limit = sig.minimum if r < sig.raw_min else sig.maximum
                raise SignalRangeError(
                    f"received {physical} outside [{sig.minimum}|{sig.maximum}]",
                    message=spec.name,
                    signal=sig.name,
                    value=physical,
                    limit=limit,
                )
            if decode_choices and r in sig.choice_names:
                values[sig.name] = sig.choice_names[r]
            elif sig.is_int:
                values[sig.name] = r
            else:
                values[sig.name] = round(r * sig.resolution + sig.offset, sig.decimals)
        return DecodedFrame(
            name=spec.name,
            arbitration_id=spec.frame_id,
            signals=MappingProxyType(values),
            counter=int(raw[COUNTER]),  # type: ignore[arg-type]
            timestamp=float(msg.timestamp),
        )

    def decode(
        self, msg: can.Message, *, check_range: bool = True, decode_choices: bool = True
    ) -> DecodedFrame:
        """Check and decode one frame (no counter check: that needs history, see :class:`FrameReceiver`).

        :param msg: the received frame.
        :param check_range: reject values outside the DBC ``[min|max]`` (cantools does not check
            on decode); a sender that emits them is broken, so its frame is not trusted.
        :param decode_choices: return ``VAL_`` names as ``str`` (default) instead of ints.
        :raises UnknownFrameError: ID not in the DBC, extended ID, remote, error or FD frame.
        :raises DlcError: wrong length.
        :raises ChecksumError: CRC mismatch.
        :raises SignalRangeError: a value outside ``[min|max]`` (with ``check_range``).
        """
        return self._decode(self._resolve(msg), msg, check_range, decode_choices)


# --------------------------------------------------------------------------------------------------
# Receiver
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class RxStats:
    """Counts of a :class:`FrameReceiver` since it started (a snapshot; publish it as-is).

    :ivar accepted: frames that passed every check.
    :ivar ignored: well-formed IDs of the DBC that this receiver does not track.
    :ivar unknown: IDs not in the DBC (or non-data / extended / FD frames).
    :ivar dlc: wrong length.
    :ivar checksum: CRC mismatch.
    :ivar counter_repeated: COUNTER equal to the last one.
    :ivar counter_skipped: COUNTER not last + 1.
    :ivar range: a value outside the DBC range.
    """

    accepted: int = 0
    ignored: int = 0
    unknown: int = 0
    dlc: int = 0
    checksum: int = 0
    counter_repeated: int = 0
    counter_skipped: int = 0
    range: int = 0

    @property
    def counter(self) -> int:
        """All COUNTER errors."""
        return self.counter_repeated + self.counter_skipped

    @property
    def errors(self) -> int:
        """All rejected frames (ignored frames are not errors)."""
        return self.unknown + self.dlc + self.checksum + self.counter + self.range


class _RxState:
    __slots__ = ("counter_faults", "last_counter", "last_time", "latest", "spec", "timeout_s")

    def __init__(self, spec: _MessageSpec, timeout_s: float) -> None:
        self.spec = spec
        self.timeout_s = timeout_s
        self.last_counter: int | None = None
        self.last_time: float | None = None
        self.latest: DecodedFrame | None = None
        self.counter_faults = 0

    def clear(self) -> None:
        self.last_counter = None
        self.last_time = None
        self.latest = None
        self.counter_faults = 0


class FrameReceiver:
    """Receive-side checks of one node: counter sequence, freshness, statistics.

    Per tracked message it keeps the last COUNTER, the time of the last *valid* frame and that
    frame. A frame failing any check never replaces the stored frame or its time, so a stream of
    bad frames makes a message go stale. The first frame of a message, and the first after it went
    stale, accepts any COUNTER (a restarted sender must be able to rejoin).

    After a *skipped* COUNTER the reference moves to the new value (the frame is still rejected),
    so one lost frame costs one more frame instead of locking the stream out. A *repeated* COUNTER
    leaves the reference alone.

    Because a stale message accepts any COUNTER, a sender whose counter is stuck still gets one
    frame in about eleven through. :meth:`valid` adds the hysteresis that keeps such a sender out:
    use :meth:`valid` (not just ``not stale``) to decide whether to trust a message.

    All times are given by the caller (seconds, any monotonic base, the same one for every call).

    :param codec: the codec of the DBC.
    :param names: messages to track (default: all of the DBC). Frames of other DBC messages are
        counted as ``ignored`` and :meth:`receive` returns ``None`` for them.
    :param stale_cycles: a message is stale after this many of its cycle times without a valid frame.
    :param check_range: passed to :meth:`CanCodec.decode`.
    :param decode_choices: passed to :meth:`CanCodec.decode`.
    :raises UnknownMessageError: if a name is not in the DBC.
    """

    def __init__(
        self,
        codec: CanCodec,
        names: Iterable[str] | None = None,
        *,
        stale_cycles: float = STALE_CYCLES,
        check_range: bool = True,
        decode_choices: bool = True,
    ) -> None:
        self._codec = codec
        self._check_range = check_range
        self._decode_choices = decode_choices
        wanted = codec.message_names if names is None else tuple(names)
        self._states: dict[int, _RxState] = {}
        self._by_name: dict[str, _RxState] = {}
        for name in wanted:
            spec = codec._spec(name)
            state = _RxState(spec, stale_cycles * spec.cycle_time_s)
            self._states[spec.frame_id] = state
            self._by_name[name] = state
        self._n = dict.fromkeys(RxStats.__dataclass_fields__, 0)

    @property
    def names(self) -> tuple[str, ...]:
        """The tracked messages."""
        return tuple(self._by_name)

    def _state(self, name: str) -> _RxState:
        state = self._by_name.get(name)
        if state is None:
            raise UnknownMessageError(name, self._by_name)
        return state

    def receive(self, msg: can.Message, now: float) -> DecodedFrame | None:
        """Check one frame and, if it passes, store it as the latest of its message.

        :param msg: the received frame.
        :param now: reception time in the caller's time base (the one given to :meth:`stale`).
        :returns: the decoded frame, or ``None`` if it belongs to an untracked DBC message.
        :raises UnknownFrameError: ID not in the DBC (or not a classic data frame).
        :raises DlcError: wrong length.
        :raises ChecksumError: CRC mismatch.
        :raises SignalRangeError: a value outside the DBC range.
        :raises CounterError: repeated or skipped COUNTER (``kind``, ``expected``, ``got``).
        """
        n = self._n
        state = self._states.get(msg.arbitration_id)
        if state is None:
            if self._codec.is_known(msg):
                n["ignored"] += 1
                return None
            n["unknown"] += 1
            logger.debug("rejected frame 0x%03X: unknown ID", msg.arbitration_id)
            raise UnknownFrameError("ID not in the DBC", arbitration_id=msg.arbitration_id)
        try:
            frame = self._codec._decode(
                self._codec._resolve(msg), msg, self._check_range, self._decode_choices
            )
        except CodecError as exc:
            key = {UnknownFrameError: "unknown", DlcError: "dlc", ChecksumError: "checksum"}.get(
                type(exc), "range"
            )
            n[key] += 1
            logger.debug("rejected frame: %s", exc)
            raise
        last = state.last_counter
        in_sequence = last is not None and not self._is_stale(state, now)
        if in_sequence:
            expected = (last + 1) & state.spec.counter_mask
            got = frame.counter
            if got != expected:
                kind = CounterErrorKind.REPEATED if got == last else CounterErrorKind.SKIPPED
                if kind is CounterErrorKind.REPEATED:
                    n["counter_repeated"] += 1
                else:
                    n["counter_skipped"] += 1
                    state.last_counter = got
                state.counter_faults = min(state.counter_faults + 1, MAX_COUNTER_FAULTS)
                err = CounterError(
                    arbitration_id=state.spec.frame_id,
                    message=state.spec.name,
                    kind=kind,
                    expected=expected,
                    got=got,
                    frame=frame,
                )
                logger.debug("rejected frame: %s", err)
                raise err
        if in_sequence and state.counter_faults:
            state.counter_faults -= 1
        state.last_counter = frame.counter
        state.last_time = now
        state.latest = frame
        n["accepted"] += 1
        return frame

    @staticmethod
    def _is_stale(state: _RxState, now: float) -> bool:
        return state.last_time is None or now - state.last_time > state.timeout_s

    def stale(self, name: str, now: float) -> bool:
        """Whether message ``name`` had no valid frame for more than its stale timeout at ``now``.

        A message never received is stale.
        """
        return self._is_stale(self._state(name), now)

    def valid(self, name: str, now: float) -> bool:
        """Whether message ``name`` can be trusted at ``now``: fresh and with a healthy COUNTER.

        False while :meth:`stale`, and while the counter-fault score is at
        :data:`MAX_COUNTER_FAULTS` (it falls by one per frame received in sequence).
        """
        state = self._state(name)
        return not self._is_stale(state, now) and state.counter_faults < MAX_COUNTER_FAULTS

    def counter_faults(self, name: str) -> int:
        """The counter-fault score of message ``name`` (0 = healthy, see :meth:`valid`)."""
        return self._state(name).counter_faults

    def any_stale(self, now: float, names: Iterable[str] | None = None) -> bool:
        """Whether any of ``names`` (default: every tracked message) is stale at ``now``."""
        states = self._by_name.values() if names is None else (self._state(n) for n in names)
        return any(self._is_stale(s, now) for s in states)

    def stale_timeout_s(self, name: str) -> float:
        """The stale timeout of message ``name`` in seconds (cycle time × ``stale_cycles``)."""
        return self._state(name).timeout_s

    def latest(self, name: str) -> DecodedFrame | None:
        """The last valid frame of ``name`` (``None`` before the first); check :meth:`stale` too."""
        return self._state(name).latest

    def last_rx_time(self, name: str) -> float | None:
        """The ``now`` of the last valid frame of ``name``."""
        return self._state(name).last_time

    def __iter__(self) -> Iterator[DecodedFrame]:
        """The latest valid frame of every tracked message received so far."""
        return (s.latest for s in self._by_name.values() if s.latest is not None)

    @property
    def stats(self) -> RxStats:
        """A snapshot of the counts (accepted, ignored and per error kind)."""
        return RxStats(**self._n)

    def reset(self) -> None:
        """Forget every message's history and the counts (a restarted receiver)."""
        for state in self._by_name.values():
            state.clear()
        for key in self._n:
            self._n[key] = 0
