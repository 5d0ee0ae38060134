"""The DBC model of the C-AWS CAN bus: message and signal specs, resolved and checked once.

The DBC (:mod:`dbc`) says *where* the bits are; :class:`DbcModel` reads it once at start-up into
the specs the hot paths need (:class:`MessageSpec`, :class:`SignalSpec`) and raises
:class:`~bridge.can.errors.DbcContractError` if the DBC lacks something the stack relies on, so a
bad DBC fails at launch, not on the first frame of a manoeuvre. It holds no state that changes:
the encoder (:class:`~bridge.can.codec.CanCodec`, which adds the transmit counters) and anything
that only needs to *know* the bus share it.

What the rest of the stack derives from the DBC instead of writing it again goes through two
accessors (both on a model / codec instance and, for the shipped DBC, as module functions):

* :func:`value_table` (``DbcModel.value_table(message, signal)``): a signal's ``VAL_`` table,
  choice name → raw value in raw order, e.g. ``value_table("VCU_STATUS", "MODE")`` — the VCU's
  modes (:class:`vcu.interface.Mode`) and the zenoh status schema's mode names.
* :func:`cycle_time_s` (``DbcModel.cycle_time_s(message)``): a message's ``GenMsgCycleTime`` in
  seconds, e.g. ``cycle_time_s("WHEEL_CMD_FL")`` — the VCU's 20 ms cycle, the simulated wheel
  modules' feedback period.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from decimal import Decimal
from functools import cache
from types import MappingProxyType

import can
from cantools.database.can import Database, Message, Signal

from bridge.can.crc import CRC8_J1850_INIT, CRC8_J1850_TABLE, CRC8_J1850_XOROUT, crc8_j1850_update, id_bytes
from bridge.can.errors import DbcContractError, UnknownFrameError, UnknownMessageError, UnknownSignalError
from bridge.can.frame import DecodedFrame, SignalValue

__all__ = [
    "CHECKSUM",
    "COUNTER",
    "ESTOP",
    "EXPECTED_SIGNALS",
    "VCU_STATUS",
    "WHEELS",
    "WHEEL_CMD",
    "WHEEL_FB",
    "DbcModel",
    "DecodedFrame",
    "MessageSpec",
    "SignalSpec",
    "SignalValue",
    "cycle_time_s",
    "shipped_model",
    "value_table",
    "wheel_modules",
]

#: Signal names the codec owns (opendbc convention: recognised by name).
COUNTER = "COUNTER"
CHECKSUM = "CHECKSUM"



def wheel_modules(db: Database) -> tuple[str, ...]:
    """The wheel modules on the bus, in DBC order: every ``WHEEL_CMD_<name>`` with its ``WHEEL_FB_<name>``.

    The DBC, not the code, says how many wheels the bus carries (a 6-wheel robot's DBC adds
    ``WHEEL_CMD_ML``/``WHEEL_FB_ML``...); the vehicle file must name the same wheels.

    :raises DbcContractError: no wheel module, or a command without its feedback (or the reverse).
    """
    names = [m.name for m in db.messages]
    cmd = [n.removeprefix("WHEEL_CMD_") for n in names if n.startswith("WHEEL_CMD_")]
    fb = [n.removeprefix("WHEEL_FB_") for n in names if n.startswith("WHEEL_FB_")]
    if not cmd:
        raise DbcContractError("the DBC has no WHEEL_CMD_<wheel> message: it must describe the wheel modules")
    unpaired = sorted(set(cmd) ^ set(fb))
    if unpaired:
        raise DbcContractError(
            "every wheel module needs both WHEEL_CMD_<wheel> and WHEEL_FB_<wheel>; unpaired: " + ", ".join(unpaired)
        )
    return tuple(cmd)


def _active_wheels() -> tuple[str, ...]:
    from dbc import load_database

    try:
        return wheel_modules(load_database())
    except FileNotFoundError as exc:
        raise DbcContractError(str(exc)) from None


#: The wheel modules of the bus (the active DBC's, :func:`wheel_modules`); the shipped DBC's are
#: FL, FR, RL, RR. Commands and feedback go by these names, whatever the order in the vehicle file.
WHEELS: tuple[str, ...] = _active_wheels()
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


class MessageSpec:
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


class DbcModel:
    """The messages of one DBC, resolved and checked once (the stateless half of the codec).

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
        specs = [MessageSpec(m) for m in db.messages]
        self._by_name: dict[str, MessageSpec] = {s.name: s for s in specs}
        self._by_id: dict[int, MessageSpec] = {s.frame_id: s for s in specs}
        if len(self._by_id) != len(specs):
            raise DbcContractError("two messages share an arbitration ID")
        for msg_name, sig_names in expected.items():
            spec = self._by_name.get(msg_name)
            if spec is None:
                raise DbcContractError(f"the DBC has no message {msg_name!r}")
            missing = sorted(set(sig_names) - set(spec.signals))
            if missing:
                raise DbcContractError(f"{msg_name}: the DBC lacks signal(s) {', '.join(missing)}")

    # ---- look-ups ------------------------------------------------------------------------------

    @property
    def message_names(self) -> tuple[str, ...]:
        """Names of every message of the DBC, in file order."""
        return tuple(self._by_name)

    def spec(self, name: str) -> MessageSpec:
        """Everything the codec knows about message ``name``.

        :raises UnknownMessageError: if there is no such message.
        """
        spec = self._by_name.get(name)
        if spec is None:
            raise UnknownMessageError(name, self._by_name)
        return spec

    def message_id(self, name: str) -> int:
        """Arbitration ID of message ``name``.

        :raises UnknownMessageError: if there is no such message.
        """
        return self.spec(name).frame_id

    def message_name(self, arbitration_id: int) -> str | None:
        """Name of the message with this ID, or ``None``."""
        spec = self._by_id.get(arbitration_id)
        return spec.name if spec else None

    def cycle_time_s(self, name: str) -> float:
        """Nominal period of message ``name`` in seconds (``GenMsgCycleTime``).

        :raises UnknownMessageError: if there is no such message.
        """
        return self.spec(name).cycle_time_s

    def dlc(self, name: str) -> int:
        """Payload length of message ``name`` in bytes."""
        return self.spec(name).length

    def signal_specs(self, name: str) -> Mapping[str, SignalSpec]:
        """Application signals of message ``name`` (without COUNTER and CHECKSUM), read-only."""
        return self.spec(name).signals

    def limits(self, name: str) -> dict[str, tuple[float, float]]:
        """``{signal: (min, max)}`` of message ``name`` in physical units: what the VCU clamps to."""
        return {s.name: (s.minimum, s.maximum) for s in self.spec(name).signals.values()}

    def is_known(self, msg: can.Message) -> bool:
        """Whether ``msg`` is a classic 11-bit data frame with an ID of the DBC."""
        return (
            msg.arbitration_id in self._by_id
            and not msg.is_extended_id
            and not msg.is_remote_frame
            and not msg.is_error_frame
            and not msg.is_fd
        )

    def value_table(self, message: str, signal: str) -> Mapping[str, int]:
        """The ``VAL_`` table of ``message.signal``: choice name → raw value, in raw order (read-only).

        Empty for a signal without a table. What the stack derives its enumerations from (the
        VCU's modes, the status schema's mode names) instead of writing them again.

        :raises UnknownMessageError: if there is no such message.
        :raises UnknownSignalError: if the message has no such application signal.
        """
        spec = self.spec(message).signals.get(signal)
        if spec is None:
            raise UnknownSignalError("no such signal", message=message, signal=signal)
        return MappingProxyType(dict(sorted(spec.choices.items(), key=lambda kv: kv[1])))

    def resolve(self, msg: can.Message) -> MessageSpec:
        """The spec of a received frame's message.

        :raises UnknownFrameError: ID not in the DBC, extended ID, remote, error or FD frame.
        """
        spec = self._by_id.get(msg.arbitration_id)
        if spec is None or msg.is_extended_id:
            raise UnknownFrameError("ID not in the DBC", arbitration_id=msg.arbitration_id)
        if msg.is_remote_frame or msg.is_error_frame or msg.is_fd:
            raise UnknownFrameError(
                "not a classic data frame", arbitration_id=msg.arbitration_id, message=spec.name
            )
        return spec


@cache
def shipped_model() -> DbcModel:
    """The model of the shipped DBC (:func:`dbc.load_database`), built once per process."""
    return DbcModel()


def value_table(message: str, signal: str) -> Mapping[str, int]:
    """:meth:`DbcModel.value_table` of the shipped DBC."""
    return shipped_model().value_table(message, signal)


def cycle_time_s(message: str) -> float:
    """:meth:`DbcModel.cycle_time_s` of the shipped DBC: ``GenMsgCycleTime`` of ``message`` in s."""
    return shipped_model().cycle_time_s(message)
