#!/usr/bin/env python3
"""Tracking and learning figures of the controller, as markdown tables (docs/controller.md
quotes them).

    .venv/bin/python tools/tracking_report.py [--config FILE] [SECTION ...]

Sections (default: all), each a `kneectl simulate` closed loop (run_simulation) on the
default plant, firmware_sim's (drive train, one period of bus delay, quantised readings),
unless the row says otherwise:

    learning    subject A, 1 km/h, 20 cycles: per-cycle error, ‖Ŵ‖, the residual f̂ - f
    tracking    subjects none, A, B, C at 0.5, 1, 1.5, 2 km/h, delay 1 and 2 periods:
                max |e| after cycle 3 and torque above 8 Hz, or the refusal
    ablation    --no-rbf with the same gains; the paper's Γ = 0.01, θ = 0.01
    robustness  subject A, 1 km/h: delay 0-3 periods, plant inertia ±30 %, Coulomb friction
                ×2, sensor noise 0.05°
    gains       the learning condition c2 > c1 (J - M̂) and the adaptation gain Γ
    long        subject A, 1 km/h, 100 cycles: does anything drift
    network     the same over 100 cycles without the acceleration direction (one centre:
                the paper's five inputs alone), on the shipped and on a finer grid
    limit       a gait the daemon refuses, forced: subject B at 2 km/h
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from kneectl.config import Config, Grid, WearerConfig, load_config, replace  # noqa: E402
from kneectl.control.axis import axis_model  # noqa: E402
from kneectl.control.metrics import high_pass, rms  # noqa: E402
from kneectl.control.model import nominal_model  # noqa: E402
from kneectl.simulate import (  # noqa: E402
    InadmissibleGaitError,
    PlantOptions,
    paper_config,
    run_simulation,
)

SECTIONS = ("learning", "tracking", "ablation", "robustness", "gains", "long", "network", "limit")


def fmt(value: Any, digits: int = 3) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def after(values: list[float], cycles: int) -> float:
    """The largest of the values of cycles ``cycles + 1`` on (1-based)."""
    return max(values[cycles:])


def w_change_percent(w: list[float], last: int = 5) -> float:
    return 100.0 * max(abs(w[i] / w[i - 1] - 1.0) for i in range(len(w) - last, len(w)))


def with_controller(cfg: Config, **changes: Any) -> Config:
    return replace(cfg, controller=replace(cfg.controller, **changes))


def learning(cfg: Config) -> None:
    s = run_simulation(cfg, cycles=20, speed_kph=1.0, subject="A").summary()
    print("### Learning: subject A, 1 km/h, 20 cycles, default plant\n")
    print("| cycle | max \\|e\\| (°) | RMS e (°) | ‖Ŵ‖ at its end | ‖Ŵ‖ change |")
    print("|---|---|---|---|---|")
    w = s["per_cycle_w_norm"]
    for i, (e_max, e_rms) in enumerate(
        zip(s["per_cycle_max_abs_error_deg"], s["per_cycle_rms_error_deg"], strict=True)
    ):
        change = "" if i == 0 else f"{100.0 * (w[i] / w[i - 1] - 1.0):+.2f} %"
        print(f"| {i + 1} | {e_max:.3f} | {e_rms:.3f} | {w[i]:.1f} | {change} |")
    per_cycle = s["per_cycle_max_abs_error_deg"]
    print(
        f"\n- max |e| cycle 20 / cycle 2: {per_cycle[19]:.3f}° / {per_cycle[1]:.3f}° = "
        f"{per_cycle[19] / per_cycle[1]:.2f} (goal ≤ 0.5)"
    )
    print(
        f"- RMS(f̂ - f) / RMS(f) over cycle 20: {s['f_residual_rms_ratio_last_cycle']:.3f} "
        "(goal ≤ 0.25)"
    )
    print(f"- largest ‖Ŵ‖ change per cycle over cycles 16-20: {w_change_percent(w):.2f} % "
          "(goal < 1 %)")
    print(
        f"- torque above 8 Hz after cycle 1: {s['torque_hf_rms_nm_after_first_cycle']:.3f} N·m "
        f"RMS; saturated samples after cycle 1: {s['saturated_samples_after_first_cycle']}, "
        f"slew-limited: {s['slew_limited_samples_after_first_cycle']}\n"
    )


def tracking(cfg: Config) -> None:
    print("### Tracking: every subject and speed, 10 cycles, delay 1 and 2 periods\n")
    print("| subject | km/h | delay 1: max \\|e\\| after cycle 3 (°) / HF (N·m) | "
          "delay 2: max \\|e\\| after cycle 3 (°) / HF (N·m) | max \\|u\\| after cycle 1 (N·m) "
          "| largest torque step (N·m per ms) |")
    print("|---|---|---|---|---|---|")
    worst_e = worst_hf = 0.0
    refusals = []
    for subject in ("none", "A", "B", "C"):
        for speed in (0.5, 1.0, 1.5, 2.0):
            cells = []
            torque = step = 0.0
            refused = None
            for delay in (1, 2):
                try:
                    s = run_simulation(cfg, cycles=10, speed_kph=speed, subject=subject,
                                       plant=PlantOptions(delay_cycles=delay)).summary()
                except InadmissibleGaitError as exc:
                    refused = exc.admission
                    break
                e = after(s["per_cycle_max_abs_error_deg"], 3)
                hf = s["torque_hf_rms_nm_after_first_cycle"]
                worst_e, worst_hf = max(worst_e, e), max(worst_hf, hf)
                cells.append(f"{e:.3f} / {hf:.3f}")
                torque = max(torque, s["max_abs_torque_nm_after_first_cycle"])
                step = max(step, s["max_torque_step_nm_after_first_cycle"])
            if refused is not None:
                word = f"refused ({refused.limited_by})"
                print(f"| {subject} | {speed:g} | {word} | {word} | | |")
                refusals.append(refused.reason)
            else:
                print(f"| {subject} | {speed:g} | {cells[0]} | {cells[1]} | {torque:.1f} | "
                      f"{step:.2f} |")
    print(f"\nWorst admissible: max |e| after cycle 3 {worst_e:.3f}° (goal ≤ 0.5°), "
          f"torque above 8 Hz {worst_hf:.3f} N·m RMS (goal ≤ 1 N·m). The refusals:\n")
    for reason in dict.fromkeys(refusals):
        print(f"- {reason}")
    print("\nAt each subject's highest admissible speed (what the refusal names):\n")
    print("| subject | km/h | delay 1: max \\|e\\| after cycle 3 (°) / HF (N·m) | "
          "delay 2 | max \\|u\\| after cycle 1 (N·m) | predicted peak torque (N·m) | "
          "largest torque step (N·m per ms) |")
    print("|---|---|---|---|---|---|---|")
    for subject in ("none", "A", "B", "C"):
        speed = highest = 0.0
        cells = []
        torque = step = 0.0
        for delay in (1, 2):
            probe = run_simulation(cfg, cycles=1, speed_kph=1.0, subject=subject)
            highest = probe.admission.highest_admissible_speed_kph
            speed = highest
            s = run_simulation(cfg, cycles=10, speed_kph=speed, subject=subject,
                               plant=PlantOptions(delay_cycles=delay)).summary()
            cells.append(f"{after(s['per_cycle_max_abs_error_deg'], 3):.3f} / "
                         f"{s['torque_hf_rms_nm_after_first_cycle']:.3f}")
            torque = max(torque, s["max_abs_torque_nm_after_first_cycle"])
            step = max(step, s["max_torque_step_nm_after_first_cycle"])
            predicted = s["feasibility"]["predicted_peak_torque_nm"]
        print(f"| {subject} | {speed:g} | {cells[0]} | {cells[1]} | {torque:.1f} | "
              f"{predicted:.1f} | {step:.2f} |")
    print()


def ablation(cfg: Config) -> None:
    print("### The adaptation matters: 10 cycles at 1 km/h, RMS e after cycle 1\n")
    print(f"| plant | subject | RBF, Γ = {cfg.controller.adaptation_gain:g} (°) | "
          "no RBF, same gains (°) | ratio |")
    print("|---|---|---|---|---|")
    for plant_name, plant in (("default", PlantOptions()), ("ideal", PlantOptions.ideal())):
        for subject in ("none", "A", "B"):
            on = run_simulation(cfg, cycles=10, subject=subject, plant=plant).summary()
            off = run_simulation(cfg, cycles=10, subject=subject, plant=plant,
                                 rbf_enabled=False).summary()
            a = on["rms_error_deg_after_first_cycle"]
            b = off["rms_error_deg_after_first_cycle"]
            print(f"| {plant_name} | {subject} | {a:.3f} | {b:.3f} | {b / a:.1f} |")
    paper = paper_config(cfg)
    print("\nThe paper's values (`kneectl simulate --paper`: Γ = 0.01, θ = 0.01, the bare link, "
          "1 km/h, the ideal plant), 10 cycles:\n")
    print("| run | max \\|e\\| after cycle 1 (°) | RMS e (°) | RMS(f̂ - f)/RMS(f), cycle 10 | ‖Ŵ‖ |")
    print("|---|---|---|---|---|")
    for name, rbf in (("--paper", None), ("--paper --no-rbf", False)):
        s = run_simulation(paper, cycles=10, subject="none", speed_kph=1.0,
                           plant=PlantOptions.ideal(), rbf_enabled=rbf).summary()
        print(f"| {name} | {s['max_abs_error_deg_after_first_cycle']:.3f} | "
              f"{s['rms_error_deg_after_first_cycle']:.3f} | "
              f"{fmt(s['f_residual_rms_ratio_last_cycle'])} | {s['final_w_norm']:.2e} |")
    print()


def robustness(cfg: Config) -> None:
    print("### Robustness: subject A, 1 km/h, 10 cycles (the controller unchanged)\n")
    print("| plant | max \\|e\\| after cycle 3 (°) | RMS e after cycle 1 (°) | "
          "HF torque (N·m RMS) | RMS(f̂ - f)/RMS(f), cycle 10 | limited samples after cycle 1 |")
    print("|---|---|---|---|---|---|")
    rows: list[tuple[str, PlantOptions]] = [
        (f"delay {d} period{'s' if d != 1 else ''}", PlantOptions(delay_cycles=d))
        for d in (0, 1, 2, 3)
    ]
    rows += [
        ("plant inertia −30 %", PlantOptions(inertia_scale=0.7)),
        ("plant inertia +30 %", PlantOptions(inertia_scale=1.3)),
        ("gear Coulomb friction ×2", PlantOptions(coulomb_scale=2.0)),
        ("angle sensor noise 0.05° (σ)", PlantOptions(sensor_noise_deg=0.05)),
        ("ideal plant (paper)", PlantOptions.ideal()),
    ]
    for name, plant in rows:
        s = run_simulation(cfg, cycles=10, speed_kph=1.0, subject="A", plant=plant,
                           force=True).summary()
        limited = s["saturated_samples_after_first_cycle"] + s[
            "slew_limited_samples_after_first_cycle"]
        print(f"| {name} | {after(s['per_cycle_max_abs_error_deg'], 3):.3f} | "
              f"{s['rms_error_deg_after_first_cycle']:.3f} | "
              f"{s['torque_hf_rms_nm_after_first_cycle']:.3f} | "
              f"{s['f_residual_rms_ratio_last_cycle']:.3f} | {limited} |")
    noisy = PlantOptions(sensor_noise_deg=0.05)
    off = run_simulation(cfg, cycles=10, speed_kph=1.0, subject="A", rbf_enabled=False,
                         plant=noisy).summary()
    print(f"\nWith the noise and no RBF: HF torque {off['torque_hf_rms_nm_after_first_cycle']:.3f}"
          f" N·m RMS, max |e| after cycle 3 {after(off['per_cycle_max_abs_error_deg'], 3):.3f}°.")
    for tau2 in (0.003, 0.005):
        c = with_controller(cfg, tau2_s=tau2)
        s = run_simulation(c, cycles=10, speed_kph=1.0, subject="A", plant=noisy).summary()
        print(f"With the noise and τ2 = {tau2 * 1000:g} ms: HF torque "
              f"{s['torque_hf_rms_nm_after_first_cycle']:.3f} N·m RMS, max |e| after cycle 3 "
              f"{after(s['per_cycle_max_abs_error_deg'], 3):.3f}°.")
    print()


def gains(cfg: Config) -> None:
    ctl = cfg.controller
    person = cfg.plant.subjects["A"]
    wearer = WearerConfig(worn=True, height_m=person.height_m, mass_kg=person.mass_kg)
    excess = axis_model(cfg, wearer).inertia_kgm2 - nominal_model(cfg.model)[1].inertia_kgm2
    print("### The gains: subject A, 1 km/h, 20 cycles, default plant\n")
    print(f"Around the shipped c2 = {ctl.c2_nms_per_rad:g}, Γ = {ctl.adaptation_gain:g}, "
          f"τ2 = {ctl.tau2_s * 1000:g} ms; c1 = {ctl.c1_per_s:g} s⁻¹, J − M̂ = {excess:.2f} kg·m² "
          f"here: the learning condition is c2 > {ctl.c1_per_s * excess:.1f} N·m·s/rad.\n")
    print("| c2 (N·m·s/rad) | Γ | τ2 (ms) | max \\|e\\| cycle 2 (°) | cycle 20 (°) | ratio | "
          "RMS(f̂ - f)/RMS(f) | ‖Ŵ‖ change, cycles 16-20 | HF torque, cycles 2-20 (N·m) |")
    print("|---|---|---|---|---|---|---|---|---|")
    c2_0, gamma_0, tau2_0 = ctl.c2_nms_per_rad, ctl.adaptation_gain, ctl.tau2_s
    runs = [(c2, gamma_0, tau2_0) for c2 in (30.0, 40.0, 60.0, c2_0, 120.0)]
    runs += [(c2_0, g, tau2_0) for g in (4000.0, 8000.0, 16000.0, 48000.0)]
    runs += [(c2_0, gamma_0, tau2) for tau2 in (0.003, 0.005)]
    for c2, gamma, tau2 in runs:
        c = with_controller(cfg, c2_nms_per_rad=c2, adaptation_gain=gamma, tau2_s=tau2)
        s = run_simulation(c, cycles=20, speed_kph=1.0, subject="A").summary()
        m = s["per_cycle_max_abs_error_deg"]
        print(f"| {c2:g} | {gamma:g} | {tau2 * 1000:g} | {m[1]:.3f} | {m[19]:.3f} | "
              f"{m[19] / m[1]:.2f} | "
              f"{s['f_residual_rms_ratio_last_cycle']:.3f} | "
              f"{w_change_percent(s['per_cycle_w_norm']):.2f} % | "
              f"{s['torque_hf_rms_nm_after_first_cycle']:.3f} |")
    print()


def long_run(cfg: Config) -> None:
    s = run_simulation(cfg, cycles=100, speed_kph=1.0, subject="A").summary()
    print("### 100 cycles (280 s): subject A, 1 km/h, default plant\n")
    print("| cycle | max \\|e\\| (°) | ‖Ŵ‖ |")
    print("|---|---|---|")
    for c in (2, 10, 20, 50, 100):
        print(f"| {c} | {s['per_cycle_max_abs_error_deg'][c - 1]:.3f} | "
              f"{s['per_cycle_w_norm'][c - 1]:.1f} |")
    print(f"\nOver all 100: RMS(f̂ - f)/RMS(f) in cycle 100 "
          f"{s['f_residual_rms_ratio_last_cycle']:.3f}, torque above 8 Hz after cycle 1 "
          f"{s['torque_hf_rms_nm_after_first_cycle']:.3f} N·m RMS, largest ‖Ŵ‖ change over "
          f"cycles 96-100 {w_change_percent(s['per_cycle_w_norm']):.3f} % per cycle.\n")


def network(cfg: Config) -> None:
    print("### Without the acceleration direction: subject A, 1 km/h, 100 cycles\n")
    print("| network | nodes | max \\|e\\| cycle 20 / 100 (°) | RMS(f̂ - f)/RMS(f) cycle 20 / 100 "
          "| HF torque in cycle 2 / 20 / 100 (N·m RMS) | ‖Ŵ‖ cycle 20 / 100 |")
    print("|---|---|---|---|---|---|")
    rbf = cfg.controller.rbf
    one = Grid(start=0.0, stop=0.0, count=1)
    fine = replace(rbf, angle_centres_deg=Grid(start=-10.0, stop=70.0, count=33),
                   velocity_centres_dps=Grid(start=-250.0, stop=250.0, count=21),
                   angle_width_deg=2.5, velocity_width_dps=25.0)
    variants = (
        ("shipped: angle × velocity × ẍ1d", rbf),
        ("angle × velocity (five inputs)", replace(rbf, acceleration_centres_rad_s2=one)),
        ("finer angle × velocity (2.5°, 25 °/s)", replace(fine, acceleration_centres_rad_s2=one)),
    )
    for name, layout in variants:
        c = with_controller(cfg, rbf=layout)
        result = run_simulation(c, cycles=100, speed_kph=1.0, subject="A")
        cycle = result.cycle_index()
        hf = high_pass(result.column("torque_nm"), result.period_s)
        f_hat, f_true = result.column("f_hat_nm"), result.column("f_true_nm")

        def residual(k: int, f_hat: Any = f_hat, f_true: Any = f_true, cycle: Any = cycle) -> float:
            m = cycle == k - 1
            return rms(f_hat[m] - f_true[m]) / rms(f_true[m])

        s = result.summary()
        e, w = s["per_cycle_max_abs_error_deg"], s["per_cycle_w_norm"]
        print(f"| {name} | {layout.node_count} | {e[19]:.3f} / {e[99]:.3f} | "
              f"{residual(20):.3f} / {residual(100):.3f} | "
              f"{rms(hf[cycle == 1]):.3f} / {rms(hf[cycle == 19]):.3f} / "
              f"{rms(hf[cycle == 99]):.3f} | {w[19]:.1f} / {w[99]:.1f} |")
    print()


def limit(cfg: Config) -> None:
    print("### At the limit: subject B at 2 km/h, forced (the daemon refuses it), 10 cycles\n")
    print("| run | max \\|e\\| per cycle (°) | HF torque after cycle 1 (N·m) | "
          "saturated / slew-limited samples after cycle 1 |")
    print("|---|---|---|---|")
    for name, c in (("shipped", cfg),
                    ("no slew limit", with_controller(cfg, torque_slew_nm_per_ms=1e6)),
                    ("adaptation not frozen while limited",
                     with_controller(cfg, freeze_adaptation_when_saturated=False))):
        s = run_simulation(c, cycles=10, speed_kph=2.0, subject="B", force=True).summary()
        per_cycle = ", ".join(f"{e:.2f}" for e in s["per_cycle_max_abs_error_deg"])
        print(f"| {name} | {per_cycle} | {s['torque_hf_rms_nm_after_first_cycle']:.3f} | "
              f"{s['saturated_samples_after_first_cycle']} / "
              f"{s['slew_limited_samples_after_first_cycle']} |")
    print()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path)
    parser.add_argument("sections", nargs="*", choices=(*SECTIONS, []), metavar="SECTION",
                        help=f"one or more of {', '.join(SECTIONS)} (default: all)")
    args = parser.parse_args()
    cfg = load_config(args.config)
    chosen = args.sections or SECTIONS
    table = {"learning": learning, "tracking": tracking, "ablation": ablation,
             "robustness": robustness, "gains": gains, "long": long_run, "network": network,
             "limit": limit}
    for name in SECTIONS:
        if name in chosen:
            table[name](cfg)
    return 0


if __name__ == "__main__":
    sys.exit(main())
