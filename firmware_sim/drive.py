"""Node 1's application: the EPOS4 axis in cyclic synchronous torque mode.

The drive turns its CiA 402 state and the objects written by the master into a motor
torque for the leg, and reports the leg back in its own units (``units.py``):

* OPERATION ENABLED: the target torque 0x6071, limited to ±0x6072 (statusword bit 11 while
  limited); zero while SYNC is lost (no SYNC for ``simulator.sync_lost_periods``).
* QUICK STOP ACTIVE / FAULT REACTION ACTIVE: braking to standstill with the deceleration
  0x605A / 0x605E ask for (0x6084 slow-down ramp, 0x6085 quick-stop ramp, or the torque
  limit), then the state machine moves on; fault reaction 0 (the default here) switches
  the power stage off at once.
* any other state: no torque.

Faults (0x603F, EMCY, CiA 402 / maxon error codes): over-current 0x2310, supply
under-voltage 0x3220 (persists while the supply is low), lost master heartbeat 0x8130 (as
0x6007 says, default: fault). The position counter is an incremental encoder: zero where the
joint is when the drive starts or is reset (NMT reset node), as on the hardware.

Everything the drive does runs in the compiled cycle (the jitted functions below, on the
arrays of ``layout.py``); the Python side only refuses what the device refuses by SDO.
"""

from __future__ import annotations

import math

from firmware_sim import cia402
from firmware_sim.emcy import ERROR_REGISTER_COMMUNICATION, ERROR_REGISTER_GENERIC, emcy
from firmware_sim.frames import STATE_OPERATIONAL, STATE_PRE_OPERATIONAL, heartbeat_consumer_entry
from firmware_sim.layout import (
    DRIVE,
    O_ABORT_CONNECTION,
    O_CONTROLWORD,
    O_CONTROLWORD_IGNORED,
    O_DISTURBANCE_NM,
    O_ERROR_CODE,
    O_FAULT_REACTION_OPTION,
    O_MAX_TORQUE,
    O_MODE,
    O_MODE_DISPLAY,
    O_OVER_CURRENT,
    O_POSITION,
    O_PROFILE_DECELERATION,
    O_QUICK_STOP_DECELERATION,
    O_QUICK_STOP_OPTION,
    O_RATED_TORQUE,
    O_STATUSWORD,
    O_TARGET_TORQUE,
    O_TORQUE,
    O_TORQUE_IGNORED,
    O_TORQUE_LAG_SYNCS,
    O_UNDER_VOLTAGE,
    O_VELOCITY,
    SimArrays,
    cyclic,
)
from firmware_sim.objects import ABORT_VALUE_RANGE, Key, ObjectStore, SdoAbort, Value
from firmware_sim.units import (
    I32_MAX,
    clamp,
    joint_angle_to_counts,
    joint_torque_nm,
    joint_velocity_to_motor_rpm,
    motor_rpm_to_joint_velocity_rad_s,
    wrap_i32,
)
from kneectl.config import Config
from kneectl.plant import K_INERTIA

__all__ = [
    "EMCY_HEARTBEAT",
    "EMCY_OVER_CURRENT",
    "EMCY_UNDER_VOLTAGE",
    "MODE_CST",
    "Drive",
    "drive_boot_values",
]

MODE_CST = 10

EMCY_OVER_CURRENT = 0x2310  # CiA 402 / maxon: over-current error
EMCY_UNDER_VOLTAGE = 0x3220  # maxon: under-voltage error (DC link)
EMCY_HEARTBEAT = 0x8130  # CiA 301: life guard or heartbeat error
EMCY_NO_ERROR = 0x0000

REGISTER_GENERIC = ERROR_REGISTER_GENERIC
REGISTER_CURRENT = 0x02
REGISTER_VOLTAGE = 0x04

STANDSTILL_JOINT_RAD_S = math.radians(2.0)  # below this the braking states count as stopped
BRAKE_TIME_CONSTANT_S = 0.02  # the braking loop: τ = -J v / T, limited by the deceleration

ABORT_CONNECTION_NONE = 0
ABORT_CONNECTION_FAULT = 1
ABORT_CONNECTION_DISABLE_VOLTAGE = 2
ABORT_CONNECTION_QUICK_STOP = 3


def drive_boot_values(cfg: Config) -> dict[Key, Value]:
    """What the commissioned drive holds at power-on (its non-volatile parameters)."""
    timeout_ms = cfg.simulator.master_heartbeat_timeout_ms
    consumer = heartbeat_consumer_entry(cfg.bus.master_node_id, timeout_ms) if timeout_ms else 0
    return {
        (0x1016, 1): consumer,
        (0x1017, 0): cfg.bus.heartbeat_period_ms,
        (0x6072, 0): cfg.drive.max_torque_permille,
        (0x6076, 0): round(cfg.drive.motor_rated_torque_nm * 1e6),  # µN·m
    }


