"""CiA 402 (drives and motion control): statusword states and controlword commands.

The (mask, value) pairs are those of BRIEF §3 (CiA 402 / IEC 61800-7-201).
"""

from __future__ import annotations

from kneectl.jit import njit

__all__ = ["STATE_NAMES", "decode_state"]

NOT_READY = 0
SWITCH_ON_DISABLED = 1
READY_TO_SWITCH_ON = 2
SWITCHED_ON = 3
OPERATION_ENABLED = 4
QUICK_STOP_ACTIVE = 5
FAULT_REACTION_ACTIVE = 6
FAULT = 7
UNKNOWN = 8

STATE_NAMES = (
    "NOT READY TO SWITCH ON",
    "SWITCH ON DISABLED",
    "READY TO SWITCH ON",
    "SWITCHED ON",
    "OPERATION ENABLED",
    "QUICK STOP ACTIVE",
    "FAULT REACTION ACTIVE",
    "FAULT",
    "UNKNOWN",
)

# controlword commands
CW_DISABLE_VOLTAGE = 0x00
CW_QUICK_STOP = 0x02
CW_SHUTDOWN = 0x06
CW_SWITCH_ON = 0x07
CW_ENABLE_OPERATION = 0x0F
CW_FAULT_RESET = 0x80  # acts on the rising edge of bit 7

SW_FAULT_BIT = 0x0008

MODE_CYCLIC_SYNCHRONOUS_TORQUE = 10


@njit(cache=True, nogil=True)
def decode_state(statusword: int) -> int:  # pragma: no cover - jitted
    """The CiA 402 state a statusword reports."""
    s4f = statusword & 0x4F
    s6f = statusword & 0x6F
    if s4f == 0x00:
        return NOT_READY
    if s4f == 0x40:
        return SWITCH_ON_DISABLED
    if s6f == 0x21:
        return READY_TO_SWITCH_ON
    if s6f == 0x23:
        return SWITCHED_ON
    if s6f == 0x27:
        return OPERATION_ENABLED
    if s6f == 0x07:
        return QUICK_STOP_ACTIVE
    if s4f == 0x0F:
        return FAULT_REACTION_ACTIVE
    if s4f == 0x08:
        return FAULT
    return UNKNOWN
