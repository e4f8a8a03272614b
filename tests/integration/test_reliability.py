"""Reliability: CAN fuzzing from a third node, and SIGKILL at any point then a restart.

The daemon must never crash; whatever it meets ends either in nothing or in a safe FAULT; a
killed daemon leaves the drive safe and a telemetry file that reads back; a restarted one
comes up READY and never enables the torque by itself.
"""

from __future__ import annotations

import json
import random
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from kneectl.bus import cia402 as C
from kneectl.daemon.cli import daemon_argv
from kneectl.daemon.telemetry import FLUSH_PERIOD_S
from kneectl.trials import read_run_of
from tests.busutil import REPO_ROOT, SimProcess
from tests.integration.daemon_util import (
    DRIVE_EMCY,
    MASTER_HEARTBEAT,
    BusWatch,
    DaemonProcess,
    daemon_config,
    needs_fast_loop,
    running_daemon,
    watching,
)

FUZZ = [sys.executable, str(REPO_ROOT / "tools" / "can_fuzz.py")]


def fuzz(spec: str, mode: str, seconds: float, seed: int) -> dict[str, object]:
    proc = subprocess.run(
        [
            *FUZZ,
            "--bus",
            spec,
            "--mode",
            mode,
            "--seconds",
            str(seconds),
            "--rate",
            "2000",
            "--seed",
            str(seed),
        ],
        capture_output=True,
        text=True,
        timeout=seconds + 60,
        cwd=REPO_ROOT,
    )
    assert proc.returncode == 0, proc.stderr
    report: dict[str, object] = json.loads(proc.stdout.strip().splitlines()[-1])
    return report


@needs_fast_loop
def test_benign_fuzzing_during_a_gait_changes_nothing(
    firmware_sim: SimProcess, tmp_path: Path
) -> None:
    """Unknown COB-IDs, garbage SDO answers, extended, remote and error frames, wrong-length
    copies of the PDOs, 2000 a second through a gait: no fault, the gait completes."""
    with running_daemon(firmware_sim.spec, tmp_path) as daemon:
        assert daemon.command("enable")["ok"]
        daemon.wait_state("ENABLED")
        assert daemon.command("gait", speed_kph=1.0, cycles=3)["ok"]
        report = fuzz(str(firmware_sim.spec), "benign", 6.0, seed=7)
        done = daemon.wait_for(lambda s: s["state"] != "RUNNING", 15.0, "the gait's end")
        assert done["state"] == "ENABLED", done
        assert done["fault"] is None
        assert done["malformed_frames"] > 0  # it did see the wrong-length copies
        sent = report["sent"]
        assert isinstance(sent, dict) and sent["wrong_length_pdo"] > 500
        assert daemon.proc.poll() is None
    assert daemon.exit_code == 0


def test_hostile_fuzzing_ends_in_a_safe_fault_never_a_crash(
    firmware_sim: SimProcess, tmp_path: Path
) -> None:
    """EMCY floods with unknown codes and frames imitating the master (SYNC, RPDO1, its
    heartbeat): the daemon stays up and answers throughout, ends in FAULT with the drive out
    of OPERATION ENABLED, logs the unknown EMCY codes with their raw bytes, and resets once
    the noise is gone."""
    with (
        watching(firmware_sim.spec) as watch,
        running_daemon(firmware_sim.spec, tmp_path) as daemon,
    ):
        assert daemon.command("enable")["ok"]
        daemon.wait_state("ENABLED")
        proc = subprocess.Popen(
            [
                *FUZZ,
                "--bus",
                str(firmware_sim.spec),
                "--mode",
                "hostile",
                "--seconds",
                "4",
                "--rate",
                "2000",
                "--seed",
                "11",
            ],
            stdout=subprocess.PIPE,
            text=True,
            cwd=REPO_ROOT,
        )
        answered = 0
        while proc.poll() is None:
            assert daemon.status()["state"] in ("ENABLED", "FAULT", "RESETTING", "READY")
            answered += 1
            time.sleep(0.05)
        assert proc.returncode == 0
        assert answered > 20
        status = daemon.wait_state("FAULT", 2.0)
        assert status["fault"]["reason"] in (
            "drive_emcy",
            "sensor_emcy",
            "drive_left_operation",
            "drive_fault",
            "drive_state_timeout",
        ), status
        time.sleep(0.2)
        last_tpdo1 = watch.frames(0x181)[-1]
        state = C.decode_state(int.from_bytes(last_tpdo1.data[:2], "little"))
        assert state != C.OPERATION_ENABLED
        emcys = daemon.events("emergency message")
        unknown = [e for e in emcys if "unknown code" in e["meaning"]]
        assert unknown, "no unknown EMCY code was logged"
        assert all(len(bytes.fromhex(e["raw"])) == 8 for e in unknown[:50])
        daemon.wait_for(lambda s: abs(s["velocity_dps"]) < 2.0, 20.0, "the leg at rest")
        assert daemon.command("reset")["ok"]
        daemon.wait_state("READY", 10.0)
        assert daemon.proc.poll() is None
    assert daemon.exit_code == 0


