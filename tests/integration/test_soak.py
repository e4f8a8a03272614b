"""Two minutes of tools/soak.py: continuous gait, memory flat after warm-up, no telemetry
drop, no fault (the hour-long run is in docs/reliability.md)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from tests.busutil import REPO_ROOT


def test_two_minute_soak(tmp_path: Path) -> None:
    out = tmp_path / "soak.json"
    proc = subprocess.run(
        [
            sys.executable,
            str(REPO_ROOT / "tools" / "soak.py"),
            "--minutes",
            "2",
            "--warmup-s",
            "30",
            "--bare-s",
            "30",
            "--json",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=REPO_ROOT,
    )
    print(proc.stdout)
    assert out.exists(), proc.stdout + proc.stderr[-3000:]
    result = json.loads(out.read_text())
    assert proc.returncode == 0, proc.stdout + proc.stderr[-3000:]
    assert result["rss_growth_mb"] < 1.0
    assert result["telemetry_drops"] == 0
    assert result["fault"] is None
    assert result["loop_cycles"] > 100_000
    # 2 min of 2.8 s cycles: the tracking of each is reported, and the run's files removed
    assert result["gait_cycles_completed"] >= 30
    assert 0.0 < result["tracking_per_cycle_median_deg"] < 1.0
    assert not Path(result["run_dir"]).exists()
    # the missing PDOs at their worst, held against the limits they did not reach (no fault)
    limits = result["pdo_missing_limits"]
    for node in ("drive", "sensor"):
        worst = result["pdo_missing"][node]
        assert 0 <= worst["longest_run"] < limits["in_a_row"], (node, worst)
        assert worst["most_in_window"] <= limits["in_window_max"], (node, worst)
