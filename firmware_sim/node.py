"""One CiA 301 node, its Python side: NMT, the SDO server, the parameter rules of its
communication objects and PDOs (CiA 301), the error history (0x1003), and the tables the
compiled cycle runs the node's cyclic side by: PDOs, heartbeat producer and consumer, EMCY
(firmware_sim/cycle.py, heartbeat.py, pdo.py, emcy.py).

The node does no I/O of its own: it talks to the cycle through a :class:`Link` (the mailbox
and the transmit ring, runtime.py), and the runtime calls :meth:`Node.service` when
:meth:`Node.next_deadline` has passed.
"""

from __future__ import annotations

import enum
from collections.abc import Callable
from typing import Protocol

from firmware_sim import faults as F
from firmware_sim.cycle import (
    COMMAND_ENTER_BOOTUP,
    COMMAND_NMT,
    COMMAND_REFRESH,
    COMMAND_RESET_APPLICATION,
    COMMAND_WRITE,
)
from firmware_sim.device import SOURCE_RESET, SOURCE_SDO
from firmware_sim.frames import (
    COB_INVALID,
    COB_NO_RTR,
    NMT_RESET_COMMUNICATION,
    NMT_RESET_NODE,
    STATE_BOOTUP,
    STATE_OPERATIONAL,
    STATE_PRE_OPERATIONAL,
    STATE_STOPPED,
    parse_heartbeat_consumer,
    parse_nmt,
)
from firmware_sim.layout import (
    LIVE_SLOTS,
    MAX_CONSUMERS,
    O_SILENT,
    SLOT_OF,
    SimArrays,
)
from firmware_sim.objects import (
    ABORT_INCOMPATIBLE,
    ABORT_VALUE_RANGE,
    Key,
    ObjectStore,
    SdoAbort,
    Value,
    struct_format,
)
from firmware_sim.pdo import PdoSet
from firmware_sim.sdo_server import SdoServer

__all__ = ["Kind", "Link", "Node", "nmt_state_name"]

COMMUNICATION_AREA = range(0x1000, 0x2000)

_STATE_NAMES = {
    STATE_BOOTUP: "INITIALISING",
    STATE_STOPPED: "STOPPED",
    STATE_OPERATIONAL: "OPERATIONAL",
    STATE_PRE_OPERATIONAL: "PRE-OPERATIONAL",
}


def nmt_state_name(state: int) -> str:
    return _STATE_NAMES.get(state, f"0x{state:02X}")


class Kind(enum.Enum):
    """What a frame the Python side sends is, for the fault injection's 'silent' filter."""

    BOOTUP = "boot-up"
    SDO = "sdo"


class Link(Protocol):
    """The Python side's way to the compiled cycle (runtime.py)."""

    arrays: SimArrays

    def command(
        self, command: int, node: int, slot: int = 0, arg: int = 0, value: float = 0.0
    ) -> int:
        """Carry out one mailbox command (firmware_sim/cycle.py) and return its result."""

    def send(self, node: int, cob_id: int, data: bytes) -> None:
        """Queue a frame for the bus."""


