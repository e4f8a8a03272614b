"""``kneectl trials`` and ``kneectl plot TRIAL``: the trials on disk, and their figures.

The figures of a trial (docs/figures.md shows one of each, with the commands):

- ``gait``: knee angle and tracking error against % of the gait cycle, every cycle overlaid,
  mean ± SD;
- ``cycles``: max and RMS tracking error per gait cycle against the cycle's number;
- ``adaptation``: the network's f̂ and ‖Ŵ‖ over time;
- ``torque``: commanded and measured torque over time (its high-frequency RMS in the title,
  kneectl.control.metrics.torque_hf_rms_nm);
- ``angles``: the sensor's and the motor encoder's joint angle over time, and their difference;
- ``timing``: histograms of the cycle's wake latency and work time.

Every time plot marks the cycles with a missing drive PDO (torque held), a missing sensor PDO,
and each fault; every title carries the trial, subject, speed, date and version.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["FIGURES", "plot_trial", "register"]

FIGURES = ("gait", "cycles", "adaptation", "torque", "angles", "timing")
RUNNING = 4  # State.RUNNING (kneectl/daemon/layout.py), without importing numba here
MISSING_DRIVE_TPDO1 = 1  # bit 0 of the `missing` column: the drive's TPDO1 (torque held)
MISSING_SENSOR_TPDO1 = 4  # bit 2: the sensor's TPDO1
GAIT_BINS = 101  # 0 %, 1 %, ... 100 % of the cycle


def _title(info: dict[str, Any], what: str) -> str:
    subject = info.get("subject", {}) or {}
    label = subject.get("label") or "no label"
    gaits = [m for m in info.get("motions", []) if m.get("kind") == "gait"]
    speeds = sorted({m.get("speed_kph") for m in gaits if m.get("speed_kph") is not None})
    speed = ", ".join(f"{s:g} km/h" for s in speeds) if speeds else "no gait"
    return (
        f"{what}\n{info.get('trial', '?')} · subject {label} · {speed} · "
        f"{info.get('start_utc', '?')} · kneectl {info.get('version', '?')}"
    )


def _mark_events(ax: Any, rows: np.ndarray, info: dict[str, Any]) -> None:
    """Missing-PDO cycles as ticks along the bottom, faults as vertical lines (legend)."""
    t = rows["t_s"]
    drive = t[(rows["missing"].astype(np.int64) & MISSING_DRIVE_TPDO1) != 0]
    sensor = t[(rows["missing"].astype(np.int64) & MISSING_SENSOR_TPDO1) != 0]
    transform = ax.get_xaxis_transform()
    if len(drive):
        ax.plot(
            drive,
            np.full(len(drive), 0.02),
            "|",
            color="tab:red",
            ms=8,
            transform=transform,
            label=f"drive PDO missing, torque held ({len(drive)})",
        )
    if len(sensor):
        ax.plot(
            sensor,
            np.full(len(sensor), 0.06),
            "|",
            color="tab:purple",
            ms=8,
            transform=transform,
            label=f"sensor PDO missing ({len(sensor)})",
        )
    for i, fault in enumerate(info.get("faults", [])):
        ax.axvline(
            float(fault["t_s"]),
            color="black",
            ls="--",
            lw=1,
            label=f"fault: {fault.get('name', fault.get('text', '?'))}" if i < 3 else None,
        )


def _gait_cycles(rows: np.ndarray, info: dict[str, Any]) -> list[np.ndarray]:
    """The row indices of each completed gait cycle (its end from the sidecar)."""
    t = rows["t_s"]
    out = []
    for c in info.get("gait_cycles", []):
        gait: dict[str, Any] = next(
            (m for m in info.get("motions", []) if m.get("index") == c["gait"]), {}
        )
        cycle_s = gait.get("cycle_s")
        if not cycle_s:
            continue
        idx = np.flatnonzero((t > c["t_end_s"] - cycle_s) & (t <= c["t_end_s"]))
        if len(idx) > 10:
            out.append(idx)
    return out


def _resample(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    phase = np.linspace(0.0, 100.0, GAIT_BINS)
    out: np.ndarray = np.interp(phase, 100.0 * (x - x[0]) / (x[-1] - x[0]), y)
    return out


def plot_trial(path: Path, out_dir: Path, fmt: str = "png", dpi: int = 120) -> list[Path]:
    """Write the trial's figures into ``out_dir``; their paths."""
    from kneectl import trials

    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise RuntimeError("plots need matplotlib: pip install 'kneectl[plot]'") from exc

    rows = trials.read_trial(path)
    info = trials.read_sidecar(path)
    if not len(rows):
        raise ValueError(f"{path}: the trial has no rows")
    base = info.get("trial", path.stem)
    out_dir.mkdir(parents=True, exist_ok=True)
    t = rows["t_s"]
    written: list[Path] = []

    def save(fig: Any, name: str) -> None:
        p = out_dir / f"{base}-{name}.{fmt}"
        fig.savefig(p, dpi=dpi, format=fmt)
        plt.close(fig)
        written.append(p)

    # gait: angle and error against % of the cycle, overlaid, mean ± SD
    cycles = _gait_cycles(rows, info)
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 7), sharex=True, layout="constrained")
    phase = np.linspace(0.0, 100.0, GAIT_BINS)
    if cycles:
        actual = np.array([_resample(t[i], rows["actual_deg"][i]) for i in cycles])
        desired = np.array([_resample(t[i], rows["desired_deg"][i]) for i in cycles])
        error = np.array([_resample(t[i], rows["z1_deg"][i]) for i in cycles])
        for k, (y, e) in enumerate(zip(actual, error, strict=True)):
            a1.plot(
                phase,
                y,
                color="tab:blue",
                alpha=0.25,
                lw=0.8,
                label="each cycle, measured" if k == 0 else None,
            )
            a2.plot(
                phase,
                e,
                color="tab:orange",
                alpha=0.25,
                lw=0.8,
                label="each cycle" if k == 0 else None,
            )
        for ax, y, color, what in (
            (a1, actual, "tab:blue", "measured"),
            (a2, error, "tab:orange", "error"),
        ):
            m, s = y.mean(axis=0), y.std(axis=0)
            ax.fill_between(phase, m - s, m + s, color=color, alpha=0.3, label=f"{what} mean ± SD")
            ax.plot(phase, m, color=color, lw=2, label=f"{what} mean")
        a1.plot(phase, desired.mean(axis=0), "k--", lw=1.5, label="desired")
    else:
        a1.text(
            0.5, 0.5, "no completed gait cycle in this trial", ha="center", transform=a1.transAxes
        )
    a1.set_ylabel("knee angle (°)")
    a2.set_ylabel("tracking error z1 (°)")
    a2.set_xlabel("gait cycle (%)")
    for ax in (a1, a2):
        ax.grid(alpha=0.3)
        if cycles:
            ax.legend(loc="upper right", fontsize=8)
    fig.suptitle(
        _title(info, f"Angle and error over the gait cycle ({len(cycles)} cycles)"), fontsize=10
    )
    save(fig, "gait")

    # cycles: max and RMS error per cycle
    fig, ax = plt.subplots(figsize=(9, 4.5), layout="constrained")
    per = info.get("gait_cycles", [])
    if per:
        n = np.arange(1, len(per) + 1)
        ax.plot(n, [c["max_abs_error_deg"] for c in per], "o-", label="max |z1|")
        ax.plot(n, [c["rms_error_deg"] for c in per], "s-", label="RMS z1")
        ax.legend()
    else:
        ax.text(
            0.5, 0.5, "no completed gait cycle in this trial", ha="center", transform=ax.transAxes
        )
    ax.set_xlabel("gait cycle (number in the trial)")
    ax.set_ylabel("tracking error (°)")
    ax.grid(alpha=0.3)
    ax.set_title(_title(info, "Tracking error per gait cycle"), fontsize=10)
    save(fig, "cycles")

    # adaptation: f̂ and ‖Ŵ‖
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(10, 6), sharex=True, layout="constrained")
    a1.plot(t, rows["f_hat_nm"], lw=0.7, label="f̂ (network output)")
    a1.set_ylabel("f̂ (N·m)")
    a2.plot(t, rows["w_norm"], lw=1.0, color="tab:green", label="‖Ŵ‖")
    a2.set_ylabel("‖Ŵ‖ (N·m)")
    a2.set_xlabel("loop time (s)")
    for ax in (a1, a2):
        _mark_events(ax, rows, info)
        ax.grid(alpha=0.3)
        ax.legend(loc="upper left", fontsize=8)
    fig.suptitle(_title(info, "The network's estimate and weights"), fontsize=10)
    save(fig, "adaptation")

    # torque: commanded and measured
    from kneectl.control.metrics import torque_hf_rms_nm

    period_s = float(info.get("period_s", 0.001))
    on = rows["state"] >= 2
    hf = torque_hf_rms_nm(rows["u_nm"], period_s) if len(rows) > 10 else float("nan")
    fig, ax = plt.subplots(figsize=(10, 4.5), layout="constrained")
    ax.plot(t, rows["u_nm"], lw=0.8, label="commanded u")
    ax.plot(t, rows["torque_actual_nm"], lw=0.8, alpha=0.8, label="measured (0x6077)")
    _mark_events(ax, rows, info)
    ax.set_xlabel("loop time (s)")
    ax.set_ylabel("joint torque (N·m)")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title(
        _title(
            info,
            f"Torque (high-frequency RMS of u: {hf:.3f} N·m, "
            f"{int(on.sum())} cycles with torque on)",
        ),
        fontsize=10,
    )
    save(fig, "torque")

    # angles: sensor vs encoder
    fig, (a1, a2) = plt.subplots(
        2, 1, figsize=(10, 6), sharex=True, layout="constrained", height_ratios=(2, 1)
    )
    a1.plot(t, rows["actual_deg"], lw=0.8, label="angle sensor")
    a1.plot(t, rows["encoder_angle_deg"], lw=0.8, ls="--", label="motor encoder / gear")
    a1.plot(t, rows["desired_deg"], lw=0.8, color="gray", alpha=0.7, label="desired")
    a1.set_ylabel("knee angle (°)")
    a2.plot(
        t,
        rows["actual_deg"] - rows["encoder_angle_deg"],
        lw=0.7,
        color="tab:red",
        label="sensor − encoder",
    )
    a2.set_ylabel("difference (°)")
    a2.set_xlabel("loop time (s)")
    for ax in (a1, a2):
        _mark_events(ax, rows, info)
        ax.grid(alpha=0.3)
        ax.legend(loc="upper left", fontsize=8)
    fig.suptitle(_title(info, "Joint angle: sensor and encoder"), fontsize=10)
    save(fig, "angles")

    # timing: histograms
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4.5), layout="constrained")
    for ax, col, what in ((a1, "wake_latency_us", "wake latency"), (a2, "work_us", "work time")):
        v = rows[col]
        p50, p99 = np.percentile(v, [50, 99])
        ax.hist(v, bins=100, color="tab:blue", alpha=0.8, label=f"{len(v)} cycles")
        ax.axvline(p50, color="black", lw=1, label=f"median {p50:.0f} µs")
        ax.axvline(p99, color="tab:red", lw=1, label=f"p99 {p99:.0f} µs, max {v.max():.0f} µs")
        ax.set_yscale("log")
        ax.set_xlabel(f"{what} (µs)")
        ax.set_ylabel("cycles (count, log scale)")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    fig.suptitle(_title(info, "Cycle timing: deadline → awake, SYNC → RPDO sent"), fontsize=10)
    save(fig, "timing")
    return written


