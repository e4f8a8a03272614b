"""The daemon and firmware_sim as separate processes on a bus: gait tracking and jog."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from kneectl.daemon.layout import State
from kneectl.trials import read_run_of
from tests.busutil import REPO_ROOT, SimProcess, sync_period_s
from tests.integration.daemon_util import DaemonProcess, needs_fast_loop, running_daemon

STALL_PERIODS = 10


def machine_stall(data: np.ndarray, start_s: float, end_s: float) -> int:
    """The longest stall in [start_s, end_s), in periods: SYNCs the loop skipped, or cycles in
    a row with no PDO at all: the machine stopping a process (docs/benchmarks.md measures
    how often this VM does it)."""
    rows = data[(data["t_s"] >= start_s) & (data["t_s"] < end_s)]
    longest = int(np.max(np.diff(rows["cycle"]) - 1)) if len(rows) > 1 else 0
    run = 0
    for silent in rows["missing"] == 7:
        run = run + 1 if silent else 0
        longest = max(longest, run)
    return longest


@needs_fast_loop
@pytest.mark.firmware_sim_args("--subject", "A")
def test_five_gait_cycles_track_within_a_degree(firmware_sim: SimProcess, tmp_path: Path) -> None:
    """Subject A, 1 km/h, 5 cycles: max |e| of every cycle after the first ≤ 1°.

    A cycle in which the machine stopped the loop or the simulator for STALL_PERIODS or more
    periods in a row is reported and not judged (the controller cannot act while it is not
    run: a 27-period stall here once left the leg falling for 27 ms, 1.8° of error); at
    least three of the four must be judged. Shorter stalls, a few periods, happen in most
    gait cycles on this machine and are judged."""
    with running_daemon(firmware_sim.spec, tmp_path) as daemon:
        assert daemon.command("enable")["ok"]
        daemon.wait_state("ENABLED")
        reply = daemon.command("gait", speed_kph=1.0, cycles=5)
        assert reply["ok"], reply
        daemon.wait_for(lambda s: s["state"] == "RUNNING", 5.0, "the gait to start")
        done = daemon.wait_for(lambda s: s["state"] != "RUNNING", 5 * 2.8 + 10.0, "the gait's end")
        assert done["state"] == "ENABLED", done
        assert done["fault"] is None
        daemon.wait_for(
            lambda s: len(daemon.events("gait cycle done")) == 5,
            2.0,
            "the last gait cycle in the log",
        )
        cycles = daemon.events("gait cycle done")
        assert [c["cycle"] for c in cycles] == [1, 2, 3, 4, 5]
        errors = [c["max_abs_error_deg"] for c in cycles]
        assert done["tracking_max_abs_error_deg"] == pytest.approx(errors[-1], abs=1e-3)
        assert done["telemetry_drops"] == 0
        telemetry = daemon.telemetry_file()
    assert daemon.exit_code == 0
    data = read_run_of(telemetry)
    assert np.all(np.diff(data["cycle"]) >= 1)  # every cycle's sample, in order
    # the trial spans the gait, counted in periods: a period the machine stalled the loop
    # past is skipped and counted (loop.py: the cycle number jumps, no sample; CI at load 5:
    # 13 987 samples for 14 000 periods, here at load 4-5 up to 1.1 % skipped); that no
    # sample of a cycle that ran is lost is telemetry_drops == 0 above
    span = data["cycle"][data["state"] >= 2]  # ENABLING and after: the trial's rows
    assert span[-1] - span[0] + 1 >= 5 * 2.8 / sync_period_s()
    ends = [c["loop_time_s"] for c in cycles]
    cycle_s = ends[1] - ends[0]
    stalls = [machine_stall(data, end - cycle_s, end) for end in ends]
    print("max |e| per gait cycle (deg):", errors, "longest machine stall (periods):", stalls)
    judged = [
        e for e, stalled in zip(errors[1:], stalls[1:], strict=True) if stalled < STALL_PERIODS
    ]
    assert len(judged) >= 3, (errors, stalls)
    assert max(judged) <= 1.0, (errors, stalls)


@needs_fast_loop
def test_jog_to_30_degrees_arrives_and_holds(firmware_sim: SimProcess, tmp_path: Path) -> None:
    with running_daemon(firmware_sim.spec, tmp_path) as daemon:
        assert daemon.command("enable")["ok"]
        daemon.wait_state("ENABLED")
        assert daemon.command("jog", target_deg=30.0, speed_dps=30.0)["ok"]
        daemon.wait_for(
            lambda s: s["state"] == "ENABLED" and s["target_deg"] == pytest.approx(30.0),
            10.0,
            "the jog's end",
        )
        arrived = daemon.status()
        assert abs(arrived["angle_deg"] - 30.0) <= 0.5, arrived
        holds = []
        for _ in range(20):  # one second of holding
            holds.append(daemon.status()["angle_deg"])
            __import__("time").sleep(0.05)
        assert max(abs(a - 30.0) for a in holds) <= 0.5, holds
        assert daemon.command("disable")["ok"]
        daemon.wait_state("READY")
    assert daemon.exit_code == 0


# --- operator presence: a motion belongs to the client that asked for it (BRIEF §4) ---------

LEASE_STOP_LIMIT_MS = 250.0  # issue 13: the motion stops within 250 ms of its client's end


def _attached_gait(daemon: DaemonProcess, *extra: str) -> subprocess.Popen[str]:
    """`kneectl gait` as an operator runs it, its output a pipe; returns once its gait is
    past the approach (motion "gait")."""
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "kneectl",
            "gait",
            "--socket",
            daemon.socket_path,
            "--speed-kph",
            "1",
            "--cycles",
            "5",
            *extra,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        cwd=REPO_ROOT,
    )
    daemon.wait_for(lambda s: s["motion"] == "gait", 20.0, "the gait past its approach")
    return proc


def _stop_latency_ms(daemon: DaemonProcess, before_s: float) -> float:
    """From the loop time ``before_s`` (read just before the client was ended) to the first
    telemetry row of the `stop` run-out (STOPPING), in ms: an upper bound of the reaction."""
    daemon.wait_for(lambda s: s["state"] != "RUNNING", 2.0, "the motion to stop")
    time.sleep(1.2)  # the telemetry flushes every 0.5 s
    data = read_run_of(daemon.telemetry_file())  # the trial in progress: its .npy
    after = data[(data["t_s"] >= before_s) & (data["state"] == State.STOPPING)]
    assert len(after), "no STOPPING row after the client ended"
    return float(after["t_s"][0] - before_s) * 1000.0


@needs_fast_loop
@pytest.mark.parametrize("end", ["SIGKILL", "SIGSTOP"])
def test_the_gaits_client_ended_stops_the_motion(
    firmware_sim: SimProcess, tmp_path: Path, end: str
) -> None:
    """SIGKILL: the connection closes; SIGSTOP: it stays open and the keepalives stop (the
    lease lapses after protocol.LEASE_S). Either way the `stop` run-out within 250 ms, and
    a second client's motion is refused while the lease is held."""
    with running_daemon(firmware_sim.spec, tmp_path) as daemon:
        assert daemon.command("enable")["ok"]
        daemon.wait_state("ENABLED")
        proc = _attached_gait(daemon)
        try:
            busy = daemon.command("jog", target_deg=20.0)
            assert not busy["ok"] and busy["error"] == "busy", busy
            assert f"pid {proc.pid}" in busy["message"]
            time.sleep(0.5)
            assert daemon.status()["state"] == "RUNNING"  # the keepalives hold it
            before_s = float(daemon.status()["loop_time_s"])
            proc.send_signal(getattr(signal, end))
            latency_ms = _stop_latency_ms(daemon, before_s)
        finally:
            proc.kill()
            out = proc.communicate(timeout=10)[0]
        print(f"client {end}: stop run-out began {latency_ms:.1f} ms after (upper bound)")
        assert latency_ms <= LEASE_STOP_LIMIT_MS, latency_ms
        assert "gait: 0/5 cycles" in out  # the progress, a line per change on a pipe
        daemon.wait_for(
            lambda s: bool(daemon.events("motion lease lapsed: stopping")), 2.0, "the log"
        )
        (lapsed,) = daemon.events("motion lease lapsed: stopping")
        assert lapsed["pid"] == proc.pid and lapsed["stop_taken"], lapsed
        daemon.wait_state("ENABLED", 5.0)  # the run-out ends in a hold, torque on


