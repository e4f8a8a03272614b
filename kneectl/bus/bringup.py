"""Start-up of the bus, before the cycle runs: NMT, identity, PDO mappings, heartbeats, mode.

Uses the ``canopen`` package's SDO client and NMT master on a python-can bus (not the hot
path). Every object's final value is read back and compared (not the steps of a PDO
remapping that the next writes overwrite: the invalidated COB-ID and the zeroed count); a
device that is not what the config says it is, or that does not take a setting, stops the
start-up with a :class:`BringupError` that says which node, which object and what was found.

Objects: BRIEF §3; the PDO mappings come from the bus layout table (kneectl/bus/layout.py).
"""

from __future__ import annotations

import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import canopen
from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError

from kneectl.bus import layout
from kneectl.bus.cia402 import MODE_CYCLIC_SYNCHRONOUS_TORQUE
from kneectl.bus.layout import COB_INVALID, PDOS_PER_DIRECTION, Direction, Pdo
from kneectl.bus.nmt import NmtCommand, NmtState
from kneectl.config import Config

__all__ = ["Bringup", "BringupError", "BringupReport"]

DEVICE_TYPE_CIA402_SERVO = 0x00020192
CIA406_PROFILE = 0x0196
MAXON_VENDOR_ID = 0x000000FB

# (index, sub) -> struct format (little-endian)
U8, I8, U16, I16, U32, I32 = "<B", "<b", "<H", "<h", "<I", "<i"


class BringupError(RuntimeError):
    """The bus or a device is not as the config says; nothing has been enabled."""


@dataclass
class BringupReport:
    steps: list[str] = field(default_factory=list)
    drive_identity: dict[str, int] = field(default_factory=dict)
    sensor_identity: dict[str, int] = field(default_factory=dict)


