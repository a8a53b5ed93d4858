"""CAN bus load: bits on the wire per frame (worst case and exact bit stuffing) and load.

Classical CAN data frame, 11-bit identifier: SOF, identifier, RTR, IDE, r0, DLC, data
and CRC (34 + 8 n bits) are bit-stuffed; CRC delimiter, ACK slot and delimiter, EOF
and the inter-frame space (13 bits) are not. With worst-case stuffing (one stuff bit
per 4 bits after the first) an 8-byte frame is 135 bits, a SYNC without data 55
(DOMAIN.md). :func:`frame_bits_exact` computes the real CRC-15 and counts the stuff
bits the frame actually needs.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Final

STUFFED_OVERHEAD_STD: Final = 34
"""SOF 1 + id 11 + RTR 1 + IDE 1 + r0 1 + DLC 4 + CRC 15."""
STUFFED_OVERHEAD_EXT: Final = 54
"""SOF 1 + id 11 + SRR 1 + IDE 1 + id 18 + RTR 1 + r1 1 + r0 1 + DLC 4 + CRC 15."""
UNSTUFFED_TAIL: Final = 13
"""CRC delimiter 1 + ACK slot 1 + ACK delimiter 1 + EOF 7 + inter-frame space 3."""
STUFF_RUN: Final = 5
BITS_PER_BYTE: Final = 8
CRC15_POLY: Final = 0x4599
CRC15_BITS: Final = 15
ERROR_FRAME_BITS: Final = 20
"""Error flag 6 + (superposition up to 6) + delimiter 8: counted as 20 bits."""
LOAD_REFUSE: Final = 0.80
LOAD_WARN: Final = 0.60


def frame_bits_worst(dlc: int, extended: bool = False) -> int:
    """Bits of a data frame with ``dlc`` data bytes under worst-case bit stuffing."""
    stuffed = (STUFFED_OVERHEAD_EXT if extended else STUFFED_OVERHEAD_STD) + BITS_PER_BYTE * dlc
    return stuffed + (stuffed - 1) // (STUFF_RUN - 1) + UNSTUFFED_TAIL


def frame_bits_nominal(dlc: int, extended: bool = False) -> int:
    """Bits of a data frame without any stuff bit."""
    stuffed = (STUFFED_OVERHEAD_EXT if extended else STUFFED_OVERHEAD_STD) + BITS_PER_BYTE * dlc
    return stuffed + UNSTUFFED_TAIL


def _crc15(bits: list[int]) -> int:
    crc = 0
    for b in bits:
        nxt = b ^ ((crc >> (CRC15_BITS - 1)) & 1)
        crc = (crc << 1) & ((1 << CRC15_BITS) - 1)
        if nxt:
            crc ^= CRC15_POLY
    return crc


def _push(bits: list[int], value: int, width: int) -> None:
    for i in range(width - 1, -1, -1):
        bits.append((value >> i) & 1)


def frame_bits_exact(
    arbitration_id: int, data: bytes | bytearray, extended: bool = False, remote: bool = False
) -> int:
    """Bits of this very frame on the wire, with the stuff bits it really needs."""
    bits: list[int] = [0]  # SOF
    if extended:
        _push(bits, arbitration_id >> 18, 11)
        bits += [1, 1]  # SRR, IDE
        _push(bits, arbitration_id & 0x3FFFF, 18)
        bits += [1 if remote else 0, 0, 0]
    else:
        _push(bits, arbitration_id, 11)
        bits += [1 if remote else 0, 0, 0]
    _push(bits, len(data), 4)
    if not remote:
        for byte in data:
            _push(bits, byte, BITS_PER_BYTE)
    _push(bits, _crc15(bits), CRC15_BITS)
    stuff = 0
    run_bit = -1
    run = 0
    for b in bits:
        if b == run_bit:
            run += 1
        else:
            run_bit, run = b, 1
        if run == STUFF_RUN:
            stuff += 1
            run_bit, run = 1 - b, 1  # the stuff bit starts a new run
    return len(bits) + stuff + UNSTUFFED_TAIL


def bus_load(bits_per_cycle: float, period_s: float, bitrate: int) -> float:
    """Fraction (0..1) of the bus a periodic traffic of ``bits_per_cycle`` occupies."""
    return bits_per_cycle / (period_s * bitrate)


def worst_bits(dlcs: Iterable[int]) -> int:
    """Sum of worst-case bits of standard frames with these data lengths."""
    return sum(frame_bits_worst(d) for d in dlcs)
