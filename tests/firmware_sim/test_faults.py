"""Every fault injection, written over the bus (SDO to 0x5F00) or by --inject, observed on
the bus."""

from __future__ import annotations

import itertools
import math
import struct
import time

import pytest

from firmware_sim.bus import BusSpec
from kneectl.config import load_config
from tests.busutil import Frame, SimProcess, StartSim
from tests.firmware_sim.master import (
    DRIVE_EMCY,
    DRIVE_HEARTBEAT,
    DRIVE_TPDO1,
    DRIVE_TPDO2,
    NMT_START,
    SENSOR_HEARTBEAT,
    SENSOR_TPDO1,
    Master,
    rpdo1,
)

FI = 0x5F00
CFG = load_config()
SENSOR_UNITS = CFG.sensor.resolution_counts_per_turn
COUNTS_PER_RAD = CFG.drive.encoder_counts_per_turn * CFG.drive.gear_ratio / (2 * math.pi)


def sensor_deg(counts: int) -> float:
    deg = counts / SENSOR_UNITS * 360.0
    return deg - 360.0 if deg > 180.0 else deg


def emcy_after(m: Master, cob: int, mark: int, timeout_s: float = 3.0) -> tuple[int, int]:
    frame = m.recorder.wait_for(lambda f: f.cob_id == cob, timeout_s, mark)
    assert frame is not None, f"no EMCY on 0x{cob:03X}"
    code, register = struct.unpack_from("<HB", frame.data)
    return code, register


def from_node(frames: list[Frame], node_id: int) -> list[Frame]:
    """Frames a node transmits (EMCY, TPDO 1-4, SDO answers, heartbeat)."""
    sent = {base + node_id for base in (0x080, 0x180, 0x280, 0x380, 0x480, 0x580, 0x700)}
    return [f for f in frames if f.cob_id in sent]


def test_drive_silent_by_sdo(firmware_sim: SimProcess, bus_spec: BusSpec,
                             sync_period: float) -> None:
    with Master(bus_spec, sync_period) as m:
        m.nmt(NMT_START)
        assert DRIVE_TPDO1 in m.cycle().frames
        m.drive.sdo[FI][1].raw = 1  # the answer to this write still comes (0x5F00)
        mark = m.recorder.mark()
        cycles = m.run(20, wait_s=0.05)
        time.sleep(0.1)  # > 10 heartbeat periods
        m.drive.sdo.RESPONSE_TIMEOUT = 0.2
        with pytest.raises(Exception, match="No SDO response"):
            _ = m.drive.sdo[0x1000].raw
        assert not from_node(m.recorder.frames(since=mark), 1)
        assert all(SENSOR_TPDO1 in c.frames for c in cycles)
        assert m.recorder.frames(SENSOR_HEARTBEAT, mark)
        m.drive.sdo.RESPONSE_TIMEOUT = 1.0 * m.slowness
        assert m.drive.sdo[FI][1].raw == 1
        m.drive.sdo[FI][1].raw = 0
        assert DRIVE_TPDO1 in m.cycle().frames
        assert m.wait_frame(DRIVE_HEARTBEAT, 1.0, since=m.recorder.mark()) is not None


def test_sensor_silent_from_the_command_line(start_firmware_sim: StartSim, bus_spec: BusSpec,
                                             sync_period: float) -> None:
    start_firmware_sim("--inject", "sensor.silent", boot_nodes=(1,))
    with Master(bus_spec, sync_period) as m:
        m.nmt(NMT_START)
        mark = m.recorder.mark()
        cycles = m.run(20, expect=(DRIVE_TPDO1, DRIVE_TPDO2), wait_s=0.2)
        time.sleep(0.1)
        assert all(DRIVE_TPDO1 in c.frames for c in cycles)
        assert not from_node(m.recorder.frames(since=mark), 2)
        m.sensor.sdo[FI][1].raw = 0
        assert m.wait_frame(SENSOR_HEARTBEAT, 1.0, since=m.recorder.mark()) is not None
        assert SENSOR_TPDO1 in m.cycle().frames


