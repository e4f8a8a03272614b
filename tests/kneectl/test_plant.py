"""The plant: its dynamics, its integrator, and the wearer's segments."""

from __future__ import annotations

import math

import numpy as np
import pytest

from kneectl.anthropometry import leg_segments
from kneectl.config import Config, load_config, replace
from kneectl.plant import (
    K_COULOMB,
    K_GRAVITY,
    K_INERTIA,
    acceleration,
    advance,
    describe_plant,
    plant_vector,
    required_torque_nm,
)


@pytest.fixture(scope="module")
def cfg() -> Config:
    return load_config()


def test_bare_link_is_the_paper_model(cfg: Config) -> None:
    pp = plant_vector(cfg, "none")
    assert pp[K_INERTIA] == pytest.approx(1.2871 * 0.503**2 + 1.0)  # eq. 19, M_r
    assert pp[K_GRAVITY] == pytest.approx(1.2871 * 9.81 * 0.503)  # m g L of G_r
    torque, angle = 5.0, 0.4
    expected = (torque - pp[K_GRAVITY] * math.sin(angle)) / pp[K_INERTIA]  # eq. 20
    assert acceleration(pp, angle, 0.0, torque) == pytest.approx(expected, rel=1e-12)


def test_frictionless_pendulum_conserves_energy_under_rk4(cfg: Config) -> None:
    pp = plant_vector(cfg, "none")
    state = np.array([math.radians(8.0), 0.0])  # swings within the end stops

    def energy(s: np.ndarray) -> float:
        return float(0.5 * pp[K_INERTIA] * s[1] ** 2 - pp[K_GRAVITY] * math.cos(s[0]))

    e0 = energy(state)
    advance(pp, state, 0.0, 1e-4, 50_000)  # 5 s of free swinging at 10 kHz
    assert energy(state) == pytest.approx(e0, rel=1e-9)


def test_rk4_converges_at_fourth_order(cfg: Config) -> None:
    pp = plant_vector(cfg, "A")
    start = math.radians(30.0)  # half a second of swinging, well inside the end stops
    reference = np.array([start, 0.0])
    advance(pp, reference, 3.0, 5e-6, 100_000)
    errors = []
    for steps in (50, 100):
        s = np.array([start, 0.0])
        advance(pp, s, 3.0, 0.5 / steps, steps)
        errors.append(abs(s[0] - reference[0]))
    assert 12.0 < errors[0] / errors[1] < 20.0  # 2⁴ = 16


def test_leg_falls_and_settles_without_torque(cfg: Config) -> None:
    pp = plant_vector(cfg, "A", drive_train=True)
    state = np.array([math.radians(60.0), 0.0])
    advance(pp, state, 0.0, 1e-4, 200_000)  # 20 s
    assert abs(state[0]) < math.radians(1.0)
    assert abs(state[1]) < 0.01


def test_end_stop_holds_the_link(cfg: Config) -> None:
    pp = plant_vector(cfg, "none")
    state = np.array([math.radians(100.0), 0.0])
    advance(pp, state, 80.0, 1e-4, 50_000)  # pushed hard into the upper stop
    assert (
        math.radians(cfg.plant.end_stop_max_deg)
        < state[0]
        < math.radians(cfg.plant.end_stop_max_deg + 10.0)
    )


def test_drive_train_adds_reflected_inertia_and_friction(cfg: Config) -> None:
    bare = plant_vector(cfg, "none")
    full = plant_vector(cfg, "none", drive_train=True)
    reflected = cfg.drive.motor_rotor_inertia_kgm2 * cfg.drive.gear_ratio**2
    assert full[K_INERTIA] == pytest.approx(bare[K_INERTIA] + reflected)
    assert full[K_COULOMB] == cfg.plant.coulomb_friction_nm
    off = replace(cfg, plant=replace(cfg.plant, include_reflected_motor_inertia=False))
    assert plant_vector(off, "none", drive_train=True)[K_INERTIA] == bare[K_INERTIA]


def test_subject_adds_shank_and_foot(cfg: Config) -> None:
    a = describe_plant(cfg, "A")
    assert set(a.parts) == {"exoskeleton link", "subject A shank and foot"}
    leg = leg_segments(1.75, 75.0, 9.81)
    assert a.inertia_kgm2 == pytest.approx(
        plant_vector(cfg, "none")[K_INERTIA] + leg.inertia_about_knee_kgm2
    )
    with pytest.raises(ValueError, match="unknown subject 'Z'"):
        describe_plant(cfg, "Z")


def test_winter_segment_fractions() -> None:
    leg = leg_segments(1.75, 75.0, 9.81)  # subject A
    assert leg.shank_mass_kg == pytest.approx(0.0465 * 75.0)
    assert leg.foot_mass_kg == pytest.approx(0.0145 * 75.0)
    assert leg.shank_length_m == pytest.approx(0.246 * 1.75)
    assert leg.shank_com_m == pytest.approx(0.433 * 0.246 * 1.75)
    # about 0.43 kg·m² and 11.3 N·m of gravity moment for a 75 kg, 1.75 m wearer
    assert 0.35 < leg.inertia_about_knee_kgm2 < 0.5
    assert 10.0 < leg.gravity_moment_nm < 13.0


@pytest.mark.parametrize("drive_train", [False, True])
def test_required_torque_is_the_inverse_of_the_dynamics(cfg: Config, drive_train: bool) -> None:
    """What `kneectl simulate` records as the true model error rests on this."""
    pp = plant_vector(cfg, "B", drive_train)
    rng = np.random.default_rng(3)
    for _ in range(200):
        angle = rng.uniform(math.radians(-20), math.radians(130))  # end stops included
        velocity = rng.uniform(-4.0, 4.0)
        accel = rng.uniform(-40.0, 40.0)
        torque = required_torque_nm(pp, angle, velocity, accel)
        back = acceleration(pp, angle, velocity, torque)
        assert back == pytest.approx(accel, rel=1e-12, abs=1e-9)
