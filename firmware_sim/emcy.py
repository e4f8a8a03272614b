"""EMCY (CiA 301 7.2.7), sent from the cycle: every cause of one is there (a drive fault, a
lost heartbeat, an RPDO of the wrong length, a fault reset).

The error register 0x1001 is a slot the cycle writes; the pre-defined error field 0x1003 is
the Python side's (firmware_sim/node.py), told of each error code through the event ring.
"""

from __future__ import annotations

from firmware_sim.events import push_event
from firmware_sim.frames import COB_INVALID, STATE_OPERATIONAL, STATE_PRE_OPERATIONAL
from firmware_sim.layout import (
    EV_ERROR_HISTORY,
    KIND_EMCY,
    O_EMCY_COB,
    O_ERROR_REGISTER,
    O_SILENT,
    SimArrays,
    cyclic,
)
from firmware_sim.wire import enqueue

__all__ = ["ERROR_REGISTER_COMMUNICATION", "ERROR_REGISTER_GENERIC", "emcy"]

EMCY_DLC = 8
ERROR_REGISTER_GENERIC = 0x01
ERROR_REGISTER_COMMUNICATION = 0x10


@cyclic
def emcy(
    a: SimArrays, node: int, error_code: int, error_register: int, now_ns: int
) -> None:  # pragma: no cover - jitted
    """Send an EMCY (error code u16, error register u8, 5 manufacturer bytes of 0) and keep
    0x1001/0x1003 up to date; code 0 is the error reset."""
    a.obj[node, O_ERROR_REGISTER] = error_register
    if error_code != 0:
        push_event(a, EV_ERROR_HISTORY, node, error_code, 0)
    cob = int(a.obj[node, O_EMCY_COB])
    state = a.nodes[node].nmt
    if cob & COB_INVALID or state not in (STATE_PRE_OPERATIONAL, STATE_OPERATIONAL):
        return
    if a.obj[node, O_SILENT]:
        return
    data = (error_code & 0xFFFF) | ((error_register & 0xFF) << 16)
    enqueue(a.cycle, a.queue, node, KIND_EMCY, cob & 0x7FF, EMCY_DLC, data, now_ns)
