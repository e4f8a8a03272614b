"""NMT (CiA 301 network management): the states a node reports, the commands a master sends.

The two tables share names and not values: 0x7F is the pre-operational *state* a heartbeat
reports, 0x80 the *command* that sends a node there (canopen/nmt.py keeps them apart in the
same way). Both are IntEnums, so the jitted cycle compares with them as with plain ints.
"""

from __future__ import annotations

from enum import IntEnum

__all__ = ["STATE_MASK", "NmtCommand", "NmtState", "state_name"]


class NmtState(IntEnum):
    """The state byte of a heartbeat or boot-up message (CiA 301 7.2.8.3.2)."""

    BOOTUP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


class NmtCommand(IntEnum):
    """The command specifier, byte 0 of an NMT frame on COB-ID 0x000 (CiA 301 7.2.8.3.1)."""

    START = 0x01  # to OPERATIONAL
    STOP = 0x02  # to STOPPED
    ENTER_PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


STATE_MASK = 0x7F  # bit 7 of a heartbeat is node guarding's toggle bit, not the state

_STATE_NAMES = {s.value: s.name.replace("_", "-") for s in NmtState}


def state_name(state: int) -> str | None:
    """'OPERATIONAL', 'PRE-OPERATIONAL', ... for a reported state byte; None for no state yet
    (the cycle's -1) or a value CiA 301 does not define."""
    return _STATE_NAMES.get(state)
