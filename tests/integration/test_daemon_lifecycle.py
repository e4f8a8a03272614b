"""The daemon's life: start-up checks, systemd notifications, SIGTERM, kill -9, and a
control socket that garbage, floods and hang-ups cannot disturb."""

from __future__ import annotations

import contextlib
import json
import os
import resource
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from kneectl.bus import cia402
from kneectl.bus.spec import BusSpec
from kneectl.daemon.cli import daemon_argv
from tests.busutil import REPO_ROOT, SimProcess, bench_cpu, sync_period_s, threads_pinned_to
from tests.integration.daemon_util import (
    DRIVE_EMCY,
    DRIVE_RPDO1,
    MASTER_HEARTBEAT,
    SYNC,
    daemon_config,
    exoskeleton_consumer_ms,
    needs_fast_loop,
    running_daemon,
    watching,
)


def run_daemon_briefly(
    args: list[str], timeout_s: float = 60.0
) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "kneectl", "run", *args],
        capture_output=True,
        text=True,
        timeout=timeout_s,
        cwd=REPO_ROOT,
    )


def test_bad_config_is_refused_before_the_bus_is_touched(bus_spec: BusSpec, tmp_path: Path) -> None:
    config = daemon_config(tmp_path, {"limits.velocity_max_dps": -1})
    with watching(bus_spec) as watch:
        proc = run_daemon_briefly(
            ["--config", str(config), "--bus", str(bus_spec), "--socket", str(tmp_path / "s.sock")]
        )
        time.sleep(0.2)
        frames = watch.frames()
    assert proc.returncode == 2
    assert "limits.velocity_max_dps" in proc.stderr and "Traceback" not in proc.stderr
    assert frames == []  # not a single frame on the bus
    assert not (tmp_path / "s.sock").exists()


@pytest.mark.skipif(
    os.geteuid() == 0 and not shutil.which("setpriv"), reason="root without setpriv gets SCHED_FIFO"
)
def test_no_sched_fifo_refuses_the_exoskeletons_config(
    firmware_sim: SimProcess, tmp_path: Path
) -> None:
    """daemon.require_realtime (etc/kneectl.yaml: true): no SCHED_FIFO, no start (and no
    torque); RLIMIT_RTPRIO 0, and for root no CAP_SYS_NICE, make sure there is none."""
    config = daemon_config(
        tmp_path, {"daemon.require_realtime": True, "daemon.realtime_priority": 80}
    )
    argv = daemon_argv(
        config, firmware_sim.spec, tmp_path / "c.sock", tmp_path / "t", tmp_path / "state"
    )
    if os.geteuid() == 0:
        argv = ["setpriv", "--bounding-set=-sys_nice", "--", *argv]
    with watching(firmware_sim.spec) as watch:
        proc = subprocess.run(
            argv,
            capture_output=True,
            text=True,
            timeout=120,
            cwd=REPO_ROOT,
            preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0)),
        )
        frames = watch.frames(DRIVE_RPDO1)
    assert proc.returncode == 1, proc.stderr
    assert "no SCHED_FIFO" in proc.stderr and "require_realtime" in proc.stderr
    assert all(int.from_bytes(f.data[:2], "little") != cia402.CW_ENABLE_OPERATION for f in frames)
    assert not (tmp_path / "c.sock").exists()


def test_bad_bus_argument_is_refused(tmp_path: Path) -> None:
    proc = run_daemon_briefly(["--bus", "udp_multicast:10.0.0.1", "--socket", str(tmp_path / "s")])
    assert proc.returncode == 2
    assert "not a multicast address" in proc.stderr


def test_no_nodes_on_the_bus_is_a_clear_start_up_error(bus_spec: BusSpec, tmp_path: Path) -> None:
    config = daemon_config(tmp_path, {"daemon.boot_timeout_s": 1.0})
    proc = run_daemon_briefly(
        [
            "--config",
            str(config),
            "--bus",
            str(bus_spec),
            "--socket",
            str(tmp_path / "s.sock"),
            "--log-format",
            "json",
        ]
    )
    assert proc.returncode == 1
    assert "no boot-up message from the drive (node 1)" in proc.stderr
    assert not (tmp_path / "s.sock").exists()


def test_a_wrong_device_is_refused(firmware_sim: SimProcess, tmp_path: Path) -> None:
    # node 2 is the angle sensor, not a CiA 402 drive
    config = daemon_config(tmp_path, {"bus.drive_node_id": 2, "bus.sensor_node_id": 1})
    proc = run_daemon_briefly(
        [
            "--config",
            str(config),
            "--bus",
            str(firmware_sim.spec),
            "--socket",
            str(tmp_path / "s.sock"),
        ]
    )
    assert proc.returncode == 1
    assert "node 2 is not a CiA 402 servo drive: 0x1000 = 0x00010196" in proc.stderr


