"""Node 2's application: a CiA 406 single-turn absolute encoder on the knee axis.

Position value 0x6004 = the measured angle in 0x6001 measuring units per turn, wrapped into
one turn (single-turn), quantised (floor) — where the measured angle is

    joint angle + mounting offset (+ Gaussian noise of sensor.noise_deg) (+ injected jump),

negated when 0x6000 bit 0 (code sequence) is set, and shifted by the preset 0x6003 (writing
P makes the current position read P). Injected "stuck" freezes the value.

The reading is made in the compiled cycle (the jitted functions below); the noise is numba's
generator, seeded by ``firmware-sim --seed`` in the cycle's thread.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from firmware_sim.emcy import ERROR_REGISTER_COMMUNICATION, ERROR_REGISTER_GENERIC, emcy
from firmware_sim.layout import (
    O_MEASURING_RANGE,
    O_OPERATING_PARAMETERS,
    O_OPERATING_STATUS,
    O_POSITION_VALUE,
    O_PRESET,
    O_RESOLUTION,
    O_SENSOR_JUMP_DEG,
    O_SENSOR_STUCK,
    SENSOR,
    SimArrays,
)
from firmware_sim.objects import ABORT_VALUE_HIGH, Key, ObjectStore, SdoAbort, Value
from firmware_sim.units import angle_to_sensor_counts
from kneectl.config import Config

__all__ = ["AngleSensor", "sensor_boot_values"]

EMCY_HEARTBEAT = 0x8130
CODE_SEQUENCE_DOWN = 0x0001  # 0x6000 bit 0


def sensor_boot_values(cfg: Config) -> dict[Key, Value]:
    resolution = cfg.sensor.resolution_counts_per_turn
    return {
        (0x1017, 0): cfg.bus.heartbeat_period_ms,
        (0x6001, 0): resolution,
        (0x6002, 0): resolution,
        (0x6501, 0): resolution,
    }


class AngleSensor:
    """The sensor's rules on SDO writes (what the compiled cycle does is below)."""

    def __init__(self, cfg: Config, store: ObjectStore, arrays: SimArrays) -> None:
        self.store = store
        s = arrays.sensor[0]
        s["offset_rad"] = math.radians(cfg.sensor.mounting_offset_deg)
        s["noise_rad"] = math.radians(cfg.sensor.noise_deg)
        store.on_write(0x6001, self._on_resolution)

    def _on_resolution(self, key: Key, value: Value) -> None:
        assert isinstance(value, int)
        physical = self.store.get_int((0x6501, 0))
        if value > physical:
            raise SdoAbort(ABORT_VALUE_HIGH, f"the sensor resolves {physical} units per turn")


# --- the compiled sensor -------------------------------------------------------------------


@njit(cache=True, nogil=True)
def measured_angle_rad(a: SimArrays) -> float:  # pragma: no cover - jitted
    s = a.sensor[0]
    angle = a.leg_state[0] + s.offset_rad
    if s.noise_rad > 0:
        angle += np.random.normal(0.0, s.noise_rad)
    jump_deg = a.obj[SENSOR, O_SENSOR_JUMP_DEG]
    if jump_deg:
        angle += math.radians(jump_deg)
    if int(a.obj[SENSOR, O_OPERATING_PARAMETERS]) & CODE_SEQUENCE_DOWN:
        angle = -angle
    return float(angle)


@njit(cache=True, nogil=True)
def _raw_counts(a: SimArrays) -> int:  # pragma: no cover - jitted
    return int(angle_to_sensor_counts(measured_angle_rad(a), int(a.obj[SENSOR, O_RESOLUTION])))


@njit(cache=True, nogil=True)
def position_value(a: SimArrays) -> int:  # pragma: no cover - jitted
    s = a.sensor[0]
    if s.frozen:
        return int(s.frozen_counts)
    counts: int = (_raw_counts(a) + s.preset_counts) % int(a.obj[SENSOR, O_RESOLUTION])
    return counts


@njit(cache=True, nogil=True)
def on_write(a: SimArrays, slot: int, value: float, now_ns: int) -> None:  # pragma: no cover
    s = a.sensor[0]
    if slot == O_RESOLUTION:
        s.preset_counts = 0
    elif slot == O_PRESET:
        s.preset_counts = (int(value) - _raw_counts(a)) % int(a.obj[SENSOR, O_RESOLUTION])
    elif slot == O_SENSOR_STUCK:
        if value:
            s.frozen_counts = position_value(a)
            s.frozen = 1
        else:
            s.frozen = 0


@njit(cache=True, nogil=True)
def reset_application(a: SimArrays) -> None:  # pragma: no cover - jitted
    a.sensor[0].preset_counts = 0


@njit(cache=True, nogil=True)
def heartbeat_lost(a: SimArrays, node_id: int, now_ns: int) -> None:  # pragma: no cover
    emcy(a, SENSOR, EMCY_HEARTBEAT, ERROR_REGISTER_GENERIC | ERROR_REGISTER_COMMUNICATION, now_ns)


@njit(cache=True, nogil=True)
def refresh(a: SimArrays) -> None:  # pragma: no cover - jitted
    obj = a.obj
    obj[SENSOR, O_POSITION_VALUE] = position_value(a)
    obj[SENSOR, O_MEASURING_RANGE] = obj[SENSOR, O_RESOLUTION]
    obj[SENSOR, O_OPERATING_STATUS] = obj[SENSOR, O_OPERATING_PARAMETERS]
