"""`kneectl simulate`: the measured claims of issue 14 (and of the control core), as tests.

A run of 10 gait cycles at 1 km/h (28 s of motion) takes about a third of a second, so these
are functional checks of what the controller learns and how it tracks, not timing checks.
Unless a test says otherwise the plant is the default: firmware_sim's (drive train, one
period of bus delay, quantised readings).
"""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from kneectl.config import Config, load_config, replace
from kneectl.control.feasibility import admit_gait
from kneectl.plant import K_INERTIA, plant_vector
from kneectl.plotting import FIGURE_FILES
from kneectl.simulate import (
    CSV_COLUMNS,
    InadmissibleGaitError,
    PlantOptions,
    paper_config,
    run_simulation,
)

SUBJECTS = ("none", "A", "B", "C")
SPEEDS_KPH = (0.5, 1.0, 1.5, 2.0)


@pytest.fixture(scope="module")
def cfg() -> Config:
    shipped = load_config()
    # max_speed_kph (1.35) lifted: the refusals of 1.5 and 2 km/h here must come from the
    # torque and the knee speed, not from the cap (the cap: test_feasibility.py)
    return replace(shipped, trajectory=replace(shipped.trajectory, gait=replace(
        shipped.trajectory.gait, max_speed_kph=2.0)))


def test_it_learns_the_model_error(cfg: Config) -> None:
    """Subject A, 1 km/h, 20 cycles: the error halves from cycle 2 to cycle 20, f̂ ends within
    25 % RMS of the true model error, and the weights have settled (< 1 % per cycle)."""
    s = run_simulation(cfg, cycles=20, speed_kph=1.0, subject="A").summary()
    assert s["plant"]["drive_train"] and s["plant"]["delay_cycles"] == 1 and s["plant"]["quantised"]
    per_cycle = s["per_cycle_max_abs_error_deg"]
    assert len(per_cycle) == 20
    assert per_cycle[19] <= 0.5 * per_cycle[1]
    assert s["f_residual_rms_ratio_last_cycle"] <= 0.25
    w = s["per_cycle_w_norm"]
    assert w[-1] > 0.0
    assert max(abs(w[i] / w[i - 1] - 1.0) for i in range(15, 20)) < 0.01
    assert s["torque_hf_rms_nm_after_first_cycle"] <= 1.0


@pytest.mark.parametrize("delay_cycles", [1, 2])
@pytest.mark.parametrize("speed_kph", SPEEDS_KPH)
@pytest.mark.parametrize("subject", SUBJECTS)
def test_every_admissible_gait_tracks_and_every_other_is_refused(
    cfg: Config, subject: str, speed_kph: float, delay_cycles: int
) -> None:
    plant = PlantOptions(delay_cycles=delay_cycles)
    worn = subject != "none"
    wearer = cfg.plant.subjects[subject] if worn else None
    admission = admit_gait(
        cfg,
        speed_kph,
        None
        if wearer is None
        else type(cfg.wearer)(worn=True, height_m=wearer.height_m, mass_kg=wearer.mass_kg),
    )
    if not admission.admissible:
        with pytest.raises(InadmissibleGaitError, match="highest admissible speed") as refused:
            run_simulation(cfg, cycles=4, speed_kph=speed_kph, subject=subject, plant=plant)
        assert refused.value.admission.limited_by in ("torque", "velocity")
        return
    s = run_simulation(
        cfg, cycles=10, speed_kph=speed_kph, subject=subject, plant=plant
    ).summary()
    assert max(s["per_cycle_max_abs_error_deg"][3:]) <= 0.5
    assert s["torque_hf_rms_nm_after_first_cycle"] <= 1.0
    assert s["saturated_samples_after_first_cycle"] == 0


def test_the_admissible_set_is_what_the_docs_say(cfg: Config) -> None:
    """0.5 and 1 km/h for everyone; 1.5 and 2 km/h for no one (the knee speed alone passes
    0.8 × 200 °/s above 1.37 km/h)."""
    for subject in SUBJECTS:
        for speed in SPEEDS_KPH:
            try:
                run_simulation(cfg, cycles=1, speed_kph=speed, subject=subject)
                admitted = True
            except InadmissibleGaitError:
                admitted = False
            assert admitted == (speed <= 1.0), (subject, speed)


