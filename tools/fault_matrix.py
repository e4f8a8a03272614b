#!/usr/bin/env python3
"""The fault matrix of docs/reliability.md, measured: every fault the safety tests inject.

    .venv/bin/python tools/fault_matrix.py [--runs 3]

Runs tests/integration/test_daemon_safety.py ``--runs`` times with $KNEECTL_FAULT_MATRIX
set, so that each test writes what it measured on the bus (the bench profile's config,
firmware_sim under SCHED_FIFO): detection (SYNCs from the injection's SDO answer to the
detecting cycle's quick stop), reaction (SYNCs from that quick stop until the drive reports
it has left OPERATION ENABLED), torque off (SYNCs until it reports no torque and a
torque-free state), recovery (reset → READY, ms). Prints the matrix as markdown, each figure
the median and the range over the runs.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from collections import defaultdict
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent

# test (without parameters) -> (fault, what injects it, reaction)
ROWS = {
    "test_angle_outside_the_hard_limits": "sensor jump +40° at a 30° hold (reads 70°)",
    "test_joint_velocity_above_the_limit": "300 N·m push at a 10° hold",
    "test_torque_saturates_at_the_maximum_then_tracking_error_trips": "−75 N·m push at a 20° hold",
    "test_angle_sensor_and_motor_encoder_disagree": "sensor jump +5°",
    "test_pdo_missing_for_three_cycles[1-drive_pdo_missing]": "drive drops 3 TPDO sets",
    "test_pdo_missing_for_three_cycles[2-sensor_pdo_missing]": "sensor drops 3 TPDOs",
    "test_malformed_drive_pdo_counts_as_missing": "drive TPDO1 one byte short, 3 times",
    "test_drive_emergency_with_its_meaning[6-0x2310-over-current]": "over-current (EMCY 0x2310)",
    "test_drive_emergency_with_its_meaning[7-0x3220-under-voltage]": "under-voltage (0x3220)",
    "test_heartbeat_lost_for_three_periods[1-drive_heartbeat_lost]": "drive heartbeat silent",
    "test_heartbeat_lost_for_three_periods[2-sensor_heartbeat_lost]": "sensor heartbeat silent",
    "test_sensor_sent_out_of_nmt_operational": "NMT enter pre-operational to the sensor",
    "test_drive_sent_out_of_nmt_operational": "NMT enter pre-operational to the drive",
    "test_stuck_sensor_is_caught": "sensor stuck during a jog",
    "test_loop_overruns_in_a_row": "daemon stopped (SIGSTOP) for 20 ms",
    "test_pdos_missing_every_other_cycle_fault_within_the_window": (
        "sensor TPDO at every other SYNC only (an intermittent connector)"
    ),
    "test_disagreement_every_other_cycle_faults_within_the_window": (
        "sensor 5° off at every other SYNC"
    ),
    "test_a_drive_whose_torque_does_not_follow_faults[14-1]": "drive ignores the torque, jog",
    "test_a_drive_whose_torque_does_not_follow_faults[13-200]": "drive torque lags 200 SYNCs, jog",
    "test_a_torque_that_oscillates_faults": "c2 = 3000 N·m·s/rad, no slew limit (a limit cycle)",
    "test_a_drive_that_ignores_the_controlword_is_cut_off_for_its_heartbeat_consumer": (
        "drive ignores the controlword; sensor jump +40°"
    ),
}


def spread(values: list[float]) -> str:
    if not values:
        return "–"
    med = statistics.median(values)
    lo, hi = min(values), max(values)
    text = f"{med:g}"
    return text if lo == hi else f"{text} ({lo:g}–{hi:g})"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--runs", type=int, default=3)
    args = parser.parse_args()
    results: dict[str, list[dict[str, Any]]] = defaultdict(list)
    failures = 0
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "matrix.jsonl"
        for _ in range(args.runs):
            proc = subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "pytest",
                    "-q",
                    "-p",
                    "no:cacheprovider",
                    "tests/integration/test_daemon_safety.py",
                ],
                cwd=ROOT,
                env={**os.environ, "KNEECTL_FAULT_MATRIX": str(out)},
                capture_output=True,
                text=True,
            )
            failures += proc.returncode != 0
            if proc.returncode != 0:
                sys.stderr.write(proc.stdout[-3000:])
        for line in out.read_text().splitlines():
            row = json.loads(line)
            results[row["test"]].append(row)
    print(
        f"Command: `.venv/bin/python tools/fault_matrix.py --runs {args.runs}` "
        f"({args.runs} runs of tests/integration/test_daemon_safety.py; "
        f"{failures} run(s) with a failing test)\n"
    )
    print(
        "| fault (reason) | injected by | detection, SYNCs after the injection | "
        "reaction: drive out of OPERATION ENABLED, SYNCs after detection | "
        "torque off, SYNCs after detection | recovery: reset → READY, ms |"
    )
    print("|---|---|---|---|---|---|")
    for test, what in ROWS.items():
        rows = results.get(test, [])
        reasons = sorted({r["fault"]["reason"] for r in rows if r.get("fault")})

        def col(key: str, rows: list[dict[str, Any]] = rows) -> str:
            return spread([r[key] for r in rows if r.get(key) is not None])

        print(
            f"| {' / '.join(reasons) or '–'} | {what} | {col('detection_syncs')} | "
            f"{col('reaction_syncs')} | {col('torque_off_syncs')} | {col('recovery_ms')} |"
        )
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
