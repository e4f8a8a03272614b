"""The config keys of the controller, the gait's admission and the wearer, and their checks."""

from __future__ import annotations

from typing import Any

import pytest

from kneectl.config import SOURCE_TREE_CONFIG, ConfigError, edited_yaml, load_config, parse_config


def parsed(edits: dict[str, Any]) -> None:
    parse_config(edited_yaml(SOURCE_TREE_CONFIG, edits), "k.yaml")


def test_shipped_values() -> None:
    cfg = load_config(SOURCE_TREE_CONFIG)
    ctl = cfg.controller
    assert (ctl.c1_per_s, ctl.c2_nms_per_rad, ctl.tau2_s) == (20.0, 80.0, 0.002)
    assert (ctl.adaptation_gain, ctl.sigma_modification) == (24000.0, 0.0)
    assert ctl.weight_limit_nm == 60.0
    assert ctl.torque_slew_nm_per_ms == 5.0 and ctl.virtual_acceleration_max_rad_s2 == 30.0
    assert ctl.rbf.acceleration_centres_rad_s2.values() == tuple(10.0 * k for k in range(-3, 4))
    assert cfg.trajectory.gait.limit_fraction == 0.8
    assert cfg.wearer.worn and (cfg.wearer.height_m, cfg.wearer.mass_kg) == (1.75, 75.0)


@pytest.mark.parametrize(
    ("edits", "message"),
    [
        (
            {"controller.rbf.velocity_centres_dps": {"start": 0.0, "stop": 0.0, "count": 1}},
            r"controller\.rbf\.velocity_centres_dps\.count: expected at least 2 centres",
        ),
        ({"controller.torque_slew_nm_per_ms": 0.0}, r"slew_nm_per_ms: expected a number > 0"),
        ({"controller.weight_limit_nm": -1.0}, r"weight_limit_nm: expected a number > 0"),
        ({"trajectory.gait.limit_fraction": 1.2}, r"limit_fraction: expected a number in \[0\.05"),
        ({"wearer.height_m": 3.0}, r"wearer\.height_m: expected a number in \[0\.5, 2\.5\]"),
        ({"wearer.worn": "yes"}, r"wearer\.worn: expected true or false"),
        # the learning condition: c2 > c1 (J - M̂), J = 2.52 kg·m² for the shipped wearer
        (
            {"controller.c2_nms_per_rad": 40.0},
            r"controller\.c2_nms_per_rad: must exceed c1 × \(J − M̂\) = 42\.5 N·m·s/rad for "
            r"the configured wearer \(J = 2\.52 kg·m²\)",
        ),
    ],
)
def test_bad_values_are_refused(edits: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        parsed(edits)


def test_learning_condition_follows_the_wearer_and_the_switch() -> None:
    parsed({"controller.c2_nms_per_rad": 40.0, "wearer.worn": False})  # J - M̂ = 1.69: 33.8
    parsed({"controller.c2_nms_per_rad": 40.0, "controller.rbf.enabled": False})
    with pytest.raises(ConfigError, match="c2_nms_per_rad: must exceed"):
        parsed({"wearer.height_m": 2.4, "wearer.mass_kg": 250.0})  # a leg of 2.6 kg·m²