def _telemetry_reads_back(path: Path) -> int:
    """Every line complete and parseable; the number of samples."""
    lines = path.read_text().splitlines()
    width = len(lines[0].split(","))
    assert all(len(line.split(",")) == width for line in lines[1:]), "a torn line"
    if len(lines) == 1:
        return 0
    data = read_run_of(path)
    assert np.all(np.diff(data["cycle"]) >= 1)
    return len(data)


# where to kill: during start-up (before READY), just after READY, while holding with the
# torque on, and in the middle of a gait; each with a random delay inside that phase
KILL_POINTS = ["start-up", "ready", "enabled", pytest.param("gait", marks=needs_fast_loop)]


@pytest.mark.parametrize("point", KILL_POINTS)
def test_sigkill_then_restart(firmware_sim: SimProcess, tmp_path: Path, point: str) -> None:
    rng = random.Random(f"kill-{point}")
    config = daemon_config(tmp_path)
    socket_path = str(tmp_path / "control.sock")
    telemetry = tmp_path / "telemetry"
    with watching(firmware_sim.spec) as watch:
        log = (tmp_path / "killed.log").open("wb")
        proc = subprocess.Popen(
            daemon_argv(config, firmware_sim.spec, socket_path, telemetry, tmp_path / "state"),
            stdout=log,
            stderr=subprocess.STDOUT,
            cwd=REPO_ROOT,
        )
        killed = DaemonProcess(proc, socket_path, tmp_path / "killed.log", telemetry)
        try:
            if point == "start-up":
                time.sleep(rng.uniform(0.05, 0.4))
            else:
                _wait_up(killed)
                if point in ("enabled", "gait"):
                    assert killed.command("enable")["ok"]
                    killed.wait_state("ENABLED")
                if point == "gait":
                    assert killed.command("gait", speed_kph=1.0, cycles=2)["ok"]
                    killed.wait_state("RUNNING")
                if point in ("enabled", "gait"):  # past the telemetry's first flush
                    ran_s = float(killed.status()["loop_time_s"])
                    time.sleep(max(0.0, 2 * FLUSH_PERIOD_S - ran_s))
                time.sleep(rng.uniform(0.0, 1.5))
            killed.close_client()
            kill_mark = watch.mark()
            proc.send_signal(signal.SIGKILL)
            proc.wait(5)
        finally:
            log.close()
            if proc.poll() is None:
                proc.kill()
        # the drive is safe within its heartbeat consumer time: it faults (EMCY 0x8130) if
        # it was consuming the master's heartbeat, and is never left in OPERATION ENABLED
        consumer_s = consumer_ms(config) / 1000.0
        time.sleep(2 * consumer_s + 0.3)
        frames = watch.frames()
        heartbeats = [f for f in frames if f.cob_id == MASTER_HEARTBEAT]
        emcy = [
            f
            for f in watch.frames(DRIVE_EMCY, kill_mark)
            if f.data[:2] == b"\x30\x81"  # heartbeat error, after the kill
        ]
        if point in ("enabled", "gait"):
            assert emcy, "the drive did not fault when the master died"
            # the kernel's receive stamps: this process's listener got the last heartbeat
            # 30 ms late in a CI run (its arrival time gave 171 ms at a 200 ms consumer time)
            gap = emcy[0].wire_time_s - heartbeats[-1].wire_time_s
            print(f"SIGKILL at {point}: last heartbeat -> EMCY 0x8130 {gap * 1000:.1f} ms")
            assert 0.9 * consumer_s <= gap <= 2 * consumer_s, gap
        tpdo1 = [f for f in frames if f.cob_id == 0x181]
        if tpdo1:  # its last word before SYNC stopped
            last = C.decode_state(int.from_bytes(tpdo1[-1].data[:2], "little"))
            assert last != C.OPERATION_ENABLED or point in ("enabled", "gait")
        # the killed run's telemetry reads back up to its last flushed sample
        files = sorted(telemetry.glob("kneectl-*.csv"))
        if point != "start-up":
            assert files, "no telemetry file"
        for file in files:  # a run killed before its first flush has the header only
            samples = _telemetry_reads_back(file)
            print(f"SIGKILL at {point}: telemetry reads back {samples} samples")
            if point in ("enabled", "gait"):  # ran for more than two flush periods
                assert samples > 0
        # systemd restarts it after RestartSec; by then a leg let go of has fallen and come to
        # rest (read over SDO from the sensor: there is no SYNC now, so no PDO)
        _wait_for_rest(watch)
        # restarted on the same bus, socket and state directory: killed with torque on, it
        # comes up in FAULT (unclean_shutdown, BRIEF §4) and refuses to enable until a reset;
        # killed without torque, READY; either way it stays there by itself
        (tmp_path / "restart").mkdir()
        restart_mark = watch.mark()
        torque_was_on = point in ("enabled", "gait")
        with running_daemon(
            firmware_sim.spec,
            tmp_path / "restart",
            state_dir=tmp_path / "state",
            comes_up_in="FAULT" if torque_was_on else "READY",
        ) as again:
            if torque_was_on:
                fault = again.status()["fault"]
                assert fault["reason"] == "unclean_shutdown" and fault["restored"], fault
                assert f"pid {proc.pid}" in fault["text"], fault
                refused = again.command("enable")
                assert not refused["ok"] and refused["error"] == "state", refused
                time.sleep(1.0)
                assert again.status()["state"] == "FAULT"
                assert again.command("reset")["ok"]
                again.wait_state("READY")
                assert (tmp_path / "state" / "fault.json").exists() is False
            status = again.status()
            assert status["state"] == "READY", status
            time.sleep(1.0)
            status = again.status()
            assert status["state"] == "READY"
            assert status["drive_state"] != "OPERATION ENABLED"
            assert status["torque_nm"] == 0.0
        # nothing on the bus asked the drive to enable since the restart began
        words = [
            int.from_bytes(f.data[:2], "little") for f in watch.frames(0x201, restart_mark)
        ]
        assert words and C.CW_ENABLE_OPERATION not in words


