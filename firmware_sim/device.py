"""The two applications behind one interface, for the compiled cycle: a write to an object,
the live objects, a lost heartbeat, an NMT change, a reset (drive.py, sensor.py)."""

from __future__ import annotations

from firmware_sim import drive, sensor
from firmware_sim.layout import DRIVE, NEVER_NS, O_HEARTBEAT_MS, SimArrays, cyclic
from firmware_sim.physics import advance_leg

__all__ = ["SOURCE_PDO", "SOURCE_RESET", "SOURCE_SDO", "write_object"]

SOURCE_SDO = 0  # checked by the Python side already; the device reacts
SOURCE_PDO = 1  # an RPDO: the EDS limits apply here (a refused value is not taken)
SOURCE_RESET = 2  # an NMT reset restoring a boot value: stored, no reaction


@cyclic
def write_object(
    a: SimArrays, node: int, slot: int, value: float, source: int, now_ns: int
) -> bool:  # pragma: no cover - jitted
    """Store an object's value and let the device react; False if an RPDO's value is out
    of the object's range (a value the device refuses by SDO is not taken from a PDO)."""
    if source == SOURCE_PDO and not a.obj_min[node, slot] <= value <= a.obj_max[node, slot]:
        return False
    a.obj[node, slot] = value
    if source == SOURCE_RESET:
        return True
    if slot == O_HEARTBEAT_MS:  # a new producer time: a heartbeat now, then every period
        a.nodes[node].heartbeat_next_ns = now_ns if value else NEVER_NS
    elif node == DRIVE:
        drive.on_write(a, slot, value, now_ns)
    else:
        sensor.on_write(a, slot, value, now_ns)
    return True


@cyclic
def refresh(a: SimArrays, node: int) -> None:  # pragma: no cover - jitted
    """The node's live objects, as of the leg's state now."""
    if node == DRIVE:
        drive.refresh(a)
    else:
        sensor.refresh(a)


@cyclic
def refresh_now(a: SimArrays, node: int, now_ns: int) -> None:  # pragma: no cover - jitted
    advance_leg(a.plant, a.leg, a.leg_state, now_ns)
    refresh(a, node)


@cyclic
def heartbeat_lost(a: SimArrays, node: int, node_id: int, now_ns: int) -> None:  # pragma: no cover
    if node == DRIVE:
        drive.heartbeat_lost(a, node_id, now_ns)
    else:
        sensor.heartbeat_lost(a, node_id, now_ns)


@cyclic
def nmt_changed(
    a: SimArrays, node: int, old: int, new: int, now_ns: int
) -> None:  # pragma: no cover - jitted
    if node == DRIVE:
        drive.nmt_changed(a, old, new, now_ns)


@cyclic
def reset_application(a: SimArrays, node: int) -> None:  # pragma: no cover - jitted
    if node == DRIVE:
        drive.reset_application(a)
    else:
        sensor.reset_application(a)
