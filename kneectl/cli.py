"""The ``kneectl`` command line."""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from kneectl import __version__
from kneectl.config import ConfigError, load_config
from kneectl.daemon.client import DaemonUnavailableError

__all__ = ["main"]

EXIT_USAGE = 2
EXIT_SIGPIPE = 128 + 13  # what a shell reports for a command ended by SIGPIPE

# Modules that add subcommands: each has ``register(subparsers)``; the parser they add sets
# ``func`` to a callable taking the parsed arguments and returning the exit status.
COMMAND_MODULES: tuple[str, ...] = (
    "kneectl.daemon.cli",
    "kneectl.demo",
    "kneectl.design.cli",
    "kneectl.research",
    "kneectl.doctor",
)
# The daemon and the commands that talk to it need kneectl.daemon.cli alone: not the other
# modules' imports (numba, which an operator's `kneectl status` has no cache directory for),
# nor their time at the daemon's start-up (docs/deployment.md). tests/kneectl/test_cli.py
# checks that these are the commands kneectl.daemon.cli registers.
DAEMON_COMMANDS = frozenset(
    {"run", "status", "enable", "disable", "stop", "reset", "gait", "jog"}
)


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected at least 1, got {value}")
    return value


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value > 0.0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text}")
    return value


def _non_negative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected 0 or more, got {value}")
    return value


def _non_negative_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 0.0 <= value < float("inf"):
        raise argparse.ArgumentTypeError(f"expected a finite number, 0 or more, got {text}")
    return value


EXIT_REFUSED = 1  # the gait is inadmissible (as the daemon would refuse it)


def _add_simulate(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "simulate",
        help="closed-loop simulation: the adaptive controller against firmware_sim's plant",
        description="Run the adaptive controller at the loop period against the true plant "
        "(RK4 under zero-order-hold torque) and report the tracking error and what the RBF "
        "network learned. The plant is firmware_sim's unless --ideal: the drive train, one "
        "period of bus delay, the readings quantised as the bus carries them. A gait the "
        "daemon would refuse (predicted torque or knee speed above the configured fraction "
        "of the limits) is refused here too, unless --force.",
    )
    p.add_argument(
        "--config",
        type=Path,
        help="config file (default: $KNEECTL_CONFIG, "
        "/etc/kneectl/kneectl.yaml, then the source tree's etc/kneectl.yaml)",
    )
    p.add_argument("--cycles", type=_positive_int, help="gait cycles (default: config)")
    p.add_argument(
        "--speed-kph", type=_positive_float, help="walking speed, km/h (default: config)"
    )
    p.add_argument(
        "--subject",
        choices=("none", "A", "B", "C"),
        help="wearer of paper Table 1 (default: config plant.subject)",
    )
    p.add_argument("--no-rbf", action="store_true", help="ablation: f̂ = 0, no adaptation")
    p.add_argument(
        "--ideal",
        action="store_true",
        help="the paper's plant: no drive train, no bus delay, exact readings",
    )
    p.add_argument(
        "--delay-cycles",
        type=_non_negative_int,
        help="torque reaches the plant this many periods late (default: 1, the bus; "
        "0 with --ideal)",
    )
    p.add_argument(
        "--sensor-noise-deg",
        type=_non_negative_float,
        help="Gaussian noise on the measured angle, ° (default: config sensor.noise_deg)",
    )
    p.add_argument(
        "--paper",
        action="store_true",
        help="the paper's section 5.1: Γ = 0.01, θ = 0.01, the bare link (subject none), "
        "1 km/h, the ideal plant (explicit options still apply)",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="run a gait the daemon would refuse (research only: the figures say so)",
    )
    p.add_argument("--out", type=Path, help="write samples.csv, summary.json and PNGs here")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.set_defaults(func=_cmd_simulate)


