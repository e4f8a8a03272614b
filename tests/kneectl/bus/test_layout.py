"""The bus layout table (kneectl/bus/layout.py): BRIEF §3 to the byte, what bring-up writes
from it, the cycle's codec constants, and firmware_sim's EDS files against it."""

from __future__ import annotations

import struct
from pathlib import Path
from typing import Any

import canopen
import numpy as np
import pytest
from canopen.objectdictionary import ODVariable, import_od
from canopen.objectdictionary import datatypes as dt
from canopen.sdo.exceptions import SdoAbortedError

from kneectl.bus import frames, layout
from kneectl.bus.bringup import Bringup, BringupError
from kneectl.bus.layout import PDOS, Direction, Pdo
from kneectl.bus.nmt import NmtCommand, NmtState
from kneectl.config import Config, load_config

EDS_DIR = Path(__file__).resolve().parents[3] / "firmware_sim" / "eds"
EDS = {"drive": EDS_DIR / "epos4.eds", "sensor": EDS_DIR / "angle_sensor.eds"}
NODE_IDS = {"drive": 1, "sensor": 2}


@pytest.fixture(scope="module")
def cfg() -> Config:
    return load_config()


def test_the_table_is_brief_section_3() -> None:
    """COB-IDs (node 1 drive, node 2 sensor), mapping entries, DLCs, as BRIEF §3 writes them."""
    got = {
        p.name: (p.cob_id(NODE_IDS[p.node]), [o.mapping_entry for o in p.objects], p.dlc)
        for p in PDOS
    }
    assert got == {
        "drive RPDO1": (0x201, [0x60400010, 0x60710010], 4),
        "drive TPDO1": (0x181, [0x60410010, 0x60640020, 0x60770010], 8),
        "drive TPDO2": (0x281, [0x606C0020], 4),
        "sensor TPDO1": (0x182, [0x60040020], 4),
    }
    assert [(p.comm_index, p.mapping_index) for p in PDOS] == [
        (0x1400, 0x1600),
        (0x1800, 0x1A00),
        (0x1801, 0x1A01),
        (0x1800, 0x1A00),
    ]
    assert all(p.transmission == 1 for p in PDOS)  # synchronous, every SYNC


def test_the_cycles_codec_constants_are_offsets_sizes_and_signs_of_the_table() -> None:
    assert layout.CONTROLWORD == (0, 2, 0) and layout.TARGET_TORQUE == (2, 2, 1)
    assert layout.STATUSWORD == (0, 2, 0)
    assert layout.POSITION_ACTUAL == (2, 4, 1) and layout.TORQUE_ACTUAL == (6, 2, 1)
    assert layout.VELOCITY_ACTUAL == (0, 4, 1) and layout.SENSOR_POSITION == (0, 4, 0)


def test_read_and_write_field_agree_with_struct_for_every_mapped_object() -> None:
    tpdo1 = struct.pack("<Hih", 0x1237, -123456, -25)
    frame = np.zeros(frames.FRAME_SIZE, np.int64)
    frame[frames.F_DATA : frames.F_DATA + 8] = np.frombuffer(tpdo1, np.uint8)
    assert frames.read_field(frame, layout.STATUSWORD) == 0x1237
    assert frames.read_field(frame, layout.POSITION_ACTUAL) == -123456
    assert frames.read_field(frame, layout.TORQUE_ACTUAL) == -25
    sensor = struct.pack("<I", 0xFFFFFFF0)
    frame[frames.F_DATA : frames.F_DATA + 4] = np.frombuffer(sensor, np.uint8)
    assert frames.read_field(frame, layout.SENSOR_POSITION) == 0xFFFFFFF0
    assert frames.read_field(frame, layout.VELOCITY_ACTUAL) == -16
    data = np.zeros(8, np.uint8)
    frames.write_field(data, layout.CONTROLWORD, 0x000F)
    frames.write_field(data, layout.TARGET_TORQUE, -300)
    assert bytes(data[: layout.DRIVE_RPDO1_DLC]) == struct.pack("<Hh", 0x000F, -300)


