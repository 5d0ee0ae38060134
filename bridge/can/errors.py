"""The typed errors of the CAN codec: a bad DBC, a bad value to send, a bad frame received.

They live apart from the codec so the DBC model (:mod:`bridge.can.dbc_model`), the codec
(:mod:`bridge.can.codec`) and the receiver (:mod:`bridge.can.receiver`) raise the same types, and a
caller can catch one base (:class:`~bridge.errors.CodecError`) for all of them.
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable
from enum import Enum

from bridge.can.frame import DecodedFrame
from bridge.errors import CodecError

__all__ = [
    "ChecksumError",
    "CounterError",
    "CounterErrorKind",
    "DbcContractError",
    "DlcError",
    "FrameError",
    "MissingSignalError",
    "NonFiniteSignalError",
    "SignalError",
    "SignalRangeError",
    "SignalTypeError",
    "UnknownFrameError",
    "UnknownMessageError",
    "UnknownSignalError",
]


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
