"""The leg on the knee axis, paced by the clock.

The plant is ``kneectl.plant`` (the same code as ``kneectl simulate``, drive train included:
reflected rotor inertia, gear friction), in its jitted form. :func:`advance_leg` integrates
it in fixed RK4 sub-steps up to a time on CLOCK_MONOTONIC with the joint torque held since
the last call; the part of a sub-step left over is carried to the next call, so the
integration never takes a step other than ``step_ns`` and the state is at most one sub-step
behind the clock. The cycle calls it at every SYNC (the state is sampled there for the
TPDOs), on the idle tick when no SYNC comes (so the leg keeps moving, and falls, without a
master) and before an SDO read of a live object.
"""

from __future__ import annotations

import math

import numpy as np

from firmware_sim.layout import cyclic
from kneectl.config import Config
from kneectl.plant import advance, plant_vector

__all__ = ["MAX_CATCH_UP_S", "advance_leg", "init_leg"]

MAX_CATCH_UP_S = 5.0  # after a longer stall (process stopped), the lost time is skipped


def init_leg(
    leg: np.ndarray, state: np.ndarray, cfg: Config, subject: str, now_ns: int
) -> np.ndarray:
    """Set the leg record and state for start-up; the plant vector (compiled before the bus)."""
    sim = cfg.simulator
    pp = plant_vector(cfg, subject, drive_train=True)
    leg[0]["time_ns"] = now_ns
    leg[0]["step_ns"] = round(sim.physics_step_s * 1e9)
    state[0] = math.radians(sim.initial_angle_deg)
    state[1] = 0.0
    advance(pp, state.copy(), 0.0, sim.physics_step_s, 1)  # compile (or load) the plant
    return pp


@cyclic
def advance_leg(
    pp: np.ndarray, leg: np.ndarray, state: np.ndarray, now_ns: int
) -> None:  # pragma: no cover - jitted
    """Integrate the leg up to ``now_ns`` (the torque held: motor plus disturbance)."""
    r = leg[0]
    step_ns = r.step_ns
    lag = now_ns - r.time_ns
    if lag > MAX_CATCH_UP_S * 1e9:
        r.time_ns = now_ns - step_ns
        lag = step_ns
    steps = lag // step_ns
    if steps <= 0:
        return
    advance(pp, state, r.motor_torque_nm + r.disturbance_nm, step_ns * 1e-9, steps)
    r.time_ns += steps * step_ns
    r.steps += steps