@pytest.mark.parametrize("node_id", [1, 2])
def test_heartbeat_only_silent(firmware_sim: SimProcess, bus_spec: BusSpec,
                               sync_period: float, node_id: int) -> None:
    heartbeat = 0x700 + node_id
    with Master(bus_spec, sync_period) as m:
        m.nmt(NMT_START)
        m.network[node_id].sdo[FI][2].raw = 1
        mark = m.recorder.mark()
        cycles = m.run(20)
        time.sleep(0.15)  # 15 heartbeat periods
        assert not m.recorder.frames(heartbeat, mark)
        assert m.recorder.frames(0x700 + (3 - node_id), mark)  # the other node's go on
        assert all(len(c.frames) == 3 for c in cycles)  # PDOs go on
        assert m.network[node_id].sdo[0x1000].raw  # SDO too
        m.network[node_id].sdo[FI][2].raw = 0
        assert m.wait_frame(heartbeat, 1.0, since=m.recorder.mark()) is not None


def test_drop_n_tpdos(firmware_sim: SimProcess, bus_spec: BusSpec, sync_period: float) -> None:
    with Master(bus_spec, sync_period) as m:
        m.nmt(NMT_START)
        m.run(3)
        m.drive.sdo[FI][3].raw = 5
        cycles = m.run(12, wait_s=0.3)
        missing = [DRIVE_TPDO1 not in c.frames for c in cycles]
        assert missing == [True] * 5 + [False] * 7
        assert all(DRIVE_TPDO2 not in c.frames for c in cycles[:5])
        assert all(SENSOR_TPDO1 in c.frames for c in cycles)
        assert m.drive.sdo[FI][3].raw == 0


def test_drop_every_kth_tpdo(firmware_sim: SimProcess, bus_spec: BusSpec,
                             sync_period: float) -> None:
    """An intermittent connector: every other SYNC without the node's TPDOs, for ever."""
    with Master(bus_spec, sync_period) as m:
        m.nmt(NMT_START)
        m.run(3)
        m.sensor.sdo[FI][11].raw = 2
        cycles = m.run(12, wait_s=0.3)
        missing = [SENSOR_TPDO1 not in c.frames for c in cycles]
        assert sum(missing) == 6 and all(a != b for a, b in itertools.pairwise(missing))
        assert all(DRIVE_TPDO1 in c.frames for c in cycles)
        assert m.sensor.sdo[FI][11].raw == 2  # it stays
        m.sensor.sdo[FI][11].raw = 0
        assert all(SENSOR_TPDO1 in c.frames for c in m.run(4))


def test_delay_tpdos(firmware_sim: SimProcess, bus_spec: BusSpec, sync_period: float) -> None:
    delay_s = 0.030
    with Master(bus_spec, sync_period) as m:
        m.nmt(NMT_START)
        m.sensor.sdo[FI][4].raw = round(delay_s * 1e6)
        cycle = m.cycle(wait_s=1.0)
        assert set(cycle.frames) == {DRIVE_TPDO1, DRIVE_TPDO2, SENSOR_TPDO1}
        assert cycle.frames[SENSOR_TPDO1].time_s - cycle.sync_time_s >= delay_s
        m.sensor.sdo[FI][4].raw = 0
        assert SENSOR_TPDO1 in m.cycle().frames


def test_malformed_tpdos(firmware_sim: SimProcess, bus_spec: BusSpec,
                         sync_period: float) -> None:
    with Master(bus_spec, sync_period) as m:
        m.nmt(NMT_START)
        m.drive.sdo[FI][5].raw = 3
        m.sensor.sdo[FI][5].raw = 1
        cycles = m.run(5)
        assert [len(c.frames[DRIVE_TPDO1].data) for c in cycles] == [7, 7, 7, 8, 8]
        assert [len(c.frames[DRIVE_TPDO2].data) for c in cycles] == [4] * 5  # TPDO1 only
        assert [len(c.frames[SENSOR_TPDO1].data) for c in cycles] == [3, 4, 4, 4, 4]