def test_the_cycle_receives_the_tpdos_emcy_and_heartbeats_of_both_nodes() -> None:
    assert sorted(layout.cycle_receive_cob_ids(1, 2)) == [
        0x081,
        0x082,
        0x181,
        0x182,
        0x281,
        0x701,
        0x702,
    ]


def test_nmt_states_and_commands_are_apart() -> None:
    states = {s.name: int(s) for s in NmtState}
    commands = {c.name: int(c) for c in NmtCommand}
    assert states["PRE_OPERATIONAL"] == 0x7F and commands["ENTER_PRE_OPERATIONAL"] == 0x80
    assert states["OPERATIONAL"] == 0x05 and commands["START"] == 0x01
    assert states["BOOTUP"] == 0x00 and commands["RESET_NODE"] == 0x81


# --- firmware_sim's EDS files agree with the table -------------------------------------------


def _od(node: str) -> Any:
    return import_od(str(EDS[node]), NODE_IDS[node])


@pytest.mark.parametrize("pdo", PDOS, ids=lambda p: p.name)
def test_firmware_sims_eds_has_every_mapped_object_of_that_size_and_direction(pdo: Pdo) -> None:
    od = _od(pdo.node)
    for obj in pdo.objects:
        var = od[obj.index] if obj.sub == 0 else od[obj.index][obj.sub]
        assert isinstance(var, ODVariable), obj
        assert var.pdo_mappable, f"{pdo.node} EDS: 0x{obj.index:04X} ({obj.name}) not mappable"
        if pdo.direction is Direction.TPDO:
            assert var.readable, f"0x{obj.index:04X} cannot be sent in a TPDO"
        else:
            assert var.writable, f"0x{obj.index:04X} cannot be received in an RPDO"
        assert len(var.encode_raw(0)) == obj.size, obj
        assert (var.data_type in dt.SIGNED_TYPES) == obj.signed, obj


@pytest.mark.parametrize("pdo", PDOS, ids=lambda p: p.name)
def test_firmware_sims_eds_has_the_pdo_and_its_default_cob_id(pdo: Pdo) -> None:
    od = _od(pdo.node)
    assert pdo.comm_index in od and pdo.mapping_index in od
    assert od[pdo.comm_index][1].default == pdo.cob_id(NODE_IDS[pdo.node])
    assert od[pdo.mapping_index][0].writable  # remappable, as bring-up does


# --- bring-up writes the table ---------------------------------------------------------------


class FakeSdo:
    """A node's object dictionary as bytes; download stores, upload returns (no bus)."""

    def __init__(self, values: dict[tuple[int, int], bytes]) -> None:
        self.values = dict(values)
        self.writes: list[tuple[int, int, bytes]] = []
        self.uploads: list[tuple[int, int]] = []

    def download(self, index: int, sub: int, data: bytes) -> None:
        self.writes.append((index, sub, bytes(data)))
        self.values[(index, sub)] = bytes(data)

    def upload(self, index: int, sub: int) -> bytes:
        self.uploads.append((index, sub))
        return self.values[(index, sub)]


def _fake_nodes(cfg: Config) -> tuple[FakeSdo, FakeSdo]:
    drive = FakeSdo(
        {
            (0x6061, 0): struct.pack("<b", 10),
            (0x6076, 0): struct.pack("<I", round(cfg.drive.motor_rated_torque_nm * 1e6)),
        }
    )
    sensor = FakeSdo({(0x6001, 0): struct.pack("<I", cfg.sensor.resolution_counts_per_turn)})
    return drive, sensor


def _bringup(cfg: Config, drive: FakeSdo, sensor: FakeSdo) -> Bringup:
    """A bring-up whose nodes' SDO clients are these fakes (no bus)."""
    bringup = Bringup(canopen.Network(), cfg, lambda _msg, _kv: None)
    bringup.drive.sdo = drive
    bringup.sensor.sdo = sensor
    return bringup


