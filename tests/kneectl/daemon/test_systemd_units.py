"""The systemd units: systemd-analyze verifies them, and the service is hardened.

``systemd-analyze`` comes from Debian's systemd package, which tools/test installs when it
is missing; without it these tests fail rather than skip.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.busutil import REPO_ROOT

UNITS = REPO_ROOT / "systemd"
INSTALLED = "/opt/kneectl/venv/bin/kneectl"


def analyze(*args: str) -> subprocess.CompletedProcess[str]:
    exe = shutil.which("systemd-analyze")
    assert exe, "systemd-analyze is missing: tools/test installs Debian's systemd package"
    return subprocess.run([exe, *args], capture_output=True, text=True, timeout=60)


@pytest.fixture
def service(tmp_path: Path) -> Path:
    """kneectl.service with its ExecStart pointed at this checkout's kneectl (the unit
    names the installed path, /opt/kneectl, which a test machine does not have)."""
    text = (UNITS / "kneectl.service").read_text()
    assert INSTALLED in text
    here = str(Path(sys.executable).parent / "kneectl")
    unit = tmp_path / "kneectl.service"
    unit.write_text(text.replace(INSTALLED, here))
    return unit


def test_service_verifies(service: Path) -> None:
    proc = analyze("verify", str(service))
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.strip() == "", proc.stderr


def test_vcan_unit_verifies() -> None:
    proc = analyze("verify", str(UNITS / "kneectl-vcan0.service"))
    assert proc.returncode == 0, proc.stderr


def test_service_is_a_notify_service_with_watchdog_and_restart() -> None:
    text = (UNITS / "kneectl.service").read_text()
    for line in (
        "Type=notify",
        "WatchdogSec=2",
        "Restart=on-failure",
        "User=kneectl",
        "NoNewPrivileges=yes",
        "ProtectSystem=strict",
        "LimitRTPRIO=90",
        "LimitMEMLOCK=infinity",
        "CapabilityBoundingSet=\n",
    ):
        assert line in text + "\n", line


def test_service_security_exposure_is_low(service: Path) -> None:
    proc = analyze("security", "--offline=yes", str(service))
    assert proc.returncode == 0, proc.stderr
    match = re.search(r"Overall exposure level for kneectl.service: ([0-9.]+)", proc.stdout)
    assert match, proc.stdout[-500:]
    assert float(match.group(1)) <= 2.0, proc.stdout[-2000:]


def test_can0_network_sets_one_megabit() -> None:
    text = (UNITS / "80-can0.network").read_text()
    assert re.search(r"^Name=can0$", text, re.M)
    assert re.search(r"^BitRate=1M$", text, re.M)