def test_a_second_daemon_on_the_same_socket_is_refused(
    firmware_sim: SimProcess, tmp_path: Path
) -> None:
    with (
        running_daemon(firmware_sim.spec, tmp_path) as daemon,
        watching(firmware_sim.spec) as watch,
    ):
        mark = watch.mark()
        proc = run_daemon_briefly(
            [
                "--config",
                str(tmp_path / "kneectl.yaml"),
                "--bus",
                str(firmware_sim.spec),
                "--socket",
                daemon.socket_path,
            ]
        )
        assert proc.returncode == 1
        assert "another kneectl daemon is serving" in proc.stderr
        time.sleep(0.1)
        # it never touched the bus: no NMT command, no SDO request (a start-up's first frames)
        start_up = [
            f for f in watch.frames(since=mark) if f.cob_id == 0x000 or 0x600 < f.cob_id < 0x680
        ]
        assert not start_up, start_up[:5]
        status = daemon.status()
        # the first daemon serves on; its state is its own (READY, unless a stall of this
        # shared VM longer than the bench profile's tolerances faulted it meanwhile)
        timing = ("drive_pdo_missing", "sensor_pdo_missing", "loop_overruns")
        assert status["state"] == "READY" or status["fault"]["reason"] in timing, status


@pytest.mark.skipif(bench_cpu() < 0, reason="one CPU (or $KNEECTL_TEST_CPU=-1): nothing pinned")
def test_the_bench_puts_both_cycles_on_one_cpu(firmware_sim: SimProcess, tmp_path: Path) -> None:
    """The bus tests pin the daemon's cycle (daemon.cpu) and firmware_sim's to the same CPU,
    so that a stall of it stops master and drive together (firmware_sim/cpus.py): in each
    process exactly one thread is pinned there, and where SCHED_FIFO is permitted it is the
    real-time one; the other threads may run anywhere."""
    cpu = bench_cpu()
    with running_daemon(firmware_sim.spec, tmp_path) as daemon:
        for pid in (daemon.proc.pid, firmware_sim.proc.pid):
            pinned = threads_pinned_to(pid, cpu)
            assert len(pinned) == 1, (pid, pinned)
            if os.geteuid() == 0 and not os.environ.get("KNEECTL_TEST_NO_RT"):
                assert os.sched_getscheduler(pinned[0]) == os.SCHED_FIFO, pid


def test_sigterm_stops_safely_and_exits_0(firmware_sim: SimProcess, tmp_path: Path) -> None:
    with (
        watching(firmware_sim.spec) as watch,
        running_daemon(firmware_sim.spec, tmp_path) as daemon,
    ):
        assert daemon.command("enable")["ok"]
        daemon.wait_state("ENABLED")
        mark = watch.mark()
        assert daemon.stop(signal.SIGTERM) == 0
        time.sleep(0.1)
        frames = watch.frames(since=mark)
    rpdos = [f for f in frames if f.cob_id == 0x201]
    assert rpdos and int.from_bytes(rpdos[-1].data[:2], "little") == 0x06  # shutdown: no torque
    assert all(int.from_bytes(f.data[2:4], "little", signed=True) == 0 for f in rpdos[-3:])
    nmt = [f for f in frames if f.cob_id == 0x000]
    assert nmt and nmt[-1].data[0] == 0x80  # nodes sent to pre-operational
    assert not Path(daemon.socket_path).exists()
    assert any(e.get("event") == "stopped" for e in daemon.events())


