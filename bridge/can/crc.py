"""CRC-8 SAE J1850, the checksum of every C-AWS CAN frame.

Parameters (the Rocksoft model's CRC-8/SAE-J1850): width 8, poly ``0x1D``, init ``0xFF``,
no reflection, final XOR ``0xFF``; the check value over ``b"123456789"`` is ``0x4B``.

Why this CRC: it is the one AUTOSAR E2E profile 1 and the Dataspeed DBW frames use, it detects
every single-bit error and every error burst of up to 8 bits, and it is cheap with a 256-entry
table (one lookup per byte). The frame CRC covers the arbitration ID as well as the
payload, so a frame that arrives under the wrong ID (wrong addressing, masquerade) fails it.
"""

from __future__ import annotations

from collections.abc import Iterable

__all__ = [
    "CRC8_J1850_INIT",
    "CRC8_J1850_POLY",
    "CRC8_J1850_TABLE",
    "CRC8_J1850_XOROUT",
    "crc8_j1850",
    "crc8_j1850_update",
    "frame_crc",
    "id_bytes",
]

CRC8_J1850_POLY = 0x1D
CRC8_J1850_INIT = 0xFF
CRC8_J1850_XOROUT = 0xFF


def _make_table(poly: int) -> tuple[int, ...]:
    """The 256 CRC register values after shifting each possible byte through ``poly``, MSB first."""
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


#: Precomputed at import: ``CRC8_J1850_TABLE[register ^ byte]`` is the next register value.
CRC8_J1850_TABLE: tuple[int, ...] = _make_table(CRC8_J1850_POLY)


def crc8_j1850_update(state: int, data: Iterable[int]) -> int:
    """Feed ``data`` into a raw CRC register (no final XOR).

    Exposed so callers can precompute the register after a constant prefix (the frame's ID bytes)
    once and feed only the payload per frame.

    :param state: the register value so far (``CRC8_J1850_INIT`` to start).
    :param data: the bytes to feed.
    :returns: the new register value, before the final XOR.
    """
    table = CRC8_J1850_TABLE
    for byte in data:
        state = table[state ^ byte]
    return state


def crc8_j1850(data: Iterable[int]) -> int:
    """CRC-8 SAE J1850 of ``data`` (init ``0xFF``, final XOR ``0xFF``).

    :param data: bytes (or any iterable of ints 0..255).
    :returns: the CRC, 0..255.
    """
    return crc8_j1850_update(CRC8_J1850_INIT, data) ^ CRC8_J1850_XOROUT


def id_bytes(arbitration_id: int, *, is_extended_id: bool = False) -> bytes:
    """The arbitration ID as the CRC sees it: 2 bytes big-endian (11-bit) or 4 bytes (29-bit).

    :raises ValueError: if the ID does not fit its format.
    """
    limit = 0x1FFFFFFF if is_extended_id else 0x7FF
    if not 0 <= arbitration_id <= limit:
        raise ValueError(f"arbitration ID 0x{arbitration_id:X} does not fit {limit.bit_length()} bits")
    return arbitration_id.to_bytes(4 if is_extended_id else 2, "big")


def frame_crc(arbitration_id: int, payload: Iterable[int], *, is_extended_id: bool = False) -> int:
    """CRC of a frame: over the ID bytes (:func:`id_bytes`) followed by ``payload``.

    ``payload`` must already exclude the CHECKSUM byte itself.
    """
    state = crc8_j1850_update(CRC8_J1850_INIT, id_bytes(arbitration_id, is_extended_id=is_extended_id))
    return crc8_j1850_update(state, payload) ^ CRC8_J1850_XOROUT
