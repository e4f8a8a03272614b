#!/usr/bin/env python3
"""What `kneectl run --bus-log` costs: the daemon enabled and holding for ``--seconds``, without
and with a bus log, alternating ``--runs`` times; per run the daemon's CPU time per second
(/proc/PID/stat) and the cycle's wake latency and work time (median, p99) from its trial.

    .venv/bin/python tools/bench_bus_log.py [--seconds 20] [--runs 2] [--suffix .log]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from kneectl import trials  # noqa: E402
from tests.busutil import running_firmware_sim, unique_bus_spec  # noqa: E402
from tests.integration.daemon_util import running_daemon  # noqa: E402


def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def one(seconds: float, suffix: str | None) -> dict[str, float]:
    spec = unique_bus_spec()
    with tempfile.TemporaryDirectory() as tmp:
        tmp_path = Path(tmp)
        args = ("--bus-log", str(tmp_path / f"run{suffix}")) if suffix else ()
        with (
            running_firmware_sim(spec, log_path=tmp_path / "sim.log"),
            running_daemon(spec, tmp_path, args=args) as daemon,
        ):
            assert daemon.command("enable")["ok"]
            daemon.wait_state("ENABLED")
            c0, t0 = cpu_s(daemon.proc.pid), time.monotonic()
            time.sleep(seconds)
            c1, t1 = cpu_s(daemon.proc.pid), time.monotonic()
            daemon.command("disable")
            daemon.wait_state("READY")
        (trial,) = trials.list_trials(daemon.telemetry_dir)
        rows = trials.read_trial(trial.base)
        size = (tmp_path / f"run{suffix}").stat().st_size if suffix else 0
    rows = rows[rows["state"] == 3]  # ENABLED
    return {
        "cpu_per_s": (c1 - c0) / (t1 - t0),
        "wake_p50": float(np.percentile(rows["wake_latency_us"], 50)),
        "wake_p99": float(np.percentile(rows["wake_latency_us"], 99)),
        "work_p50": float(np.percentile(rows["work_us"], 50)),
        "work_p99": float(np.percentile(rows["work_us"], 99)),
        "log_mb_per_min": size / 1e6 / (seconds / 60),
    }


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--runs", type=int, default=2)
    p.add_argument("--suffix", default=".log", choices=(".log", ".asc"))
    a = p.parse_args()
    print(f"load at the start: {Path('/proc/loadavg').read_text().split()[:3]}\n")
    print(
        "| run | bus log | daemon CPU (s/s) | wake p50 / p99 (µs) | work p50 / p99 (µs) "
        "| log (MB/min) |"
    )
    print("|---|---|---|---|---|---|")
    for i in range(a.runs):
        for suffix in (None, a.suffix):
            r = one(a.seconds, suffix)
            print(
                f"| {i + 1} | {suffix or 'none'} | {r['cpu_per_s']:.3f} | "
                f"{r['wake_p50']:.0f} / {r['wake_p99']:.0f} | {r['work_p50']:.0f} / "
                f"{r['work_p99']:.0f} | {r['log_mb_per_min']:.2f} |",
                flush=True,
            )
    print(f"\nload at the end: {Path('/proc/loadavg').read_text().split()[:3]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
