#!/usr/bin/env python3
"""Continuous gait against firmware_sim: how often the drive's and sensor's TPDOs are all in
the daemon's receive window, and how long a config's limits hold.

    .venv/bin/python tools/gait_timing.py [--minutes 10] [--runs 1] [--shipped-limits]
                                          [--sim-arg=--no-wire-time] [--hold]
                                          [--fuzz-rate 5000]

firmware_sim (its defaults: the CAN wire model on, SCHED_FIFO 50) and `kneectl run` (SCHED_FIFO
80) on a fresh bus, enabled, walking gait after gait at 1 km/h with subject A for
``--minutes`` or until the daemon faults. The daemon's config is the bench profile at the
shipped `daemon.rx_window_s` (0.8 ms); with ``--shipped-limits`` the profile's tolerances go
back to etc/kneectl.yaml's (the exoskeleton's), and the run ends at the first fault: the
minutes it took and the fault's row are the figure. From the telemetry of each run: the
cycles whose three TPDOs were all in the window, SYNC → last TPDO as the daemon measures it
(``rx_us``), the cycles the loop itself missed. ``--hold``: enabled and holding, no gait;
``--fuzz-rate R``: tools/can_fuzz.py in benign mode, R frames a second, the whole time.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from kneectl.bus.timing import cycle_answer_wire_s  # noqa: E402
from kneectl.config import BENCH_PROFILE, load_config, profile_changes  # noqa: E402
from kneectl.trials import read_run_of  # noqa: E402
from tests.busutil import running_firmware_sim, unique_bus_spec  # noqa: E402
from tests.integration.daemon_util import running_daemon  # noqa: E402

GAIT_CYCLES = 200  # per gait command (daemon.max_gait_cycles is 1000)


def shipped_limits() -> dict[str, Any]:
    """The exoskeleton's values of the keys the bench profile loosens."""
    shipped = load_config()
    out = {}
    for key in profile_changes(BENCH_PROFILE):
        section, name = key.split(".")
        out[key] = getattr(getattr(shipped, section), name)
    return out


def one_run(
    minutes: float, edits: dict[str, Any], sim_args: list[str], hold: bool, fuzz_rate: float
) -> dict[str, Any]:
    spec = unique_bus_spec()
    fault: dict[str, Any] | None = None
    fuzzed: dict[str, Any] | None = None
    with tempfile.TemporaryDirectory() as tmp:
        tmp_path = Path(tmp)
        with (
            running_firmware_sim(spec, "--subject", "A", *sim_args, log_path=tmp_path / "sim.log"),
            running_daemon(spec, tmp_path, edits=edits) as daemon,
        ):
            if not daemon.command("enable")["ok"]:
                raise RuntimeError("enable refused")
            daemon.wait_state("ENABLED")
            start_s = daemon.status()["loop_time_s"]
            fuzz = None
            if fuzz_rate:
                fuzz = subprocess.Popen(
                    [sys.executable, str(ROOT / "tools" / "can_fuzz.py"), "--bus", str(spec),
                     "--mode", "benign", "--rate", str(fuzz_rate),
                     "--seconds", str(minutes * 60.0)],
                    stdout=subprocess.PIPE, text=True,
                )
            end = time.monotonic() + minutes * 60.0
            while time.monotonic() < end:
                status = daemon.status()
                if status["state"] == "FAULT":
                    fault = {**status["fault"], "after_min": (status["loop_time_s"] - start_s) / 60}
                    break
                if status["state"] == "ENABLED" and not hold:
                    reply = daemon.command("gait", speed_kph=1.0, cycles=GAIT_CYCLES)
                    if not reply["ok"]:
                        raise RuntimeError(f"gait refused: {reply}")
                time.sleep(0.5)
            if fuzz is not None:
                if fault is not None:
                    fuzz.terminate()
                output, _ = fuzz.communicate(timeout=120)
                fuzzed = json.loads(output) if output.strip() else {"total": "stopped early"}
            data = read_run_of(daemon.telemetry_file())
    walking = data[data["t_s"] >= start_s]
    complete = walking["missing"] == 0
    rx_us = walking["rx_us"][complete]
    return {
        "cycles": int(walking.size),
        "all_tpdos_in_window": float(np.mean(complete)),
        "cycles_with_a_tpdo_missing": int(np.sum(~complete)),
        "loop_missed_cycles": int(np.sum(np.diff(walking["cycle"]) - 1)),
        "rx_us_median_p99_p999_max": [round(float(v), 1) for v in
                                      (*np.percentile(rx_us, [50, 99, 99.9]), rx_us.max())],
        "fault": fault,
        "fuzz": fuzzed,
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    p.add_argument("--minutes", type=float, default=10.0)
    p.add_argument("--runs", type=int, default=1)
    p.add_argument("--shipped-limits", action="store_true",
                   help="the exoskeleton's tolerances (etc/kneectl.yaml), until the first fault")
    p.add_argument("--sim-arg", action="append", default=[], metavar="ARG",
                   help="an extra firmware-sim argument, e.g. --sim-arg=--no-wire-time")
    p.add_argument("--hold", action="store_true", help="enabled and holding, no gait")
    p.add_argument("--fuzz-rate", type=float, default=0.0,
                   help="benign CAN fuzzing (tools/can_fuzz.py) at this many frames a second")
    p.add_argument("--json", type=Path)
    args = p.parse_args()
    edits = shipped_limits() if args.shipped_limits else {}
    cfg = load_config(BENCH_PROFILE)
    runs = []
    for k in range(args.runs):
        loadavg = list(Path("/proc/loadavg").read_text().split()[:3])
        result = one_run(args.minutes, edits, args.sim_arg, args.hold, args.fuzz_rate)
        run = {"run": k + 1, "loadavg_start": loadavg, **result}
        runs.append(run)
        print(json.dumps(run), file=sys.stderr)
    what = "holding" if args.hold else "gait"
    noise = f", benign CAN fuzzing at {args.fuzz_rate:g}/s" if args.fuzz_rate else ""
    print(f"## {what} against firmware_sim{noise}: {args.minutes:g} min per run, "
          f"{'shipped limits' if args.shipped_limits else 'bench profile'}, "
          f"rx window {cfg.daemon.rx_window_s * 1e6:.0f} µs, wire time of the answer "
          f"{cycle_answer_wire_s(cfg.bus.bitrate) * 1e6:.0f} µs, simulator args "
          f"{' '.join(args.sim_arg) or '(defaults)'}\n")
    print("| run | load avg (start) | cycles | all TPDOs in the window | SYNC → last TPDO µs "
          "median / p99 / p99.9 / max | loop's missed cycles | first fault | fuzz frames sent |")
    print("|---|---|---|---|---|---|---|---|")
    for r in runs:
        fault = r["fault"]
        fault_text = (f"{fault['reason']} after {fault['after_min']:.1f} min ({fault['text']})"
                      if fault else "none")
        print(f"| {r['run']} | {' '.join(r['loadavg_start'])} | {r['cycles']} | "
              f"{r['all_tpdos_in_window']:.4%} | "
              f"{' / '.join(f'{v:g}' for v in r['rx_us_median_p99_p999_max'])} | "
              f"{r['loop_missed_cycles']} | {fault_text} | "
              f"{r['fuzz']['total'] if r['fuzz'] else ''} |")
    if args.json:
        args.json.write_text(json.dumps(runs, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
