"""DBC codec of the C-AWS CAN bus: validation, counters and checksums around cantools.

The DBC (:mod:`dbc`) says *where* the bits are; this module adds what a DBC cannot say and what a
safety-relevant bus needs (opendbc-style: counter and checksum handling live in the codec, keyed by
the signal names ``COUNTER`` and ``CHECKSUM``, never in application code):

* :class:`~bridge.can.dbc_model.DbcModel` (the base of :class:`CanCodec`) resolves every message
  and signal once, at start-up, and raises :class:`DbcContractError` if the DBC lacks something the
  stack relies on, so a bad DBC fails at launch, not on the first frame of a manoeuvre.
* :meth:`CanCodec.encode` validates *before* cantools sees the values: cantools lets NaN through its
  range checks (and crashes on it with a bare ``ValueError``), and with ``strict=False`` it encodes
  out-of-range values silently. Every rejection is a typed :class:`SignalError` naming message,
  signal, value and limit. It then fills the rolling ``COUNTER`` and the CRC-8 ``CHECKSUM``.
* :meth:`CanCodec.decode` is stateless: ID, DLC, CRC and range checks, then plain Python values.
* :class:`FrameReceiver` (:mod:`bridge.can.receiver`) is the stateful receive side, one per
  receiving node: counter sequence (repeated / skipped), freshness (:meth:`FrameReceiver.stale`
  after 10 cycle times) and error statistics. Time is always passed in (no clock reads), so it
  runs in lockstep simulations and tests deterministically.

Frame CRC: CRC-8 SAE J1850 (:mod:`bridge.can.crc`) over the 11-bit ID as 2 bytes big-endian followed by
every payload byte except the CHECKSUM byte (the last one).

Modules: :mod:`bridge.can.dbc_model` (specs, names, the accessors below), :mod:`bridge.can.errors`
(the typed errors), :mod:`bridge.can.receiver` (:class:`FrameReceiver`), this one (encode/decode);
every public name of the three is re-exported here, so ``from bridge.can.codec import …`` is the
one import of the CAN contract.

Derived from the DBC, not written again (use these, e.g. in the status schema and the simulator):

* ``value_table(message, signal)`` — a signal's ``VAL_`` table, choice name → raw value in raw
  order (``bridge.can.codec.value_table("VCU_STATUS", "MODE")``; also ``CanCodec.value_table``);
* ``cycle_time_s(message)`` — a message's ``GenMsgCycleTime`` in s
  (``bridge.can.codec.cycle_time_s("WHEEL_FB_FL")``; also ``CanCodec.cycle_time_s``).
"""

from __future__ import annotations

import difflib
import logging
import math
import numbers
from collections.abc import Iterable, Mapping
from types import MappingProxyType

import can
import cantools
from cantools.database.can import Database

from bridge.can.dbc_model import (
    CHECKSUM,
    COUNTER,
    ESTOP,
    EXPECTED_SIGNALS,
    VCU_STATUS,
    WHEEL_CMD,
    WHEEL_FB,
    WHEELS,
    DbcModel,
    DecodedFrame,
    MessageSpec,
    SignalSpec,
    SignalValue,
    cycle_time_s,
    shipped_model,
    value_table,
)
from bridge.can.errors import (
    ChecksumError,
    CounterError,
    CounterErrorKind,
    DbcContractError,
    DlcError,
    FrameError,
    MissingSignalError,
    NonFiniteSignalError,
    SignalError,
    SignalRangeError,
    SignalTypeError,
    UnknownFrameError,
    UnknownMessageError,
    UnknownSignalError,
)
from bridge.can.receiver import MAX_COUNTER_FAULTS, STALE_CYCLES, FrameReceiver, RxStats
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
    "DbcModel",
    "DecodedFrame",
    "DlcError",
    "FrameError",
    "FrameReceiver",
    "MessageSpec",
    "MissingSignalError",
    "NonFiniteSignalError",
    "RxStats",
    "SignalError",
    "SignalRangeError",
    "SignalSpec",
    "SignalTypeError",
    "SignalValue",
    "UnknownFrameError",
    "UnknownMessageError",
    "UnknownSignalError",
    "cycle_time_s",
    "shipped_model",
    "value_table",
]

logger = logging.getLogger(__name__)


class CanCodec(DbcModel):
    """Encoder and stateless decoder for the frames of one DBC (its look-ups: :class:`DbcModel`).

    The encoder keeps one rolling COUNTER per message, so use one codec per transmitting process
    (the VCU, the simulated wheel modules, an E-stop node).

    :param db: the cantools database; default :func:`dbc.load_database` (the shipped DBC, strict).
    :param expected: message → application signals that must exist; default
        :data:`EXPECTED_SIGNALS` (the stack's contract). Pass ``{}`` to use an unrelated DBC.
    :raises DbcContractError: see :class:`DbcModel`.
    """

    def __init__(
        self,
        db: Database | None = None,
        *,
        expected: Mapping[str, Iterable[str]] = EXPECTED_SIGNALS,
    ) -> None:
        super().__init__(db, expected=expected)
        self._tx_counter: dict[str, int] = dict.fromkeys(self._by_name, 0)
        logger.debug("CAN codec ready: %s", ", ".join(f"{s.name}=0x{s.frame_id:03X}" for s in self._by_name.values()))

    # ---- transmit ------------------------------------------------------------------------------

    def next_counter(self, name: str) -> int:
        """The COUNTER the next :meth:`encode` of ``name`` will use when none is given."""
        return self._tx_counter[self.spec(name).name]

    def reset_counters(self) -> None:
        """Restart every transmit COUNTER at 0 (a restarted node)."""
        for name in self._tx_counter:
            self._tx_counter[name] = 0

    def _validate(self, spec: MessageSpec, signals: Mapping[str, SignalValue]) -> dict[str, float | int]:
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
        spec = self.spec(name)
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
    def _decode(
        self, spec: MessageSpec, msg: can.Message, check_range: bool, decode_choices: bool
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
        return self._decode(self.resolve(msg), msg, check_range, decode_choices)
