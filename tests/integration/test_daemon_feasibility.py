"""A gait the axis cannot follow is refused before anything moves (BRIEF §2, issue 14): one
test through the bus per reason the daemon gives (torque, knee speed, the configured top
speed), each asserting the reply, the highest admissible speed it names, and a knee that
stayed where it was held."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import pytest

from kneectl.config import load_config
from kneectl.control.feasibility import admit_gait
from tests.busutil import SimProcess
from tests.integration.daemon_util import DaemonProcess, running_daemon

HOLD_S = 0.5  # how long the knee is watched after the refusal
# max_speed_kph (1.35) lifted: the admission's torque and knee speed, not the socket's cap on
# the speed, must refuse 1.5 km/h in the first two tests (the cap: the third)
ABOVE_THE_CAP = {"trajectory.gait.max_speed_kph": 2.0}


def refused_and_still(
    daemon: DaemonProcess, speed_kph: float, *, infeasible: bool = True
) -> dict[str, Any]:
    """Enable, ask for the gait, and return the refusal after checking that nothing moved
    (and, for an infeasible gait, that the daemon logged why)."""
    assert daemon.command("enable")["ok"]
    held = daemon.wait_state("ENABLED")
    reply = daemon.command("gait", speed_kph=speed_kph, cycles=3)
    assert not reply["ok"], reply
    angles = []
    end = time.monotonic() + HOLD_S
    while time.monotonic() < end:
        status = daemon.status()
        assert status["state"] == "ENABLED" and status["motion"] is None, status
        assert status["target_deg"] == pytest.approx(held["target_deg"]), status
        angles.append(status["angle_deg"])
        time.sleep(0.05)
    assert max(abs(a - held["angle_deg"]) for a in angles) < 0.5, angles
    if infeasible:
        assert any("gait refused" in line for line in daemon.log().splitlines())
    return reply


@pytest.mark.firmware_sim_args("--subject", "A")
def test_a_gait_above_the_axis_torque_is_refused_naming_the_highest_speed(
    firmware_sim: SimProcess, tmp_path: Path
) -> None:
    """Subject A (the shipped wearer) at 1.5 km/h: the predicted peak torque is above 0.8 of
    limits.torque_max_nm."""
    with running_daemon(firmware_sim.spec, tmp_path, edits=ABOVE_THE_CAP) as daemon:
        reply = refused_and_still(daemon, 1.5)
    expected = admit_gait(load_config(tmp_path / "kneectl.yaml"), 1.5)
    assert not expected.admissible and expected.limited_by == "torque"
    assert reply["error"] == "infeasible" and reply["limited_by"] == "torque"
    assert reply["message"] == expected.reason
    assert reply["highest_admissible_speed_kph"] == pytest.approx(
        expected.highest_admissible_speed_kph, abs=0.01
    )
    assert 0.5 < reply["highest_admissible_speed_kph"] < 1.5
    assert "highest admissible speed" in reply["message"]


@pytest.mark.firmware_sim_args("--subject", "none")
def test_a_gait_above_the_knee_speed_limit_is_refused(
    firmware_sim: SimProcess, tmp_path: Path
) -> None:
    """The exoskeleton alone at 1.5 km/h: the desired peak knee speed is above 0.8 of
    limits.velocity_max_dps."""
    edits = {"wearer.worn": False, **ABOVE_THE_CAP}
    with running_daemon(firmware_sim.spec, tmp_path, edits=edits) as daemon:
        reply = refused_and_still(daemon, 1.5)
    expected = admit_gait(load_config(tmp_path / "kneectl.yaml"), 1.5)
    assert reply["error"] == "infeasible" and reply["limited_by"] == "velocity"
    assert reply["message"] == expected.reason
    assert "limits.velocity_max_dps" in reply["message"]


@pytest.mark.firmware_sim_args("--subject", "A")
def test_a_gait_above_the_configured_top_speed_is_refused(
    firmware_sim: SimProcess, tmp_path: Path
) -> None:
    with running_daemon(firmware_sim.spec, tmp_path) as daemon:
        reply = refused_and_still(daemon, 1.4, infeasible=False)
    assert reply["error"] == "out_of_range"
    assert "speed_kph must be in (0, 1.35]" in reply["message"], reply
