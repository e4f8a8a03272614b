"""The drive's torque path, the sensor's reading and the leg's physics, seen on the bus."""

from __future__ import annotations

import itertools
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from firmware_sim.bus import BusSpec
from kneectl.config import Config, load_config, parse_config
from kneectl.plant import advance, plant_vector
from tests.busutil import REPO_ROOT, StartSim
from tests.firmware_sim.master import (
    DRIVE_TPDO1,
    DRIVE_TPDO2,
    NMT_START,
    SENSOR_TPDO1,
    Cycle,
    Master,
    rpdo1,
)


def config_file(tmp_path: Path, **sections: dict[str, Any]) -> tuple[Path, Config]:
    data = yaml.safe_load((REPO_ROOT / "etc" / "kneectl.yaml").read_text())
    for section, changes in sections.items():
        data[section].update(changes)
    text = yaml.safe_dump(data)
    path = tmp_path / "kneectl.yaml"
    path.write_text(text)
    return path, parse_config(text)


def sensor_deg(cycle: Cycle, units: int) -> float:
    deg = cycle.u32(SENSOR_TPDO1) / units * 360.0
    return deg - 360.0 if deg > 180.0 else deg


def test_without_sync_the_leg_falls(tmp_path: Path, start_firmware_sim: StartSim,
                                    bus_spec: BusSpec, sync_period: float) -> None:
    path, cfg = config_file(tmp_path, simulator={"initial_angle_deg": 40.0})
    start_firmware_sim("--config", str(path))
    units = cfg.sensor.resolution_counts_per_turn
    with Master(bus_spec, sync_period) as m:
        # held at 40° by the drive (gravity compensation), with SYNC
        pp = plant_vector(cfg, "none", drive_train=True)
        hold = round(pp[1] * math.sin(math.radians(40.0)) / cfg.drive.joint_torque_per_permille_nm)
        m.enable(hold)
        cycles = m.run(100, rpdo1(0x0F, hold))
        assert sensor_deg(cycles[-1], units) > 25.0
        # SYNC stops: after sync_lost_periods the drive's torque goes, the leg falls
        time.sleep(3.0)
        assert m.drive.sdo[0x6077].raw == 0
        assert m.drive.sdo[0x6041].raw & 0x6F == 0x27  # still enabled: it is not a fault
        angle = m.sensor.sdo[0x6004].raw / units * 360.0
        assert angle < 10.0 or angle > 350.0


def test_the_leg_falls_without_any_master(tmp_path: Path, start_firmware_sim: StartSim,
                                          bus_spec: BusSpec, sync_period: float) -> None:
    path, cfg = config_file(tmp_path, simulator={"initial_angle_deg": 60.0})
    start_firmware_sim("--config", str(path))
    with Master(bus_spec, sync_period) as m:
        readings = []
        for _ in range(10):
            readings.append(m.sensor.sdo[0x6004].raw / cfg.sensor.resolution_counts_per_turn)
            time.sleep(0.1)
        assert readings[0] * 360 < 60.0
        assert all(b < a for a, b in itertools.pairwise(readings[:5]))


def test_torque_limit_and_quick_stop(firmware_sim: object, bus_spec: BusSpec,
                                     sync_period: float) -> None:
    # Few cycles at each step: the leg moves on the simulator's clock, and a master slower
    # than the period (3 ms a cycle in CI's UML stage at 1 ms) stretches every cycle count;
    # 60 ms + 100 ms of cycles at 60 N·m then ran the leg into its upper stop and back.
    with Master(bus_spec, sync_period) as m:
        limit = m.drive.sdo[0x6072].raw
        m.enable()
        cycles = m.run(10, rpdo1(0x0F, limit + 1000))
        assert cycles[-1].i16(DRIVE_TPDO1, 6) == limit
        assert cycles[-1].u16(DRIVE_TPDO1) & (1 << 11)  # internal limit active
        m.drive.sdo[0x6072].raw = 500  # the limit takes effect at once
        assert m.run(3, rpdo1(0x0F, limit + 1000))[-1].i16(DRIVE_TPDO1, 6) == 500
        moving = m.run(10, rpdo1(0x0F, 500))
        assert moving[-1].i32(DRIVE_TPDO2, 0) > 0
        # quick stop (0x605A = 2): brake against the motion, then SWITCH ON DISABLED
        states = []
        torques = []
        for _ in range(400):
            c = m.cycle(rpdo1(0x02))
            states.append(c.u16(DRIVE_TPDO1) & 0x6F)
            torques.append(c.i16(DRIVE_TPDO1, 6))
            if states[-1] & 0x4F == 0x40:
                break
        assert 0x07 in states  # QUICK STOP ACTIVE on the way
        assert states[-1] & 0x4F == 0x40
        braking = [t for s, t in zip(states, torques, strict=True) if s == 0x07]
        assert braking and min(braking) < 0  # against the (positive) motion
        # stopped when it let go (the cycle that reports SWITCH ON DISABLED; after it the leg
        # falls freely, by as much as the next cycle is late)
        assert abs(c.i32(DRIVE_TPDO2, 0)) < 100  # rpm


