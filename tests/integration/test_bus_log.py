"""`kneectl run --bus-log FILE`: a run's frames in a file python-can (and candump, Vector
tools) read back: bring-up's SDO traffic, NMT, heartbeats, SYNC and the cycle's PDOs."""

from __future__ import annotations

import itertools
import subprocess
import sys
from collections import Counter
from pathlib import Path

import can
import pytest

from tests.busutil import REPO_ROOT, SimProcess, sync_period_s
from tests.integration.daemon_util import daemon_config, running_daemon


@pytest.mark.parametrize("suffix", [".log", ".asc"])
def test_a_run_in_a_bus_log(firmware_sim: SimProcess, tmp_path: Path, suffix: str) -> None:
    path = tmp_path / f"run{suffix}"
    with running_daemon(firmware_sim.spec, tmp_path, args=("--bus-log", str(path))) as daemon:
        assert daemon.command("enable")["ok"]
        daemon.wait_state("ENABLED")
        hold_s = 1.0
        t0 = daemon.status()["loop_time_s"]
        daemon.wait_for(lambda s: s["loop_time_s"] > t0 + hold_s, 10.0, "a second enabled")
        assert daemon.command("disable")["ok"]
        daemon.wait_state("READY")
    assert daemon.exit_code == 0
    frames = list(can.LogReader(path))
    ids = Counter(f.arbitration_id for f in frames)
    for cob, what in (
        (0x000, "NMT"),
        (0x601, "SDO to the drive"),
        (0x581, "the drive's SDO"),
        (0x602, "SDO to the sensor"),
        (0x080, "SYNC"),
        (0x201, "RPDO1"),
        (0x181, "drive TPDO1"),
        (0x281, "drive TPDO2"),
        (0x182, "sensor TPDO1"),
        (0x77F, "the master's heartbeat"),
        (0x701, "the drive's heartbeat"),
    ):
        assert ids[cob] > 0, f"no {what} (0x{cob:03X}) in the bus log: {ids}"
    # a SYNC a cycle while enabled (the listener may miss a few on a busy machine)
    assert ids[0x080] >= 0.8 * hold_s / sync_period_s(), ids[0x080]
    # in order to within a millisecond (udp_multicast stamps a frame with its sender's clock,
    # so two senders' frames may come in a microsecond out of order)
    times = [f.timestamp for f in frames]
    assert min(b - a for a, b in itertools.pairwise(times)) > -1e-3


def test_a_bus_log_name_that_is_no_log_is_refused(tmp_path: Path) -> None:
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "kneectl",
            "run",
            "--config",
            str(daemon_config(tmp_path)),
            "--bus-log",
            str(tmp_path / "run.txt"),
        ],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO_ROOT,
    )
    assert proc.returncode == 2 and "must end in .log or .asc" in proc.stderr, proc.stderr