def test_over_current(firmware_sim: SimProcess, bus_spec: BusSpec, sync_period: float) -> None:
    with Master(bus_spec, sync_period) as m:
        m.enable(200)
        mark = m.recorder.mark()
        m.drive.sdo[FI][6].raw = 1
        assert emcy_after(m, DRIVE_EMCY, mark) == (0x2310, 0x03)
        cycle = m.run(2, rpdo1(0x0F, 200))[-1]
        assert cycle.u16(DRIVE_TPDO1) & 0x4F == 0x08 and cycle.i16(DRIVE_TPDO1, 6) == 0
        assert m.drive.sdo[0x603F].raw == 0x2310
        assert m.drive.sdo[0x1001].raw == 0x03
        mark = m.recorder.mark()
        m.run(3, rpdo1(0x80))  # fault reset
        assert emcy_after(m, DRIVE_EMCY, mark) == (0x0000, 0x00)
        assert m.cycle(rpdo1(0x00)).u16(DRIVE_TPDO1) & 0x4F == 0x40
        assert m.drive.sdo[0x603F].raw == 0


def test_torque_that_lags_or_ignores_the_command(firmware_sim: SimProcess, bus_spec: BusSpec,
                                                 sync_period: float) -> None:
    with Master(bus_spec, sync_period) as m:
        m.enable()
        m.drive.sdo[FI][13].raw = 4  # a lag of 4 SYNCs: a quarter of the way each SYNC
        torques = [c.i16(DRIVE_TPDO1, 6) for c in m.run(6, rpdo1(0x0F, 400))]
        assert torques[1] < torques[2] < torques[-1] < 400, torques
        m.drive.sdo[FI][13].raw = 0
        assert m.run(3, rpdo1(0x0F, 400))[-1].i16(DRIVE_TPDO1, 6) == 400
        m.drive.sdo[FI][14].raw = 1  # ignored: the torque stays where it was
        assert {c.i16(DRIVE_TPDO1, 6) for c in m.run(4, rpdo1(0x0F, -300))} == {400}
        m.drive.sdo[FI][14].raw = 0
        assert m.run(3, rpdo1(0x0F, -300))[-1].i16(DRIVE_TPDO1, 6) == -300
        m.run(2, rpdo1(0x00))


def test_under_voltage_persists_until_the_supply_is_back(
    firmware_sim: SimProcess, bus_spec: BusSpec, sync_period: float
) -> None:
    with Master(bus_spec, sync_period) as m:
        m.enable()
        mark = m.recorder.mark()
        m.drive.sdo[FI][7].raw = 1
        assert emcy_after(m, DRIVE_EMCY, mark) == (0x3220, 0x05)
        cycle = m.run(2, rpdo1(0x00))[-1]
        assert cycle.u16(DRIVE_TPDO1) & 0x4F == 0x08
        assert not cycle.u16(DRIVE_TPDO1) & 0x10  # voltage enabled: no
        for cw in (0x80, 0x00):  # a fault reset edge while the supply is low
            m.run(2, rpdo1(cw))
        assert m.cycle(rpdo1(0x00)).u16(DRIVE_TPDO1) & 0x4F == 0x08
        m.drive.sdo[FI][7].raw = 0
        m.run(3, rpdo1(0x80))
        cycle = m.run(2, rpdo1(0x00))[-1]
        assert cycle.u16(DRIVE_TPDO1) & 0x4F == 0x40 and cycle.u16(DRIVE_TPDO1) & 0x10