def test_sensor_offset_resolution_quantisation(tmp_path: Path, start_firmware_sim: StartSim,
                                               bus_spec: BusSpec, sync_period: float) -> None:
    path, _ = config_file(tmp_path, sensor={"resolution_counts_per_turn": 3600,
                                            "mounting_offset_deg": -20.05})
    start_firmware_sim("--config", str(path))
    with Master(bus_spec, sync_period) as m:
        m.nmt(NMT_START)
        assert m.sensor.sdo[0x6001].raw == 3600
        values = {c.u32(SENSOR_TPDO1) for c in m.run(20)}
        assert values == {3399}  # the leg hangs at 0°: floor((360 - 20.05) * 10), wrapped
        m.sensor.sdo[0x6003].raw = 100  # preset: the current position reads 100
        assert m.run(2)[-1].u32(SENSOR_TPDO1) == 100
        m.sensor.sdo[0x6000].raw = 1  # code sequence reversed
        assert m.run(2)[-1].u32(SENSOR_TPDO1) != 100


def test_sensor_noise(tmp_path: Path, start_firmware_sim: StartSim, bus_spec: BusSpec,
                      sync_period: float) -> None:
    path, cfg = config_file(tmp_path, sensor={"noise_deg": 0.5, "mounting_offset_deg": 30.0})
    start_firmware_sim("--config", str(path), "--seed", "7")
    with Master(bus_spec, sync_period) as m:
        m.nmt(NMT_START)
        deg = np.array([sensor_deg(c, cfg.sensor.resolution_counts_per_turn)
                        for c in m.run(400)])
        assert deg.mean() == pytest.approx(30.0, abs=0.1)
        assert deg.std() == pytest.approx(0.5, rel=0.15)


def test_velocity_actual_is_the_derivative_of_position(firmware_sim: object,
                                                       bus_spec: BusSpec,
                                                       sync_period: float) -> None:
    cfg = load_config()
    with Master(bus_spec, sync_period) as m:
        m.enable()
        n = m.cycles_for(0.1)
        window = m.run(3 * n, rpdo1(0x0F, 1500))[n : 2 * n + 1]
        # The simulator samples on its own clock; the master knows only when it sent each
        # SYNC. A sample answered late was taken late, and as an end of the window it skews
        # a slope over the master's clock (6 % in 100 ms under UML, CI of 2026-12-22; 0.58-
        # 1.18 in 30 windows there). So each end is the promptest answer of its ten, and the
        # velocity is integrated between them (it need not be linear in time).
        sync_s = np.array([c.sync_time_s for c in window])
        latency_s = np.array([c.frames[DRIVE_TPDO1].time_s for c in window]) - sync_s
        a = int(np.argmin(latency_s[:10]))
        b = len(window) - 10 + int(np.argmin(latency_s[-10:]))
        turns = (window[b].i32(DRIVE_TPDO1, 2) - window[a].i32(DRIVE_TPDO1, 2)) \
            / cfg.drive.encoder_counts_per_turn
        rpm = np.array([c.i32(DRIVE_TPDO2, 0) for c in window[a : b + 1]], dtype=float)
        turns_from_velocity = np.trapezoid(rpm, sync_s[a : b + 1]) / 60.0
        # within 1 % in all 30 windows measured under UML; 3 % leaves room
        assert turns_from_velocity == pytest.approx(turns, rel=0.03)


@pytest.mark.parametrize("subject", ["A", "C"])
def test_a_wearer_moves_as_the_model_says(start_firmware_sim: StartSim, bus_spec: BusSpec,
                                          sync_period: float, subject: str) -> None:
    cfg = load_config()
    start_firmware_sim("--subject", subject)
    with Master(bus_spec, sync_period) as m:
        m.enable()
        permille = 1500
        cycles = [c for c in m.run(300, rpdo1(0x0F, permille)) if DRIVE_TPDO1 in c.frames]
        torques = np.array([c.i16(DRIVE_TPDO1, 6) for c in cycles])
        first = int(np.argmax(torques != 0))
        t = np.array([c.sync_time_s for c in cycles]) - cycles[first - 1].sync_time_s
        per_rad = cfg.drive.encoder_counts_per_turn * cfg.drive.gear_ratio / (2 * math.pi)
        angle = np.array([c.i32(DRIVE_TPDO1, 2) for c in cycles]) / per_rad
        window = (t > 0.01) & (t < max(0.21, 10 * sync_period))
        pp = plant_vector(cfg, subject, drive_train=True)
        state = np.array([angle[first - 1], 0.0])
        predicted, elapsed = [], 0.0
        for ti in t[window]:
            steps = round((ti - elapsed) / 1e-4)
            advance(pp, state, permille * cfg.drive.joint_torque_per_permille_nm, 1e-4, steps)
            elapsed += steps * 1e-4
            predicted.append(state[0])
        measured = 2 * np.polyfit(t[window], angle[window], 2)[0]
        model = 2 * np.polyfit(t[window], np.array(predicted), 2)[0]
        assert measured == pytest.approx(model, rel=0.05)