@pytest.mark.parametrize("subject", ["none", "A"])
def test_the_adaptation_does_the_work(cfg: Config, subject: str) -> None:
    """--no-rbf, all else equal, at least triples the RMS error."""
    with_rbf = run_simulation(cfg, cycles=10, subject=subject).summary()
    without = run_simulation(cfg, cycles=10, subject=subject, rbf_enabled=False).summary()
    ratio = without["rms_error_deg_after_first_cycle"] / with_rbf["rms_error_deg_after_first_cycle"]
    assert ratio >= 3.0
    assert without["final_w_norm"] == 0.0
    assert without["f_residual_rms_ratio_last_cycle"] is None


def test_the_paper_adaptation_gain_does_not_adapt(cfg: Config) -> None:
    """Γ = 0.01, θ = 0.01 (paper 5.1) in SI units, on the paper's plant: the RBF is
    indistinguishable from no RBF (docs/controller.md §5)."""
    paper = paper_config(cfg)
    ideal = PlantOptions.ideal()
    slow = run_simulation(paper, cycles=5, subject="none", plant=ideal).summary()
    off = run_simulation(paper, cycles=5, subject="none", plant=ideal, rbf_enabled=False).summary()
    assert slow["rms_error_deg_after_first_cycle"] == pytest.approx(
        off["rms_error_deg_after_first_cycle"], rel=0.01
    )
    assert slow["f_residual_rms_ratio_last_cycle"] > 0.99  # learned next to nothing


def test_recorded_model_error_is_what_eq26_needs(cfg: Config) -> None:
    """On the ideal plant (no delay) the recorded f_true makes the error dynamics exact:
    J ż2 = -c2 z2 + f̂ - f, step by step (to the discretisation of one period)."""
    result = run_simulation(cfg, cycles=2, subject="A", plant=PlantOptions.ideal())
    j = plant_vector(cfg, "A")[K_INERTIA]
    z2 = result.column("z2_rad_s")
    f_hat = result.column("f_hat_nm")
    f_true = result.column("f_true_nm")
    period = cfg.loop.period_s
    k = np.arange(3000, 5000)
    lhs = j * (z2[k + 1] - z2[k]) / period
    rhs = -cfg.controller.c2_nms_per_rad * z2[k] + f_hat[k] - f_true[k]
    # one period's finite difference against the sampled right-hand side: 0.13 % here
    assert np.sqrt(np.mean((lhs - rhs) ** 2)) < 0.01 * np.sqrt(np.mean(f_true[k] ** 2))


def test_inadmissible_speed_is_refused_unless_forced(cfg: Config) -> None:
    with pytest.raises(InadmissibleGaitError) as refused:
        run_simulation(cfg, cycles=2, speed_kph=2.0, subject="B")
    message = str(refused.value)
    assert "refused" in message and "1.31 km/h" in message and "--force" in message
    forced = run_simulation(cfg, cycles=2, speed_kph=2.0, subject="B", force=True).summary()
    assert forced["feasibility"]["forced"] and not forced["feasibility"]["admissible"]


def test_forced_gait_beyond_the_limit_does_not_chatter(cfg: Config) -> None:
    """Subject B at 2 km/h needs 76 N·m of the axis's 60: it saturates once a cycle, at heel
    strike, and comes off the limit without a limit cycle (7a61914 swung ±60 N·m at 11 Hz
    through stance here: docs/controller.md §8)."""
    s = run_simulation(cfg, cycles=6, speed_kph=2.0, subject="B", force=True).summary()
    assert s["saturated_samples_after_first_cycle"] > 0  # it did reach the limit
    assert s["torque_hf_rms_nm_after_first_cycle"] <= 4.0  # 7a61914: 15.2 N·m
    per_cycle = s["per_cycle_max_abs_error_deg"]
    assert per_cycle[-1] <= per_cycle[2]  # it does not run away either


