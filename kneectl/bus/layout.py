"""The bus layout of BRIEF §3, written once: which node sends which PDO on which COB-ID, and
which objects it carries at which byte offsets.

Everything else is derived from this table at import time:

* bring-up's SDO writes of the PDO mappings (kneectl/bus/bringup.py);
* the cycle's decode and encode constants: ``(offset, bytes, signed)`` of each mapped
  object, each PDO's COB-ID base and DLC (kneectl/daemon/stages.py);
* the daemon's receive filter (:func:`cycle_receive_cob_ids`);
* a test that firmware_sim's EDS files hold every mapped object, of that size, mappable in
  that direction (tests/kneectl/bus/test_layout.py).

COB-IDs follow the CiA 301 predefined connection set: function code + node-id.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

__all__ = [
    "PDOS",
    "Direction",
    "Mapped",
    "Pdo",
    "cycle_receive_cob_ids",
]

# --- CiA 301 predefined connection set: COB-ID = function code (+ node-id) ---------------------
NMT_COB = 0x000
SYNC_COB = 0x080
EMCY_BASE = 0x080
TPDO_BASES = (0x180, 0x280, 0x380, 0x480)  # TPDO1..4
RPDO_BASES = (0x200, 0x300, 0x400, 0x500)  # RPDO1..4
SDO_RESPONSE_BASE = 0x580
SDO_REQUEST_BASE = 0x600
HEARTBEAT_BASE = 0x700

SYNC_DLC = 0
NMT_DLC = 2  # command specifier, node-id
EMCY_DLC = 8
HEARTBEAT_DLC = 1
PDOS_PER_DIRECTION = 4  # the connection set's four of each; bring-up disables those unused

# --- PDO parameter objects (CiA 301 7.5.2.35-38) -------------------------------------------------
RPDO_COMM = 0x1400
TPDO_COMM = 0x1800
MAPPING_OFFSET = 0x200  # mapping parameter = communication parameter + 0x200
COB_INVALID = 0x80000000  # bit 31 of a COB-ID entry: the PDO does not exist
TRANSMISSION_SYNCHRONOUS = 1  # sent (TPDO) or applied (RPDO) at every SYNC


class Direction(Enum):
    """Seen from the node, as CiA 301 names PDOs: a TPDO is one the node transmits."""

    RPDO = "RPDO"
    TPDO = "TPDO"


@dataclass(frozen=True, slots=True)
class Mapped:
    """One object in a PDO: index, sub-index, size; ``offset`` is its first byte."""

    index: int
    sub: int
    bits: int
    signed: bool
    name: str
    offset: int = 0

    @property
    def size(self) -> int:
        """Bytes."""
        return self.bits // 8

    @property
    def mapping_entry(self) -> int:
        """The value of a mapping parameter's sub-entry (CiA 301: index, sub, bit length)."""
        return (self.index << 16) | (self.sub << 8) | self.bits

    @property
    def codec(self) -> tuple[int, int, int]:
        """``(offset, bytes, signed)``: what the cycle's ``read_field``/``write_field`` take."""
        return (self.offset, self.size, int(self.signed))


@dataclass(frozen=True, slots=True)
class Pdo:
    node: str  # "drive" or "sensor"
    direction: Direction
    number: int  # 1..4
    objects: tuple[Mapped, ...]
    transmission: int = TRANSMISSION_SYNCHRONOUS
    dlc: int = field(init=False)

    def __post_init__(self) -> None:
        offset = 0
        placed = []
        for obj in self.objects:
            if obj.bits % 8 or not 8 <= obj.bits <= 32:
                raise ValueError(f"{self.name}: {obj.name} is {obj.bits} bits, not 1-4 bytes")
            placed.append(Mapped(obj.index, obj.sub, obj.bits, obj.signed, obj.name, offset))
            offset += obj.size
        if offset > 8:
            raise ValueError(f"{self.name}: {offset} bytes do not fit a CAN frame")
        object.__setattr__(self, "objects", tuple(placed))
        object.__setattr__(self, "dlc", offset)

    @property
    def name(self) -> str:
        return f"{self.node} {self.direction.value}{self.number}"

    @property
    def comm_index(self) -> int:
        base = TPDO_COMM if self.direction is Direction.TPDO else RPDO_COMM
        return base + self.number - 1

    @property
    def mapping_index(self) -> int:
        return self.comm_index + MAPPING_OFFSET

    @property
    def cob_base(self) -> int:
        bases = TPDO_BASES if self.direction is Direction.TPDO else RPDO_BASES
        return bases[self.number - 1]

    def cob_id(self, node_id: int) -> int:
        return self.cob_base + node_id

    def object(self, index: int) -> Mapped:
        for obj in self.objects:
            if obj.index == index:
                return obj
        raise KeyError(f"{self.name} maps no 0x{index:04X}")


