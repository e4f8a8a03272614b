"""The README's main job, `kneectl demo` (what tools/demo runs), end to end on the test's bus:
two processes started, enabled, gait walked, the summary printed, the files left."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np

from firmware_sim.bus import BusSpec
from kneectl.trials import read_trial
from tests.busutil import REPO_ROOT
from tests.integration.daemon_util import needs_fast_loop

DEMO_TIMEOUT_S = 240.0  # a cold numba cache compiles both processes' kernels first


@needs_fast_loop
def test_demo_walks_its_gait_and_leaves_logs_telemetry_and_figures(
    bus_spec: BusSpec, tmp_path: Path
) -> None:
    out = tmp_path / "demo"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "kneectl",
            "demo",
            "--bus",
            str(bus_spec),
            "--cycles",
            "2",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        cwd=REPO_ROOT,
        timeout=DEMO_TIMEOUT_S,
    )
    text = proc.stdout + proc.stderr
    assert proc.returncode == 0, text
    assert "daemon READY" in text and "enabled, holding" in text, text
    assert "] cycle compiled" in text and "] READY" in text, text  # the start-up display
    cycles = re.findall(r"cycle (\d): (\d+\.\d+)°", text)
    assert [c for c, _ in cycles] == ["1", "2"], text
    assert re.search(r"after the first cycle: max \|e\| = \d+\.\d+°", text), text
    assert "daemon exit status 0" in text, text
    # the daemon checks the gait against the leg firmware_sim simulates (subject A)
    assert "wearer.height_m = 1.75, wearer.mass_kg = 75.0" in text, text
    # the torque's HF RMS is printed; its goal (≤ 1 N·m, issue 14) is a measured figure in
    # docs/controller.md, not a gate here: held cycles on a loaded VM raise it (2.5 N·m seen
    # in CI with 1.5° of error after a stall)
    assert re.search(r"above 8 Hz \d+\.\d+ N·m RMS", text), text
    assert (out / "daemon.log").stat().st_size > 0
    assert (out / "firmware_sim.log").exists()
    trial = re.search(r"trial (\S+\.parquet)", text)
    assert trial is not None, text
    data = read_trial(Path(trial.group(1)))
    assert len(data) > 2 * 2.5 / 0.001  # two gait cycles of ~2.8 s at 1 kHz, every cycle
    assert np.all(np.diff(data["cycle"]) >= 1)
    figures = re.findall(r"figure (\S+)", text)
    assert len(figures) == 3, text
    assert all(Path(f).stat().st_size > 0 for f in figures)