class Drive:
    """The drive's rules on SDO writes (what the compiled cycle does is below)."""

    def __init__(self, cfg: Config, store: ObjectStore, arrays: SimArrays) -> None:
        d = arrays.drive[0]
        d["gear_ratio"] = cfg.drive.gear_ratio
        d["gear_efficiency"] = cfg.drive.gear_efficiency
        d["counts_per_turn"] = cfg.drive.encoder_counts_per_turn
        d["master_node_id"] = cfg.bus.master_node_id
        arrays.obj_min[DRIVE, O_MODE] = arrays.obj_max[DRIVE, O_MODE] = MODE_CST  # RPDO writes
        store.on_write(0x6060, self._on_mode)

    def _on_mode(self, key: Key, value: Value) -> None:
        if value != MODE_CST:
            raise SdoAbort(ABORT_VALUE_RANGE, f"mode {value!r} not supported (only 10, CST)")


# --- the compiled drive --------------------------------------------------------------------


@cyclic
def fault(
    a: SimArrays, error_code: int, error_register: int, now_ns: int
) -> None:  # pragma: no cover - jitted
    if cia402.fault(a.machine, error_code):
        emcy(a, DRIVE, error_code, error_register, now_ns)


@cyclic
def on_write(a: SimArrays, slot: int, value: float, now_ns: int) -> None:  # pragma: no cover
    """What a written object does (by SDO or RPDO; the value is stored already)."""
    d = a.drive[0]
    if slot == O_CONTROLWORD:
        if a.obj[DRIVE, O_CONTROLWORD_IGNORED]:
            return  # injected: a drive that does not obey
        before = a.machine[0].state
        cia402.controlword(
            a.machine, int(value), int(a.obj[DRIVE, O_QUICK_STOP_OPTION]), d.under_voltage != 0
        )
        if before == cia402.FAULT and a.machine[0].state != cia402.FAULT:
            emcy(a, DRIVE, EMCY_NO_ERROR, 0, now_ns)  # fault reset: error cleared
    elif slot == O_OVER_CURRENT:
        if value:
            fault(a, EMCY_OVER_CURRENT, REGISTER_GENERIC | REGISTER_CURRENT, now_ns)
    elif slot == O_UNDER_VOLTAGE:
        if value:
            d.under_voltage = 1
            fault(a, EMCY_UNDER_VOLTAGE, REGISTER_GENERIC | REGISTER_VOLTAGE, now_ns)
        else:
            d.under_voltage = 0
    elif slot == O_DISTURBANCE_NM:
        a.leg[0].disturbance_nm = value


@cyclic
def reset_application(a: SimArrays) -> None:  # pragma: no cover - jitted
    d = a.drive[0]
    cia402.power_up(a.machine)
    d.encoder_zero_rad = a.leg_state[0]
    d.torque_permille = 0
    d.internal_limit = 0
    a.leg[0].motor_torque_nm = 0.0


@cyclic
def heartbeat_lost(a: SimArrays, node_id: int, now_ns: int) -> None:  # pragma: no cover
    register = REGISTER_GENERIC | ERROR_REGISTER_COMMUNICATION
    if node_id != a.drive[0].master_node_id:
        emcy(a, DRIVE, EMCY_HEARTBEAT, register, now_ns)
        return
    option = int(a.obj[DRIVE, O_ABORT_CONNECTION])
    if option == ABORT_CONNECTION_FAULT:
        fault(a, EMCY_HEARTBEAT, register, now_ns)
        control(a, now_ns)  # the torque goes now, not at the next tick
        return
    emcy(a, DRIVE, EMCY_HEARTBEAT, register, now_ns)
    if option == ABORT_CONNECTION_DISABLE_VOLTAGE:
        cia402.disable_voltage(a.machine)
    elif option == ABORT_CONNECTION_QUICK_STOP:
        cia402.quick_stop(a.machine, int(a.obj[DRIVE, O_QUICK_STOP_OPTION]))
    control(a, now_ns)


@cyclic
def nmt_changed(a: SimArrays, old: int, new: int, now_ns: int) -> None:  # pragma: no cover
    if old == STATE_OPERATIONAL and cia402.output(a.machine) == cia402.OUT_COMMAND:
        # RPDOs stop being processed: do not hold the last torque; stop as commanded
        cia402.quick_stop(a.machine, int(a.obj[DRIVE, O_QUICK_STOP_OPTION]))
    if new == STATE_PRE_OPERATIONAL and a.drive[0].under_voltage:
        fault(a, EMCY_UNDER_VOLTAGE, REGISTER_GENERIC | REGISTER_VOLTAGE, now_ns)


