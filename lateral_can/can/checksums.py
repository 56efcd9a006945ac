"""Frame checksums: pure functions over bytes, and a registry a signal map names them by.

Each algorithm computes the checksum of a whole frame (the checksum byte itself is
ignored) from its arbitration ID and data, and says which byte holds it.  Counters and
checksums are generated after the DBC encode and checked before the DBC decode, as
opendbc does: cantools has no OEM checksum support.

- ``crc8_j1850``: CRC-8 SAE J1850, polynomial 0x1D, MSB first, no reflection; with
  init 0xFF and xorout 0xFF the check value of b"123456789" is 0x4B.
- ``lateral_can``: our DBC's checksum: CRC-8 SAE J1850 (init 0xFF, xorout 0xFF) over
  bytes 0..6, XOR the low byte of the arbitration ID (a frame copied to another ID
  fails), in byte 7.
- ``toyota``: the checksum opendbc computes for Toyota (e.g. the RAV4's STEERING_LKA
  0x2E4): the 8-bit sum of the frame length, every byte of the arbitration ID and the
  data bytes except the last, which holds it.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

__all__ = [
    "CRC8_J1850_POLY",
    "ChecksumAlgorithm",
    "REGISTRY",
    "crc8_j1850",
    "get_algorithm",
    "lateral_can_checksum",
    "toyota_checksum",
]

CRC8_J1850_POLY = 0x1D


def _crc8_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_J1850_TABLE = _crc8_table(CRC8_J1850_POLY)


def crc8_j1850(data: bytes | bytearray, init: int = 0xFF, xorout: int = 0xFF) -> int:
    """CRC-8 SAE J1850 (poly 0x1D, not reflected) of ``data``."""
    table = _J1850_TABLE
    crc = init
    for byte in data:
        crc = table[crc ^ byte]
    return crc ^ xorout


def lateral_can_checksum(arbitration_id: int, data: bytes | bytearray) -> int:
    """Checksum of our DBC: CRC-8 J1850 over bytes 0..6, XOR the ID's low byte (byte 7)."""
    t = _J1850_TABLE  # unrolled: this runs for every frame
    crc = t[0xFF ^ data[0]]
    crc = t[crc ^ data[1]]
    crc = t[crc ^ data[2]]
    crc = t[crc ^ data[3]]
    crc = t[crc ^ data[4]]
    crc = t[crc ^ data[5]]
    crc = t[crc ^ data[6]]
    return crc ^ 0xFF ^ (arbitration_id & 0xFF)


def toyota_checksum(arbitration_id: int, data: bytes | bytearray) -> int:
    """Toyota checksum (opendbc): length + ID bytes + data bytes but the last, mod 256."""
    n = len(data)
    s = n
    address = arbitration_id
    while address:
        s += address & 0xFF
        address >>= 8
    for i in range(n - 1):
        s += data[i]
    return s & 0xFF


Checksum = Callable[[int, bytes | bytearray], int]    # (arbitration_id, the whole frame) -> the 8-bit checksum


class ChecksumAlgorithm(NamedTuple):
    """A checksum a map can name: ``compute(arbitration_id, data) -> int`` over the whole
    frame, and where the 8-bit result sits: ``byte_index(length)`` for a frame of that
    length (``min_length``: the shortest frame the algorithm is defined for)."""

    name: str
    compute: Checksum
    byte_index: Callable[[int], int]
    min_length: int
    description: str


def _last_byte(length: int) -> int:
    return length - 1


def _byte_7(length: int) -> int:
    return 7


REGISTRY: dict[str, ChecksumAlgorithm] = {
    "lateral_can": ChecksumAlgorithm(
        "lateral_can", lateral_can_checksum, _byte_7, 8,
        "CRC-8 SAE J1850 (init 0xFF, xorout 0xFF) over bytes 0..6 XOR the ID's low byte, in byte 7",
    ),
    "toyota": ChecksumAlgorithm(
        "toyota", toyota_checksum, _last_byte, 1,
        "8-bit sum of length, ID bytes and data bytes but the last, in the last byte",
    ),
}


def get_algorithm(name: str) -> ChecksumAlgorithm:
    """The registered algorithm ``name``; ``KeyError`` naming the known ones otherwise."""
    try:
        return REGISTRY[name]
    except KeyError:
        raise KeyError(f"unknown checksum algorithm {name!r}; known: {', '.join(sorted(REGISTRY))}") from None
