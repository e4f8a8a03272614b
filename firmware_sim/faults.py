"""Fault injection: object 0x5F00 of each node, and the ``--inject`` flag that writes it.

One table says which fault is which sub-index on which node; the CLI, the docs and the tests
all read it. Faults are written over the bus by SDO (any CANopen tool can do it) or at
start-up (optionally after a delay) by ``--inject NAME=VALUE[@SECONDS]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = [
    "FAULTS",
    "FAULT_INDEX",
    "FaultSpec",
    "Injection",
    "InjectionError",
    "parse_injection",
]

FAULT_INDEX = 0x5F00

SUB_SILENT = 1
SUB_HEARTBEAT_SILENT = 2
SUB_DROP_TPDO_SYNCS = 3
SUB_TPDO_DELAY_US = 4
SUB_MALFORMED_TPDO_SYNCS = 5
SUB_OVER_CURRENT = 6
SUB_UNDER_VOLTAGE = 7
SUB_DISTURBANCE_NM = 8
SUB_SENSOR_STUCK = 9
SUB_SENSOR_JUMP_DEG = 10
SUB_DROP_EVERY_SYNCS = 11
SUB_SENSOR_JUMP_EVERY_SYNCS = 12
SUB_TORQUE_LAG_SYNCS = 13
SUB_TORQUE_IGNORED = 14
SUB_CONTROLWORD_IGNORED = 15


@dataclass(frozen=True, slots=True)
class FaultSpec:
    name: str  # as --inject spells it: NODE.FAULT
    node: str  # "drive" or "sensor"
    subindex: int
    kind: type  # int or float (the object's type: UNSIGNED8/32 or REAL32)
    meaning: str


def _both(fault: str, sub: int, meaning: str) -> tuple[FaultSpec, FaultSpec]:
    return (
        FaultSpec(f"drive.{fault}", "drive", sub, int, meaning),
        FaultSpec(f"sensor.{fault}", "sensor", sub, int, meaning),
    )


FAULTS: tuple[FaultSpec, ...] = (
    *_both("silent", SUB_SILENT, "1: the node transmits nothing (PDO, heartbeat, EMCY, SDO "
           "answers) except SDO answers about 0x5F00; it keeps receiving"),
    *_both("heartbeat_silent", SUB_HEARTBEAT_SILENT, "1: heartbeats stop, PDOs and SDO go on"),
    *_both("drop_tpdos", SUB_DROP_TPDO_SYNCS, "N: no TPDO of this node at the next N SYNCs "
           "(reads back what is left)"),
    *_both("drop_every", SUB_DROP_EVERY_SYNCS, "K: no TPDO of this node at every K-th SYNC, "
           "for ever (2: every other; an intermittent connector); 0: off"),
    *_both("delay_tpdos_us", SUB_TPDO_DELAY_US, "D: every TPDO leaves D µs after its SYNC "
           "(0: at once)"),
    *_both("malformed_tpdos", SUB_MALFORMED_TPDO_SYNCS, "N: TPDO1 of the next N SYNCs goes "
           "out one byte short (wrong DLC)"),
    FaultSpec("drive.over_current", "drive", SUB_OVER_CURRENT, int,
              "write 1: over-current fault now (EMCY 0x2310), cleared by fault reset"),
    FaultSpec("drive.under_voltage", "drive", SUB_UNDER_VOLTAGE, int,
              "1: supply under-voltage (EMCY 0x3220); fault reset fails until 0"),
    FaultSpec("drive.disturbance_nm", "drive", SUB_DISTURBANCE_NM, float,
              "external torque on the joint, N·m (REAL32), held until changed"),
    FaultSpec("drive.torque_lag_syncs", "drive", SUB_TORQUE_LAG_SYNCS, int,
              "N: the torque follows the target with a time constant of N SYNCs; 0: at once"),
    FaultSpec("drive.torque_ignored", "drive", SUB_TORQUE_IGNORED, int,
              "1: the target torque is ignored, the torque stays as it was"),
    FaultSpec("drive.controlword_ignored", "drive", SUB_CONTROLWORD_IGNORED, int,
              "1: controlwords (RPDO or SDO) are ignored: the drive stays in its CiA 402 state"),
    FaultSpec("sensor.stuck", "sensor", SUB_SENSOR_STUCK, int,
              "1: the position value freezes at its current value"),
    FaultSpec("sensor.jump_deg", "sensor", SUB_SENSOR_JUMP_DEG, float,
              "degrees added to the reading (REAL32), held until changed"),
    FaultSpec("sensor.jump_every", "sensor", SUB_SENSOR_JUMP_EVERY_SYNCS, int,
              "K: the jump only at every K-th SYNC (2: every other); 0: at every SYNC"),
)

_BY_NAME = {f.name: f for f in FAULTS}


class InjectionError(ValueError):
    pass


@dataclass(frozen=True, slots=True)
class Injection:
    fault: FaultSpec
    value: int | float
    delay_s: float  # after start-up


def parse_injection(text: str) -> Injection:
    """``NODE.FAULT[=VALUE][@SECONDS]``; VALUE defaults to 1."""
    spec, _, delay_text = text.partition("@")
    name, has_value, value_text = spec.partition("=")
    fault = _BY_NAME.get(name.strip())
    if fault is None:
        known = ", ".join(sorted(_BY_NAME))
        raise InjectionError(f"unknown fault {name!r} (known: {known})")
    try:
        value: int | float = fault.kind(value_text) if has_value else 1
    except ValueError:
        raise InjectionError(f"{fault.name}: {value_text!r} is not a number") from None
    if isinstance(value, float) and not math.isfinite(value):
        raise InjectionError(f"{fault.name}: expected a finite number, got {value_text!r}")
    if isinstance(value, int) and value < 0:
        raise InjectionError(f"{fault.name}: expected 0 or more, got {value}")
    delay_s = 0.0
    if delay_text:
        try:
            delay_s = float(delay_text)
        except ValueError:
            raise InjectionError(f"{fault.name}: delay {delay_text!r} is not a number") from None
        if not (math.isfinite(delay_s) and delay_s >= 0):
            raise InjectionError(f"{fault.name}: delay must be 0 s or more, got {delay_text}")
    return Injection(fault, value, delay_s)
