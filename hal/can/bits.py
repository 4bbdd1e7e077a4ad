"""Bits on the wire of classic CAN frames (ISO 11898-1), for bus-load figures.

A data frame with an 11-bit id and n data bytes is 44 + 8 n bits from start-of-frame to
end-of-frame, plus 3 bits of interframe space: 47 + 8 n.  Bit stuffing (a complement bit
after five equal bits) applies from start-of-frame to the end of the CRC (34 + 8 n bits)
and adds at most floor((34 + 8 n - 1) / 4) bits: an 8-byte frame takes 111 to 135 bits.
:func:`frame_bits` computes the exact stuffed length of one frame (CRC-15 included).
"""

from __future__ import annotations

from functools import lru_cache

CRC15_POLY = 0x4599
#: CRC delimiter 1 + ACK slot and delimiter 2 + end of frame 7 + interframe space 3
_UNSTUFFED_TAIL = 1 + 2 + 7 + 3


def _crc15(bits: list[int]) -> int:
    crc = 0
    for b in bits:
        nxt = b ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= CRC15_POLY
    return crc


def _stuffed_length(bits: list[int]) -> int:
    out, run, last = 0, 0, None
    for b in bits:
        out += 1
        run = run + 1 if b == last else 1
        last = b
        if run == 5:
            out += 1  # stuff bit, the complement, starts a new run
            last, run = 1 - b, 1
    return out


@lru_cache(maxsize=4096)
def frame_bits(arbitration_id: int, data: bytes) -> int:
    """Exact length [bits] of a standard-id data frame on the wire, interframe space included."""
    n = len(data)
    bits = [0]  # start of frame (dominant)
    bits += [(arbitration_id >> (10 - i)) & 1 for i in range(11)]
    bits += [0, 0, 0]  # RTR (data frame), IDE (standard), r0
    bits += [(n >> (3 - i)) & 1 for i in range(4)]
    for byte in data:
        bits += [(byte >> (7 - i)) & 1 for i in range(8)]
    crc = _crc15(bits)
    bits += [(crc >> (14 - i)) & 1 for i in range(15)]
    return _stuffed_length(bits) + _UNSTUFFED_TAIL


def frame_bits_unstuffed(n_bytes: int) -> int:
    """Length [bits] without stuffing: 47 + 8 n."""
    return 47 + 8 * n_bytes


def frame_bits_worst_case(n_bytes: int) -> int:
    """Length [bits] with the most stuffing possible: 47 + 8 n + floor((33 + 8 n) / 4)."""
    return frame_bits_unstuffed(n_bytes) + (34 + 8 * n_bytes - 1) // 4
