"""An independent master (the ``canopen`` package: RemoteNode, BaseNode402, its PDO and SYNC
machinery) drives the simulator as it would drive an EPOS4: identity, segmented SDO,
remapping, the CiA 402 walk, CST, and 1000 SYNC cycles whose motion is checked against the
model."""

from __future__ import annotations

import math
from pathlib import Path

import canopen
import numpy as np
import pytest

from firmware_sim.bus import BusSpec
from kneectl.config import default_config_path, edited_yaml, load_config
from kneectl.plant import advance, plant_vector
from tests.busutil import SimProcess, StartSim
from tests.firmware_sim.master import DRIVE_TPDO1, SENSOR_TPDO1, Master, co, rpdo1

TPDO3 = 0x381


def test_identity_and_segmented_device_name(
    firmware_sim: SimProcess, bus_spec: BusSpec, sync_period: float
) -> None:
    with Master(bus_spec, sync_period) as m:
        assert m.drive.sdo[0x1000].raw == 0x00020192
        assert m.drive.sdo[0x1018][1].raw == 0x000000FB
        assert m.drive.sdo[0x1018][0].raw == 4
        assert m.sensor.sdo[0x1000].raw & 0xFFFF == 406  # CiA 406 profile
        mark = m.recorder.mark()
        name = m.drive.sdo[0x1008].raw
        assert "EPOS4" in name and len(name) > 4
        initiate = m.recorder.wait_for(lambda f: f.cob_id == 0x581, 1.0, mark)
        assert initiate is not None
        assert initiate.data[0] == 0x41  # initiate upload response: segmented, size given
        assert int.from_bytes(initiate.data[4:8], "little") == len(name)
        segments = m.recorder.frames(0x581, mark)[1:]
        assert len(segments) == math.ceil(len(name) / 7)
        assert segments[-1].data[0] & 0x01  # last segment flagged


def _remap(m: Master) -> None:
    """The master's start-up mapping (BRIEF section 3) plus TPDO3 = mode display, error code."""
    drive = m.drive
    drive.rpdo.read()
    drive.tpdo.read()
    rx1 = drive.rpdo[1]
    rx1.clear()
    rx1.add_variable(0x6040)
    rx1.add_variable(0x6071)
    rx1.trans_type = 1
    rx1.enabled = True
    tx1 = drive.tpdo[1]
    tx1.clear()
    tx1.add_variable(0x6041)
    tx1.add_variable(0x6064)
    tx1.add_variable(0x6077)
    tx1.trans_type = 1
    tx1.enabled = True
    tx2 = drive.tpdo[2]
    tx2.clear()
    tx2.add_variable(0x606C)
    tx2.trans_type = 1
    tx2.enabled = True
    tx3 = drive.tpdo[3]
    tx3.clear()
    tx3.add_variable(0x6061)
    tx3.add_variable(0x603F)
    tx3.cob_id = TPDO3
    tx3.trans_type = 1
    tx3.enabled = True
    drive.rpdo.save()
    drive.tpdo.save()


# The drive's SYNC-loss watch (no SYNC for simulator.sync_lost_periods expected periods:
# torque 0; tests/firmware_sim/test_leg_bus.py trips it) is widened for the motion check
# only: this test's master is a Python loop at normal priority, whose SYNCs came up to 12
# periods late at load 6 here, and the drive then rightly took the torque off for part of
# the cycles (seen as a fitted θ̈ 30-45 % low, the reported torque alternating 0 / 795 ‰).
SYNC_LOST_PERIODS = 1000
# canopen's own SYNC and periodic RPDO for the 402 walk at 10 ms, not the bus tests' period:
# its notifier decodes every TPDO in Python, and in CI's UML stage at 1 ms it fell behind the
# four TPDOs of each SYNC (op_mode's 0.2 s wait for TPDO3 timed out, or an SDO answer was lost:
# 3 of 3 runs on 2026-12-23). The walk's subject is the state machine, not the rate; the
# lockstep cycles below run at the tests' period (and the walk too where that is longer).
WALK_SYNC_PERIOD_S = 0.01
EARLY_SAMPLES_MIN = 20  # cycles in the analytic start's 50 ms, for its fit