def test_bringup_writes_each_pdo_of_the_table_and_disables_the_others(cfg: Config) -> None:
    drive, sensor = _fake_nodes(cfg)
    _bringup(cfg, drive, sensor).configure()

    def pdo_writes(sdo: FakeSdo) -> list[tuple[int, int, int]]:
        return [
            (i, s, int.from_bytes(d, "little"))
            for i, s, d in sdo.writes
            if 0x1400 <= i < 0x1C00
        ]

    invalid = layout.COB_INVALID
    assert pdo_writes(drive) == [
        (0x1400, 1, 0x201 | invalid),
        (0x1400, 2, 1),
        (0x1600, 0, 0),
        (0x1600, 1, 0x60400010),
        (0x1600, 2, 0x60710010),
        (0x1600, 0, 2),
        (0x1400, 1, 0x201),
        (0x1401, 1, 0x301 | invalid),
        (0x1402, 1, 0x401 | invalid),
        (0x1403, 1, 0x501 | invalid),
        (0x1800, 1, 0x181 | invalid),
        (0x1800, 2, 1),
        (0x1A00, 0, 0),
        (0x1A00, 1, 0x60410010),
        (0x1A00, 2, 0x60640020),
        (0x1A00, 3, 0x60770010),
        (0x1A00, 0, 3),
        (0x1800, 1, 0x181),
        (0x1801, 1, 0x281 | invalid),
        (0x1801, 2, 1),
        (0x1A01, 0, 0),
        (0x1A01, 1, 0x606C0020),
        (0x1A01, 0, 1),
        (0x1801, 1, 0x281),
        (0x1802, 1, 0x381 | invalid),
        (0x1803, 1, 0x481 | invalid),
    ]
    assert pdo_writes(sensor) == [
        (0x1800, 1, 0x182 | invalid),
        (0x1800, 2, 1),
        (0x1A00, 0, 0),
        (0x1A00, 1, 0x60040020),
        (0x1A00, 0, 1),
        (0x1800, 1, 0x182),
        (0x1801, 1, 0x282 | invalid),
        (0x1802, 1, 0x382 | invalid),
        (0x1803, 1, 0x482 | invalid),
    ]


def test_bringup_stop_nodes_sends_enter_pre_operational_to_each_node(cfg: Config) -> None:
    bringup = Bringup(canopen.Network(), cfg, lambda _msg, _kv: None)
    sent: list[tuple[int, int]] = []

    def recorder(node_id: int) -> Any:
        return lambda code: sent.append((node_id, code))

    for node, node_id in ((bringup.drive, 1), (bringup.sensor, 2)):
        node.nmt.send_command = recorder(node_id)  # type: ignore[method-assign]
    bringup.stop_nodes()
    assert sent == [(1, 0x80), (2, 0x80)]


def test_bringup_reads_back_each_pdo_objects_final_value_once(cfg: Config) -> None:
    """Not the invalidated COB-ID or the zeroed count, which the remapping overwrites."""
    drive, sensor = _fake_nodes(cfg)
    _bringup(cfg, drive, sensor).configure()
    for sdo in (drive, sensor):
        written = {(i, s) for i, s, _ in sdo.writes if 0x1400 <= i < 0x1C00}
        read = [(i, s) for i, s in sdo.uploads if 0x1400 <= i < 0x1C00]
        assert sorted(read) == sorted(written)  # each once, after its last write


def test_bringup_refuses_a_pdo_count_the_drive_did_not_keep(cfg: Config) -> None:
    class DropsTheCount(FakeSdo):
        def download(self, index: int, sub: int, data: bytes) -> None:
            super().download(index, sub, b"\x00" if (index, sub) == (0x1A00, 0) else data)

    drive, sensor = _fake_nodes(cfg)
    bringup = _bringup(cfg, DropsTheCount(drive.values), sensor)
    with pytest.raises(BringupError, match=r"0x1A00:0 reads back 0x0 after writing 0x3"):
        bringup.configure()


