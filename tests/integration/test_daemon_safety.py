"""Every row of the safety table (BRIEF §4), tripped through the bus by firmware_sim's fault
injection (SDO writes to its object 0x5F00, as any CANopen tool would do it).

Each test enables the daemon (torque on, holding), injects the fault, and checks:

* the daemon is in FAULT with the right reason;
* on the bus, the drive is in a safe state within 3 SYNCs of the daemon's detection: the
  first RPDO1 with the quick-stop controlword marks the detecting cycle; within the next 3
  SYNCs a TPDO1 of the drive reports it has left OPERATION ENABLED (QUICK STOP ACTIVE,
  braking to standstill by itself, or SWITCH ON DISABLED, or FAULT); no RPDO1 after
  detection asks for torque; and the drive ends torque-free (torque actual 0) after that;
* ``reset`` brings the daemon back to READY once the cause is gone.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import signal
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from kneectl.bus import cia402 as C
from kneectl.config import load_config, most_lost_cycles
from tests.busutil import SimProcess, sync_period_s
from tests.integration.daemon_util import (
    DRIVE_RPDO1,
    DRIVE_TPDO1,
    MASTER_HEARTBEAT,
    SYNC,
    BusWatch,
    DaemonProcess,
    controlword,
    drive_statusword,
    drive_torque_permille,
    exoskeleton_consumer_ms,
    needs_fast_loop,
    rpdo_torque_permille,
    running_daemon,
    watching,
)

DRIVE, SENSOR = 1, 2
SENSOR_TPDO1 = 0x182
# firmware_sim's 0x5F00 sub-indices (firmware_sim/faults.py, docs/firmware_sim.md)
SILENT, HEARTBEAT_SILENT, DROP_TPDOS, DELAY_US, MALFORMED = 1, 2, 3, 4, 5
OVER_CURRENT, UNDER_VOLTAGE, DISTURBANCE_NM, SENSOR_STUCK, SENSOR_JUMP_DEG = 6, 7, 8, 9, 10
DROP_EVERY, SENSOR_JUMP_EVERY, TORQUE_LAG_SYNCS, TORQUE_IGNORED = 11, 12, 13, 14
CONTROLWORD_IGNORED = 15

SAFE_DRIVE_STATES = (C.QUICK_STOP_ACTIVE, C.SWITCH_ON_DISABLED, C.FAULT, C.READY_TO_SWITCH_ON)
TORQUE_FREE_STATES = (C.SWITCH_ON_DISABLED, C.FAULT, C.READY_TO_SWITCH_ON, C.NOT_READY)


# the detecting cycle's command: quick stop, or straight to disable voltage when the drive
# is already out of OPERATION ENABLED (a drive fault seen in the same TPDO as its EMCY)
STOP_CONTROLWORDS = (C.CW_QUICK_STOP, C.CW_DISABLE_VOLTAGE)


def _state(statusword: int) -> int:
    return int(C.decode_state(statusword))


class Rig:
    """The daemon enabled and holding, with a bus watch for injections and observations."""

    def __init__(self, daemon: DaemonProcess, watch: BusWatch) -> None:
        self.daemon = daemon
        self.watch = watch
        self.figures: dict[str, Any] = {}
        self.mark = 0  # frames recorded before the injection
        self.injected_s: float | None = None

    def enable(self, hold_deg: float | None = None) -> None:
        assert self.daemon.command("enable")["ok"]
        self.daemon.wait_state("ENABLED")
        if hold_deg is not None:
            assert self.daemon.command("jog", target_deg=hold_deg, speed_dps=60.0)["ok"]
            self.daemon.wait_for(
                lambda s: s["state"] == "ENABLED" and abs(s["angle_deg"] - hold_deg) < 0.5,
                10.0,
                "the hold",
            )

    def trip(
        self, node: int, sub: int, value: int | float, reason: str, timeout_s: float = 5.0
    ) -> dict[str, Any]:
        self.mark = self.watch.mark()
        self.watch.inject(node, sub, value)
        self.injected_s = time.monotonic()  # the SDO answer is in: the fault is on
        status = self.daemon.wait_for(
            lambda s: s["state"] == "FAULT", timeout_s, f"FAULT ({reason})"
        )
        assert status["fault"]["reason"] == reason, status["fault"]
        self.figures["_status"] = status["fault"]
        return status

    def safe_state_syncs(self) -> int:
        """SYNCs from the detecting cycle's quick stop until the drive reports it has left
        OPERATION ENABLED (QUICK STOP ACTIVE: braking to standstill on its own, or already
        SWITCH ON DISABLED / FAULT). No RPDO1 after detection may ask for torque, and the
        drive must end torque-free (torque actual 0, out of QUICK STOP) within a second."""
        time.sleep(1.0)
        frames = self.watch.frames(since=self.mark)
        stop_at = next(
            (
                i
                for i, f in enumerate(frames)
                if f.cob_id == DRIVE_RPDO1 and controlword(f) in STOP_CONTROLWORDS
            ),
            None,
        )
        assert stop_at is not None, "no quick stop (or disable voltage) on the bus"
        if controlword(frames[stop_at]) == C.CW_DISABLE_VOLTAGE:  # only if already out
            before = [f for f in frames[:stop_at] if f.cob_id == DRIVE_TPDO1]
            assert before and _state(drive_statusword(before[-1])) != C.OPERATION_ENABLED, (
                "disable voltage while the drive was in OPERATION ENABLED: no quick stop"
            )
        after = frames[stop_at:]
        for f in after:  # no torque asked for after detection
            if f.cob_id == DRIVE_RPDO1:
                assert rpdo_torque_permille(f) == 0, f
        syncs = 0
        left_operation = None
        torque_off = None
        for f in after:
            if f.cob_id == SYNC:
                syncs += 1
            elif f.cob_id == DRIVE_TPDO1 and syncs >= 1:
                state = _state(drive_statusword(f))
                if left_operation is None and state in SAFE_DRIVE_STATES:
                    left_operation = syncs
                if (
                    torque_off is None
                    and state in TORQUE_FREE_STATES
                    and drive_torque_permille(f) == 0
                ):
                    torque_off = syncs
        assert left_operation is not None, "the drive never left OPERATION ENABLED"
        assert torque_off is not None, "the drive never became torque-free"
        injected = self.injected_s
        detection = None
        if injected is not None:  # SYNCs from the injection to the detecting cycle's output
            detection = sum(
                1 for f in frames[:stop_at] if f.cob_id == SYNC and f.time_s >= injected
            )
        self.record(
            detection_syncs=detection, reaction_syncs=left_operation, torque_off_syncs=torque_off
        )
        return left_operation

    def record(self, **figures: Any) -> None:
        """Add figures to this test's row of the fault matrix (docs/reliability.md), written
        to $KNEECTL_FAULT_MATRIX (JSON lines) when it is set."""
        self.figures.update(figures)

    def flush_figures(self, test: str) -> None:
        path = os.environ.get("KNEECTL_FAULT_MATRIX")
        if path and self.figures:
            status = self.figures.pop("_status", None)
            with open(path, "a", encoding="utf-8") as fh:
                fh.write(json.dumps({"test": test, **self.figures, "fault": status}) + "\n")

    def clear_and_reset(self, node: int, sub: int, value: int | float = 0) -> None:
        """Take the fault away, let the leg come to rest inside the limits (it falls and
        swings once the torque is off), then reset."""
        self.watch.inject(node, sub, value)
        self.daemon.wait_for(
            lambda s: abs(s["velocity_dps"]) < 2.0 and -4.0 < s["angle_deg"] < 64.0,
            30.0,
            "the leg at rest within the limits",
        )
        reset_s = time.monotonic()
        reply = self.daemon.command("reset")
        assert reply["ok"], reply
        self.daemon.wait_state("READY", 10.0)
        self.record(recovery_ms=round((time.monotonic() - reset_s) * 1000.0, 1))


@pytest.fixture
def rig(request: pytest.FixtureRequest, firmware_sim: SimProcess, tmp_path: Path) -> Iterator[Rig]:
    """The daemon with the test config; ``@pytest.mark.daemon_edits({...})`` changes it
    (the tests of a row put that row back to the exoskeleton's value)."""
    marker = request.node.get_closest_marker("daemon_edits")
    edits: dict[str, Any] = marker.args[0] if marker else {}
    with (
        watching(firmware_sim.spec) as watch,
        running_daemon(firmware_sim.spec, tmp_path, edits=edits) as daemon,
    ):
        rig = Rig(daemon, watch)
        yield rig
        report = getattr(request.node, "rep_call", None)
        if report is not None and report.passed:  # a failed run's figures mean nothing
            rig.flush_figures(request.node.name)


SHIPPED = load_config()
EXOSKELETON_PDO_LIMIT = {"limits.pdo_missing_cycles": SHIPPED.limits.pdo_missing_cycles}
EXOSKELETON_OVERRUN_LIMIT = {"limits.overruns_in_row": SHIPPED.limits.overruns_in_row}
EXOSKELETON_HEARTBEAT_LIMIT = {
    "limits.heartbeat_lost_periods": SHIPPED.limits.heartbeat_lost_periods
}
# a stall of this machine is not what these tests are about (as in the soak, tools/soak.py)
# (the most the safety envelope allows: 200 ms of overruns in a row)
OVERRUNS_DO_NOT_END_THE_RUN = {"limits.overruns_in_row": most_lost_cycles(sync_period_s())}


def test_a_latched_fault_survives_sigterm_and_a_restart_until_reset(
    rig: Rig, firmware_sim: SimProcess, tmp_path: Path
) -> None:
    """BRIEF §4: a fault survives a restart (written to the state directory), with its
    reason, value and the drive's error code."""
    rig.enable()
    rig.trip(DRIVE, OVER_CURRENT, 1, "drive_emcy")
    rig.watch.inject(DRIVE, OVER_CURRENT, 0)
    before = rig.daemon.status()["fault"]
    assert before["code"] == "0x2310"
    assert rig.daemon.stop(signal.SIGTERM) == 0
    with running_daemon(firmware_sim.spec, tmp_path, comes_up_in="FAULT") as again:
        fault = again.status()["fault"]
        assert fault["reason"] == "drive_emcy" and fault["restored"], fault
        for key in ("text", "value", "code"):
            assert fault[key] == before[key], (key, fault, before)
        refused = again.command("enable")
        assert not refused["ok"] and refused["error"] == "state", refused
        again.wait_for(lambda s: abs(s["velocity_dps"]) < 2.0, 30.0, "the leg at rest")
        assert again.command("reset")["ok"]
        again.wait_state("READY")
    with running_daemon(firmware_sim.spec, tmp_path) as third:  # the file is gone
        assert third.status()["fault"] is None


@needs_fast_loop
def test_angle_outside_the_hard_limits(rig: Rig) -> None:
    rig.enable(hold_deg=30.0)
    # the sensor reads 40° more than the joint: 70° > 65°
    status = rig.trip(SENSOR, SENSOR_JUMP_DEG, 40.0, "angle_limit")
    assert status["fault"]["value"] > 65.0
    assert rig.safe_state_syncs() <= 3
    rig.clear_and_reset(SENSOR, SENSOR_JUMP_DEG, 0.0)


@needs_fast_loop
def test_joint_velocity_above_the_limit(rig: Rig) -> None:
    rig.enable(hold_deg=10.0)
    # a push far beyond what the drive may hold against: the leg swings up fast
    status = rig.trip(DRIVE, DISTURBANCE_NM, 300.0, "velocity_limit")
    assert status["fault"]["value"] > 200.0
    assert rig.safe_state_syncs() <= 3
    rig.watch.inject(DRIVE, DISTURBANCE_NM, 0.0)
    rig.daemon.wait_for(lambda s: abs(s["velocity_dps"]) < 5.0, 20.0, "the leg to settle")
    rig.clear_and_reset(DRIVE, DISTURBANCE_NM, 0.0)


@needs_fast_loop
def test_torque_saturates_at_the_maximum_then_tracking_error_trips(rig: Rig) -> None:
    """Two rows at once: a push a little beyond what the drive may give makes the controller
    ask for more than the maximum, which is saturated (never sent above it), and the leg
    drifts away until the tracking error (controller divergence) passes 10°."""
    rig.enable(hold_deg=20.0)
    mark = rig.watch.mark()
    status = rig.trip(DRIVE, DISTURBANCE_NM, -75.0, "tracking_error", timeout_s=10.0)
    assert status["fault"]["value"] > 10.0
    torques = [abs(rpdo_torque_permille(f)) for f in rig.watch.frames(DRIVE_RPDO1, mark)]
    cfg = SHIPPED
    limit = math.floor(cfg.limits.torque_max_nm / cfg.drive.joint_torque_per_permille_nm)
    assert max(torques) == limit  # it did saturate...
    assert all(t <= limit for t in torques)  # ...and never sent more
    assert rig.daemon.status()["saturated_cycles"] > 0
    assert rig.safe_state_syncs() <= 3
    rig.watch.inject(DRIVE, DISTURBANCE_NM, 0.0)
    rig.daemon.wait_for(lambda s: abs(s["velocity_dps"]) < 5.0, 20.0, "the leg to settle")
    rig.clear_and_reset(DRIVE, DISTURBANCE_NM, 0.0)


@needs_fast_loop
def test_angle_sensor_and_motor_encoder_disagree(rig: Rig) -> None:
    rig.enable(hold_deg=20.0)
    status = rig.trip(SENSOR, SENSOR_JUMP_DEG, 5.0, "encoder_disagreement")
    assert 3.0 < status["fault"]["value"] < 7.0
    assert rig.safe_state_syncs() <= 3
    rig.clear_and_reset(SENSOR, SENSOR_JUMP_DEG, 0.0)


@needs_fast_loop
@pytest.mark.daemon_edits(OVERRUNS_DO_NOT_END_THE_RUN)
def test_first_disagreeing_reading_holds_the_torque_and_the_next_faults(rig: Rig) -> None:
    """limits.encoder_disagreement_cycles (2): in the first cycle whose two angles disagree
    the daemon sends the torque of the cycle before (one of them is wrong, and which is not
    known); the second in a row faults. The sensor jumps +5° in a jog, read on the bus."""
    assert SHIPPED.limits.encoder_disagreement_cycles == 2
    rig.enable()
    assert rig.daemon.command("jog", target_deg=40.0, speed_dps=60.0)["ok"]
    time.sleep(0.2)  # in the middle of the motion: the torque changes from cycle to cycle
    mark = rig.watch.mark()
    time.sleep(0.05)  # cycles before the jump on record
    status = rig.trip(SENSOR, SENSOR_JUMP_DEG, 5.0, "encoder_disagreement")
    assert 3.0 < status["fault"]["value"] < 7.0
    time.sleep(0.1)  # the detecting cycle's RPDO1 on record
    # cycle by cycle on the bus: (sensor counts, RPDO1 torque, RPDO1 controlword)
    cycles: list[tuple[int | None, int, int]] = []
    counts: int | None = None
    rpdo: tuple[int, int] | None = None
    for f in rig.watch.frames(since=mark):
        if f.cob_id == SYNC:
            if rpdo is not None:
                cycles.append((counts, *rpdo))
            counts, rpdo = None, None
        elif f.cob_id == SENSOR_TPDO1 and len(f.data) == 4:
            counts = int.from_bytes(f.data, "little")
        elif f.cob_id == DRIVE_RPDO1:
            rpdo = (rpdo_torque_permille(f), controlword(f))
    three_deg = 3.0 / 360.0 * SHIPPED.sensor.resolution_counts_per_turn
    readings = [(i, c[0]) for i, c in enumerate(cycles) if c[0] is not None]
    jump = next(i for (_, a), (i, b) in itertools.pairwise(readings) if b - a > three_deg)
    assert jump > 10, "no cycles before the jump on record"
    (_, torque_before, _), (_, torque_at, cw_at) = cycles[jump - 1], cycles[jump]
    assert cw_at not in STOP_CONTROLWORDS, cycles[jump - 2 : jump + 3]
    assert torque_at == torque_before, cycles[jump - 2 : jump + 3]
    assert any(cw in STOP_CONTROLWORDS for _, _, cw in cycles[jump + 1 : jump + 3]), cycles[
        jump - 2 : jump + 4
    ]
    # and the comparison means something: the torque moves in the cycles before
    changed = sum(cycles[i][1] != cycles[i - 1][1] for i in range(1, jump))
    assert changed > (jump - 1) // 4, (changed, jump)
    rig.clear_and_reset(SENSOR, SENSOR_JUMP_DEG, 0.0)


@pytest.mark.daemon_edits(EXOSKELETON_PDO_LIMIT)
@pytest.mark.parametrize(
    ("node", "reason"), [(DRIVE, "drive_pdo_missing"), (SENSOR, "sensor_pdo_missing")]
)
def test_pdo_missing_for_three_cycles(rig: Rig, node: int, reason: str) -> None:
    rig.enable()
    # exactly as many as the limit: the drive's next TPDO1 shows its reaction on the bus
    status = rig.trip(node, DROP_TPDOS, SHIPPED.limits.pdo_missing_cycles, reason)
    assert status["fault"]["value"] == 3.0
    assert rig.safe_state_syncs() <= 3
    rig.clear_and_reset(node, DROP_TPDOS, 0)


@needs_fast_loop
@pytest.mark.daemon_edits(OVERRUNS_DO_NOT_END_THE_RUN)
def test_sensor_pdos_missing_below_the_limit_hold_the_torque(rig: Rig) -> None:
    """One short of the exoskeleton's limit: no fault, and in the cycles without the
    sensor's angle the daemon sends the torque of the cycle before (it neither computes nor
    adapts on a held reading: loop.py 4e). The limits are the tolerant test config's, and
    overruns do not end the run (as in the soak): a stall of this machine is not what this
    tests (one, 81 periods long, faulted a run of the full suite)."""
    rig.enable()
    assert rig.daemon.command("jog", target_deg=40.0, speed_dps=60.0)["ok"]
    time.sleep(0.2)  # in the middle of the motion: the torque changes from cycle to cycle
    held_before = rig.daemon.status()["held_cycles"]
    mark = rig.watch.mark()
    time.sleep(0.02)  # cycles before the drops on record (a CI run dropped into the first)
    rig.watch.inject(SENSOR, DROP_TPDOS, SHIPPED.limits.pdo_missing_cycles - 1)
    status = rig.daemon.wait_for(lambda s: s["state"] == "ENABLED", 10.0, "the jog's end")
    assert status["fault"] is None
    # the two dropped, and any other cycle this machine's stalls left without a PDO
    assert status["held_cycles"] - held_before >= SHIPPED.limits.pdo_missing_cycles - 1
    # cycle by cycle on the bus: (the sensor's TPDO1 was seen, the RPDO1's torque)
    cycles: list[tuple[bool, int]] = []
    sensor_seen, torque = False, None
    for f in rig.watch.frames(since=mark):
        if f.cob_id == SYNC:
            if torque is not None:
                cycles.append((sensor_seen, torque))
            sensor_seen, torque = False, None
        elif f.cob_id == SENSOR_TPDO1:
            sensor_seen = True
        elif f.cob_id == DRIVE_RPDO1:
            torque = rpdo_torque_permille(f)
    without = [i for i, (seen, _) in enumerate(cycles) if not seen and i > 0]
    assert len(without) >= 2, "the dropped sensor TPDOs are not on the bus"
    for i in without:
        assert cycles[i][1] == cycles[i - 1][1], (i, cycles[max(0, i - 2) : i + 2])
    # and the comparison means something: the torque moves in the cycles that have the angle
    with_angle = [i for i, (seen, _) in enumerate(cycles[:200]) if seen and i > 0]
    changed = sum(cycles[i][1] != cycles[i - 1][1] for i in with_angle)
    assert changed > len(with_angle) // 4, (changed, len(with_angle))


def _exoskeleton(*keys: str) -> dict[str, Any]:
    """The exoskeleton's N-of-M window and the given rules' N (the others keep the bench
    profile's, or this machine's stalls trip one of them first)."""
    return {f"limits.{k}": getattr(SHIPPED.limits, k) for k in ("window_cycles", *keys)}


@needs_fast_loop
@pytest.mark.daemon_edits(_exoskeleton("pdo_missing_in_window_max"))
def test_pdos_missing_every_other_cycle_fault_within_the_window(rig: Rig) -> None:
    """An intermittent connector: the sensor's TPDO at every other SYNC only, for ever.
    Never two in a row (the streak rule alone held the torque on every other cycle for
    ever); more than N of the last M: FAULT by the (N+1)th missing one, 2(N+1) SYNCs."""
    n = SHIPPED.limits.pdo_missing_in_window_max
    rig.enable()
    status = rig.trip(SENSOR, DROP_EVERY, 2, "sensor_pdo_missing")
    assert (status["fault"]["value"], status["fault"]["limit_value"]) == (n + 1, n)
    assert rig.safe_state_syncs() <= 3
    detection = rig.figures["detection_syncs"]
    assert detection <= 2 * (n + 1) + 1, detection  # + the SYNC the SDO answer straddled
    rig.clear_and_reset(SENSOR, DROP_EVERY, 0)


@needs_fast_loop
@pytest.mark.daemon_edits(_exoskeleton("encoder_disagreement_in_window_max"))
def test_disagreement_every_other_cycle_faults_within_the_window(rig: Rig) -> None:
    """The sensor 5° off at every other SYNC: never two disagreeing pairs in a row (the
    streak rule, 2, never trips), more than N of the last M do."""
    n = SHIPPED.limits.encoder_disagreement_in_window_max
    rig.enable(hold_deg=20.0)
    rig.watch.inject(SENSOR, SENSOR_JUMP_EVERY, 2)
    status = rig.trip(SENSOR, SENSOR_JUMP_DEG, 5.0, "encoder_disagreement")
    assert 3.0 < status["fault"]["value"] < 7.0
    assert status["fault"]["limit_value"] == pytest.approx(
        SHIPPED.limits.encoder_disagreement_deg
    )
    assert rig.safe_state_syncs() <= 3
    detection = rig.figures["detection_syncs"]
    assert detection <= 2 * (n + 1) + 1, detection
    rig.watch.inject(SENSOR, SENSOR_JUMP_EVERY, 0)
    rig.clear_and_reset(SENSOR, SENSOR_JUMP_DEG, 0.0)


@needs_fast_loop
@pytest.mark.parametrize(("sub", "value"), [(TORQUE_IGNORED, 1), (TORQUE_LAG_SYNCS, 200)])
def test_a_drive_whose_torque_does_not_follow_faults(rig: Rig, sub: int, value: int) -> None:
    """0x6077 against the torque sent two periods before: a drive that ignores the target
    torque (or lags it by 200 SYNCs) while a jog asks for more and more of it."""
    lim = SHIPPED.limits
    rig.enable()
    rig.watch.inject(DRIVE, sub, value)
    rig.mark = rig.watch.mark()
    assert rig.daemon.command("jog", target_deg=40.0, speed_dps=60.0)["ok"]
    rig.injected_s = None
    status = rig.daemon.wait_for(lambda s: s["state"] == "FAULT", 5.0, "FAULT")
    fault = status["fault"]
    assert fault["reason"] == "torque_following", fault
    assert fault["value"] > lim.torque_following_band_nm
    assert fault["limit_value"] == pytest.approx(lim.torque_following_band_nm)
    rig.figures["_status"] = fault
    assert rig.safe_state_syncs() <= 3
    rig.clear_and_reset(DRIVE, sub, 0)


@pytest.mark.daemon_edits(
    {"daemon.drive_heartbeat_consumer_ms": exoskeleton_consumer_ms(sync_period_s())}
)
def test_a_drive_that_ignores_the_controlword_is_cut_off_for_its_heartbeat_consumer(
    rig: Rig,
) -> None:
    """In FAULT the drive stays in OPERATION ENABLED whatever it is sent: the daemon stops
    the master heartbeat and sends it NMT stop. Its consumer (the exoskeleton's 50 ms, not
    the bench's 200; 100 ms at the vcan stage's 5 ms, whose master heartbeat is 50 ms) then
    stops it within 200 ms of the FAULT: the last heartbeat + the consumer time.
    (firmware_sim's drive also quick-stops on leaving NMT OPERATIONAL; in STOPPED it sends
    no PDO and no EMCY, so its state is read after the reset's NMT start.)"""
    consumer_s = exoskeleton_consumer_ms(sync_period_s()) * 1e-3
    rig.enable(hold_deg=30.0)
    rig.watch.inject(DRIVE, CONTROLWORD_IGNORED, 1)
    rig.trip(SENSOR, SENSOR_JUMP_DEG, 40.0, "angle_limit")
    time.sleep(0.5)
    frames = rig.watch.frames(since=rig.mark)
    stop_at = next(
        i
        for i, f in enumerate(frames)
        if f.cob_id == DRIVE_RPDO1 and controlword(f) in STOP_CONTROLWORDS
    )
    fault_s = frames[stop_at].time_s
    after = [f for f in frames[stop_at:] if f.cob_id == DRIVE_TPDO1]
    assert after and all(_state(drive_statusword(f)) == C.OPERATION_ENABLED for f in after[:5])
    nmt_stop = next(f for f in frames if f.cob_id == 0x000 and f.data[:2] == bytes([0x02, 1]))
    # every heartbeat seen, not only since the mark: at the vcan stage's 5 ms the master's
    # heartbeat is 50 ms, and the FAULT can come before the first one after the mark
    beats = [f.time_s for f in rig.watch.frames() if f.cob_id == MASTER_HEARTBEAT]
    assert not [t for t in beats if t > nmt_stop.time_s], "the master heartbeat went on"
    last_beat = max(t for t in beats if t <= nmt_stop.time_s)
    cut_ms = (nmt_stop.time_s - fault_s) * 1000.0
    stopped_ms = (last_beat + consumer_s - fault_s) * 1000.0
    rig.record(cut_off_ms=round(cut_ms, 1), consumer_stops_it_by_ms=round(stopped_ms, 1))
    assert stopped_ms <= 200.0, (cut_ms, stopped_ms)
    rig.watch.inject(SENSOR, SENSOR_JUMP_DEG, 0.0)
    mark = rig.watch.mark()
    assert rig.daemon.command("reset")["ok"]  # NMT start to the drive, heartbeat again
    rig.watch.inject(DRIVE, CONTROLWORD_IGNORED, 0)
    back = rig.watch.recorder.wait_for(lambda f: f.cob_id == DRIVE_TPDO1, 2.0, mark)
    assert back is not None, "no drive TPDO after the NMT start"
    assert _state(drive_statusword(back)) in TORQUE_FREE_STATES, hex(drive_statusword(back))
    assert drive_torque_permille(back) == 0
    for _ in range(3):  # the first reset ran while the drive still ignored it
        status = rig.daemon.wait_for(lambda s: s["state"] in ("READY", "FAULT"), 10.0, "reset")
        if status["state"] == "READY":
            break
        # the leg swings down from 30° torque-free meanwhile: a reset while it is past the
        # hard limit (-9.7° seen at 5 ms) faults angle_limit again
        rig.daemon.wait_for(
            lambda s: abs(s["velocity_dps"]) < 2.0 and abs(s["angle_deg"]) < 5.0, 10.0,
            "the leg at rest",
        )
        assert rig.daemon.command("reset")["ok"]
        # the cycle takes the request up (RESETTING) at its next period: until then the
        # status still says FAULT (at 5 ms the three resets went by before one was walked)
        time.sleep(50 * sync_period_s())
    rig.daemon.wait_state("READY")


# the limit cycle of a controller with too much gain and no slew limit (in simulation it
# chatters between ±60 N·m: tests/kneectl/daemon/test_stages.py)
HIGH_GAIN = {"controller.c2_nms_per_rad": 3000.0, "controller.torque_slew_nm_per_ms": 120.0}


@needs_fast_loop
@pytest.mark.daemon_edits(HIGH_GAIN)
def test_a_torque_that_oscillates_faults(rig: Rig) -> None:
    assert rig.daemon.command("enable")["ok"]
    rig.mark = rig.watch.mark()
    status = rig.daemon.wait_for(
        lambda s: s["state"] == "FAULT" or s["state"] == "ENABLED", 5.0, "ENABLED or FAULT"
    )
    if status["state"] == "ENABLED":  # holding still can be quiet: a jog excites it
        assert rig.daemon.command("jog", target_deg=30.0, speed_dps=60.0)["ok"]
        status = rig.daemon.wait_for(lambda s: s["state"] == "FAULT", 5.0, "FAULT")
    fault = status["fault"]
    assert fault["reason"] == "torque_oscillation", fault
    assert fault["value"] > SHIPPED.limits.torque_reversals_in_window_max
    rig.figures["_status"] = fault
    assert rig.safe_state_syncs() <= 3


@pytest.mark.daemon_edits(EXOSKELETON_PDO_LIMIT)
def test_malformed_drive_pdo_counts_as_missing(rig: Rig) -> None:
    rig.enable()
    rig.trip(DRIVE, MALFORMED, SHIPPED.limits.pdo_missing_cycles, "drive_pdo_missing")
    assert rig.safe_state_syncs() <= 3
    assert rig.daemon.status()["malformed_frames"] >= 3
    rig.clear_and_reset(DRIVE, MALFORMED, 0)


@pytest.mark.parametrize(
    ("sub", "code", "meaning"),
    [
        (OVER_CURRENT, "0x2310", "over-current"),
        (UNDER_VOLTAGE, "0x3220", "under-voltage"),
    ],
)
def test_drive_emergency_with_its_meaning(rig: Rig, sub: int, code: str, meaning: str) -> None:
    rig.enable()
    status = rig.trip(DRIVE, sub, 1, "drive_emcy")
    assert status["fault"]["code"] == code
    assert meaning in status["fault"]["text"]
    assert rig.safe_state_syncs() <= 3
    faults = rig.daemon.events("fault")
    assert faults and faults[-1]["code"] == code
    rig.clear_and_reset(DRIVE, sub, 0)


@pytest.mark.daemon_edits(EXOSKELETON_HEARTBEAT_LIMIT)
@pytest.mark.parametrize(
    ("node", "reason"), [(DRIVE, "drive_heartbeat_lost"), (SENSOR, "sensor_heartbeat_lost")]
)
def test_heartbeat_lost_for_three_periods(rig: Rig, node: int, reason: str) -> None:
    rig.enable()
    status = rig.trip(node, HEARTBEAT_SILENT, 1, reason)
    period_ms = max(10.0, round(10.0 * sync_period_s() / 0.001))  # as daemon_config sets it
    assert 3 * period_ms < status["fault"]["value"] < 3 * period_ms + 2 * period_ms
    assert rig.safe_state_syncs() <= 3
    rig.clear_and_reset(node, HEARTBEAT_SILENT, 0)


NMT_ENTER_PRE_OPERATIONAL, NMT_START, NMT_PRE_OPERATIONAL_STATE = 0x80, 0x01, 0x7F


# A node sent to PRE-OPERATIONAL stops its PDOs at once but tells its state only with its
# next heartbeat (10 ms): with PDO missing at 25 cycles the margin would be a VM stall.
# (and the sensor's missing angle holds the torque: the held rules get the same margin)
_MOST = most_lost_cycles(sync_period_s())
NMT_BEFORE_PDO_MISSING = {
    "limits.pdo_missing_cycles": min(100, _MOST),
    "limits.held_cycles_max": min(100, _MOST) - 1,
    "limits.pdo_missing_in_window_max": min(62, _MOST) - 1,
    "limits.held_in_window_max": min(62, _MOST) - 1,
}


def _nmt(rig: Rig, command: int, node: int) -> None:
    """What another master on the bus (a CANopen tool) may send: an NMT command."""
    rig.watch.network.send_message(0x000, bytes([command, node]))


def _back_to_operational(rig: Rig, node: int) -> None:
    """NMT start, then until the node's heartbeat says OPERATIONAL (0x05)."""
    mark = rig.watch.mark()
    _nmt(rig, NMT_START, node)
    end = time.monotonic() + 5.0
    while not any(f.data[:1] == b"\x05" for f in rig.watch.frames(0x700 + node, mark)):
        assert time.monotonic() < end, f"node {node} not back in OPERATIONAL"
        time.sleep(0.01)


@pytest.mark.daemon_edits(NMT_BEFORE_PDO_MISSING)
def test_sensor_sent_out_of_nmt_operational(rig: Rig) -> None:
    rig.enable()
    rig.mark = rig.watch.mark()
    _nmt(rig, NMT_ENTER_PRE_OPERATIONAL, SENSOR)
    rig.injected_s = time.monotonic()
    status = rig.daemon.wait_for(lambda s: s["state"] == "FAULT", 5.0, "FAULT")
    assert status["fault"]["reason"] == "sensor_nmt_state", status["fault"]
    assert status["fault"]["value"] == NMT_PRE_OPERATIONAL_STATE
    rig.figures["_status"] = status["fault"]
    assert rig.safe_state_syncs() <= 3
    _back_to_operational(rig, SENSOR)
    rig.clear_and_reset(SENSOR, SENSOR_JUMP_DEG, 0.0)


@pytest.mark.daemon_edits(NMT_BEFORE_PDO_MISSING)
def test_drive_sent_out_of_nmt_operational(rig: Rig) -> None:
    """The drive itself quick-stops when it leaves OPERATIONAL (its RPDOs stop counting);
    in PRE-OPERATIONAL it sends no PDO, so its state is read over SDO."""
    rig.enable()
    mark = rig.watch.mark()
    _nmt(rig, NMT_ENTER_PRE_OPERATIONAL, DRIVE)
    injected = time.monotonic()
    status = rig.daemon.wait_for(lambda s: s["state"] == "FAULT", 5.0, "FAULT")
    assert status["fault"]["reason"] == "drive_nmt_state", status["fault"]
    assert status["fault"]["value"] == NMT_PRE_OPERATIONAL_STATE
    rig.figures["_status"] = status["fault"]
    time.sleep(1.0)
    frames = rig.watch.frames(since=mark)
    stop_at = next(
        (
            i
            for i, f in enumerate(frames)
            if f.cob_id == DRIVE_RPDO1 and controlword(f) in STOP_CONTROLWORDS
        ),
        None,
    )
    assert stop_at is not None, "no quick stop (or disable voltage) on the bus"
    stop = frames[stop_at]
    assert all(  # no torque asked for after detection
        rpdo_torque_permille(f) == 0 for f in frames[stop_at:] if f.cob_id == DRIVE_RPDO1
    )
    rig.record(
        detection_syncs=sum(
            1 for f in frames if f.cob_id == SYNC and injected <= f.time_s <= stop.time_s
        )
    )
    drive = rig.watch.node(DRIVE)
    state = _state(int.from_bytes(drive.sdo.upload(0x6041, 0), "little"))
    assert state in TORQUE_FREE_STATES, state
    assert int.from_bytes(drive.sdo.upload(0x6077, 0), "little", signed=True) == 0
    _back_to_operational(rig, DRIVE)
    rig.clear_and_reset(DRIVE, DISTURBANCE_NM, 0.0)


@needs_fast_loop
def test_stuck_sensor_is_caught(rig: Rig) -> None:
    rig.enable(hold_deg=30.0)
    # the sensor freezes while a jog goes on: the controller believes the leg is not moving;
    # the motor encoder sees it move, and the error to the trajectory grows
    rig.mark = rig.watch.mark()
    rig.watch.inject(SENSOR, SENSOR_STUCK, 1)
    rig.injected_s = time.monotonic()
    assert rig.daemon.command("jog", target_deg=50.0, speed_dps=60.0)["ok"]
    status = rig.daemon.wait_for(lambda s: s["state"] == "FAULT", 5.0, "FAULT")
    assert status["fault"]["reason"] in ("encoder_disagreement", "tracking_error"), status["fault"]
    rig.figures["_status"] = status["fault"]
    assert rig.safe_state_syncs() <= 3
    rig.clear_and_reset(SENSOR, SENSOR_STUCK, 0)


@pytest.mark.daemon_edits(EXOSKELETON_OVERRUN_LIMIT)
def test_loop_overruns_in_a_row(rig: Rig) -> None:
    rig.enable()
    rig.mark = rig.watch.mark()
    # stop the daemon's process for 20 periods: the cycle cannot keep its schedule
    rig.injected_s = time.monotonic()
    rig.daemon.proc.send_signal(signal.SIGSTOP)
    time.sleep(20 * sync_period_s())
    rig.daemon.proc.send_signal(signal.SIGCONT)
    status = rig.daemon.wait_for(lambda s: s["state"] == "FAULT", 5.0, "FAULT")
    assert status["fault"]["reason"] == "loop_overruns", status["fault"]
    rig.figures["_status"] = status["fault"]
    assert status["fault"]["value"] >= 5
    assert status["loop_overruns"] >= 5
    assert rig.safe_state_syncs() <= 3
    reset_s = time.monotonic()
    reply = rig.daemon.command("reset")
    assert reply["ok"], reply
    rig.daemon.wait_state("READY", 10.0)
    rig.record(recovery_ms=round((time.monotonic() - reset_s) * 1000.0, 1))