# --- the table (BRIEF §3) --------------------------------------------------------------------
DRIVE_RPDO1 = Pdo(
    "drive",
    Direction.RPDO,
    1,
    (
        Mapped(0x6040, 0, 16, False, "controlword"),
        Mapped(0x6071, 0, 16, True, "target torque"),  # per mille of 0x6076
    ),
)
DRIVE_TPDO1 = Pdo(
    "drive",
    Direction.TPDO,
    1,
    (
        Mapped(0x6041, 0, 16, False, "statusword"),
        Mapped(0x6064, 0, 32, True, "position actual value"),  # motor increments
        Mapped(0x6077, 0, 16, True, "torque actual value"),  # per mille
    ),
)
DRIVE_TPDO2 = Pdo(
    "drive", Direction.TPDO, 2, (Mapped(0x606C, 0, 32, True, "velocity actual value"),)
)
SENSOR_TPDO1 = Pdo(
    "sensor",
    Direction.TPDO,
    1,
    (Mapped(0x6004, 0, 32, False, "position value"),),  # CiA 406
)
PDOS = (DRIVE_RPDO1, DRIVE_TPDO1, DRIVE_TPDO2, SENSOR_TPDO1)

# --- what the cycle's codec uses, derived from the table (jitted code reads module globals) -----
CONTROLWORD = DRIVE_RPDO1.object(0x6040).codec
TARGET_TORQUE = DRIVE_RPDO1.object(0x6071).codec
STATUSWORD = DRIVE_TPDO1.object(0x6041).codec
POSITION_ACTUAL = DRIVE_TPDO1.object(0x6064).codec
TORQUE_ACTUAL = DRIVE_TPDO1.object(0x6077).codec
VELOCITY_ACTUAL = DRIVE_TPDO2.object(0x606C).codec
SENSOR_POSITION = SENSOR_TPDO1.object(0x6004).codec

DRIVE_RPDO1_BASE, DRIVE_RPDO1_DLC = DRIVE_RPDO1.cob_base, DRIVE_RPDO1.dlc
DRIVE_TPDO1_BASE, DRIVE_TPDO1_DLC = DRIVE_TPDO1.cob_base, DRIVE_TPDO1.dlc
DRIVE_TPDO2_BASE, DRIVE_TPDO2_DLC = DRIVE_TPDO2.cob_base, DRIVE_TPDO2.dlc
SENSOR_TPDO1_BASE, SENSOR_TPDO1_DLC = SENSOR_TPDO1.cob_base, SENSOR_TPDO1.dlc


def node_pdos(node: str) -> tuple[Pdo, ...]:
    return tuple(p for p in PDOS if p.node == node)


def cycle_receive_cob_ids(drive_id: int, sensor_id: int) -> tuple[int, ...]:
    """What the cycle's socket takes: the TPDOs of the table, EMCY and heartbeats of both."""
    ids = {"drive": drive_id, "sensor": sensor_id}
    tpdos = tuple(p.cob_id(ids[p.node]) for p in PDOS if p.direction is Direction.TPDO)
    others = tuple(base + node for base in (EMCY_BASE, HEARTBEAT_BASE) for node in ids.values())
    return tpdos + others
