"""Conversions between the joint (rad, rad/s, N·m) and what the nodes put on the bus.

Drive (EPOS4 default units): position in encoder increments at the motor shaft, velocity
in motor rpm (0x60A9 = 0x00B44700), torque in per mille of the motor rated torque 0x6076,
which the EPOS4 gives in µN·m. The joint turns 1/N of the motor; joint torque is motor
torque × N × gear efficiency (``DriveConfig.joint_torque_per_permille_nm``).

Sensor (CiA 406): position value in measuring units per revolution (0x6001), single-turn.

All of them are jitted: the compiled cycle (firmware_sim/cycle.py) calls them, and so can
Python (the same code, for the tests and the set-up).
"""

from __future__ import annotations

import math

from firmware_sim.layout import cyclic

__all__ = [
    "I32_MAX",
    "I32_MIN",
    "angle_to_sensor_counts",
    "clamp",
    "counts_to_joint_angle_rad",
    "joint_angle_to_counts",
    "joint_torque_nm",
    "joint_velocity_to_motor_rpm",
    "motor_rpm_to_joint_velocity_rad_s",
    "sensor_counts_to_angle_rad",
    "wrap_i32",
]

I32_MIN = -(1 << 31)
I32_MAX = (1 << 31) - 1
TWO_PI = 2.0 * math.pi


@cyclic
def clamp(value: int, lo: int, hi: int) -> int:
    return lo if value < lo else hi if value > hi else value


@cyclic
def wrap_i32(value: int) -> int:
    """Two's-complement wrap of a position counter (as the drive's 32-bit counter does)."""
    return ((value - I32_MIN) & 0xFFFFFFFF) + I32_MIN


@cyclic
def joint_angle_to_counts(angle_rad: float, counts_per_turn: int, gear_ratio: float) -> int:
    """Motor encoder increments for a joint angle (unwrapped)."""
    return round(angle_rad / TWO_PI * gear_ratio * counts_per_turn)


@cyclic
def counts_to_joint_angle_rad(counts: int, counts_per_turn: int, gear_ratio: float) -> float:
    return counts / (counts_per_turn * gear_ratio) * TWO_PI


@cyclic
def joint_velocity_to_motor_rpm(velocity_rad_s: float, gear_ratio: float) -> int:
    return clamp(round(velocity_rad_s * gear_ratio * 60.0 / TWO_PI), I32_MIN, I32_MAX)


@cyclic
def motor_rpm_to_joint_velocity_rad_s(rpm: float, gear_ratio: float) -> float:
    return rpm * TWO_PI / 60.0 / gear_ratio


@cyclic
def joint_torque_nm(
    torque_permille: float, rated_torque_unm: int, gear_ratio: float, gear_efficiency: float
) -> float:
    """Joint torque of a motor torque in per mille of the rated torque (0x6076, µN·m)."""
    return torque_permille / 1000.0 * rated_torque_unm * 1e-6 * gear_ratio * gear_efficiency


@cyclic
def angle_to_sensor_counts(angle_rad: float, counts_per_turn: int) -> int:
    """CiA 406 single-turn position value: quantised, wrapped into [0, counts_per_turn)."""
    return math.floor(angle_rad / TWO_PI * counts_per_turn) % counts_per_turn


@cyclic
def sensor_counts_to_angle_rad(counts: int, counts_per_turn: int) -> float:
    return counts / counts_per_turn * TWO_PI
