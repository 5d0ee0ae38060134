"""A decoded CAN frame: the one value type the codec, its errors and the receiver share.

Its own module because both :mod:`bridge.can.dbc_model` / :mod:`bridge.can.codec` (which make
frames) and :mod:`bridge.can.errors` (whose counter errors carry one) need it, without a cycle.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

#: What an application signal value may be on encode, and is on decode.
SignalValue = float | int | str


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
