"""`kneectl doctor` and `kneectl calibrate zero` against firmware_sim on a real (virtual) bus:
all pass on a healthy bus; each injected fault fails its own line, with its advice."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from firmware_sim.bus import BusSpec
from kneectl.config import edited_yaml, load_config
from tests.busutil import REPO_ROOT, StartSim
from tests.integration.daemon_util import daemon_config

DOCTOR_TIMEOUT_S = 120
# the lines about the machine, not the bus: they pass or fail with the machine the test runs on
MACHINE_LINES = {"real-time scheduling", "locked memory", "clock source"}


def doctor(config: Path, spec: BusSpec, tmp_path: Path) -> tuple[int, dict[str, str], str]:
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "kneectl",
            "doctor",
            "--config",
            str(config),
            "--bus",
            str(spec),
            "--socket",
            str(tmp_path / "none.sock"),
        ],
        capture_output=True,
        text=True,
        timeout=DOCTOR_TIMEOUT_S,
        cwd=REPO_ROOT,
    )
    verdicts = {
        name: verdict
        for verdict, name in re.findall(r"^(PASS|FAIL)  ([^:]+):", proc.stdout, re.MULTILINE)
    }
    return proc.returncode, verdicts, proc.stdout + proc.stderr


def test_doctor_passes_on_a_healthy_bus(
    start_firmware_sim: StartSim, bus_spec: BusSpec, tmp_path: Path
) -> None:
    start_firmware_sim()
    code, verdicts, text = doctor(daemon_config(tmp_path), bus_spec, tmp_path)
    print(text)
    bus_lines = {k: v for k, v in verdicts.items() if k not in MACHINE_LINES}
    assert set(bus_lines) >= {
        "config",
        "interface",
        "drive boot-up",
        "angle sensor boot-up",
        "identity",
        "PDO mappings",
        "heartbeat consumer",
        "drive heartbeat",
        "angle sensor heartbeat",
    }, text
    assert all(v == "PASS" for v in bus_lines.values()), text
    machine_ok = all(verdicts[k] == "PASS" for k in MACHINE_LINES)
    assert code == (0 if machine_ok else 1), text


def test_silent_sensor_fails_its_boot_up_line(
    start_firmware_sim: StartSim, bus_spec: BusSpec, tmp_path: Path
) -> None:
    start_firmware_sim("--inject", "sensor.silent", boot_nodes=(1,))
    code, verdicts, text = doctor(daemon_config(tmp_path), bus_spec, tmp_path)
    print(text)
    assert code == 1
    assert verdicts["drive boot-up"] == "PASS", text
    assert verdicts["angle sensor boot-up"] == "FAIL", text
    assert "→ power, node id (bus.sensor_node_id" in text
    assert verdicts["identity"] == "FAIL" and "no SDO answer" in text, text


def test_wrong_identity_fails_the_identity_line(
    start_firmware_sim: StartSim, bus_spec: BusSpec, tmp_path: Path
) -> None:
    start_firmware_sim()
    # drive and sensor swapped: node 2 (the sensor) is asked to be the CiA 402 drive
    config = daemon_config(tmp_path, {"bus.drive_node_id": 2, "bus.sensor_node_id": 1})
    code, verdicts, text = doctor(config, bus_spec, tmp_path)
    print(text)
    assert code == 1
    assert verdicts["drive boot-up"] == "PASS" and verdicts["angle sensor boot-up"] == "PASS"
    assert verdicts["identity"] == "FAIL", text
    assert "is not a CiA 402 servo drive" in text and "→ bus.drive_node_id" in text, text


def test_silent_heartbeat_fails_the_heartbeat_line(
    start_firmware_sim: StartSim, bus_spec: BusSpec, tmp_path: Path
) -> None:
    start_firmware_sim("--inject", "sensor.heartbeat_silent", boot_nodes=(1,))
    code, verdicts, text = doctor(daemon_config(tmp_path), bus_spec, tmp_path)
    print(text)
    assert code == 1
    assert verdicts["identity"] == "PASS" and verdicts["PDO mappings"] == "PASS", text
    assert verdicts["drive heartbeat"] == "PASS", text
    assert verdicts["angle sensor heartbeat"] == "FAIL", text
    assert "does not produce its heartbeat" in text


@pytest.mark.parametrize("offset_deg", [7.3, -12.85])
def test_calibrate_zero_writes_the_offset(
    start_firmware_sim: StartSim, bus_spec: BusSpec, tmp_path: Path, offset_deg: float
) -> None:
    """firmware_sim's sensor mounted ``offset_deg`` off, the leg straight (at rest at 0°):
    the offset written into the named file within 0.05°, its comments kept, a backup beside."""
    sim_config = tmp_path / "sim.yaml"
    sim_config.write_text(
        edited_yaml(
            daemon_config(tmp_path),
            {"sensor.mounting_offset_deg": offset_deg, "sensor.noise_deg": 0.02},
        )
    )
    start_firmware_sim("--config", str(sim_config))
    target = tmp_path / "site.yaml"
    original = (REPO_ROOT / "etc" / "kneectl.yaml").read_text()
    target.write_text(original)
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "kneectl",
            "calibrate",
            "zero",
            "--config",
            str(daemon_config(tmp_path)),
            "--bus",
            str(bus_spec),
            "--socket",
            str(tmp_path / "none.sock"),
            "--write",
            str(target),
        ],
        capture_output=True,
        text=True,
        timeout=DOCTOR_TIMEOUT_S,
        cwd=REPO_ROOT,
    )
    print(proc.stdout, proc.stderr)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    written = load_config(target).sensor.mounting_offset_deg
    assert abs(written - offset_deg) <= 0.05, (written, offset_deg)
    assert (tmp_path / "site.yaml.bak").read_text() == original
    new = target.read_text()
    # only that one value changed: every comment and every other line kept
    changed = [
        (a, b) for a, b in zip(original.splitlines(), new.splitlines(), strict=True) if a != b
    ]
    assert len(changed) == 1 and "mounting_offset_deg" in changed[0][1], changed
    assert yaml.safe_load(new)["sensor"]["mounting_offset_deg"] == pytest.approx(written)