@needs_fast_loop
def test_sigterm_mid_gait_stops_the_leg_before_the_torque_goes_off(
    firmware_sim: SimProcess, tmp_path: Path
) -> None:
    """SIGTERM (systemctl stop) in the swing of a gait: the `stop` run-out, then the quick
    stop, then torque off, read in the telemetry: the joint is at rest before the torque
    goes, and neither the desired nor the measured angle leaves the soft limits."""
    import numpy as np

    from kneectl.config import load_config
    from kneectl.daemon.layout import State
    from kneectl.trials import read_run_of

    cfg = load_config()
    with running_daemon(firmware_sim.spec, tmp_path) as daemon:
        assert daemon.command("enable")["ok"]
        daemon.wait_state("ENABLED")
        assert daemon.command("gait", speed_kph=1.0, cycles=3)["ok"]
        daemon.wait_for(lambda s: s["motion"] == "gait", 10.0, "the gait to start")
        daemon.wait_for(lambda s: abs(s["velocity_dps"]) > 60.0, 5.0, "the swing")
        assert daemon.stop(signal.SIGTERM) == 0
        rows = read_run_of(daemon.telemetry_file())  # the idle CSV and the trial
    state = rows["state"].astype(int)
    torque_states = (State.ENABLED, State.RUNNING, State.STOPPING, State.SHUTTING_DOWN)
    term = int(np.argmax(state == State.STOPPING))  # SIGTERM: the run-out begins
    assert state[term] == State.STOPPING and abs(rows["velocity_dps"][term]) > 20.0
    off = term + int(np.argmax(rows["u_nm"][term:] == 0.0))  # the first cycle without torque
    assert off > term and state[off - 1] in torque_states
    assert np.all(state[term:off] != State.FAULT)
    standstill = cfg.daemon.standstill_dps
    assert abs(rows["velocity_dps"][off - 1]) <= standstill + 1.0, rows[off - 3 : off + 1]
    lo, hi = cfg.limits.soft_angle_min_deg, cfg.limits.soft_angle_max_deg
    run_out = slice(term, off)
    assert np.all((lo <= rows["desired_deg"][run_out]) & (rows["desired_deg"][run_out] <= hi))
    assert np.all((lo - 1.0 <= rows["actual_deg"][run_out]) & (rows["actual_deg"][run_out] <= hi))
    # the run-out took stop_duration_s, not less (the leg is not dropped)
    assert rows["t_s"][off] - rows["t_s"][term] >= 0.9 * cfg.daemon.stop_duration_s


def test_kill_9_makes_the_drive_fault_within_its_heartbeat_consumer_time(
    firmware_sim: SimProcess, tmp_path: Path
) -> None:
    # the exoskeleton's consumer time (at the test period), not the tolerant test config's
    consumer_ms = exoskeleton_consumer_ms(sync_period_s())
    edits = {"daemon.drive_heartbeat_consumer_ms": consumer_ms}
    with (
        watching(firmware_sim.spec) as watch,
        running_daemon(firmware_sim.spec, tmp_path, edits=edits) as daemon,
    ):
        assert daemon.command("enable")["ok"]
        daemon.wait_state("ENABLED")
        mark = watch.mark()
        killed_s = time.monotonic()
        daemon.proc.send_signal(signal.SIGKILL)
        daemon.proc.wait(5)
        emcy = watch.recorder.wait_for(
            lambda f: f.cob_id == DRIVE_EMCY, 2 * consumer_ms / 1000.0 + 1.0, since=mark
        )
        frames = watch.frames()
    assert emcy is not None, "the drive never faulted"
    assert emcy.data[:2] == (0x8130).to_bytes(2, "little")  # heartbeat error
    last_heartbeat = max(
        (f for f in frames if f.cob_id == MASTER_HEARTBEAT and f.time_s < emcy.time_s),
        key=lambda f: f.time_s,
    )
    gap_ms = (emcy.wire_time_s - last_heartbeat.wire_time_s) * 1000.0
    kill_to_emcy_ms = (emcy.time_s - killed_s) * 1000.0
    print(
        f"last master heartbeat -> EMCY 0x8130: {gap_ms:.1f} ms, kill -> EMCY "
        f"{kill_to_emcy_ms:.1f} ms (consumer {consumer_ms} ms)"
    )
    # safe within the consumer time of the master's death (the last heartbeat went out
    # before the kill); beyond it, the simulator's timer granularity and this machine's
    # stalls (docs/benchmarks.md)
    assert kill_to_emcy_ms <= 2 * consumer_ms
    # and not before the consumer time since the last heartbeat, by the kernel's receive
    # stamps (this process's listener thread may get a frame late: 13 ms in CI's emulated VM,
    # 30 ms in test_reliability's twin); the 10 % margin as before
    assert 0.9 * consumer_ms <= gap_ms <= 2 * consumer_ms
    syncs_after = [f for f in frames if f.cob_id == SYNC and f.time_s > emcy.time_s + 0.05]
    assert syncs_after == []  # the daemon is really gone