@needs_fast_loop
def test_a_detached_gait_goes_on_without_its_client(
    firmware_sim: SimProcess, tmp_path: Path
) -> None:
    with running_daemon(firmware_sim.spec, tmp_path) as daemon:
        assert daemon.command("enable")["ok"]
        daemon.wait_state("ENABLED")
        cli = [sys.executable, "-m", "kneectl", "gait", "--socket", daemon.socket_path]
        done = subprocess.run(
            [*cli, "--speed-kph", "1", "--cycles", "2", "--detach"],
            capture_output=True,
            text=True,
            timeout=60,
            cwd=REPO_ROOT,
        )
        assert done.returncode == 0 and "detached" in done.stdout, done
        time.sleep(1.0)
        assert daemon.status()["state"] == "RUNNING"  # its client is long gone
        daemon.wait_for(
            lambda s: bool(daemon.events("motion detached: no lease, it runs to its end")),
            2.0,
            "the log",
        )
        assert not daemon.events("motion lease lapsed: stopping")
        daemon.wait_state("ENABLED", 2 * 2.8 + 15.0)
        assert daemon.status()["gait_cycles_done"] == 2


@needs_fast_loop
def test_an_attached_gait_runs_to_its_end_and_says_so(
    firmware_sim: SimProcess, tmp_path: Path
) -> None:
    with running_daemon(firmware_sim.spec, tmp_path) as daemon:
        assert daemon.command("enable")["ok"]
        daemon.wait_state("ENABLED")
        cli = [sys.executable, "-m", "kneectl", "gait", "--socket", daemon.socket_path]
        done = subprocess.run(
            [*cli, "--speed-kph", "1", "--cycles", "2"],
            capture_output=True,
            text=True,
            timeout=60,
            cwd=REPO_ROOT,
        )
        assert done.returncode == 0, done
        lines = done.stdout.splitlines()
        assert "gait: 1/2 cycles" in done.stdout and "max |e| last cycle" in done.stdout
        assert lines[-1] == "gait: 2/2 cycles, now ENABLED", lines
        assert not daemon.events("motion lease lapsed: stopping")