# --- the commands ----------------------------------------------------------------------


def _cmd_plot(args: argparse.Namespace) -> int:
    from kneectl import trials

    path: Path = args.trial
    if path.is_dir():  # the newest trial in a telemetry directory
        found = trials.list_trials(path)
        if not found:
            print(f"kneectl plot: no trial in {path}", file=sys.stderr)
            return 2
        path = found[-1].base
    t0 = time.perf_counter()
    try:
        paths = plot_trial(path, args.out or path.parent, args.format, args.dpi)
    except (OSError, ValueError, KeyError) as exc:
        print(f"kneectl plot: cannot plot {path}: {exc}", file=sys.stderr)
        return 2
    for p in paths:
        print(p)
    print(f"{len(paths)} figures in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return 0


def _cmd_trials(args: argparse.Namespace) -> int:
    from kneectl import trials
    from kneectl.config import load_config

    directory = args.dir or Path(load_config(args.config).daemon.telemetry_dir)
    found = trials.list_trials(directory)
    total = trials.directory_bytes(directory)
    print(f"{len(found)} trials in {directory}, {total / 1e6:.1f} MB in all")
    for tr in found:
        info = tr.info
        gaits = [m for m in info.get("motions", []) if m.get("kind") == "gait"]
        jogs = [m for m in info.get("motions", []) if m.get("kind") == "jog"]
        cycles = info.get("gait_cycles", [])
        worst = max((c["max_abs_error_deg"] for c in cycles), default=None)
        print(
            f"{tr.name}  {info.get('start_utc', '?')}  {info.get('duration_s') or 0:7.1f} s  "
            f"{tr.bytes / 1e6:6.2f} MB  {_format(info):7s}  "
            f"end: {info.get('end_reason', 'open')}  gaits {len(gaits)} ({len(cycles)} cycles"
            + (f", max |e| {worst:.2f}°" if worst is not None else "")
            + f")  jogs {len(jogs)}  faults {len(info.get('faults', []))}"
        )
    return 0


def _format(info: dict[str, Any]) -> str:
    """parquet; npy once packed without pyarrow; raw while open or being packed (or left by a
    killed daemon: the next start packs it)."""
    return str(info["format"]) if "gait_cycles" in info else "raw"


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("trials", help="list the trials in the telemetry directory")
    p.add_argument(
        "--dir", type=Path, help="telemetry directory (default: config daemon.telemetry_dir)"
    )
    p.add_argument("--config", type=Path)
    p.set_defaults(func=_cmd_trials)

    p = sub.add_parser("plot", help="a trial's research figures (docs/figures.md)")
    p.add_argument(
        "trial", type=Path, help="a trial's .parquet, .npy or .json (or a directory: its newest)"
    )
    p.add_argument("--out", type=Path, help="directory for the figures (default: beside the trial)")
    p.add_argument("--format", choices=("png", "svg", "pdf"), default="png")
    p.add_argument("--dpi", type=int, default=120)
    p.set_defaults(func=_cmd_plot)