@cyclic
def set_sync_lost(a: SimArrays, lost: bool) -> None:  # pragma: no cover - jitted
    d = a.drive[0]
    if lost and not d.sync_lost:
        a.obj[DRIVE, O_TARGET_TORQUE] = 0.0  # the master is gone: its last command too
    d.sync_lost = 1 if lost else 0


@cyclic
def _joint_nm_per_permille(a: SimArrays) -> float:  # pragma: no cover - jitted
    d = a.drive[0]
    rated = a.obj[DRIVE, O_RATED_TORQUE]
    return float(joint_torque_nm(1.0, rated, d.gear_ratio, d.gear_efficiency))


@cyclic
def _braking_permille(
    a: SimArrays, velocity_rad_s: float, limit: int, decel_slot: int
) -> int:  # pragma: no cover - jitted
    """τ = -J v / T, limited by J × deceleration (or by 0x6072 for the current limit:
    ``decel_slot`` -1)."""
    per_permille_nm = _joint_nm_per_permille(a)
    inertia = a.plant[K_INERTIA]
    torque_nm = -inertia * velocity_rad_s / BRAKE_TIME_CONSTANT_S
    if decel_slot >= 0:
        decel = motor_rpm_to_joint_velocity_rad_s(a.obj[DRIVE, decel_slot], a.drive[0].gear_ratio)
        cap_nm = inertia * decel
        torque_nm = max(-cap_nm, min(cap_nm, torque_nm))
    permille = round(torque_nm / per_permille_nm) if per_permille_nm > 0 else 0
    bound = min(limit, I32_MAX)
    return int(clamp(permille, -bound, bound))


@cyclic
def control(a: SimArrays, now_ns: int) -> None:  # pragma: no cover - jitted
    """The state machine's automatic transitions and the motor torque; at every SYNC (after
    the RPDOs took effect) and on the idle tick."""
    d = a.drive[0]
    obj = a.obj
    velocity = a.leg_state[1]
    cia402.tick(
        a.machine,
        abs(velocity) < STANDSTILL_JOINT_RAD_S,
        int(obj[DRIVE, O_QUICK_STOP_OPTION]),
        int(obj[DRIVE, O_FAULT_REACTION_OPTION]),
    )
    out = cia402.output(a.machine)
    limit = int(obj[DRIVE, O_MAX_TORQUE])
    permille = 0
    limited = False
    if out == cia402.OUT_COMMAND:
        target = 0 if d.sync_lost else int(obj[DRIVE, O_TARGET_TORQUE])
        if obj[DRIVE, O_TORQUE_IGNORED]:  # injected: a drive that does not do as it is told
            target = d.torque_permille
        permille = int(clamp(target, -limit, limit))
        limited = permille != target
        lag = int(obj[DRIVE, O_TORQUE_LAG_SYNCS])
        if lag > 0:  # injected: a first-order lag of lag SYNCs (or idle ticks)
            permille = d.torque_permille + int((permille - d.torque_permille) / lag)
    elif out == cia402.OUT_QUICK_STOP:
        option = int(obj[DRIVE, O_QUICK_STOP_OPTION])
        decel = (
            O_PROFILE_DECELERATION
            if option == 1 or option == 5
            else O_QUICK_STOP_DECELERATION
            if option == 2 or option == 6
            else -1
        )
        permille = _braking_permille(a, velocity, limit, decel)
    elif out == cia402.OUT_FAULT_REACTION:
        option = int(obj[DRIVE, O_FAULT_REACTION_OPTION])
        if option:
            decel = O_PROFILE_DECELERATION if option == 1 else O_QUICK_STOP_DECELERATION
            permille = _braking_permille(a, velocity, limit, decel)
    d.torque_permille = permille
    d.internal_limit = 1 if limited else 0
    a.leg[0].motor_torque_nm = joint_torque_nm(
        float(permille), a.obj[DRIVE, O_RATED_TORQUE], d.gear_ratio, d.gear_efficiency
    )


@cyclic
def refresh(a: SimArrays) -> None:  # pragma: no cover - jitted
    """The live objects from the drive's state and the leg's."""
    d = a.drive[0]
    obj = a.obj
    obj[DRIVE, O_STATUSWORD] = cia402.statusword(
        a.machine, d.under_voltage == 0, d.internal_limit != 0
    )
    obj[DRIVE, O_MODE_DISPLAY] = obj[DRIVE, O_MODE]
    angle = a.leg_state[0] - d.encoder_zero_rad
    obj[DRIVE, O_POSITION] = wrap_i32(joint_angle_to_counts(angle, d.counts_per_turn, d.gear_ratio))
    obj[DRIVE, O_VELOCITY] = joint_velocity_to_motor_rpm(a.leg_state[1], d.gear_ratio)
    obj[DRIVE, O_TORQUE] = d.torque_permille
    obj[DRIVE, O_ERROR_CODE] = a.machine[0].error_code