def consumer_ms(config: Path) -> int:
    """The drive's heartbeat consumer time the daemon was given."""
    from kneectl.config import load_config

    return load_config(config).daemon.drive_heartbeat_consumer_ms


def _wait_for_rest(watch: BusWatch, timeout_s: float = 30.0) -> None:
    """Until the angle sensor reads the same angle, inside the hard limits, twice 0.2 s apart."""
    node = watch.node(2)
    end = time.monotonic() + timeout_s
    last = None
    while time.monotonic() < end:
        counts = int.from_bytes(node.sdo.upload(0x6004, 0), "little")
        angle = (counts * 360.0 / 65536 + 180.0) % 360.0 - 180.0
        if last is not None and abs(angle - last) < 0.05 and -5.0 < angle < 65.0:
            return
        last = angle
        time.sleep(0.2)
    raise AssertionError("the leg did not come to rest")


def _wait_up(daemon: DaemonProcess) -> None:
    end = time.monotonic() + 90.0
    while time.monotonic() < end:
        try:
            if daemon.status()["state"] == "READY":
                return
        except OSError:
            daemon.close_client()
        time.sleep(0.05)
    raise AssertionError("the daemon did not come up:\n" + daemon.log())


def test_ten_thousand_generated_requests_never_disturb_the_daemon(
    firmware_sim: SimProcess, tmp_path: Path
) -> None:
    """kneectl/daemon/fuzz.py's requests, valid and not, in connections of 1000: every line
    gets one JSON reply, the cycle keeps running, the daemon stops cleanly."""
    from kneectl.daemon.fuzz import requests

    with running_daemon(firmware_sim.spec, tmp_path) as daemon:
        before = daemon.status()["loop_cycles"]
        items = requests(seed=3, count=10_000)
        replies = {"ok": 0, "error": 0}
        for start in range(0, len(items), 1000):
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            sock.settimeout(5.0)
            sock.connect(daemon.socket_path)
            for item in items[start : start + 1000]:
                sock.sendall(item)
                if not item.endswith(b"\n"):  # hang up mid-line, come back
                    sock.close()
                    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                    sock.settimeout(5.0)
                    sock.connect(daemon.socket_path)
                    continue
                received = b""
                while received.count(b"\n") < item.count(b"\n"):
                    chunk = sock.recv(65536)
                    assert chunk, "the daemon hung up on a client"
                    received += chunk
                for line in received.splitlines():
                    reply = json.loads(line)
                    replies["ok" if reply["ok"] else "error"] += 1
            sock.close()
        status = daemon.status()
        assert status["loop_cycles"] > before
        assert daemon.proc.poll() is None
        assert replies["error"] > 5000 and replies["ok"] > 100
    assert daemon.exit_code == 0
