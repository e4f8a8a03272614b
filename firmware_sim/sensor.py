"""Node 2's application: a CiA 406 single-turn absolute encoder on the knee axis.

Position value 0x6004 = the measured angle in 0x6001 measuring units per turn, wrapped into
one turn (single-turn), quantised (floor) — where the measured angle is

    joint angle + mounting offset (+ Gaussian noise of sensor.noise_deg) (+ injected jump),

negated when 0x6000 bit 0 (code sequence) is set, and shifted by the preset 0x6003 (writing
P makes the current position read P). Injected "stuck" freezes the value.

The reading is made in the compiled cycle (the jitted functions below). The noise comes from
a generator of the sensor's own (xorshift64*, Box-Muller), seeded by ``firmware-sim --seed``:
numba's ``np.random`` fetches its per-thread state in every function that can reach it,
measured at 0.9 µs a call even where the draw is skipped (noise off), several times a SYNC.
"""

from __future__ import annotations

import math

import numpy as np

from firmware_sim.emcy import ERROR_REGISTER_COMMUNICATION, ERROR_REGISTER_GENERIC, emcy
from firmware_sim.layout import (
    O_MEASURING_RANGE,
    O_OPERATING_PARAMETERS,
    O_OPERATING_STATUS,
    O_POSITION_VALUE,
    O_PRESET,
    O_RESOLUTION,
    O_SENSOR_JUMP_DEG,
    O_SENSOR_JUMP_EVERY_SYNCS,
    O_SENSOR_STUCK,
    SENSOR,
    SimArrays,
    cyclic,
)
from firmware_sim.objects import ABORT_VALUE_HIGH, Key, ObjectStore, SdoAbort, Value
from firmware_sim.units import angle_to_sensor_counts
from kneectl.config import Config

__all__ = ["AngleSensor", "seed_noise", "sensor_boot_values"]

EMCY_HEARTBEAT = 0x8130
MASK64 = (1 << 64) - 1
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


def seed_noise(arrays: SimArrays, seed: int) -> None:
    """A non-zero generator state from any seed (splitmix64's first output)."""
    z = (seed + 0x9E3779B97F4A7C15) & MASK64
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK64
    arrays.sensor[0]["rng"] = (z ^ (z >> 31)) or 1


@cyclic
def _uniform(sensor: np.ndarray) -> float:  # pragma: no cover - jitted
    """(0, 1], xorshift64* (Vigna 2016)."""
    s = sensor[0]
    x = s.rng
    x ^= x >> np.uint64(12)
    x ^= x << np.uint64(25)
    x ^= x >> np.uint64(27)
    s.rng = x
    return float(((x * np.uint64(0x2545F4914F6CDD1D)) >> np.uint64(11)) + np.uint64(1)) * 2.0**-53


@cyclic
def gauss(sensor: np.ndarray) -> float:  # pragma: no cover - jitted
    """A standard normal draw (Box-Muller)."""
    return math.sqrt(-2.0 * math.log(_uniform(sensor))) * math.cos(2.0 * math.pi * _uniform(sensor))


@cyclic
def measured_angle_rad(a: SimArrays) -> float:  # pragma: no cover - jitted
    s = a.sensor[0]
    angle = a.leg_state[0] + s.offset_rad
    if s.noise_rad > 0:
        angle += s.noise_rad * gauss(a.sensor)
    jump_deg = a.obj[SENSOR, O_SENSOR_JUMP_DEG]
    every = int(a.obj[SENSOR, O_SENSOR_JUMP_EVERY_SYNCS])
    if jump_deg and (every <= 0 or a.cycle[0].syncs % every == 0):
        angle += math.radians(jump_deg)
    if int(a.obj[SENSOR, O_OPERATING_PARAMETERS]) & CODE_SEQUENCE_DOWN:
        angle = -angle
    return float(angle)


@cyclic
def _raw_counts(a: SimArrays) -> int:  # pragma: no cover - jitted
    return int(angle_to_sensor_counts(measured_angle_rad(a), int(a.obj[SENSOR, O_RESOLUTION])))


@cyclic
def position_value(a: SimArrays) -> int:  # pragma: no cover - jitted
    s = a.sensor[0]
    if s.frozen:
        return int(s.frozen_counts)
    counts: int = (_raw_counts(a) + s.preset_counts) % int(a.obj[SENSOR, O_RESOLUTION])
    return counts


@cyclic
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


@cyclic
def reset_application(a: SimArrays) -> None:  # pragma: no cover - jitted
    a.sensor[0].preset_counts = 0


@cyclic
def heartbeat_lost(a: SimArrays, node_id: int, now_ns: int) -> None:  # pragma: no cover
    emcy(a, SENSOR, EMCY_HEARTBEAT, ERROR_REGISTER_GENERIC | ERROR_REGISTER_COMMUNICATION, now_ns)


@cyclic
def refresh(a: SimArrays) -> None:  # pragma: no cover - jitted
    obj = a.obj
    obj[SENSOR, O_POSITION_VALUE] = position_value(a)
    obj[SENSOR, O_MEASURING_RANGE] = obj[SENSOR, O_RESOLUTION]
    obj[SENSOR, O_OPERATING_STATUS] = obj[SENSOR, O_OPERATING_PARAMETERS]
