"""NMT (CiA 301 network management): the states a node reports, the commands a master sends.

The two tables share names and not values: 0x7F is the pre-operational *state* a heartbeat
reports, 0x80 the *command* that sends a node there (canopen/nmt.py keeps them apart in the
same way). Both are IntEnums, so the jitted cycle compares with them as with plain ints.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from enum import IntEnum
from typing import TYPE_CHECKING

from kneectl.bus.layout import HEARTBEAT_BASE

if TYPE_CHECKING:
    import can

__all__ = ["STATE_MASK", "NmtCommand", "NmtState", "state_name", "wait_for_bootups"]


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


def wait_for_bootups(
    bus: can.BusABC,
    node_ids: Iterable[int],
    timeout_s: float,
    alive: Callable[[], bool] = lambda: True,
) -> set[int]:
    """Listen on ``bus`` until every node of ``node_ids`` has sent its boot-up message
    (COB-ID 0x700 + node-id, one data byte 00), ``timeout_s`` has passed, or ``alive`` says
    the process that should send them has ended; the node-ids not heard."""
    waiting = {HEARTBEAT_BASE + node for node in node_ids}
    end = time.monotonic() + timeout_s
    while waiting and time.monotonic() < end and alive():
        msg = bus.recv(0.1)
        if msg is not None and msg.arbitration_id in waiting and bytes(msg.data) == b"\0":
            waiting.discard(msg.arbitration_id)
    return {cob - HEARTBEAT_BASE for cob in waiting}
