"""The demo's daemon checks each gait against the leg firmware_sim simulates."""

from __future__ import annotations

from pathlib import Path

import pytest

from kneectl.config import BENCH_PROFILE, edited_yaml, load_config
from kneectl.control.feasibility import admit_gait
from kneectl.demo import wearer_edits


@pytest.mark.parametrize("subject", ["A", "B", "C"])
def test_the_wearer_is_the_simulated_subject(subject: str, tmp_path: Path) -> None:
    cfg = load_config(BENCH_PROFILE)
    path = tmp_path / "kneectl.yaml"
    path.write_text(edited_yaml(BENCH_PROFILE, wearer_edits(cfg, subject)))
    wearer = load_config(path).wearer
    leg = cfg.plant.subjects[subject]
    assert wearer.worn and (wearer.height_m, wearer.mass_kg) == (leg.height_m, leg.mass_kg)


def test_without_a_wearer_the_exoskeleton_is_alone() -> None:
    cfg = load_config(BENCH_PROFILE)
    assert wearer_edits(cfg, "none") == {"wearer.worn": False}


def test_a_heavier_simulated_wearer_lowers_the_admissible_speed(tmp_path: Path) -> None:
    """Subject B (183 cm, 87 kg) needs more torque than the shipped wearer (A): a speed A may
    walk can be refused for B, which is why the demo must not check B's gait against A."""
    cfg = load_config(BENCH_PROFILE)
    speeds = {}
    for subject in ("A", "B"):
        path = tmp_path / f"{subject}.yaml"
        path.write_text(edited_yaml(BENCH_PROFILE, wearer_edits(cfg, subject)))
        speeds[subject] = admit_gait(load_config(path), 1.0).highest_admissible_speed_kph
    assert speeds["B"] < speeds["A"]
