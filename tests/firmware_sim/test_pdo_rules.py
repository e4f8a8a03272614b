"""CiA 301 rules on PDO parameters and the compiled PDOs (no bus): the node's store as the
SDO server writes it."""

from __future__ import annotations

import struct
from collections.abc import Iterator

import pytest

from firmware_sim.objects import SdoAbort
from tests.firmware_sim.rig import SYNC, Rig

INVALID = 0x80000000
DRIVE_EMCY = 0x081


class Bench:
    """The drive's store as the SDO server writes it, on a simulator run in this process."""

    def __init__(self, rig: Rig) -> None:
        self.rig = rig
        self.node = rig.sim.drive_node
        self.store = self.node.store

    def write(self, index: int, sub: int, fmt: str, value: int) -> None:
        self.store.sdo_write(index, sub, struct.pack("<" + fmt, value))

    def code(self, index: int, sub: int, fmt: str, value: int) -> int:
        with pytest.raises(SdoAbort) as exc:
            self.write(index, sub, fmt, value)
        return exc.value.code


@pytest.fixture
def b() -> Iterator[Bench]:
    with Rig() as rig:
        yield Bench(rig)


def test_defaults_are_the_brief_mapping(b: Bench) -> None:
    tpdos = {t.cob_id: t for t in b.node.pdos.tpdos}
    assert set(tpdos) == {0x181, 0x281}
    assert tpdos[0x181].fmt == "<Hih" and tpdos[0x181].trans_type == 1
    assert tpdos[0x281].fmt == "<i"
    rpdo = b.node.pdos.rpdos[0x201]
    assert rpdo.keys == ((0x6040, 0), (0x6071, 0)) and rpdo.synchronous


def test_cob_id_changes_only_while_invalid(b: Bench) -> None:
    assert b.code(0x1800, 1, "I", 0x191) == 0x06090030
    b.write(0x1800, 1, "I", INVALID | 0x181)  # invalidate: same CAN-ID, allowed
    assert 0x181 not in b.node.pdos.tx_cob_ids()
    b.write(0x1800, 1, "I", INVALID | 0x191)
    b.write(0x1800, 1, "I", 0x191)  # validate with the new CAN-ID
    assert 0x191 in b.node.pdos.tx_cob_ids()


@pytest.mark.parametrize("cob", [0x701, 0x581, 0x601, 0x050, 0x7E5, 0x120])
def test_restricted_can_ids(b: Bench, cob: int) -> None:
    b.write(0x1800, 1, "I", INVALID | 0x181)
    assert b.code(0x1800, 1, "I", cob) == 0x06090030


def test_29_bit_frames_and_rtr_types_are_refused(b: Bench) -> None:
    assert b.code(0x1800, 1, "I", INVALID | (1 << 29) | 0x181) == 0x06090030
    assert b.code(0x1800, 2, "B", 252) == 0x06090030
    assert b.code(0x1800, 2, "B", 253) == 0x06090030
    assert b.code(0x1400, 2, "B", 241) == 0x06090030


def test_inhibit_time_only_while_invalid(b: Bench) -> None:
    assert b.code(0x1800, 3, "H", 10) == 0x06090030
    b.write(0x1800, 1, "I", INVALID | 0x181)
    b.write(0x1800, 3, "H", 10)


def test_mapping_rules(b: Bench) -> None:
    assert b.code(0x1A00, 1, "I", 0x60410010) == 0x06010000  # PDO valid
    b.write(0x1800, 1, "I", INVALID | 0x181)
    assert b.code(0x1A00, 1, "I", 0x60410010) == 0x06010000  # sub-index 0 not 0
    b.write(0x1A00, 0, "B", 0)
    assert b.code(0x1A00, 1, "I", 0x10080008) == 0x06040041  # device name: not mappable
    assert b.code(0x1A00, 1, "I", 0x605A0010) == 0x06040041  # quick stop option: no
    assert b.code(0x1A00, 1, "I", 0x60410020) == 0x06040041  # wrong length
    assert b.code(0x1A00, 1, "I", 0x70000010) == 0x06040041  # no such object
    b.write(0x1A00, 1, "I", 0x60640020)
    b.write(0x1A00, 2, "I", 0x606C0020)
    b.write(0x1A00, 3, "I", 0x60640020)
    assert b.code(0x1A00, 0, "B", 3) == 0x06040042  # 96 bits
    assert b.code(0x1A00, 0, "B", 9) == 0x06090031  # above 8 entries
    b.write(0x1A00, 3, "I", 0)
    assert b.code(0x1A00, 0, "B", 3) == 0x06040043  # entry 3 empty
    b.write(0x1A00, 0, "B", 2)
    b.write(0x1800, 1, "I", 0x181)
    tpdo = next(t for t in b.node.pdos.tpdos if t.cob_id == 0x181)
    assert tpdo.fmt == "<ii"