def test_remap_walk_402_and_cst_motion_matches_model(
    start_firmware_sim: StartSim, bus_spec: BusSpec, sync_period: float, tmp_path: Path
) -> None:
    config = tmp_path / "kneectl.yaml"
    config.write_text(
        edited_yaml(default_config_path(), {"simulator.sync_lost_periods": SYNC_LOST_PERIODS})
    )
    start_firmware_sim("--config", str(config))
    cfg = load_config(config)
    with Master(bus_spec, sync_period) as m:
        drive = m.drive
        drive.nmt.state = "PRE-OPERATIONAL"
        _remap(m)

        # read back as a fresh master would, from the device
        check = co.RemoteNode(1, drive.object_dictionary)
        m.network.add_node(check)
        check.tpdo.read()
        check.rpdo.read()
        assert [v.index for v in check.tpdo[1].map] == [0x6041, 0x6064, 0x6077]
        assert [v.index for v in check.tpdo[3].map] == [0x6061, 0x603F]
        assert check.tpdo[3].cob_id == TPDO3 and check.tpdo[3].enabled
        assert [v.index for v in check.rpdo[1].map] == [0x6040, 0x6071]
        assert not check.tpdo[4].enabled
        m.network.nodes.pop(1)
        m.network.add_node(drive)

        # 402 walk with canopen's own SYNC and periodic RPDO
        with m.hearing_only_answers():
            drive.setup_402_state_machine(read_pdos=False)
            drive.sdo[0x605A].raw = 6  # quick stop, then stay in QUICK STOP ACTIVE
            m.network.nmt.state = "OPERATIONAL"  # both nodes
            walk_period_s = max(WALK_SYNC_PERIOD_S, sync_period)
            m.network.sync.start(walk_period_s)
            drive.rpdo[1]["Target torque"].raw = 0
            drive.rpdo[1].start(walk_period_s)
            try:
                drive.check_statusword(timeout=2.0)  # the first TPDO1
                assert drive.state == "SWITCH ON DISABLED"
                drive.op_mode = "CYCLIC SYNCHRONOUS TORQUE"
                assert drive.op_mode == "CYCLIC SYNCHRONOUS TORQUE"
                with pytest.raises(canopen.SdoAbortedError) as refused:
                    drive.sdo[0x6060].raw = 1  # profile position: not on this drive
                assert refused.value.code == 0x06090030
                for target in ("READY TO SWITCH ON", "SWITCHED ON", "OPERATION ENABLED",
                               "QUICK STOP ACTIVE", "OPERATION ENABLED", "SWITCHED ON",
                               "READY TO SWITCH ON", "SWITCH ON DISABLED", "OPERATION ENABLED"):
                    drive.state = target
                    assert drive.state == target
            finally:
                drive.rpdo[1].stop()
                m.network.sync.stop()
        m.settle()  # the last of those SYNCs' answers (in UML they came after the next SYNC)

        # 1000 SYNC cycles in lockstep, constant torque
        torque_nm = 15.0
        permille = round(torque_nm / cfg.drive.joint_torque_per_permille_nm)
        cycles = m.run(1000, rpdo1(0x0F, permille))
        expect = (DRIVE_TPDO1, 0x281, SENSOR_TPDO1, TPDO3)
        complete = [c for c in cycles if all(cob in c.frames for cob in expect[:3])]
        assert len(complete) >= 990
        assert all(c.u16(DRIVE_TPDO1) & 0x6F == 0x27 for c in complete)
        assert cfg.simulator.sync_lost_periods == SYNC_LOST_PERIODS

        # motion against the model
        torques = np.array([c.i16(DRIVE_TPDO1, 6) for c in complete])
        first = int(np.argmax(torques != 0))
        assert first > 0 and set(torques[first:]) == {permille}  # on from onset, constant
        # The motion is judged in the phase plane, angle against velocity (0x6064 and 0x606C,
        # both the leg's state at the SYNC the drive answered), not against time: a master
        # here, a Python loop, cannot time-stamp the drive's SYNCs to better than its own
        # scheduling, and the fitted θ̈ of a time fit came out 12-45 % low under load and in
        # UML (bursts of late SYNCs handled at one leg time). TPDO k reports the torque since
        # SYNC k-1; sample first-1 is the leg at the onset.
        counts = np.array([c.i32(DRIVE_TPDO1, 2) for c in complete])
        rpm = np.array([c.i32(0x281, 0) for c in complete])
        per_rad = cfg.drive.encoder_counts_per_turn * cfg.drive.gear_ratio / (2 * math.pi)
        angle = counts / per_rad
        moved = angle - angle[first - 1]  # rad since the onset
        omega = rpm * (2 * math.pi / 60.0) / cfg.drive.gear_ratio  # joint rad/s
        joint_nm = permille * cfg.drive.joint_torque_per_permille_nm
        assert abs(omega[first - 1]) < 0.01  # at rest at the onset
        after = np.arange(len(complete)) >= first

        # (1) the analytic start: ω² = 2 θ̈(0) Δθ, θ̈(0) = (τ - F_c) / J of the link and the
        # reflected rotor, while gravity and viscous friction are still < 2 % of it (the
        # first 50 ms after 10: Δθ between ½ θ̈ (10 ms)² and ½ θ̈ (60 ms)²)
        link = cfg.plant
        inertia = (link.link_mass_kg * link.link_com_distance_m**2 + link.link_inertia_kgm2
                   + cfg.drive.motor_rotor_inertia_kgm2 * cfg.drive.gear_ratio**2)
        expected0 = (joint_nm - link.coulomb_friction_nm) / inertia
        early = after & (moved > 0.5 * expected0 * 0.010**2) & (moved < 0.5 * expected0 * 0.060**2)
        # Judged where the master sampled those 50 ms densely (natively at 1 ms: ~40 cycles);
        # a master slower than a cycle per 2.5 ms (in UML at load 3: 0-7 cycles, the fit of
        # a few integer-rpm samples 5 % off) leaves the motion to (2), which says so.
        master_cycle_s = (complete[-1].sync_time_s - complete[0].sync_time_s) / (len(complete) - 1)
        if early.sum() >= EARLY_SAMPLES_MIN:
            measured0 = np.polyfit(moved[early], omega[early] ** 2 / 2, 1)[0]
            assert measured0 == pytest.approx(expected0, rel=0.05)
        else:
            print(f"the analytic start not judged: {early.sum()} cycles in its 50 ms "
                  f"(the master took {master_cycle_s * 1e3:.1f} ms a cycle)")

        # (2) the model over 200 ms (or 10 periods): kneectl.plant from rest at the onset, its
        # phase trajectory against the drive's, sample by sample (gravity, friction and the
        # passive knee now count)
        horizon = max(0.210, 10 * sync_period)
        pp = plant_vector(cfg, "none", drive_train=True)
        state = np.array([float(angle[first - 1]), 0.0])
        step_s = 1e-4
        model_moved = [0.0]
        model_omega = [0.0]
        for _ in range(round(1.5 * horizon / step_s)):
            advance(pp, state, joint_nm, step_s, 1)
            model_moved.append(float(state[0] - angle[first - 1]))
            model_omega.append(float(state[1]))
        assert np.all(np.diff(model_moved) > 0)  # moving one way: ω a function of Δθ
        reach = 0.5 * expected0 * 0.010**2
        model_t = np.arange(len(model_moved)) * step_s
        window = after & (moved > reach) & (moved < np.interp(horizon, model_t, model_moved))
        predicted = np.interp(moved[window], model_moved, model_omega)
        assert window.sum() >= 10
        assert omega[window] == pytest.approx(predicted, rel=0.05)

        # the sensor saw the same motion (single-turn, 0x6001 units per turn)
        last = complete[-1]
        sensor_rad = last.u32(SENSOR_TPDO1) / cfg.sensor.resolution_counts_per_turn * 2 * math.pi
        assert sensor_rad == pytest.approx(angle[-1], abs=math.radians(0.05))

        # and back to SWITCH ON DISABLED
        for _ in range(5):
            back = m.cycle(rpdo1(0x00))
        assert back.u16(DRIVE_TPDO1) & 0x4F == 0x40
        assert back.i16(DRIVE_TPDO1, 6) == 0
