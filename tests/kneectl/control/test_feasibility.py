"""The gait's feasibility before it starts: the prediction, the decision and its reply."""

from __future__ import annotations

import math

import numpy as np
import pytest

from kneectl.anthropometry import leg_segments
from kneectl.config import Config, WearerConfig, load_config, replace
from kneectl.control import trajectory as tr
from kneectl.control.feasibility import (
    MAX_SPEED,
    SPEED_STEP_KPH,
    TORQUE,
    VELOCITY,
    admit_gait,
    axis_model,
    gait_load,
    highest_admissible_speed_kph,
)

BARE = WearerConfig(worn=False, height_m=1.75, mass_kg=75.0)


@pytest.fixture(scope="module")
def shipped() -> Config:
    return load_config()


@pytest.fixture(scope="module")
def cfg(shipped: Config) -> Config:
    # max_speed_kph lifted above the criteria: the torque and the knee speed must bind here
    return replace(shipped, trajectory=replace(shipped.trajectory, gait=replace(
        shipped.trajectory.gait, max_speed_kph=2.0)))


def test_the_shipped_top_speed_is_admissible_inside_the_margin(shipped: Config) -> None:
    """etc/kneectl.yaml's max_speed_kph is a gait the admission takes, for the exoskeleton
    alone and for the configured wearer: its peak knee speed within 0.8 × the velocity
    limit (BRIEF §4), its peak torque within 0.8 × the torque limit."""
    top = shipped.trajectory.gait.max_speed_kph
    for who in (BARE, shipped.wearer):
        a = admit_gait(shipped, top, who)
        assert a.admissible, a.reason
        assert a.load.peak_velocity_dps <= 0.8 * shipped.limits.velocity_max_dps
        assert a.load.peak_torque_nm <= 0.8 * shipped.limits.torque_max_nm


def wearer(cfg: Config, name: str) -> WearerConfig:
    person = cfg.plant.subjects[name]
    return WearerConfig(worn=True, height_m=person.height_m, mass_kg=person.mass_kg)


def test_axis_model_is_link_plus_leg_plus_reflected_rotor(cfg: Config) -> None:
    m = cfg.model
    link = m.link_mass_kg * m.link_com_distance_m**2 + m.link_inertia_kgm2  # eq. 19, M_r
    rotor = cfg.drive.motor_rotor_inertia_kgm2 * cfg.drive.gear_ratio**2
    leg = leg_segments(1.75, 75.0, m.gravity_mps2)
    model = axis_model(cfg, cfg.wearer)
    assert cfg.wearer.worn and cfg.wearer.height_m == 1.75 and cfg.wearer.mass_kg == 75.0
    assert model.inertia_kgm2 == pytest.approx(link + leg.inertia_about_knee_kgm2 + rotor)
    assert model.gravity_moment_nm == pytest.approx(
        m.link_mass_kg * m.gravity_mps2 * m.link_com_distance_m + leg.gravity_moment_nm
    )
    bare = axis_model(cfg, BARE, reflected_rotor=False)
    assert bare.inertia_kgm2 == pytest.approx(link)
    assert bare.who == "the exoskeleton alone"


def test_peak_torque_and_speed_are_those_of_the_sampled_gait(cfg: Config) -> None:
    """Brute force on the trajectory at the walking speed's cycle time; the torque at least
    the one that holds the leg at the gait's most flexed angle (a stop ends in a hold)."""
    model = axis_model(cfg, wearer(cfg, "B"))
    for speed in (0.5, 1.0, 1.3):
        cycle_s = tr.gait_cycle_s(cfg.trajectory.gait, speed)
        traj = tr.new_trajectory()
        tr.set_gait(traj, tr.gait_shape(cfg.trajectory.gait), 0.0, cycle_s)
        s = tr.sample(traj, np.linspace(0.0, cycle_s, 20001))
        holding = model.gravity_moment_nm * np.sin(s[:, 0])
        torque = model.inertia_kgm2 * s[:, 2] + holding
        peak = max(np.max(np.abs(torque)), np.max(np.abs(holding)))
        load = gait_load(cfg, model, speed)
        assert load.cycle_s == pytest.approx(cycle_s)
        assert load.peak_torque_nm == pytest.approx(peak, rel=1e-4)
        if speed == 0.5:  # slow enough that holding at 60° is the peak
            assert peak == pytest.approx(model.gravity_moment_nm * math.sin(math.radians(60.0)))
        assert load.peak_velocity_dps == pytest.approx(
            math.degrees(np.max(np.abs(s[:, 1]))), rel=1e-5
        )