class Bringup:
    """Runs the start-up sequence on an open ``canopen.Network``."""

    def __init__(
        self, network: canopen.Network, cfg: Config, log: Callable[[str, dict[str, object]], None]
    ) -> None:
        self.network = network
        self.cfg = cfg
        self.log = log
        self.report = BringupReport()
        bus = cfg.bus
        self.drive_id = bus.drive_node_id
        self.sensor_id = bus.sensor_node_id
        self.drive = canopen.RemoteNode(self.drive_id, canopen.ObjectDictionary())  # type: ignore[no-untyped-call]
        self.sensor = canopen.RemoteNode(self.sensor_id, canopen.ObjectDictionary())  # type: ignore[no-untyped-call]
        for node in (self.drive, self.sensor):
            network.add_node(node)
            node.sdo.RESPONSE_TIMEOUT = cfg.daemon.sdo_timeout_s
            node.sdo.MAX_RETRIES = 1

    # --- SDO helpers ------------------------------------------------------------------------

    def _name(self, node: canopen.RemoteNode) -> str:
        return "drive" if node is self.drive else "angle sensor"

    def _id(self, node: canopen.RemoteNode) -> int:
        return self.drive_id if node is self.drive else self.sensor_id

    def read(self, node: canopen.RemoteNode, index: int, sub: int, fmt: str) -> int:
        try:
            raw = node.sdo.upload(index, sub)
        except SdoAbortedError as exc:
            raise BringupError(
                f"{self._name(node)} (node {self._id(node)}): reading 0x{index:04X}:{sub} was "
                f"refused: {exc}"
            ) from None
        except SdoCommunicationError as exc:
            raise BringupError(
                f"{self._name(node)} (node {self._id(node)}): no SDO answer reading "
                f"0x{index:04X}:{sub} ({exc})"
            ) from None
        size = struct.calcsize(fmt)
        if len(raw) < size:
            raise BringupError(
                f"{self._name(node)}: 0x{index:04X}:{sub} has {len(raw)} bytes, expected {size}"
            )
        value: int = struct.unpack(fmt, raw[:size])[0]
        return value

    def write(
        self,
        node: canopen.RemoteNode,
        index: int,
        sub: int,
        fmt: str,
        value: int,
        *,
        optional: bool = False,
        verify: bool = True,
    ) -> bool:
        """Write and read back (``verify``). ``optional``: a missing object is skipped
        (False)."""
        try:
            node.sdo.download(index, sub, struct.pack(fmt, value))
        except SdoAbortedError as exc:
            if optional and exc.code in (0x06020000, 0x06090011):
                return False
            raise BringupError(
                f"{self._name(node)} (node {self._id(node)}): writing 0x{index:04X}:{sub} = "
                f"{value:#x} was refused: {exc}"
            ) from None
        except SdoCommunicationError as exc:
            raise BringupError(
                f"{self._name(node)} (node {self._id(node)}): no SDO answer writing "
                f"0x{index:04X}:{sub} ({exc})"
            ) from None
        if not verify:
            return True
        back = self.read(node, index, sub, fmt)
        if back != value:
            raise BringupError(
                f"{self._name(node)} (node {self._id(node)}): 0x{index:04X}:{sub} reads back "
                f"{back:#x} after writing {value:#x}"
            )
        return True

    # --- the sequence -----------------------------------------------------------------------

    def reset_and_wait_for_boot(self) -> None:
        """NMT reset node to both nodes, then their boot-up messages (0x700+id, state 0)."""
        booted = {self.drive_id: threading.Event(), self.sensor_id: threading.Event()}

        def on_heartbeat(can_id: int, data: bytearray, _timestamp: float) -> None:
            node_id = can_id - layout.HEARTBEAT_BASE
            if node_id in booted and len(data) == 1 and data[0] == NmtState.BOOTUP:
                booted[node_id].set()

        for node_id in booted:
            self.network.subscribe(layout.HEARTBEAT_BASE + node_id, on_heartbeat)
        try:
            for node in (self.drive, self.sensor):
                node.nmt.send_command(NmtCommand.RESET_NODE)
            deadline = time.monotonic() + self.cfg.daemon.boot_timeout_s
            for node in (self.drive, self.sensor):
                if not booted[self._id(node)].wait(max(0.0, deadline - time.monotonic())):
                    raise BringupError(
                        f"no boot-up message from the {self._name(node)} (node {self._id(node)}) "
                        f"within {self.cfg.daemon.boot_timeout_s:g} s of NMT reset: is it "
                        f"powered and on the bus ({self.cfg.bus.interface}:{self.cfg.bus.channel})?"
                    )
        finally:
            for node_id in booted:
                self.network.unsubscribe(layout.HEARTBEAT_BASE + node_id, on_heartbeat)
        self.log("boot-up received", {"drive": self.drive_id, "sensor": self.sensor_id})

    def verify_identity(self) -> None:
        drive_type = self.read(self.drive, 0x1000, 0, U32)
        vendor = self.read(self.drive, 0x1018, 1, U32)
        product = self.read(self.drive, 0x1018, 2, U32)
        if drive_type != DEVICE_TYPE_CIA402_SERVO:
            raise BringupError(
                f"node {self.drive_id} is not a CiA 402 servo drive: 0x1000 = 0x{drive_type:08X}, "
                f"expected 0x{DEVICE_TYPE_CIA402_SERVO:08X}; check bus.drive_node_id"
            )
        if vendor != MAXON_VENDOR_ID:
            raise BringupError(
                f"node {self.drive_id} is not a maxon drive: vendor-id 0x{vendor:08X}, expected "
                f"0x{MAXON_VENDOR_ID:08X} (maxon)"
            )
        sensor_type = self.read(self.sensor, 0x1000, 0, U32)
        if sensor_type & 0xFFFF != CIA406_PROFILE:
            raise BringupError(
                f"node {self.sensor_id} is not a CiA 406 encoder: 0x1000 = 0x{sensor_type:08X}; "
                "check bus.sensor_node_id"
            )
        sensor_vendor = self.read(self.sensor, 0x1018, 1, U32)
        self.report.drive_identity = {
            "device_type": drive_type,
            "vendor_id": vendor,
            "product_code": product,
        }
        self.report.sensor_identity = {"device_type": sensor_type, "vendor_id": sensor_vendor}
        self.log(
            "identity verified",
            {
                "drive_device_type": f"0x{drive_type:08X}",
                "drive_vendor_id": f"0x{vendor:08X}",
                "drive_product_code": f"0x{product:08X}",
                "sensor_device_type": f"0x{sensor_type:08X}",
            },
        )

    def _pdo(self, node: canopen.RemoteNode, pdo: Pdo) -> None:
        """CiA 301 remapping: invalidate, clear, map, count, validate. What stays is read back:
        the transmission type, the entries, the count and the COB-ID; the two steps the last
        writes overwrite are not (8 SDO uploads fewer in the start-up, docs/deployment.md). A
        device that ignored either step refuses the writes after it (CiA 301 aborts a mapping
        write to a valid PDO, or to a count that is not 0), which stops the start-up too."""
        comm, mapping, cob_id = pdo.comm_index, pdo.mapping_index, pdo.cob_id(self._id(node))
        self.write(node, comm, 1, U32, cob_id | COB_INVALID, verify=False)
        self.write(node, comm, 2, U8, pdo.transmission)
        self.write(node, mapping, 0, U8, 0, verify=False)
        for sub, obj in enumerate(pdo.objects, start=1):
            self.write(node, mapping, sub, U32, obj.mapping_entry)
        self.write(node, mapping, 0, U8, len(pdo.objects))
        self.write(node, comm, 1, U32, cob_id)

    def _disable_pdo(self, node: canopen.RemoteNode, direction: Direction, number: int) -> None:
        unused = Pdo(self._name_of(node), direction, number, ())
        cob_id = unused.cob_id(self._id(node))
        self.write(node, unused.comm_index, 1, U32, cob_id | COB_INVALID, optional=True)

    def _name_of(self, node: canopen.RemoteNode) -> str:
        return "drive" if node is self.drive else "sensor"

    def configure(self) -> None:
        cfg = self.cfg
        d, s = self.drive, self.sensor
        # the PDOs of the bus layout table (BRIEF §3); of each node's directions in use, the
        # other PDOs off
        for node in (d, s):
            node_pdos = layout.node_pdos(self._name_of(node))
            for direction in Direction:
                pdos = [p for p in node_pdos if p.direction is direction]
                for pdo in pdos:
                    self._pdo(node, pdo)
                if pdos:
                    used = {p.number for p in pdos}
                    for number in range(1, PDOS_PER_DIRECTION + 1):
                        if number not in used:
                            self._disable_pdo(node, direction, number)
        self.log("PDO mappings written and read back", {})

        # heartbeats: both produce; the drive consumes the master's (defence in depth)
        dm = cfg.daemon
        self.write(d, 0x1017, 0, U16, dm.drive_heartbeat_ms)
        self.write(s, 0x1017, 0, U16, dm.sensor_heartbeat_ms)
        self.write(
            d, 0x1016, 1, U32, (cfg.bus.master_node_id << 16) | dm.drive_heartbeat_consumer_ms
        )
        self.log(
            "heartbeats configured",
            {
                "drive_producer_ms": dm.drive_heartbeat_ms,
                "sensor_producer_ms": dm.sensor_heartbeat_ms,
                "drive_consumes_master_ms": dm.drive_heartbeat_consumer_ms,
            },
        )

        # the drive's mode and limits
        self.write(d, 0x6060, 0, I8, MODE_CYCLIC_SYNCHRONOUS_TORQUE)
        mode = self.read(d, 0x6061, 0, I8)
        if mode != MODE_CYCLIC_SYNCHRONOUS_TORQUE:
            raise BringupError(
                f"drive: modes of operation display 0x6061 = {mode}, expected 10 (CST)"
            )
        self.write(d, 0x6072, 0, U16, cfg.drive.max_torque_permille)
        self.write(d, 0x60C2, 1, U8, round(cfg.loop.period_s * 1000))
        self.write(d, 0x60C2, 2, I8, -3)  # 10^-3 s
        self.write(d, 0x605A, 0, I16, dm.quick_stop_option_code)
        rated_un = self.read(d, 0x6076, 0, U32)  # µN·m
        expected_un = round(cfg.drive.motor_rated_torque_nm * 1e6)
        if abs(rated_un - expected_un) > max(1, expected_un // 1000):
            raise BringupError(
                f"drive: motor rated torque 0x6076 = {rated_un} µN·m but the config says "
                f"drive.motor_rated_torque_nm = {cfg.drive.motor_rated_torque_nm:g}: the torque "
                "scaling would be wrong"
            )
        resolution = self.read(s, 0x6001, 0, U32)
        if resolution != cfg.sensor.resolution_counts_per_turn:
            raise BringupError(
                f"angle sensor: resolution 0x6001 = {resolution} but the config says "
                f"sensor.resolution_counts_per_turn = {cfg.sensor.resolution_counts_per_turn}"
            )
        self.log(
            "drive mode CST, limits and timing set",
            {
                "max_torque_permille": cfg.drive.max_torque_permille,
                "interpolation_period_ms": round(cfg.loop.period_s * 1000),
                "motor_rated_torque_un": rated_un,
                "sensor_resolution": resolution,
            },
        )

    def start_nodes(self) -> None:
        for node in (self.drive, self.sensor):
            node.nmt.send_command(NmtCommand.START)
        self.log("NMT start sent", {})

    def stop_nodes(self) -> None:
        """Both nodes to pre-operational: no PDOs any more, SDO still answered."""
        for node in (self.drive, self.sensor):
            node.nmt.send_command(NmtCommand.ENTER_PRE_OPERATIONAL)
        self.log("NMT enter pre-operational sent", {})