def test_sensor_stuck_and_jump(firmware_sim: SimProcess, bus_spec: BusSpec,
                               sync_period: float) -> None:
    with Master(bus_spec, sync_period) as m:
        m.enable()
        torque = m.drive.sdo[0x6072].raw // 4
        m.run(m.cycles_for(0.1), rpdo1(0x0F, torque))
        m.sensor.sdo[FI][9].raw = 1
        cycles = m.run(m.cycles_for(0.1), rpdo1(0x0F, torque))  # moving, far from the stop
        assert len({c.u32(SENSOR_TPDO1) for c in cycles}) == 1  # frozen
        assert cycles[-1].i32(DRIVE_TPDO1, 2) - cycles[0].i32(DRIVE_TPDO1, 2) > 1000  # moving
        m.sensor.sdo[FI][9].raw = 0
        m.run(m.cycles_for(0.02), rpdo1(0x00))  # disabled: the leg falls back
        m.sensor.sdo[FI][10].raw = 10.0
        cycle = m.cycle(rpdo1(0x00))
        encoder_deg = math.degrees(cycle.i32(DRIVE_TPDO1, 2) / COUNTS_PER_RAD)
        assert sensor_deg(cycle.u32(SENSOR_TPDO1)) - encoder_deg == pytest.approx(10.0, abs=0.3)
        m.sensor.sdo[FI][12].raw = 2  # the jump at every other SYNC only
        jumps = []
        for c in m.run(8, rpdo1(0x00)):
            encoder_deg = math.degrees(c.i32(DRIVE_TPDO1, 2) / COUNTS_PER_RAD)
            jumps.append(sensor_deg(c.u32(SENSOR_TPDO1)) - encoder_deg > 5.0)
        assert sum(jumps) == 4 and all(a != b for a, b in itertools.pairwise(jumps))
        m.sensor.sdo[FI][12].raw = 0
        m.sensor.sdo[FI][10].raw = 0.0


def test_disturbance_drives_the_leg_past_the_limits(firmware_sim: SimProcess,
                                                    bus_spec: BusSpec,
                                                    sync_period: float) -> None:
    with Master(bus_spec, sync_period) as m:
        m.nmt(NMT_START)
        m.drive.sdo[FI][8].raw = 20.0  # N·m, drive disabled: only the push moves the leg
        angles = []
        for _ in range(3000):
            cycle = m.cycle()
            angles.append(sensor_deg(cycle.u32(SENSOR_TPDO1)))
            if angles[-1] > CFG.limits.angle_max_deg:
                break
        assert angles[-1] > CFG.limits.angle_max_deg, angles[-10:]
        assert m.cycle().i16(DRIVE_TPDO1, 6) == 0  # the drive did nothing
        m.drive.sdo[FI][8].raw = -20.0
        for _ in range(1000):
            if sensor_deg(m.cycle().u32(SENSOR_TPDO1)) < 10.0:
                break
        else:
            raise AssertionError("the leg did not come back under a -20 N·m push")
        m.drive.sdo[FI][8].raw = 0.0


def test_injection_with_a_delay_from_the_command_line(start_firmware_sim: StartSim,
                                                      bus_spec: BusSpec,
                                                      sync_period: float) -> None:
    sim = start_firmware_sim("--inject", "drive.heartbeat_silent@0.5")
    with Master(bus_spec, sync_period) as m:
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            mark = m.recorder.mark()
            time.sleep(0.2)
            if not m.recorder.frames(DRIVE_HEARTBEAT, mark):
                break
        else:
            raise AssertionError(f"heartbeats never stopped:\n{sim.log()}")
        assert m.recorder.frames(SENSOR_HEARTBEAT, mark)
        assert m.drive.sdo[FI][2].raw == 1


def test_over_current_at_start_up(start_firmware_sim: StartSim, bus_spec: BusSpec,
                                  sync_period: float) -> None:
    start_firmware_sim("--inject", "drive.over_current")
    with Master(bus_spec, sync_period) as m:
        assert m.drive.sdo[0x6041].raw & 0x4F == 0x08
        assert m.drive.sdo[0x603F].raw == 0x2310
        assert m.drive.sdo[0x1003][1].raw == 0x2310


def test_rpdo_of_the_wrong_length_gives_emcy_8210(firmware_sim: SimProcess, bus_spec: BusSpec,
                                                  sync_period: float) -> None:
    with Master(bus_spec, sync_period) as m:
        m.nmt(NMT_START)
        mark = m.recorder.mark()
        m.cycle(b"\x0f\x00\x10")  # 3 bytes where 4 are mapped
        m.cycle()
        code, register = emcy_after(m, DRIVE_EMCY, mark)
        assert code == 0x8210 and register & 0x10