def test_one_km_h_is_admissible_for_every_subject(cfg: Config) -> None:
    for who in (BARE, wearer(cfg, "A"), wearer(cfg, "B"), wearer(cfg, "C")):
        a = admit_gait(cfg, 1.0, who)
        assert a.admissible and a.reason == "" and a.limited_by is None
        assert a.load.peak_torque_nm <= a.torque_bound_nm == 0.8 * cfg.limits.torque_max_nm
        assert a.load.peak_velocity_dps <= a.velocity_bound_dps == 0.8 * 200.0


def test_refusal_for_torque_names_it_and_the_highest_admissible_speed(cfg: Config) -> None:
    a = admit_gait(cfg, 1.5, wearer(cfg, "B"))
    assert not a.admissible and a.limited_by == TORQUE
    assert a.load.peak_torque_nm > 48.0
    assert a.reason == (
        f"gait at 1.5 km/h refused: its peak torque would be {a.load.peak_torque_nm:.1f} N·m "
        "(link, a wearer of 183 cm, 87 kg, motor rotor), above 0.8 × limits.torque_max_nm = "
        "48.0 N·m; the highest admissible speed for a wearer of 183 cm, 87 kg is 1.31 km/h"
    )


def test_refusal_for_knee_speed(cfg: Config) -> None:
    """The exoskeleton alone has torque to spare at 1.5 km/h; the knee speed is the limit."""
    a = admit_gait(cfg, 1.5, BARE)
    assert not a.admissible and a.limited_by == VELOCITY
    assert a.load.peak_torque_nm < a.torque_bound_nm
    assert "peak knee speed would be 168 °/s, above 0.8 × limits.velocity_max_dps = 160 °/s" in (
        a.reason
    )
    assert a.reason.endswith("the highest admissible speed for the exoskeleton alone is 1.37 km/h")


def test_refusal_above_the_configured_maximum_speed(cfg: Config) -> None:
    slow = replace(cfg, trajectory=replace(cfg.trajectory, gait=replace(
        cfg.trajectory.gait, max_speed_kph=0.8)))
    a = admit_gait(slow, 0.9, BARE)
    assert not a.admissible and a.limited_by == MAX_SPEED
    assert "above trajectory.gait.max_speed_kph = 0.8 km/h" in a.reason
    assert a.highest_admissible_speed_kph == pytest.approx(0.8)


def test_highest_admissible_speed_is_the_edge(cfg: Config) -> None:
    for who in (BARE, wearer(cfg, "A"), wearer(cfg, "B"), wearer(cfg, "C")):
        model = axis_model(cfg, who)
        highest, binding = highest_admissible_speed_kph(cfg, model)
        assert binding in (TORQUE, VELOCITY)
        assert admit_gait(cfg, highest, who).admissible
        assert not admit_gait(cfg, highest + SPEED_STEP_KPH, who).admissible
        for speed in np.arange(0.05, highest, 0.05):  # and everything below it
            assert admit_gait(cfg, float(speed), who).admissible


def test_the_fraction_is_configured(cfg: Config) -> None:
    loose = replace(cfg, trajectory=replace(cfg.trajectory, gait=replace(
        cfg.trajectory.gait, limit_fraction=1.0)))
    assert not admit_gait(cfg, 1.5, BARE).admissible
    assert admit_gait(loose, 1.5, BARE).admissible  # 168 °/s < 200 °/s, 44 N·m < 60 N·m


def test_a_leg_the_axis_cannot_hold_admits_no_speed(cfg: Config) -> None:
    heavy = WearerConfig(worn=True, height_m=2.4, mass_kg=250.0)
    a = admit_gait(cfg, 0.5, heavy)
    assert not a.admissible and a.limited_by == TORQUE
    assert a.reason.endswith("no walking speed is admissible for a wearer of 240 cm, 250 kg")


def test_speed_must_be_positive(cfg: Config) -> None:
    with pytest.raises(ValueError, match="positive"):
        admit_gait(cfg, 0.0)


def test_default_wearer_is_the_configs(cfg: Config) -> None:
    assert admit_gait(cfg, 1.0).who == "a wearer of 175 cm, 75 kg"
