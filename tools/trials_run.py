#!/usr/bin/env python3
"""Trials end to end: firmware_sim and `kneectl run` for ``--minutes``, ``--trials`` trials
(enable, a gait of ``--cycles`` at 1 km/h with subject A, disable) with idle READY time between
them; then the files: one .parquet and sidecar per trial, the sizes (MB per hour of gait),
and `kneectl plot` of each, timed.

    .venv/bin/python tools/trials_run.py [--minutes 10] [--trials 3] [--cycles 50] [--out DIR]

The daemon runs with the bench profile (etc/kneectl-bench.yaml). Markdown on stdout, for
docs/trials.md.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from kneectl import trials  # noqa: E402
from tests.busutil import running_firmware_sim, unique_bus_spec  # noqa: E402
from tests.integration.daemon_util import running_daemon  # noqa: E402

SPEED_KPH = 1.0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--trials", type=int, default=3)
    parser.add_argument("--cycles", type=int, default=50)
    parser.add_argument("--out", type=Path, default=ROOT / "out" / "trials_run")
    args = parser.parse_args()
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    spec = unique_bus_spec()
    t_start = time.monotonic()
    end = t_start + args.minutes * 60.0
    with (
        running_firmware_sim(spec, "--subject", "A", log_path=out / "sim.log"),
        running_daemon(spec, out) as daemon,
    ):
        telemetry = daemon.telemetry_dir
        for i in range(args.trials):
            # the idle time before each trial: what is left, shared out
            gait_s = args.cycles * 2.8 + 10.0
            left = end - time.monotonic() - (args.trials - i) * gait_s
            time.sleep(max(1.0, left / (args.trials - i + 1)))
            assert daemon.command("enable")["ok"]
            daemon.wait_state("ENABLED")
            reply = daemon.command("gait", speed_kph=SPEED_KPH, cycles=args.cycles)
            assert reply["ok"], reply
            daemon.wait_for(lambda s: s["state"] == "RUNNING", 5.0, "the gait to start")
            done = daemon.wait_for(lambda s: s["state"] != "RUNNING", gait_s + 30, "its end")
            print(
                f"trial {i + 1}: gait ended in {done['state']}, fault {done['fault']}",
                file=sys.stderr,
            )
            if done["state"] == "ENABLED":
                daemon.command("disable")
            for _ in range(10):  # after a fault: the leg, let go of, comes to rest first
                if daemon.status()["state"] == "READY":
                    break
                time.sleep(2.0)
                daemon.command("reset")
            daemon.wait_for(lambda s: s["state"] == "READY", 10.0, "READY")
        time.sleep(max(0.0, end - time.monotonic()))
    run_s = time.monotonic() - t_start
    found = trials.list_trials(telemetry)
    print(
        f"## Trials: {args.minutes:g} min, {len(found)} trials ({args.cycles} gait cycles "
        f"at {SPEED_KPH:g} km/h each), `tools/trials_run.py`\n"
    )
    load = Path("/proc/loadavg").read_text().split()[:3]
    print(f"run {run_s:.0f} s; load average at the end {' '.join(load)}\n")
    print(
        "| trial | duration (s) | rows | end | gait cycles | max / mean RMS error (°) | "
        "file (MB) | MB per hour | `kneectl plot` (s) |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    total_bytes = 0
    total_s = 0.0
    for t in found:
        info = t.info
        data = trials.trial_data_path(t.base)
        assert data is not None
        size = data.stat().st_size
        total_bytes += size
        total_s += float(info["duration_s"])
        t0 = time.perf_counter()
        proc = subprocess.run(
            [sys.executable, "-m", "kneectl", "plot", str(data), "--out", str(out / "figures")],
            capture_output=True,
            text=True,
            check=False,
        )
        plot_s = time.perf_counter() - t0
        assert proc.returncode == 0, proc.stderr
        cycles = info.get("gait_cycles", [])
        worst = max((c["max_abs_error_deg"] for c in cycles), default=float("nan"))
        rms = sum(c["rms_error_deg"] for c in cycles) / max(1, len(cycles))
        print(
            f"| {t.name} | {info['duration_s']:.1f} | {info['rows']} | {info['end_reason']} | "
            f"{len(cycles)} | {worst:.2f} / {rms:.3f} | {size / 1e6:.2f} | "
            f"{size / 1e6 / (float(info['duration_s']) / 3600):.1f} | {plot_s:.1f} |"
        )
    idle = sorted(telemetry.glob("kneectl-*.csv"))
    idle_bytes = sum(p.stat().st_size for p in idle)
    print(
        f"\nall trials: {total_bytes / 1e6:.2f} MB for {total_s:.0f} s of trial, "
        f"{total_bytes / 1e6 / (total_s / 3600):.1f} MB per hour; idle heartbeat CSV "
        f"{idle_bytes / 1e6:.3f} MB; the directory {trials.directory_bytes(telemetry) / 1e6:.2f} MB"
    )
    (out / "summary.json").write_text(json.dumps([t.info | {"config": None} for t in found]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