def _simulate_report(s: dict[str, Any]) -> str:
    def deg(key: str) -> str:
        value = s[key]
        return f"{value:.3f}°" if isinstance(value, float) else "n/a (one cycle)"

    def number(value: object, unit: str) -> str:
        return f"{value:.3f} {unit}" if isinstance(value, float) else "n/a"

    torque_after = s["max_abs_torque_nm_after_first_cycle"]
    after = f"{torque_after:.1f} N·m" if isinstance(torque_after, float) else "n/a"
    plant = s["plant"]
    kind = (
        f"drive train {'on' if plant['drive_train'] else 'off'}, "
        f"{plant['delay_cycles']} period(s) of delay, "
        f"readings {'quantised' if plant['quantised'] else 'exact'}"
    )
    feasibility = s["feasibility"]
    lines = [
        f"{s['cycles']} gait cycles of {s['cycle_s']:.3f} s at {s['speed_kph']:g} km/h, "
        f"subject {s['subject']}, RBF {'on' if s['rbf'] else 'off'} "
        f"(Γ = {s['adaptation_gain']:g}, θ = {s['sigma_modification']:g}): "
        f"{s['samples']} samples",
        f"  plant: {kind}",
    ]
    if feasibility["forced"]:
        lines.append(f"  FORCED (the daemon would refuse it): {feasibility['reason']}")
    per_cycle = s["per_cycle_max_abs_error_deg"]
    shown = ", ".join(f"{e:.3f}" for e in per_cycle[:12]) + (" ..." if len(per_cycle) > 12 else "")
    lines += [
        f"  after the first cycle: max |e| = {deg('max_abs_error_deg_after_first_cycle')}, "
        f"RMS e = {deg('rms_error_deg_after_first_cycle')}",
        f"  max |e| per cycle (°): {shown}",
        f"  last cycle: max |e| = {deg('max_abs_error_deg_last_cycle')}, "
        f"RMS(f̂ - f)/RMS(f) = {number(s['f_residual_rms_ratio_last_cycle'], '')}".rstrip(),
        f"  max |u| = {s['max_abs_torque_nm']:.1f} N·m ({after} after the first cycle; "
        f"limit {s['torque_limit_nm']:g} N·m), torque above 8 Hz after the first cycle: "
        f"{number(s['torque_hf_rms_nm_after_first_cycle'], 'N·m RMS')}",
    ]
    return "\n".join(lines)


def _cmd_simulate(args: argparse.Namespace) -> int:
    from kneectl.simulate import (
        InadmissibleGaitError,
        PlantOptions,
        paper_config,
        run_simulation,
        write_csv,
    )

    cfg = load_config(args.config)
    subject, speed = args.subject, args.speed_kph
    ideal = args.ideal
    if args.paper:
        cfg = paper_config(cfg)
        subject = "none" if subject is None else subject
        speed = 1.0 if speed is None else speed
        ideal = True
    base = PlantOptions.ideal() if ideal else PlantOptions()
    plant = PlantOptions(
        drive_train=base.drive_train,
        delay_cycles=base.delay_cycles if args.delay_cycles is None else args.delay_cycles,
        quantised=base.quantised,
        sensor_noise_deg=base.sensor_noise_deg
        if args.sensor_noise_deg is None
        else args.sensor_noise_deg,
    )
    try:
        result = run_simulation(
            cfg,
            cycles=args.cycles,
            speed_kph=speed,
            subject=subject,
            rbf_enabled=False if args.no_rbf else None,
            plant=plant,
            force=args.force,
        )
    except InadmissibleGaitError as exc:
        print(f"kneectl simulate: {exc}", file=sys.stderr)
        return EXIT_REFUSED
    except ValueError as exc:
        print(f"kneectl simulate: {exc}", file=sys.stderr)
        return EXIT_USAGE
    summary = result.summary()
    if args.out is not None:
        from kneectl.plotting import plot_tracking

        args.out.mkdir(parents=True, exist_ok=True)
        write_csv(result, args.out / "samples.csv")
        (args.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        title = (
            f"{result.speed_kph:g} km/h, subject {result.subject}, "
            f"{'RBF' if result.rbf_enabled else 'no RBF'}"
        )
        plot_tracking(
            args.out,
            result.column("t_s"),
            result.column("desired_deg"),
            result.column("actual_deg"),
            result.column("torque_nm"),
            title,
        )
    if args.json:
        print(json.dumps(summary))
    else:
        print(_simulate_report(summary))
        if args.out is not None:
            print(f"  samples, summary and figures in {args.out}/")
    return 0


def build_parser(modules: Sequence[str] = COMMAND_MODULES) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="kneectl",
        description="Control software of the adaptive knee exoskeleton.",
    )
    parser.add_argument("--version", action="version", version=f"kneectl {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    _add_simulate(sub)
    for name in modules:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    daemon_only = bool(argv) and argv[0] in DAEMON_COMMANDS
    parser = build_parser(("kneectl.daemon.cli",) if daemon_only else COMMAND_MODULES)
    args = parser.parse_args(argv)
    try:
        code: int = args.func(args)
        sys.stdout.flush()  # a closed pipe is found here, not in the interpreter's exit
    except ConfigError as exc:
        print(f"kneectl: config error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except PermissionError as exc:
        print(f"kneectl: {exc}", file=sys.stderr)
        return 1
    except DaemonUnavailableError as exc:  # it went away mid-command (a connection reset)
        print(f"kneectl: the daemon went away before it answered: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        # the reader went away (`kneectl status | head -3`): end quietly, and keep Python's
        # flush of stdout at exit from raising again (the recipe of the signal module's docs)
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return EXIT_SIGPIPE
    return code


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