def test_rpdo_mapping_needs_writable_objects(b: Bench) -> None:
    b.write(0x1400, 1, "I", INVALID | 0x201)
    b.write(0x1600, 0, "B", 0)
    assert b.code(0x1600, 1, "I", 0x60410010) == 0x06040041  # statusword is read-only
    b.write(0x1600, 1, "I", 0x60710010)


def test_synchronous_rpdo_waits_for_sync_asynchronous_applies_now(b: Bench) -> None:
    rig = b.rig
    rig.send(0x201, struct.pack("<Hh", 0x06, 123))
    rig.step()
    assert b.store.get((0x6071, 0)) == 0  # not before the SYNC
    rig.send(SYNC)
    rig.step()
    assert b.store.get((0x6071, 0)) == 123
    b.write(0x1400, 1, "I", INVALID | 0x201)
    b.write(0x1400, 2, "B", 255)
    b.write(0x1400, 1, "I", 0x201)
    rig.send(0x201, struct.pack("<Hh", 0x06, 77))
    rig.step()
    assert b.store.get((0x6071, 0)) == 77


def emcys(sent: list) -> list[int]:  # type: ignore[type-arg]
    return [struct.unpack_from("<H", s.data)[0] for s in sent if s.cob_id == DRIVE_EMCY]


def test_rpdo_length_errors_emcy_once(b: Bench) -> None:
    rig = b.rig
    rig.send(0x201, b"\x06\x00\x10")  # 3 bytes of 4: not processed
    rig.send(0x201, b"\x06\x00\x10")
    rig.send(SYNC)
    sent = rig.step()
    assert b.store.get((0x6071, 0)) == 0
    assert emcys(sent) == [0x8210]
    rig.send(0x201, struct.pack("<Hh", 0x06, 5))  # correct again: error cleared
    rig.send(0x201, struct.pack("<Hh", 0x06, 9) + b"\xFF")  # too long: processed
    rig.send(SYNC)
    sent = rig.step()
    assert b.store.get((0x6071, 0)) == 9
    assert emcys(sent) == [0x8220]


def test_transmission_type_n_sends_every_nth_sync(b: Bench) -> None:
    b.write(0x1801, 1, "I", INVALID | 0x281)
    b.write(0x1801, 2, "B", 3)
    b.write(0x1801, 1, "I", 0x281)
    sent = []
    for _ in range(6):
        b.rig.send(SYNC)
        sent.append(sorted(s.cob_id for s in b.rig.step() if s.cob_id in (0x181, 0x281)))
    assert sent == [[0x181], [0x181], [0x181, 0x281], [0x181], [0x181], [0x181, 0x281]]


def test_a_tpdo_carries_what_its_mapping_says(b: Bench) -> None:
    """The cycle packs the objects the master mapped, in its order, not a fixed layout."""
    b.write(0x1800, 1, "I", INVALID | 0x181)
    b.write(0x1A00, 0, "B", 0)
    b.write(0x1A00, 1, "I", 0x60770010)  # torque actual, i16
    b.write(0x1A00, 2, "I", 0x60410010)  # statusword, u16
    b.write(0x1A00, 3, "I", 0x60610008)  # modes of operation display, i8
    b.write(0x1A00, 0, "B", 3)
    b.write(0x1800, 1, "I", 0x181)
    b.rig.send(SYNC)
    tpdo1 = next(s for s in b.rig.step() if s.cob_id == 0x181)
    torque, statusword, mode = struct.unpack("<hHb", tpdo1.data)
    assert (torque, mode) == (0, 10)
    assert statusword == b.store.get((0x6041, 0))