class Node:
    def __init__(
        self, name: str, index: int, node_id: int, store: ObjectStore, link: Link
    ) -> None:
        self.name = name
        self.index = index  # layout.DRIVE or layout.SENSOR
        self.node_id = node_id
        self.store = store
        self.link = link
        self.sdo = SdoServer(store)
        self.on_routes_changed: Callable[[], None] = lambda: None
        link.arrays.nodes[index]["node_id"] = node_id
        for key, slot in SLOT_OF.items():
            if key in store.variables:
                self._share(key, slot)
        self.pdos = PdoSet(store, self._routes_changed)
        store.on_write(0x1003, self._check_error_history)
        store.on_write(0x1005, self._check_sync_cob)
        store.on_write(0x1014, self._check_emcy_cob)
        store.on_write(0x1016, self._check_consumer)
        self._consumers = self._parse_consumers()
        store.after_write(0x1016, self._consumers_changed)
        for index_ in (0x1005, 0x1014, 0x1016):
            store.after_write(index_, lambda _k, _v: self._routes_changed())

    def _share(self, key: Key, slot: int) -> None:
        """The object lives in the cycle's arrays (layout.SLOT_KEYS)."""
        is_float = struct_format(self.store.variables[key]) in ("f", "d")
        obj, node, link = self.link.arrays.obj, self.index, self.link

        def read() -> Value:
            if slot in LIVE_SLOTS:
                link.command(COMMAND_REFRESH, node)
            value = float(obj[node, slot])
            return value if is_float else int(value)

        def write(value: Value, reset: bool) -> None:
            assert isinstance(value, int | float)
            source = SOURCE_RESET if reset else SOURCE_SDO
            link.command(COMMAND_WRITE, node, slot, source, float(value))

        self.store.bind_shared(key, read, write)

    # --- addresses -------------------------------------------------------------------------

    @property
    def nmt_state(self) -> int:
        return int(self.link.arrays.nodes[self.index]["nmt"])

    @property
    def sync_cob_id(self) -> int:
        return self.store.get_int((0x1005, 0)) & 0x7FF

    @property
    def sdo_rx_cob_id(self) -> int:
        return self.store.get_int((0x1200, 1)) & 0x7FF

    @property
    def sdo_tx_cob_id(self) -> int:
        return self.store.get_int((0x1200, 2)) & 0x7FF

    @property
    def heartbeat_cob_id(self) -> int:
        return 0x700 + self.node_id

    def emcy_cob_id(self) -> int | None:
        cob = self.store.get_int((0x1014, 0))
        return None if cob & COB_INVALID else cob & 0x7FF

    def consumer_entries(self) -> dict[int, float]:
        """Monitored node-id -> heartbeat time (s), from 0x1016."""
        return self._consumers

    def _parse_consumers(self) -> dict[int, float]:
        out: dict[int, float] = {}
        count = self.store.get_int((0x1016, 0))
        for sub in range(1, count + 1):
            node_id, time_ms = parse_heartbeat_consumer(self.store.get_int((0x1016, sub)))
            if node_id and time_ms and node_id <= 127:
                out[node_id] = time_ms / 1000.0
        if len(out) > MAX_CONSUMERS:
            raise ValueError(f"the cycle's table holds {MAX_CONSUMERS} consumer entries")
        return out

    def tx_cob_ids(self) -> set[int]:
        cobs = {self.sdo_tx_cob_id, self.heartbeat_cob_id} | self.pdos.tx_cob_ids()
        emcy = self.emcy_cob_id()
        if emcy is not None:
            cobs.add(emcy)
        return cobs

    def stage(self, arrays: SimArrays) -> None:
        """Write this node's PDOs and consumer entries into the staged tables."""
        self.pdos.stage(arrays, self.index)
        staged = arrays.consumers_staged[self.index]
        staged[:] = 0
        staged["seen_ns"] = -1
        for i, (node_id, time_s) in enumerate(sorted(self._consumers.items())):
            staged[i]["node_id"] = node_id
            staged[i]["timeout_ns"] = round(time_s * 1e9)

    def _routes_changed(self) -> None:
        self.on_routes_changed()

    def _consumers_changed(self, key: Key, value: Value) -> None:
        self._consumers = self._parse_consumers()

    # --- NMT -------------------------------------------------------------------------------

    def boot(self, now: float) -> None:
        """Power-on: as a reset node."""
        self._reset_node(now)

    def on_nmt(self, data: bytes, now: float) -> None:
        """An NMT reset (the cycle made the state changes, in order with the frames around
        them, and put the node in INITIALISING for a reset: cycle.py ``_nmt_command``)."""
        command = parse_nmt(data)
        if command is None or command.node_id not in (0, self.node_id):
            return
        if command.command == NMT_RESET_NODE:
            self._reset_node(now)
        elif command.command == NMT_RESET_COMMUNICATION:
            self._reset_communication(now)

    def _reset_node(self, now: float) -> None:
        """Application and communication parameters to their boot values (the fault
        injection object 0x5F00 is the world around the device: it stays)."""
        self.link.command(COMMAND_ENTER_BOOTUP, self.index)
        indices = {k[0] for k in self.store.boot if k[0] != F.FAULT_INDEX}
        self.store.reset(indices - set(COMMUNICATION_AREA))
        self.link.command(COMMAND_RESET_APPLICATION, self.index)
        self._reset_communication(now)

    def _reset_communication(self, now: float) -> None:
        self.link.command(COMMAND_ENTER_BOOTUP, self.index)
        self.store.reset(COMMUNICATION_AREA)
        self._consumers = self._parse_consumers()
        self.sdo.reset()
        self.pdos.compile()
        self._routes_changed()
        self._send(self.heartbeat_cob_id, bytes([STATE_BOOTUP]), Kind.BOOTUP)
        # PRE-OPERATIONAL; the first heartbeat one period after the boot-up
        self.link.command(COMMAND_NMT, self.index, 0, STATE_PRE_OPERATIONAL, 1.0)

    # --- traffic in ------------------------------------------------------------------------

    def on_sdo(self, data: bytes, now: float) -> None:
        if self.nmt_state not in (STATE_PRE_OPERATIONAL, STATE_OPERATIONAL):
            return
        response = self.sdo.handle(data, now)
        if response is not None:
            self._send(self.sdo_tx_cob_id, response, Kind.SDO)

    # --- timers ----------------------------------------------------------------------------

    def next_deadline(self) -> float:
        return self.sdo.deadline

    def service(self, now: float) -> None:
        abort = self.sdo.check_timeout(now)
        if abort is not None:
            self._send(self.sdo_tx_cob_id, abort, Kind.SDO)

    # --- EMCY (sent by the cycle) ----------------------------------------------------------

    def push_error(self, error_code: int) -> None:
        """0x1003: an EMCY with this error code was sent (newest first)."""
        depth = max(k[1] for k in self.store.variables if k[0] == 0x1003)
        values = self.store.values
        for sub in range(depth, 1, -1):
            values[(0x1003, sub)] = values[(0x1003, sub - 1)]
        values[(0x1003, 1)] = error_code
        count = values[(0x1003, 0)]
        assert isinstance(count, int)
        values[(0x1003, 0)] = min(depth, count + 1)

    # --- parameter rules -------------------------------------------------------------------

    def _check_error_history(self, key: Key, value: Value) -> None:
        if key[1] == 0:
            if value != 0:
                raise SdoAbort(ABORT_VALUE_RANGE, "write 0 to clear the error history")
            for k in self.store.variables:
                if k[0] == 0x1003 and k[1] > 0:
                    self.store.values[k] = 0

    def _check_sync_cob(self, key: Key, value: Value) -> None:
        assert isinstance(value, int)
        if value & COB_NO_RTR:
            raise SdoAbort(ABORT_VALUE_RANGE, "this node consumes SYNC, it cannot produce it")
        if value & ~0x7FF & ~COB_NO_RTR:
            raise SdoAbort(ABORT_VALUE_RANGE, "only 11-bit CAN-IDs are supported")

    def _check_emcy_cob(self, key: Key, value: Value) -> None:
        assert isinstance(value, int)
        if value & ~(COB_INVALID | 0x7FF):
            raise SdoAbort(ABORT_VALUE_RANGE, "only 11-bit CAN-IDs are supported")
        old = self.store.get_int(key)
        if not (old & COB_INVALID) and not (value & COB_INVALID) and (old ^ value) & 0x7FF:
            raise SdoAbort(ABORT_VALUE_RANGE, "set bit 31 (invalid) before changing the CAN-ID")

    def _check_consumer(self, key: Key, value: Value) -> None:
        assert isinstance(value, int)
        node_id, time_ms = parse_heartbeat_consumer(value)
        if not node_id or not time_ms:
            return
        count = self.store.get_int((0x1016, 0))
        for sub in range(1, count + 1):
            if sub == key[1]:
                continue
            other_id, other_ms = parse_heartbeat_consumer(self.store.get_int((0x1016, sub)))
            if other_id == node_id and other_ms:
                raise SdoAbort(ABORT_INCOMPATIBLE, f"node {node_id} is already monitored")

    # --- out -------------------------------------------------------------------------------

    def _send(self, cob_id: int, data: bytes, kind: Kind) -> None:
        silent = self.link.arrays.obj[self.index, O_SILENT]
        if silent and not (kind is Kind.SDO and self.sdo.index == F.FAULT_INDEX):
            return
        self.link.send(self.index, cob_id, data)