def test_systemd_notifications(firmware_sim: SimProcess, tmp_path: Path) -> None:
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    path = str(tmp_path / "notify.sock")
    notify.bind(path)
    notify.settimeout(0.2)
    messages: list[str] = []
    env = {"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "200000"}
    with running_daemon(firmware_sim.spec, tmp_path, env=env) as daemon:
        end = time.monotonic() + 3.0
        while time.monotonic() < end:
            with contextlib.suppress(TimeoutError):
                messages.append(notify.recv(4096).decode())
        assert daemon.command("enable")["ok"]
        daemon.wait_state("ENABLED")
        time.sleep(0.3)
        daemon.stop()
    while True:
        try:
            messages.append(notify.recv(4096).decode())
        except (TimeoutError, OSError):
            break
    notify.close()
    joined = "\n".join(messages)
    assert "READY=1" in joined
    assert "STATUS=READY" in joined
    assert joined.count("WATCHDOG=1") >= 10  # every 0.1 s while the cycle keeps its deadlines
    assert "STATUS=ENABLED" in joined
    assert "STOPPING=1" in joined


def test_control_socket_survives_garbage_floods_and_hang_ups(
    firmware_sim: SimProcess, tmp_path: Path
) -> None:
    with running_daemon(firmware_sim.spec, tmp_path) as daemon:
        before = daemon.status()["loop_cycles"]
        # garbage, line by line: an error reply each, the connection stays usable
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.connect(daemon.socket_path)
        f = s.makefile("rwb")
        for line in (b"garbage", b"\xff\xfe\x00", b'{"cmd": 1}', b"[]", b'{"cmd": "fly"}'):
            f.write(line + b"\n")
            f.flush()
            reply = json.loads(f.readline())
            assert reply["ok"] is False and reply["error"]
        f.write(b'{"cmd": "status", "id": 9}\n')
        f.flush()
        assert json.loads(f.readline())["id"] == 9
        # a line far too long: refused once, the connection goes on
        f.write(b"x" * 100_000 + b"\n" + b'{"cmd": "status"}\n')
        f.flush()
        assert json.loads(f.readline())["error"] == "too_long"
        assert json.loads(f.readline())["ok"] is True
        s.close()
        # a flood that never reads its replies: cut off, nobody else notices
        flood = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        flood.connect(daemon.socket_path)
        flood.setblocking(False)
        sent = 0
        try:
            for _ in range(20000):
                flood.send(b'{"cmd": "status"}\n' * 50)
                sent += 1
        except (BlockingIOError, BrokenPipeError, ConnectionResetError):
            pass
        flood.close()
        # hang up mid-line
        half = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        half.connect(daemon.socket_path)
        half.send(b'{"cmd": "ena')
        half.close()
        time.sleep(2 * sync_period_s())  # the cycle ran on meanwhile
        status = daemon.status()
        assert status["state"] == "READY"
        assert status["loop_cycles"] > before
        # no timing assertion here: on 2 shared cores this process's flood competes with the
        # loop for the CPU (5 overruns once in CI). What the flood does to the cycle's timing
        # is measured against a baseline in tools/socket_fuzz.py (docs/reliability.md).
        assert daemon.proc.poll() is None
    assert daemon.exit_code == 0


def test_cli_without_a_daemon_says_how_to_start_it(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "kneectl", "status", "--socket", str(tmp_path / "nobody.sock")],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO_ROOT,
    )
    assert proc.returncode == 1
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "start it with `kneectl run`" in lines[0]


@needs_fast_loop
def test_cli_commands_against_the_daemon(firmware_sim: SimProcess, tmp_path: Path) -> None:
    with running_daemon(firmware_sim.spec, tmp_path) as daemon:

        def cli(*args: str) -> subprocess.CompletedProcess[str]:
            return subprocess.run(
                [sys.executable, "-m", "kneectl", *args, "--socket", daemon.socket_path],
                capture_output=True,
                text=True,
                timeout=60,
                cwd=REPO_ROOT,
            )

        status = json.loads(cli("status", "--json").stdout)
        for key in (
            "state",
            "fault",
            "angle_deg",
            "velocity_dps",
            "torque_nm",
            "loop_cycles",
            "loop_overruns",
            "tracking_max_abs_error_deg",
        ):
            assert key in status
        refused = cli("jog", "--to", "20")
        assert refused.returncode == 1 and "not allowed in READY" in refused.stderr
        assert cli("enable").returncode == 0
        daemon.wait_state("ENABLED")
        jog = cli("jog", "--to", "25", "--speed", "40")
        assert jog.returncode == 0, jog.stderr
        assert "ENABLED at 2" in jog.stdout
        assert abs(daemon.status()["angle_deg"] - 25.0) < 0.5
        out_of_range = cli("jog", "--to", "80")
        assert out_of_range.returncode == 1 and "outside the soft limits" in out_of_range.stderr
        assert cli("disable").returncode == 0
        daemon.wait_state("READY")