ABORT_UNSUPPORTED_ACCESS = 0x06010000


def _is_mapping(index: int) -> bool:
    return 0x1600 <= index < 0x1800 or 0x1A00 <= index < 0x1C00


class Cia301Sdo(FakeSdo):
    """A node that refuses what CiA 301 (and firmware_sim/pdo.py) refuse: a mapping change
    while its PDO's COB-ID is valid, and a mapping entry while the count is not 0. The
    writes in ``ignored`` it answers but does not keep (a device that ignores them)."""

    def __init__(
        self, values: dict[tuple[int, int], bytes], ignored: set[tuple[int, int, int]]
    ) -> None:
        super().__init__(values)
        self.ignored = ignored

    def _int(self, index: int, sub: int) -> int:
        return int.from_bytes(self.values.get((index, sub), b"\0"), "little")

    def download(self, index: int, sub: int, data: bytes) -> None:
        if _is_mapping(index):
            if not self._int(index - 0x200, 1) & layout.COB_INVALID:
                raise SdoAbortedError(ABORT_UNSUPPORTED_ACCESS)
            if sub != 0 and self._int(index, 0) != 0:
                raise SdoAbortedError(ABORT_UNSUPPORTED_ACCESS)
        if (index, sub, int.from_bytes(data, "little")) in self.ignored:
            self.writes.append((index, sub, bytes(data)))
            return
        super().download(index, sub, data)


def _cia301_nodes(
    cfg: Config, ignored: tuple[tuple[int, int, int], ...] = ()
) -> tuple[Cia301Sdo, Cia301Sdo]:
    """Both nodes as CiA 301 devices whose PDOs are valid and mapped when bring-up begins
    (as after a power-up with a stored configuration)."""
    drive, sensor = _fake_nodes(cfg)
    nodes = []
    for fake in (drive, sensor):
        values = dict(fake.values)
        for comm in (0x1400, 0x1800):  # RPDO1 and TPDO1, valid, one entry mapped
            values[(comm, 1)] = struct.pack("<I", 0x7F)
            values[(comm + 0x200, 0)] = struct.pack("<B", 1)
            values[(comm + 0x200, 1)] = struct.pack("<I", 0x60400010)
        nodes.append(Cia301Sdo(values, set(ignored)))
    return nodes[0], nodes[1]


def test_bringup_remaps_in_the_order_a_cia_301_device_requires(cfg: Config) -> None:
    """Invalidate, zero the count, map, count, validate: nothing refused."""
    drive, sensor = _cia301_nodes(cfg)
    _bringup(cfg, drive, sensor).configure()
    assert drive.values[(0x1A00, 0)] == struct.pack("<B", 3)
    assert int.from_bytes(drive.values[(0x1400, 1)], "little") == 0x201  # valid again


@pytest.mark.parametrize(
    ("ignored", "refused"),
    [
        # the drive keeps RPDO1 valid: its mapping count may not change
        ((0x1400, 1, 0x201 | layout.COB_INVALID), r"writing 0x1600:0 = 0x0 was refused"),
        # the drive keeps TPDO1's count: no entry may change
        ((0x1A00, 0, 0), r"writing 0x1A00:1 = 0x60410010 was refused"),
    ],
)
def test_a_device_that_ignores_the_invalidation_or_the_count_reset_is_caught(
    cfg: Config, ignored: tuple[int, int, int], refused: str
) -> None:
    """What bring-up does not read back (the invalidated COB-ID, the zeroed count), it
    relies on the device to refuse the writes after: the refusal names the object."""
    drive, sensor = _cia301_nodes(cfg, (ignored,))
    with pytest.raises(BringupError, match=rf"drive \(node 1\): {refused}"):
        _bringup(cfg, drive, sensor).configure()
