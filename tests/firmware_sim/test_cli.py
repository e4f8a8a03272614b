"""The command line: refusals before the bus, signals, entry points, the monitor."""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from firmware_sim.bus import BusSpec
from firmware_sim.faults import FAULTS
from tests.busutil import REPO_ROOT, SimProcess, StartSim, open_test_bus, threads_pinned_to


def run_cli(*args: str, timeout_s: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "firmware_sim", *args], capture_output=True,
                          text=True, timeout=timeout_s, cwd=REPO_ROOT)


@pytest.mark.parametrize("args", [
    ("--bus", "udp_multicast:10.1.2.3"),  # not a multicast group
    ("--bus", "udp_multicast"),
    ("--bus", "pcan:PCAN_USBBUS1"),
    ("--inject", "drive.bogus"),
    ("--inject", "sensor.over_current"),  # the sensor has no such fault
    ("--inject", "drive.delay_tpdos_us=2000000"),  # above 0x5F00:04's HighLimit
    ("--config", "/nonexistent/kneectl.yaml"),
    ("--subject", "Z"),
    ("--cpu", "4096"),  # not one of this machine's CPUs
    ("--cpu", "one"),
    ("--frobnicate",),
])
def test_bad_arguments_one_line_exit_2_and_silence_on_the_bus(
    args: tuple[str, ...], bus_spec: BusSpec
) -> None:
    spec_args = ("--bus", str(bus_spec)) if "--bus" not in args else ()
    listener = open_test_bus(bus_spec) if bus_spec.interface == "udp_multicast" else None
    try:
        result = run_cli(*spec_args, *args)
        assert result.returncode == 2, result.stderr
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("firmware-sim: error:"), result.stderr
        if listener is not None:
            assert listener.recv(0.2) is None  # nothing was sent
    finally:
        if listener is not None:
            listener.shutdown()


def test_bad_config_file(tmp_path: Path, bus_spec: BusSpec) -> None:
    config = tmp_path / "kneectl.yaml"
    text = (REPO_ROOT / "etc" / "kneectl.yaml").read_text()
    config.write_text(text.replace("physics_step_s: 0.0001", "physics_step_s: fast"))
    result = run_cli("--bus", str(bus_spec), "--config", str(config))
    assert result.returncode == 2
    assert "simulator.physics_step_s" in result.stderr and len(result.stderr.splitlines()) == 1


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signals_end_it_with_status_0(start_firmware_sim: StartSim, sig: int) -> None:
    sim = start_firmware_sim()
    assert sim.stop(sig) == 0, sim.log()


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="one CPU: nothing to pin to")
def test_cpu_pins_the_cycle_thread_alone(start_firmware_sim: StartSim) -> None:
    """--cpu N: the cycle's thread runs on CPU N only; the Python threads stay anywhere."""
    cpu = max(os.sched_getaffinity(0))
    sim: SimProcess = start_firmware_sim("--cpu", str(cpu))
    try:
        pinned = threads_pinned_to(sim.proc.pid, cpu)
        assert len(pinned) == 1, pinned
        if os.geteuid() == 0:  # SCHED_FIFO permitted: the pinned thread is the cycle's
            assert os.sched_getscheduler(pinned[0]) == os.SCHED_FIFO
    finally:
        assert sim.stop() == 0, sim.log()


def test_entry_points() -> None:
    assert run_cli("--version").stdout.startswith("firmware-sim ")
    script = shutil.which("firmware-sim") or str(Path(sys.executable).parent / "firmware-sim")
    result = subprocess.run([script, "--help"], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0
    for fault in FAULTS:
        assert fault.name in result.stdout


def test_monitor_line(start_firmware_sim: StartSim) -> None:
    sim: SimProcess = start_firmware_sim("--monitor")
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and sim.log().count("SWITCH ON DISABLED") < 3:
        time.sleep(0.1)
    assert sim.stop() == 0
    lines = [line for line in sim.log().splitlines() if line.startswith("t ")]
    assert len(lines) >= 3, sim.log()
    assert "drive PRE-OPERATIONAL SWITCH ON DISABLED" in lines[-1]
    assert "angle" in lines[-1] and "torque" in lines[-1] and "SYNC" in lines[-1]


def test_a_stopped_simulator_reports_the_stall_and_its_counters_at_exit(
    start_firmware_sim: StartSim,
) -> None:
    """SIGSTOP for 0.1 s, as a machine that does not run the process: its cycle wakes at
    least ~98 ms after a deadline at most 2 ms away (simulator.idle_tick_s), and says so."""
    sim: SimProcess = start_firmware_sim()
    sim.proc.send_signal(signal.SIGSTOP)
    time.sleep(0.1)
    sim.proc.send_signal(signal.SIGCONT)
    time.sleep(0.2)
    assert sim.stop() == 0, sim.log()
    log = sim.log()
    woke = [float(m) for m in re.findall(r"stall: the cycle woke ([\d.]+) ms after", log)]
    assert woke and max(woke) >= 90.0, log
    counters = re.search(r"firmware-sim: counters: .* late wake ([\d.]+) ms", log)
    assert counters and float(counters[1]) >= 90.0, log
