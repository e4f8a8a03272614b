"""How long CAN frames take on the wire: the bound the cycle's timing is designed against.

A standard data frame of n bytes is 44 + 8n bits, 3 bits of interframe space after it, and of
the 34 + 8n bits from the start of frame to the end of the CRC a stuff bit can follow every
fourth: 55 + 10n bits at worst (BRIEF §3); an extended frame 80 + 10n. Worst case, not the
stuffing the data happens to need: it is what a bus's timing must hold for any data.
firmware_sim's wire model (firmware_sim/wire.py) delays every frame it sends by these times;
the config refuses a receive window shorter than the cycle's answer takes (kneectl/config.py).
"""

from __future__ import annotations

from kneectl.bus.layout import PDOS, Direction

__all__ = [
    "BITS_PER_BYTE",
    "CYCLE_TPDO_BYTES",
    "EXTENDED_BITS",
    "STANDARD_BITS",
    "cycle_answer_wire_s",
    "frame_bits",
]

STANDARD_BITS = 55  # a standard frame without data: worst-case stuffing, interframe space
EXTENDED_BITS = 80
BITS_PER_BYTE = 10  # 8 data bits and the 2 stuff bits they may add

# the cycle's answer to a SYNC: the TPDOs of the bus layout (kneectl/bus/layout.py, BRIEF §3)
CYCLE_TPDO_BYTES = tuple(p.dlc for p in PDOS if p.direction is Direction.TPDO)


def frame_bits(dlc: int, extended: bool = False) -> int:
    n = min(max(dlc, 0), 8)
    return (EXTENDED_BITS if extended else STANDARD_BITS) + BITS_PER_BYTE * n


def cycle_answer_wire_s(bitrate: int) -> float:
    """The SYNC and the cycle's TPDOs back to back: the earliest the last TPDO can be in."""
    bits = frame_bits(0) + sum(frame_bits(n) for n in CYCLE_TPDO_BYTES)
    return bits / bitrate
