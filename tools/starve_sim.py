#!/usr/bin/env python3
"""firmware_sim starved of CPU in a gait: how late the daemon's torque reaches the leg.

    .venv/bin/python tools/starve_sim.py [--busy 0.9] [--seconds 0.6] [--runs 3]
                                         [--no-wire-time]

firmware_sim (subject A, SCHED_FIFO 50) and `kneectl run` on a fresh bus, enabled, a gait at
1 km/h; the daemon pinned to one CPU and the simulator to another; then a SCHED_FIFO 60
process on the simulator's CPU busy ``--busy`` of every millisecond for ``--seconds``. From
the daemon's telemetry over the starved stretch: the cycles with a PDO missing, the torque
lag (the shift, in periods, at which the torque the drive reports in its fresh TPDOs best
matches the torque the daemon asked for; 2 when nothing is late: RPDO after SYNC k, applied
at SYNC k+1, reported at SYNC k+2), max |z1|, and the daemon's fault at the end if any. The
checks a starved simulator trips by design (PDO missing, heartbeat lost, overruns,
tracking error) are set out of the way: what is measured is what the leg gets.
``--no-wire-time`` runs the simulator without its CAN wire model (firmware_sim's switch):
with it, each of the three TPDOs waits for its bit time after the one before, so the last
needs the CPU again ~325 µs after the first, which a starved process may not get in time.

Why: in a soak the simulator fell behind the bus and answered every SYNC 27-39 periods late
for half a second (docs/firmware_sim.md); this reproduces that on demand.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from kneectl.daemon.layout import State  # noqa: E402
from kneectl.trials import read_run_of  # noqa: E402
from tests.busutil import running_firmware_sim, unique_bus_spec  # noqa: E402
from tests.integration.daemon_util import loosest_lost_detections, running_daemon  # noqa: E402

MAX_LAG_PERIODS = 120
OUT_OF_THE_WAY = {  # the loosest the safety envelope allows (kneectl/config.py)
    **loosest_lost_detections(0.001),
    "limits.tracking_error_deg": 20.0,
}

STARVER = textwrap.dedent(
    """
    import os, sys, time
    os.sched_setaffinity(0, {int(sys.argv[1])})
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(60))
    busy, end = float(sys.argv[2]), time.monotonic() + float(sys.argv[3])
    while time.monotonic() < end:
        t = time.perf_counter()
        while time.perf_counter() - t < busy:
            pass
        time.sleep(0.001 - busy)
    """
)


def pin(pid: int, cpu: int) -> None:
    for tid in os.listdir(f"/proc/{pid}/task"):
        os.sched_setaffinity(int(tid), {cpu})


MIN_FRESH_CYCLES = 20  # fewer cycles with all their PDOs than this: no lag figure


def fresh_running(rows: np.ndarray) -> int:
    """RUNNING cycles with all their PDOs: what a torque lag can be judged on."""
    return int(np.count_nonzero((rows["missing"] == 0) & (rows["state"] == State.RUNNING)))


def torque_lag_periods(rows: np.ndarray) -> int | None:
    """Judged on the RUNNING cycles whose TPDOs all arrived: a missing one leaves the last
    reported torque in the row, which is no lag of the drive's, and after a fault both
    torques are 0 at every shift. None when fewer than MIN_FRESH_CYCLES such cycles are left
    (a simulator that answered no window in time has no lag to measure: every shift would
    fit equally, and the smallest would be reported)."""
    rows = rows[rows["state"] == State.RUNNING]
    if fresh_running(rows) < MIN_FRESH_CYCLES:
        return None
    first = int(rows["cycle"][0])
    asked = np.full(int(rows["cycle"][-1]) - first + 1, np.nan)
    asked[rows["cycle"].astype(int) - first] = rows["u_nm"]
    fresh = rows[rows["missing"] == 0]
    at = fresh["cycle"].astype(int) - first
    errors = []
    for lag in range(MAX_LAG_PERIODS):
        ok = at >= lag
        diff = np.abs(asked[at[ok] - lag] - fresh["torque_actual_nm"][ok])
        errors.append(float(np.nanmean(diff)) if np.any(~np.isnan(diff)) else np.inf)
    return int(np.argmin(errors))


def one_run(busy: float, seconds: float, wire_time: bool) -> dict[str, Any]:
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2:
        raise SystemExit("needs two CPUs: one for the daemon, one for the simulator")
    spec = unique_bus_spec()
    with tempfile.TemporaryDirectory() as tmp:
        tmp_path = Path(tmp)
        with (
            running_firmware_sim(
                spec,
                "--subject",
                "A",
                "--rt-priority",
                "50",
                *(() if wire_time else ("--no-wire-time",)),
                log_path=tmp_path / "sim.log",
            ) as sim,
            running_daemon(spec, tmp_path, edits=OUT_OF_THE_WAY) as daemon,
        ):
            if not daemon.command("enable")["ok"]:
                raise RuntimeError("enable refused")
            daemon.wait_state("ENABLED")
            if not daemon.command("gait", speed_kph=1.0, cycles=2)["ok"]:
                raise RuntimeError("gait refused")
            pin(daemon.proc.pid, cpus[0])
            pin(sim.proc.pid, cpus[1])
            time.sleep(1.0)
            start_s = daemon.status()["loop_time_s"]
            subprocess.run(
                [sys.executable, "-c", STARVER, str(cpus[1]), str(busy / 1e3), str(seconds)],
                check=True,
                timeout=30 + seconds,
            )
            end_s = daemon.status()["loop_time_s"]
            time.sleep(0.5)
            after = daemon.status()
            data = read_run_of(daemon.telemetry_file())
    starved = data[(data["t_s"] >= start_s + 0.1) & (data["t_s"] < end_s)]
    return {
        "missing": float(np.mean(starved["missing"] > 0)),
        "fresh_running": fresh_running(starved),
        "lag_periods": torque_lag_periods(starved),
        "max_abs_z1_deg": float(np.abs(starved["z1_deg"]).max()),
        "fault": after["fault"]["reason"] if after["fault"] else None,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--busy", type=float, default=0.9, help="fraction of each ms")
    parser.add_argument("--seconds", type=float, default=0.6)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument(
        "--no-wire-time", action="store_true", help="the simulator without its CAN wire model"
    )
    args = parser.parse_args()
    if not 0.0 < args.busy < 1.0:
        parser.error("--busy: a fraction between 0 and 1")
    wire_time = not args.no_wire_time
    runs = [one_run(args.busy, args.seconds, wire_time) for _ in range(args.runs)]
    wire = "wire model on" if wire_time else "no wire time (--no-wire-time)"
    print(
        f"## firmware_sim starved: busy {args.busy:g} of each ms for {args.seconds:g} s, "
        f"{wire}\n"
    )
    print(
        "| run | cycles with a PDO missing | RUNNING cycles with all PDOs | torque lag, periods "
        "| max abs z1 ° | fault |"
    )
    print("|---|---|---|---|---|---|")
    for i, r in enumerate(runs, 1):
        lag = "–" if r["lag_periods"] is None else r["lag_periods"]
        print(
            f"| {i} | {r['missing']:.0%} | {r['fresh_running']} | {lag} | "
            f"{r['max_abs_z1_deg']:.2f} | {r['fault'] or 'none'} |"
        )
    lags = [r["lag_periods"] for r in runs if r["lag_periods"] is not None]
    if lags:
        median = statistics.median(lags)
        print(
            f"\nmedian torque lag {median:g} periods (range {min(lags)}–{max(lags)}, "
            f"{len(lags)} of {len(runs)} runs with a figure)"
        )
    else:
        print(f"\nno run had {MIN_FRESH_CYCLES} RUNNING cycles with all their PDOs: no lag figure")
    return 0


if __name__ == "__main__":
    sys.exit(main())