def test_speed_must_be_positive(cfg: Config) -> None:
    with pytest.raises(ValueError, match="positive"):
        run_simulation(cfg, speed_kph=0.0)


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "kneectl", "simulate", *args],
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_cli_json_summary() -> None:
    proc = run_cli("--cycles", "3", "--json")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    for key in (
        "max_abs_error_deg_after_first_cycle",
        "rms_error_deg_after_first_cycle",
        "max_abs_torque_nm",
        "f_residual_rms_ratio_last_cycle",
        "torque_hf_rms_nm_after_first_cycle",
    ):
        assert isinstance(summary[key], float), key
    for key in ("per_cycle_max_abs_error_deg", "per_cycle_rms_error_deg", "per_cycle_w_norm"):
        assert len(summary[key]) == 3 and all(isinstance(v, float) for v in summary[key]), key
    assert summary["cycles"] == 3
    assert summary["samples"] == 8400
    assert summary["plant"]["drive_train"] and summary["plant"]["delay_cycles"] == 1


def test_cli_ideal_and_paper() -> None:
    ideal = json.loads(run_cli("--cycles", "2", "--ideal", "--json").stdout)
    assert ideal["plant"] == {
        "drive_train": False,
        "delay_cycles": 0,
        "quantised": False,
        "sensor_noise_deg": 0.0,
        "inertia_scale": 1.0,
        "coulomb_scale": 1.0,
    }
    paper = json.loads(run_cli("--cycles", "2", "--paper", "--json").stdout)
    assert paper["adaptation_gain"] == 0.01 and paper["sigma_modification"] == 0.01
    assert paper["subject"] == "none" and paper["speed_kph"] == 1.0
    assert not paper["plant"]["drive_train"]


def test_cli_refuses_an_inadmissible_gait_and_forces_it() -> None:
    proc = run_cli("--subject", "B", "--speed-kph", "2", "--cycles", "2")
    assert proc.returncode == 1
    assert "refused" in proc.stderr and "highest admissible speed" in proc.stderr
    assert "Traceback" not in proc.stderr
    forced = run_cli("--subject", "B", "--speed-kph", "2", "--cycles", "2", "--force")
    assert forced.returncode == 0, forced.stderr
    assert "FORCED" in forced.stdout


def test_cli_out_writes_every_sample_and_the_figures(tmp_path: Path) -> None:
    proc = run_cli("--cycles", "1", "--subject", "B", "--no-rbf", "--out", str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    assert "subject B" in proc.stdout and "RBF off" in proc.stdout
    with (tmp_path / "samples.csv").open() as fh:
        rows = list(csv.reader(fh))
    assert tuple(rows[0]) == CSV_COLUMNS
    assert len(rows) == 1 + 2800
    for name in FIGURE_FILES:
        assert (tmp_path / name).stat().st_size > 10_000
    assert json.loads((tmp_path / "summary.json").read_text())["rbf"] is False


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (("--cycles", "0"), "expected at least 1"),
        (("--speed-kph", "-1"), "expected a positive number"),
        (("--subject", "Z"), "invalid choice"),
        (("--delay-cycles", "-1"), "expected 0 or more"),
        (("--sensor-noise-deg", "x"), "expected a number"),
        (("--sensor-noise-deg", "inf"), "expected a finite number, 0 or more"),
    ],
)
def test_cli_bad_arguments_exit_2(args: tuple[str, ...], needle: str) -> None:
    proc = run_cli(*args)
    assert proc.returncode == 2
    assert needle in proc.stderr
    assert "Traceback" not in proc.stderr


def test_sensor_noise_reaches_the_controller(cfg: Config) -> None:
    quiet = run_simulation(cfg, cycles=2, subject="A").summary()
    noisy = run_simulation(
        cfg, cycles=2, subject="A", plant=PlantOptions(sensor_noise_deg=0.05)
    ).summary()
    assert noisy["plant"]["sensor_noise_deg"] == 0.05
    hf = "torque_hf_rms_nm_after_first_cycle"
    assert noisy[hf] > 2 * quiet[hf]
    assert math.isfinite(noisy["max_abs_error_deg_after_first_cycle"])
