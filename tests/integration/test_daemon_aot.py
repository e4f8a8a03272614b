"""The daemon on its cycle built ahead of time (kneectl/daemon/aot.py), against firmware_sim on
the bus: it runs without numba in the process, tracks a gait, and trips a safety check
with the same state and reason as the jitted cycle; without a build `--cycle
ahead-of-time` is refused before the bus is touched, and `auto` runs numba's."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from kneectl.bus.spec import BusSpec
from kneectl.daemon import aot
from tests.busutil import REPO_ROOT, SimProcess
from tests.integration.daemon_util import (
    daemon_config,
    needs_fast_loop,
    running_daemon,
    watching,
)
from tests.integration.test_daemon_safety import (
    DRIVE,
    DROP_TPDOS,
    EXOSKELETON_PDO_LIMIT,
    SHIPPED,
    Rig,
)

BUILD_TIMEOUT_S = 600  # a cold numba cache compiles the cycle first (~25 s here, 2026-12-24)


@pytest.fixture(scope="module")
def cycle_build(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One build for this module, as tools/install makes it (`python -m kneectl.daemon.aot
    build`), in a directory of its own: the other tests' daemons do not find it."""
    missing = aot.missing_toolchain()
    if missing:  # pycc's needs: not installable by the project's own files
        pytest.skip(f"the ahead-of-time build needs {missing}")
    directory = tmp_path_factory.mktemp("aot")
    proc = subprocess.run(
        [sys.executable, "-m", "kneectl.daemon.aot", "build", "--dir", str(directory)],
        capture_output=True, text=True, timeout=BUILD_TIMEOUT_S, cwd=REPO_ROOT, check=False,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert aot.usable_build(directory)[0] is not None
    return directory


def maps_of(pid: int) -> str:
    return Path(f"/proc/{pid}/maps").read_text()


@needs_fast_loop
@pytest.mark.firmware_sim_args("--subject", "A")
def test_the_ahead_of_time_cycle_tracks_a_gait_without_numba(
    firmware_sim: SimProcess, tmp_path: Path, cycle_build: Path
) -> None:
    with running_daemon(
        firmware_sim.spec, tmp_path, env={aot.ENV_DIR: str(cycle_build)},
        args=("--cycle", "ahead-of-time"),
    ) as daemon:
        status = daemon.status()
        assert status["cycle_build"] == "ahead-of-time"
        maps = maps_of(daemon.proc.pid)
        assert "kneectl_cycle" in maps
        assert "llvmlite" not in maps and "numba" not in maps  # no numba in the process
        assert daemon.command("enable")["ok"]
        daemon.wait_state("ENABLED")
        assert daemon.command("gait", speed_kph=1.0, cycles=2)["ok"]
        daemon.wait_for(lambda s: s["state"] == "RUNNING", 5.0, "the gait to start")
        done = daemon.wait_for(lambda s: s["state"] != "RUNNING", 2 * 2.8 + 10.0, "its end")
        assert done["state"] == "ENABLED" and done["fault"] is None, done
        daemon.wait_for(lambda s: len(daemon.events("gait cycle done")) == 2, 2.0, "the log")
        errors = [c["max_abs_error_deg"] for c in daemon.events("gait cycle done")]
        log = daemon.log()
    assert daemon.exit_code == 0
    assert "control cycle loaded (ahead-of-time build)" in log
    # the second cycle, settled (the first starts from the approach): the paper's ±1°, with
    # the motion tests' allowance for this machine's stalls not needed in a 2.8 s window
    # unless a stall hit it, which the gait test of test_daemon_motion.py reports apart
    assert errors[1] <= 1.0, errors


def test_the_ahead_of_time_cycle_faults_as_the_jitted_one(
    firmware_sim: SimProcess, tmp_path: Path, cycle_build: Path
) -> None:
    """The drive's TPDOs dropped for as many cycles as the shipped limit allows: FAULT
    drive_pdo_missing and the drive out of OPERATION ENABLED within 3 SYNCs, as
    test_daemon_safety.py's test_pdo_missing_for_three_cycles asks of the jitted cycle."""
    with (
        watching(firmware_sim.spec) as watch,
        running_daemon(
            firmware_sim.spec, tmp_path, edits=EXOSKELETON_PDO_LIMIT,
            env={aot.ENV_DIR: str(cycle_build)}, args=("--cycle", "ahead-of-time"),
        ) as daemon,
    ):
        assert daemon.status()["cycle_build"] == "ahead-of-time"
        rig = Rig(daemon, watch)
        rig.enable()
        limit = SHIPPED.limits.pdo_missing_cycles
        status = rig.trip(DRIVE, DROP_TPDOS, limit, "drive_pdo_missing")
        assert status["fault"]["value"] == float(limit)
        assert rig.safe_state_syncs() <= 3


def test_ahead_of_time_without_a_build_is_refused_before_the_bus(
    bus_spec: BusSpec, tmp_path: Path
) -> None:
    config = daemon_config(tmp_path)
    with watching(bus_spec) as watch:
        proc = subprocess.run(
            [sys.executable, "-m", "kneectl", "run", "--config", str(config), "--bus",
             str(bus_spec), "--socket", str(tmp_path / "s.sock"), "--cycle", "ahead-of-time"],
            capture_output=True, text=True, timeout=60, cwd=REPO_ROOT, check=False,
            env={**os.environ, aot.ENV_DIR: str(tmp_path / "none")},
        )
        time.sleep(0.2)
        frames = watch.frames()
    assert proc.returncode == 2, proc.stderr
    assert f"no ahead-of-time build in {tmp_path / 'none'}" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert frames == []


def test_auto_without_a_build_runs_numbas_cycle(firmware_sim: SimProcess, tmp_path: Path) -> None:
    with running_daemon(
        firmware_sim.spec, tmp_path, env={aot.ENV_DIR: str(tmp_path / "none")}
    ) as daemon:
        assert daemon.status()["cycle_build"] == "numba"
        assert "llvmlite" in maps_of(daemon.proc.pid)
        log = daemon.log()
    assert f"no ahead-of-time build in {tmp_path / 'none'}" in log
