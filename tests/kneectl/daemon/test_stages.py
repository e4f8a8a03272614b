"""The cycle's stages (kneectl/daemon/stages.py) called directly on plain arrays: frames,
measurements, every command in every state, the controlword state machine, motions,
control, the torque sent, the telemetry row and the status. The fault check has its own
file (test_fault_checks.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from kneectl.bus import cia402
from kneectl.bus.frames import FLAG_ERROR, FLAG_EXTENDED, FLAG_REMOTE
from kneectl.config import Config, load_config
from kneectl.control.kernel import O_DX1D, O_U, O_X1D, O_Z1, S_INITIALISED, S_U_PREV, S_X2D
from kneectl.control.trajectory import GAIT, HOLD, QUINTIC
from kneectl.daemon import stages
from kneectl.daemon.layout import (
    ALLOWED_IN,
    GOT_ALL,
    GOT_SENSOR,
    GOT_TPDO1,
    GOT_TPDO2,
    RESULT_ACCEPTED,
    RESULT_REFUSED_STATE,
    RESULT_REFUSED_TARGET,
    STATE_NAMES,
    Command,
    Event,
    Motion,
    State,
    status_reply,
)
from kneectl.daemon.safety import Fault
from tests.kneectl.daemon.cycle_rig import Rig, frame

OPERATION_ENABLED_SW = 0x0237
SWITCHED_ON_SW = 0x0233
FAULT_SW = 0x0218


@pytest.fixture(scope="module")
def cfg() -> Config:
    return load_config()


@pytest.fixture
def rig(cfg: Config) -> Rig:
    return Rig(cfg)


def take(rig: Rig, cob: int, data: bytes, in_window: bool = True, now: int = 123) -> None:
    stages.take_frame(rig.p, frame(cob, data), rig.rx, now, in_window, rig.events, 0.5)


# --- frames (moved from test_loop_units.py) --------------------------------------------------


def test_pdos_in_the_window_set_values_and_flags(rig: Rig) -> None:
    take(
        rig,
        0x181,
        (0x0237).to_bytes(2, "little")
        + (-1000).to_bytes(4, "little", signed=True)
        + (-25).to_bytes(2, "little", signed=True),
    )
    take(rig, 0x281, (-1500).to_bytes(4, "little", signed=True))
    take(rig, 0x182, (40000).to_bytes(4, "little"))
    assert rig.rx["got"] == GOT_ALL
    assert rig.rx["statusword"] == 0x0237
    assert rig.rx["position"] == -1000
    assert rig.rx["torque_permille"] == -25
    assert rig.rx["velocity"] == -1500
    assert rig.rx["sensor_counts"] == 40000


def test_a_pdo_of_the_wrong_length_counts_as_missing(rig: Rig) -> None:
    take(rig, 0x181, bytes(7))
    take(rig, 0x281, bytes(3))
    take(rig, 0x182, bytes(8))
    assert rig.rx["got"] == 0
    assert rig.rx["malformed"] == 3


def test_a_pdo_outside_the_window_is_late_and_not_used(rig: Rig) -> None:
    take(rig, 0x182, (777).to_bytes(4, "little"), in_window=False)
    assert rig.rx["got"] == 0 and rig.rx["sensor_counts"] == 0
    assert rig.rx["late"] == 1


def test_emcy_is_pending_with_its_code_and_raw_bytes_in_an_event(rig: Rig) -> None:
    take(rig, 0x081, bytes([0x10, 0x23, 0x01, 0xAA, 0xBB, 0xCC, 0xDD, 0xEE]))
    assert rig.rx["drive_emcy"] == 0x2310
    row = rig.event_rows()[0]
    assert row["kind"] == Event.EMCY and row["b"] == 0x2310
    raw = int(row["c"]).to_bytes(4, "little") + int(row["d"]).to_bytes(4, "little")
    assert raw == bytes([0x10, 0x23, 0x01, 0xAA, 0xBB, 0xCC, 0xDD, 0xEE])
    take(rig, 0x081, bytes(8))  # error reset: no new pending fault
    assert rig.rx["drive_emcy"] == 0x2310
    take(rig, 0x082, bytes([0x00, 0x73, 0, 0, 0, 0, 0, 0]))
    assert rig.rx["sensor_emcy"] == 0x7300


def test_heartbeat_records_time_and_state_changes(rig: Rig) -> None:
    take(rig, 0x701, bytes([0x7F]), now=1000)
    take(rig, 0x701, bytes([0x05]), now=2000)
    take(rig, 0x701, bytes([0x05]), now=3000)
    assert rig.rx["drive_heartbeat_ns"] == 3000 and rig.rx["drive_nmt"] == 0x05
    kinds = [int(r["kind"]) for r in rig.event_rows()]
    assert kinds == [Event.NMT, Event.NMT]  # one per change, not per heartbeat
    take(rig, 0x701, bytes([0x05, 0x00]))
    assert rig.rx["malformed"] == 1
    take(rig, 0x702, bytes([0x85]), now=4000)  # bit 7: node guarding's toggle bit
    assert rig.rx["sensor_nmt"] == 0x05 and rig.rx["sensor_heartbeat_ns"] == 4000


def test_frames_of_others_and_error_frames_are_ignored(rig: Rig) -> None:
    before = rig.rx.copy()
    for cob in (0x080, 0x201, 0x77F, 0x183, 0x601, 0x581):  # ours, or not for us
        take(rig, cob, bytes(8))
    assert rig.rx == before
    stages.take_frame(rig.p, frame(0x181, bytes(8), FLAG_ERROR), rig.rx, 0, True, rig.events, 0.0)
    assert rig.rx["bus_errors"] == 1 and rig.rx["got"] == 0


@settings(max_examples=500, deadline=None)
@given(
    cob=st.sampled_from([0x181, 0x281, 0x182, 0x081, 0x082, 0x701, 0x702]) | st.integers(0, 0x7FF),
    data=st.binary(min_size=0, max_size=8),
    flags=st.sampled_from([0, FLAG_EXTENDED, FLAG_REMOTE, FLAG_ERROR]),
    in_window=st.booleans(),
)
def test_dispatch_takes_any_frame_and_only_well_formed_pdos(
    cfg: Config, cob: int, data: bytes, flags: int, in_window: bool
) -> None:
    rig = Rig(cfg)
    stages.take_frame(rig.p, frame(cob, data, flags), rig.rx, 7, in_window, rig.events, 0.0)
    got = int(rig.rx["got"])
    expected_length = {0x181: 8, 0x281: 4, 0x182: 4}
    well_formed_pdo = flags == 0 and in_window and expected_length.get(cob, -1) == len(data)
    assert bool(got) == well_formed_pdo  # taken exactly when it is a well-formed PDO
    pending = {0x081: rig.rx["drive_emcy"], 0x082: rig.rx["sensor_emcy"]}
    for emcy_cob, code in pending.items():
        if cob == emcy_cob and flags == 0 and len(data) == 8 and data[:2] != b"\0\0":
            assert code == int.from_bytes(data[:2], "little")  # an EMCY's code is pending
        elif code != -1:
            assert cob == emcy_cob and len(data) == 8  # nothing else makes one pending
    assert rig.events.head[0]["written"] <= 1  # at most one event per frame


# --- measurements ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("counts", "expected_deg"),
    [
        (0, 0.0),
        (16384, 90.0),
        (65536 - 182, -0.9997),
        (32768, 180.0),
        (65535, -0.0055),
    ],
)
def test_sensor_counts_wrap_into_minus_180_to_180(
    rig: Rig, counts: int, expected_deg: float
) -> None:
    angle = stages.sensor_angle_rad(rig.p, counts)
    assert math.degrees(angle) == pytest.approx(expected_deg, abs=1e-3)


def test_disagreement_compares_readings_of_the_same_sync_only() -> None:
    both = GOT_TPDO1 | GOT_SENSOR
    assert stages.disagreement_rad(True, both, 0.30, 0.20) == pytest.approx(0.10)
    assert stages.disagreement_rad(True, GOT_ALL, 0.20, 0.30) == pytest.approx(0.10)
    # one of the two PDOs missing this cycle: the held value is not compared
    assert stages.disagreement_rad(True, GOT_TPDO1 | GOT_TPDO2, 0.30, 0.20) == 0.0
    assert stages.disagreement_rad(True, GOT_SENSOR, 0.30, 0.20) == 0.0
    # before the encoder is referenced to the sensor
    assert stages.disagreement_rad(False, both, 0.30, 0.20) == 0.0


def _readings(rig: Rig, got: int, counts: int, position: int, rpm: int = 0) -> None:
    rx = rig.rx
    rx["got"] = got
    rx["seen"] |= got
    rx["sensor_counts"] = counts
    rx["position"] = position
    rx["velocity"] = rpm
    rx["statusword"] = OPERATION_ENABLED_SW


def test_measure_references_the_encoder_to_the_sensor_and_holds_what_is_missing(
    rig: Rig,
) -> None:
    p, m = rig.p, rig.m
    counts_30 = round(math.radians(30) / (2 * math.pi) * p["sensor_counts_per_turn"])
    _readings(rig, GOT_ALL, counts_30, 1000, rpm=600)
    stages.measure(p, rig.rx, m, int(State.READY))
    assert math.degrees(m["angle_rad"]) == pytest.approx(30, abs=0.01)
    assert m["encoder_referenced"] and m["encoder_angle_rad"] == m["angle_rad"]
    assert m["velocity_rad_s"] == pytest.approx(600 * p["velocity_rad_s_per_unit"])
    assert m["drive_state"] == cia402.OPERATION_ENABLED and m["missing_drive"] == 0
    # the encoder moves on 100 counts: the same offset, its own angle
    _readings(rig, GOT_ALL, counts_30, 1100)
    stages.measure(p, rig.rx, m, int(State.READY))
    moved = 100 * p["encoder_rad_per_count"]
    assert m["encoder_angle_rad"] == pytest.approx(m["angle_rad"] + moved)
    assert m["disagreement_rad"] == pytest.approx(moved)
    # nothing this cycle: angle and velocity held, both counted missing
    angle, velocity = m["angle_rad"], m["velocity_rad_s"]
    _readings(rig, 0, 0, 0, rpm=-9999)
    stages.measure(p, rig.rx, m, int(State.READY))
    assert (m["angle_rad"], m["velocity_rad_s"]) == (angle, velocity)
    assert (m["missing_drive"], m["missing_sensor"], m["got"]) == (1, 1, 0)
    assert m["disagreement_rad"] == 0.0  # no pair of this SYNC to compare


def test_before_the_first_pdos_nothing_is_missing_while_starting(rig: Rig) -> None:
    stages.measure(rig.p, rig.rx, rig.m, int(State.STARTING))
    assert (rig.m["missing_drive"], rig.m["missing_sensor"]) == (0, 0)
    stages.measure(rig.p, rig.rx, rig.m, int(State.READY))
    assert (rig.m["missing_drive"], rig.m["missing_sensor"]) == (1, 1)


def test_a_disagreement_is_confirmed_after_its_cycles_in_a_row(rig: Rig) -> None:
    p, m = rig.p, rig.m
    _readings(rig, GOT_ALL, 0, 0)
    stages.measure(p, rig.rx, m, int(State.ENABLED))  # referenced at 0
    off = round(1.5 * p["disagreement_rad"] / p["encoder_rad_per_count"])
    runs = []
    for _ in range(int(p["disagreement_cycles"])):
        _readings(rig, GOT_ALL, 0, off)
        stages.measure(p, rig.rx, m, int(State.ENABLED))
        runs.append((int(m["disagreement_run"]), m["confirmed_disagreement_rad"] > 0))
    n = int(p["disagreement_cycles"])
    assert runs == [(i, i >= n) for i in range(1, n + 1)]
    _readings(rig, GOT_ALL, 0, 0)
    stages.measure(p, rig.rx, m, int(State.ENABLED))
    assert m["disagreement_run"] == 0 and m["confirmed_disagreement_rad"] == 0.0


def test_a_gap_does_not_end_a_disagreement(rig: Rig) -> None:
    p, m = rig.p, rig.m
    _readings(rig, GOT_ALL, 0, 0)
    stages.measure(p, rig.rx, m, int(State.ENABLED))  # referenced at 0
    off = round(1.5 * p["disagreement_rad"] / p["encoder_rad_per_count"])
    _readings(rig, GOT_ALL, 0, off)
    stages.measure(p, rig.rx, m, int(State.ENABLED))
    _readings(rig, GOT_TPDO1 | GOT_TPDO2, 0, off)  # no sensor PDO: no pair, no verdict
    stages.measure(p, rig.rx, m, int(State.ENABLED))
    assert m["disagreement_run"] == 1 and m["stale"]
    _readings(rig, GOT_ALL, 0, off)
    stages.measure(p, rig.rx, m, int(State.ENABLED))
    assert m["disagreement_run"] == 2 and m["confirmed_disagreement_rad"] > 0


def _every_other(rig: Rig, cycles: int, bad: int) -> list[tuple[int, int]]:
    """measure over ``cycles`` RUNNING cycles, only ``bad`` PDOs in every other one: the
    drive's missing count in the window and its streak, by cycle."""
    counts = []
    for i in range(cycles):
        _readings(rig, bad if i % 2 else GOT_ALL, 0, 0)
        stages.measure(rig.p, rig.rx, rig.m, int(State.RUNNING))
        counts.append((int(rig.m["drive_missing_in_window"]), int(rig.m["missing_drive"])))
    return counts


def test_pdos_missing_every_other_cycle_fill_the_window_and_never_a_streak(rig: Rig) -> None:
    p, m = rig.p, rig.m
    cycles, n = int(p["window_cycles"]), int(p["pdo_missing_in_window_max"])
    counts = _every_other(rig, 2 * cycles, GOT_SENSOR | GOT_TPDO2)
    assert max(streak for _count, streak in counts) == 1  # the streak never grows
    assert counts[2 * n + 1][0] == n + 1  # more than N after 2N + 2 cycles
    assert counts[-1][0] == cycles // 2  # half the window, for ever
    # the held torque counts the same way (the velocity is in TPDO2: here it comes)
    assert m["held_in_window"] == 0
    rig2 = Rig(rig.cfg)
    _every_other(rig2, 2 * cycles, GOT_TPDO1 | GOT_TPDO2)  # no angle
    assert rig2.m["held_in_window"] == cycles // 2 and rig2.m["held_run"] <= 1
    assert rig2.m["sensor_missing_in_window"] == cycles // 2


def test_disagreeing_pairs_every_other_cycle_are_confirmed_by_the_window(rig: Rig) -> None:
    p, m = rig.p, rig.m
    _readings(rig, GOT_ALL, 0, 0)
    stages.measure(p, rig.rx, m, int(State.RUNNING))  # referenced at 0
    off = round(1.5 * p["disagreement_rad"] / p["encoder_rad_per_count"])
    n = int(p["disagreement_in_window_max"])
    confirmed = []
    for i in range(4 * n):
        _readings(rig, GOT_ALL, 0, off if i % 2 else 0)
        stages.measure(p, rig.rx, m, int(State.RUNNING))
        confirmed.append(m["confirmed_disagreement_rad"] > 0)
        assert m["disagreement_run"] <= 1
    assert confirmed.index(True) == 2 * (n + 1) - 1  # the (N+1)th disagreeing pair


def test_held_cycles_count_in_torque_states_only(rig: Rig) -> None:
    for state in State:
        r = Rig(rig.cfg)
        _readings(r, GOT_TPDO1 | GOT_TPDO2, 0, 0)
        stages.measure(r.p, r.rx, r.m, int(state))
        torque = state in (State.ENABLED, State.RUNNING, State.STOPPING)
        assert (r.m["held_run"], r.m["held_in_window"]) == ((1, 1) if torque else (0, 0))


def test_a_window_forgets_what_is_older_than_its_cycles() -> None:
    history, count = 0, 0
    for _ in range(5):
        history, count = stages.slide(history, count, True, 8)
    for _ in range(7):
        history, count = stages.slide(history, count, False, 8)
    assert count == 1 and history == 0b1000_0000
    history, count = stages.slide(history, count, False, 8)
    assert (history, count) == (0, 0)
    for _ in range(100):
        history, count = stages.slide(history, count, True, 62)
    assert count == 62 and history == (1 << 62) - 1


def test_measure_notes_each_node_once_operational(rig: Rig) -> None:
    rig.rx["drive_nmt"] = 0x05
    stages.measure(rig.p, rig.rx, rig.m, int(State.STARTING))
    assert rig.m["seen_operational"] == 1
    rig.rx["drive_nmt"] = 0x7F
    rig.rx["sensor_nmt"] = 0x05
    stages.measure(rig.p, rig.rx, rig.m, int(State.STARTING))
    assert rig.m["seen_operational"] == 3  # once seen, kept: the NMT check judges leaving


# --- commands: every command in every state ---------------------------------------------------


@pytest.mark.parametrize(
    ("cmd", "allowed"),
    [
        (Command.ENABLE, {State.READY}),
        (Command.DISABLE, {State.ENABLING, State.ENABLED, State.RUNNING, State.STOPPING}),
        (Command.GAIT, {State.ENABLED}),
        (Command.JOG, {State.ENABLED}),
        (Command.STOP, {State.RUNNING}),
        (Command.RESET, {State.FAULT}),
        (Command.SHUTDOWN, set(range(len(STATE_NAMES)))),
        (Command.RESTORE_FAULT, {State.READY}),
    ],
)
def test_command_rules(cmd: int, allowed: set[int]) -> None:
    allows = stages.command_allowed
    assert {s for s in range(len(STATE_NAMES)) if allows(int(cmd), s)} == allowed


# the state an accepted command leaves the cycle in, and its motion
AFTER = {
    Command.ENABLE: (State.ENABLING, Motion.NONE),
    Command.DISABLE: (State.DISABLING, Motion.NONE),
    Command.GAIT: (State.RUNNING, Motion.APPROACH),
    Command.JOG: (State.RUNNING, Motion.JOG),
    Command.STOP: (State.STOPPING, Motion.NONE),
    Command.RESET: (State.RESETTING, Motion.NONE),
    Command.SHUTDOWN: (State.SHUTTING_DOWN, Motion.NONE),
    Command.RESTORE_FAULT: (State.FAULT, Motion.NONE),
}


@pytest.mark.parametrize("state", list(State), ids=lambda s: s.name)
@pytest.mark.parametrize("cmd", list(Command), ids=lambda c: c.name)
def test_every_command_in_every_state(cfg: Config, cmd: Command, state: State) -> None:
    rig = Rig(cfg)
    rig.c["state"] = state
    rig.c["state_cycles"] = 17
    rig.mo["kind"] = Motion.GAIT if state == State.RUNNING else Motion.NONE
    rig.mb["cmd"] = cmd
    rig.mb["arg0"] = 2.8 if cmd == Command.GAIT else math.radians(20)
    rig.mb["arg1"] = 3 if cmd == Command.GAIT else math.radians(30)
    rig.mb["seq"] = 1
    before_cycle, before_motion = rig.c.copy(), rig.mo.copy()
    before_cycle["last_seq"] = 1  # taken, refused or not
    stages.take_command(rig.p, rig.mb, rig.c, rig.m, rig.rx, rig.mo, rig.ctl, 5, 1.0, rig.events)
    accepted = state in ALLOWED_IN.get(cmd, ())
    assert rig.mb["ack_seq"] == 1 and rig.c["last_seq"] == 1
    assert rig.mb["result"] == (RESULT_ACCEPTED if accepted else RESULT_REFUSED_STATE)
    if accepted and cmd == Command.SHUTDOWN and state in (State.RUNNING, State.STOPPING):
        # a motion comes to its smooth stop first; run_motion shuts down at its end
        assert (rig.c["state"], rig.mo["kind"]) == (State.STOPPING, Motion.NONE)
        assert rig.c["shutdown_requested"]
    elif accepted:
        assert (rig.c["state"], rig.mo["kind"]) == AFTER[cmd]
    else:
        assert (rig.c, rig.mo) == (before_cycle, before_motion)  # nothing else changed
        assert rig.c["state"] == state and rig.c["state_cycles"] == 17
    (event,) = rig.event_rows(Event.COMMAND)
    assert (event["a"], event["b"], event["c"]) == (cmd, rig.mb["result"], rig.c["state"])
    # the same seq again is no new command
    stages.take_command(rig.p, rig.mb, rig.c, rig.m, rig.rx, rig.mo, rig.ctl, 5, 1.0, rig.events)
    assert len(rig.event_rows(Event.COMMAND)) == 1


def test_restore_fault_latches_the_last_runs_fault_and_reset_clears_it(cfg: Config) -> None:
    rig = Rig(cfg)
    rig.c["state"] = State.READY
    code = int(Fault.UNCLEAN_SHUTDOWN)
    assert _command(rig, Command.RESTORE_FAULT, float(code), 12.5, t_s=3.0) == RESULT_ACCEPTED
    c = rig.c
    assert (c["state"], c["fault_code"], c["fault_value"], c["fault_phase"]) == (
        State.FAULT, code, 12.5, 0
    )
    (fault,) = rig.event_rows(Event.FAULT)
    assert (fault["a"], fault["b"], fault["c"]) == (code, 12.5, 0)
    assert _command(rig, Command.ENABLE) == RESULT_REFUSED_STATE
    assert _command(rig, Command.RESET) == RESULT_ACCEPTED and rig.c["fault_code"] == 0


@pytest.mark.parametrize(
    ("cmd", "arg0_deg", "arg1"),
    [
        (Command.JOG, 61.0, math.radians(30)),  # beyond the soft limit (0…60°)
        (Command.JOG, -1.0, math.radians(30)),
        (Command.JOG, math.nan, math.radians(30)),
        (Command.JOG, 30.0, 0.0),  # no speed
        (Command.JOG, 30.0, math.radians(201)),  # faster than the velocity limit
        (Command.JOG, 30.0, math.nan),
        (Command.GAIT, math.nan, 3.0),  # cycle time (s, not deg here)
        (Command.GAIT, -2.8, 3.0),
        (Command.GAIT, 2.8, 0.0),  # no cycle
        (Command.GAIT, 2.8, math.inf),
    ],
)
def test_the_cycle_refuses_a_motion_outside_its_limits(
    cfg: Config, cmd: Command, arg0_deg: float, arg1: float
) -> None:
    """Whatever reaches the mailbox (the socket checks first): refused, nothing moves."""
    rig = Rig(cfg)
    rig.c["state"] = State.ENABLED
    arg0 = math.radians(arg0_deg) if cmd == Command.JOG else arg0_deg
    before = rig.mo.copy()
    assert _command(rig, cmd, arg0, arg1) == RESULT_REFUSED_TARGET
    assert rig.c["state"] == State.ENABLED and rig.mo == before
    assert _command(rig, Command.JOG, math.radians(60.0), math.radians(200)) == RESULT_ACCEPTED


def _command(rig: Rig, cmd: Command, arg0: float = 0.0, arg1: float = 0.0, t_s: float = 1.0) -> int:
    rig.mb["cmd"] = cmd
    rig.mb["arg0"] = arg0
    rig.mb["arg1"] = arg1
    rig.mb["seq"] += 1
    stages.take_command(rig.p, rig.mb, rig.c, rig.m, rig.rx, rig.mo, rig.ctl, 77, t_s, rig.events)
    return int(rig.mb["result"])


def test_jog_gait_and_stop_write_their_trajectories(rig: Rig) -> None:
    rig.c["state"] = State.ENABLED
    rig.ctl.out[O_X1D] = math.radians(10)
    assert _command(rig, Command.JOG, math.radians(40), math.radians(30)) == RESULT_ACCEPTED
    assert rig.ctl.traj[0] == QUINTIC and rig.mo["target_rad"] == pytest.approx(math.radians(40))
    # rest to rest over 30°: 15/8 · 30°/T = 30 °/s -> T = 1.875 s
    assert rig.mo["end_s"] == pytest.approx(1.0 + 1.875)
    rig.ctl.out[O_DX1D] = math.radians(20)  # moving at 20 °/s when the stop comes
    assert _command(rig, Command.STOP) == RESULT_ACCEPTED
    duration = rig.p["stop_duration_s"]
    assert rig.mo["end_s"] == pytest.approx(1.0 + duration)
    assert rig.mo["target_rad"] == pytest.approx(math.radians(10 + 0.5 * 20 * duration))
    rig.c["state"] = State.ENABLED
    assert _command(rig, Command.GAIT, 2.8, 4) == RESULT_ACCEPTED
    assert (rig.mo["gait_cycle_s"], rig.mo["gait_cycles"], rig.mo["gait_cycles_done"]) == (
        2.8,
        4,
        0,
    )
    assert rig.mo["target_rad"] == rig.p["gait_entry_rad"]


def test_a_stop_never_aims_outside_the_soft_limits(rig: Rig) -> None:
    rig.c["state"] = State.RUNNING
    rig.ctl.out[O_X1D] = rig.p["soft_max_rad"] - 0.01
    rig.ctl.out[O_DX1D] = 5.0
    _command(rig, Command.STOP)
    assert rig.mo["target_rad"] == rig.p["soft_max_rad"]


def test_reset_clears_the_latch_and_restarts_the_watchers(rig: Rig) -> None:
    c, m, rx = rig.c, rig.m, rig.rx
    c["state"] = State.FAULT
    c["fault_code"], c["fault_value"], c["fault_error_code"] = 7, 0x2310, 0x2310
    c["overrun_streak"] = 9
    c["send_errors"] = 137  # past the limit a count no longer clears itself (loop.py)
    rx["drive_emcy"], rx["sensor_emcy"] = 0x2310, 0x7300
    m["missing_drive"], m["missing_sensor"], m["encoder_referenced"] = 5, 6, True
    windows = [
        f"{rule}_{part}"
        for rule in ("drive_missing", "sensor_missing", "disagreement", "held")
        for part in ("history", "in_window")
    ] + ["held_run", "disagreement_run"]
    for name in windows:
        m[name] = 7
    assert _command(rig, Command.RESET) == RESULT_ACCEPTED
    assert (c["state"], c["reset_step"], c["fault_code"], c["fault_error_code"]) == (
        State.RESETTING,
        0,
        0,
        0,
    )
    assert (rx["drive_emcy"], rx["sensor_emcy"]) == (-1, -1)
    assert (rx["drive_heartbeat_ns"], rx["sensor_heartbeat_ns"]) == (77, 77)
    assert (m["missing_drive"], m["missing_sensor"], m["encoder_referenced"]) == (0, 0, False)
    assert all(m[name] == 0 for name in windows)  # the N-of-M windows start empty
    assert (c["overrun_streak"], c["send_errors"]) == (0, 0)


# --- the controlword state machine -------------------------------------------------------------

OE, SO, RTSO, SOD, NR, QSA, DFAULT = (
    cia402.OPERATION_ENABLED,
    cia402.SWITCHED_ON,
    cia402.READY_TO_SWITCH_ON,
    cia402.SWITCH_ON_DISABLED,
    cia402.NOT_READY,
    cia402.QUICK_STOP_ACTIVE,
    cia402.FAULT,
)


def _walk(rig: Rig, state: State, drive_state: int, **cycle: int) -> tuple[int, int, bool]:
    rig.c["state"] = state
    rig.m["drive_state"] = drive_state
    for name, value in cycle.items():
        rig.c[name] = value
    stages.drive_state_machine(rig.p, rig.m, rig.c, rig.mo, rig.o, rig.ctl)
    return int(rig.o["controlword"]), int(rig.c["state"]), bool(rig.o["torque_on"])


@pytest.mark.parametrize(
    ("state", "drive_state", "controlword", "then"),
    [
        (State.STARTING, NR, 0x06, State.STARTING),
        (State.STARTING, SOD, 0x06, State.STARTING),
        (State.STARTING, RTSO, 0x07, State.STARTING),
        (State.STARTING, SO, 0x07, State.READY),
        (State.STARTING, OE, 0x07, State.STARTING),  # disable operation: no torque yet
        (State.STARTING, DFAULT, 0x00, State.STARTING),
        (State.READY, SO, 0x07, State.READY),
        (State.ENABLING, SO, 0x0F, State.ENABLING),
        (State.ENABLING, OE, 0x0F, State.ENABLED),
        (State.ENABLED, OE, 0x0F, State.ENABLED),
        (State.RUNNING, OE, 0x0F, State.RUNNING),
        (State.STOPPING, OE, 0x0F, State.STOPPING),
        (State.DISABLING, OE, 0x07, State.DISABLING),
        (State.DISABLING, SO, 0x07, State.READY),
        (State.SHUTTING_DOWN, OE, 0x02, State.SHUTTING_DOWN),  # a quick stop first
        (State.SHUTTING_DOWN, RTSO, 0x06, State.STOPPED),
    ],
)
def test_controlword_and_transition_by_daemon_and_drive_state(
    rig: Rig, state: State, drive_state: int, controlword: int, then: State
) -> None:
    rig.m["seen"] = GOT_ALL
    rig.m["seen_operational"] = 3
    cw, after, torque_on = _walk(rig, state, drive_state)
    assert (cw, after) == (controlword, then)
    assert torque_on == (state in (State.ENABLED, State.RUNNING, State.STOPPING))


def test_starting_waits_for_the_drive_and_both_nodes_operational(rig: Rig) -> None:
    assert _walk(rig, State.STARTING, SO)[:2] == (0x00, State.STARTING)  # no TPDO1 yet
    rig.m["seen"] = GOT_ALL
    rig.m["seen_operational"] = 1
    assert _walk(rig, State.STARTING, SO)[:2] == (0x07, State.STARTING)
    rig.m["seen_operational"] = 3
    assert _walk(rig, State.STARTING, SO)[:2] == (0x07, State.READY)


def test_enabled_holds_the_angle_it_was_enabled_at(rig: Rig) -> None:
    rig.m["angle_rad"] = 0.4
    rig.ctl.w[:] = 1.0
    rig.ctl.out[O_X1D] = -1.0
    _walk(rig, State.ENABLING, OE)
    assert rig.ctl.traj[0] == HOLD and rig.ctl.traj[1] == 0.4
    assert rig.ctl.out[O_X1D] == 0.4 and rig.mo["target_rad"] == 0.4
    assert not rig.ctl.w.any()  # the controller starts afresh


def test_fault_quick_stops_then_takes_the_voltage_away(rig: Rig) -> None:
    assert _walk(rig, State.FAULT, OE, fault_phase=0, state_cycles=0)[0] == 0x02
    assert _walk(rig, State.FAULT, OE, state_cycles=1)[0] == 0x02
    assert _walk(rig, State.FAULT, QSA, state_cycles=2)[0] == 0x00  # stopped: torque off
    assert rig.c["fault_phase"] == 1
    assert _walk(rig, State.FAULT, OE, state_cycles=3)[0] == 0x00  # and stays off
    # a drive that never reports the quick stop: torque off after 3 cycles all the same
    assert _walk(rig, State.FAULT, OE, fault_phase=0, state_cycles=3)[0] == 0x00


def test_a_fault_keeps_braking_until_the_joint_is_at_rest_or_the_time_is_up(rig: Rig) -> None:
    """QUICK STOP ACTIVE is the drive braking: the torque goes off at standstill, not at
    once (the leg is not dropped while it moves), and after state_timeout_s at the latest."""
    rest = rig.p["standstill_rad_s"]
    timeout = int(rig.p["state_timeout_cycles"])
    rig.m["velocity_rad_s"] = 10 * rest  # still moving
    assert _walk(rig, State.FAULT, QSA, fault_phase=0, state_cycles=2)[0] == 0x02
    assert rig.c["fault_phase"] == 0
    rig.m["velocity_rad_s"] = 0.5 * rest
    assert _walk(rig, State.FAULT, QSA, fault_phase=0, state_cycles=3)[0] == 0x00
    rig.m["velocity_rad_s"] = 10 * rest  # never comes to rest: the bound
    assert _walk(rig, State.FAULT, QSA, fault_phase=0, state_cycles=timeout - 1)[0] == 0x02
    assert _walk(rig, State.FAULT, QSA, fault_phase=0, state_cycles=timeout)[0] == 0x00


def test_a_drive_still_enabled_after_the_torque_off_is_cut_off_then_restarted_on_reset(
    rig: Rig,
) -> None:
    """A drive that ignores the controlword: N cycles after disable voltage it is still in
    OPERATION ENABLED; the master heartbeat is withheld (its 0x1016 consumer stops it) and
    NMT stop is sent. A reset gives it the heartbeat again and NMT start."""
    n = int(rig.p["torque_free_cycles"])
    rig.m["got"] = GOT_ALL  # its statusword of this SYNC
    _walk(rig, State.FAULT, OE, fault_phase=0, state_cycles=3)  # torque off: phase 1
    assert rig.c["fault_phase"] == 1 and rig.c["fault_phase_cycles"] == 3
    _walk(rig, State.FAULT, OE, state_cycles=3 + n - 1)
    assert rig.c["fault_phase"] == 1 and not rig.c["master_silent"]
    assert _walk(rig, State.FAULT, OE, state_cycles=3 + n)[0] == 0x00
    assert rig.c["fault_phase"] == 2 and rig.c["master_silent"]
    assert rig.c["nmt_command"] == 0x02  # NMT stop
    # a drive that sends no statusword (sent to PRE-OPERATIONAL, say): no evidence, no cut
    r0 = Rig(rig.cfg)
    r0.m["got"] = GOT_SENSOR
    _walk(r0, State.FAULT, OE, fault_phase=0, state_cycles=3)
    _walk(r0, State.FAULT, OE, state_cycles=3 + n)
    assert r0.c["fault_phase"] == 1 and not r0.c["master_silent"]
    # a drive that obeys is torque-free by then: nothing of this
    r = Rig(rig.cfg)
    r.m["got"] = GOT_ALL
    _walk(r, State.FAULT, OE, fault_phase=0, state_cycles=3)
    _walk(r, State.FAULT, SOD, state_cycles=3 + n)
    assert r.c["fault_phase"] == 1 and not r.c["master_silent"] and r.c["nmt_command"] == 0
    rig.c["nmt_command"] = 0  # sent (loop.run_loop)
    rig.m["seen_operational"] = 3
    assert _command(rig, Command.RESET) == RESULT_ACCEPTED
    assert not rig.c["master_silent"] and rig.c["nmt_command"] == 0x01  # NMT start
    assert rig.m["seen_operational"] == 2  # the drive's NMT check re-arms when it is back


def test_sigterm_in_a_gait_runs_the_stop_then_quick_stops_then_takes_the_torque_off(
    rig: Rig,
) -> None:
    rig.c["state"] = State.RUNNING
    rig.mo["kind"] = Motion.GAIT
    rig.ctl.out[O_X1D] = math.radians(30)
    rig.ctl.out[O_DX1D] = math.radians(100)  # swinging
    assert _command(rig, Command.SHUTDOWN) == RESULT_ACCEPTED
    assert rig.c["state"] == State.STOPPING and rig.c["shutdown_requested"]
    end_s = float(rig.mo["end_s"])
    assert end_s == pytest.approx(1.0 + rig.p["stop_duration_s"])
    assert rig.p["soft_min_rad"] <= rig.mo["target_rad"] <= rig.p["soft_max_rad"]
    stages.run_motion(rig.p, rig.c, rig.mo, rig.ctl, end_s - 0.01, rig.events)
    assert rig.c["state"] == State.STOPPING  # the run-out goes on with torque
    stages.run_motion(rig.p, rig.c, rig.mo, rig.ctl, end_s, rig.events)
    assert rig.c["state"] == State.SHUTTING_DOWN  # at rest: now the shutdown
    rig.m["velocity_rad_s"] = 0.0
    assert _walk(rig, State.SHUTTING_DOWN, OE, state_cycles=0)[0] == 0x02  # quick stop
    rig.m["velocity_rad_s"] = 10 * rig.p["standstill_rad_s"]
    assert _walk(rig, State.SHUTTING_DOWN, QSA, state_cycles=1)[0] == 0x02  # braking
    rig.m["velocity_rad_s"] = 0.0
    assert _walk(rig, State.SHUTTING_DOWN, QSA, state_cycles=2)[0] == 0x00  # at rest: off
    _walk(rig, State.SHUTTING_DOWN, cia402.SWITCH_ON_DISABLED, state_cycles=3)
    assert rig.c["state"] == State.STOPPED


def _torque_off_events(
    rig: Rig, state: State, drive_state: int, got: int = GOT_ALL
) -> list[tuple[int, int]]:
    rig.c["state"] = state
    rig.m["drive_state"] = drive_state
    rig.m["got"] = got
    stages.note_torque_off(rig.m, rig.c, 1.0, rig.events)
    return [(int(e["a"]), int(e["b"])) for e in rig.event_rows(Event.TORQUE_OFF)]


def test_the_torque_of_an_enable_is_off_only_once_the_drive_says_torque_free(rig: Rig) -> None:
    """Event.TORQUE_OFF ends the torque marker (kneectl/daemon/persist.py): not while a FAULT
    brakes the leg in QUICK STOP ACTIVE (torque on), not at a shutdown that gave up on a drive
    still enabled; once, when the drive is torque-free and no state asks for torque."""
    assert _torque_off_events(rig, State.READY, SO) == []  # no enable: nothing to end
    rig.c["state"] = State.READY
    assert _command(rig, Command.ENABLE) == RESULT_ACCEPTED
    assert (rig.c["enables"], rig.c["torque_asked"]) == (1, True)
    assert _torque_off_events(rig, State.ENABLING, SO) == []  # asked: on at any moment
    assert _torque_off_events(rig, State.RUNNING, OE) == []
    assert _torque_off_events(rig, State.FAULT, OE) == []
    assert _torque_off_events(rig, State.FAULT, QSA) == []  # braking with torque
    assert _torque_off_events(rig, State.FAULT, SOD) == [(1, SOD)]
    assert _torque_off_events(rig, State.RESETTING, DFAULT) == [(1, SOD)]  # once
    rig.c["state"] = State.READY
    assert _command(rig, Command.ENABLE) == RESULT_ACCEPTED  # the second enable
    _torque_off_events(rig, State.ENABLED, OE)
    timeout = int(rig.p["state_timeout_cycles"])
    assert _walk(rig, State.SHUTTING_DOWN, OE, state_cycles=timeout + 1)[1] == State.STOPPED
    assert _torque_off_events(rig, State.STOPPED, OE) == [(1, SOD)]  # still enabled: not off
    assert rig.c["torque_asked"]
    rig.c["state"] = State.DISABLING
    assert _walk(rig, State.DISABLING, SO)[1] == State.READY
    assert _torque_off_events(rig, State.READY, SO) == [(1, SOD), (2, SO)]


def test_a_statusword_held_from_an_earlier_tpdo1_does_not_end_the_torque(rig: Rig) -> None:
    """m.drive_state is the last TPDO1's, however old: in FAULT with the drive's PDOs missing,
    a torque-free statusword from before the fault must not clear the torque marker while the
    drive, unheard, may still brake (or push) with torque."""
    rig.c["state"] = State.READY
    assert _command(rig, Command.ENABLE) == RESULT_ACCEPTED
    for got in (0, GOT_SENSOR, GOT_TPDO2 | GOT_SENSOR):  # this SYNC's TPDO1 missing
        assert _torque_off_events(rig, State.FAULT, SOD, got=got) == []
        assert rig.c["torque_asked"]
    assert _torque_off_events(rig, State.FAULT, SOD, got=GOT_TPDO1) == [(1, SOD)]
    assert not rig.c["torque_asked"]


def test_reset_makes_the_rising_edge_then_walks_to_switched_on(rig: Rig) -> None:
    seq = [_walk(rig, State.RESETTING, DFAULT, state_cycles=i)[0] for i in range(2)]
    assert seq == [0x00, 0x80]  # bit 7 low, then high
    assert [_walk(rig, State.RESETTING, DFAULT, state_cycles=i)[0] for i in range(2, 6)] == [
        0x00,
        0x00,
        0x80,
        0x80,
    ]  # still FAULT: the edge again every 4 cycles
    assert _walk(rig, State.RESETTING, SOD)[:2] == (0x06, State.RESETTING)
    assert _walk(rig, State.RESETTING, RTSO)[:2] == (0x07, State.RESETTING)
    assert _walk(rig, State.RESETTING, QSA)[:2] == (0x00, State.RESETTING)
    assert _walk(rig, State.RESETTING, SO)[:2] == (0x07, State.READY)


def test_shutting_down_gives_up_waiting_after_the_state_timeout(rig: Rig) -> None:
    timeout = int(rig.p["state_timeout_cycles"])
    assert _walk(rig, State.SHUTTING_DOWN, OE, state_cycles=timeout)[1] == State.SHUTTING_DOWN
    assert _walk(rig, State.SHUTTING_DOWN, OE, state_cycles=timeout + 1)[1] == State.STOPPED


# --- motions ---------------------------------------------------------------------------------


def _run(rig: Rig, t_s: float) -> None:
    stages.run_motion(rig.p, rig.c, rig.mo, rig.ctl, t_s, rig.events)


def test_a_gait_starts_at_the_approachs_end_counts_its_cycles_and_ends_in_a_hold(
    rig: Rig,
) -> None:
    rig.c["state"] = State.ENABLED
    _command(rig, Command.GAIT, 2.0, 2, t_s=0.0)
    approach_end = rig.mo["end_s"]
    _run(rig, approach_end - 0.001)
    assert rig.mo["kind"] == Motion.APPROACH
    _run(rig, approach_end)
    assert rig.mo["kind"] == Motion.GAIT and rig.ctl.traj[0] == GAIT
    assert rig.mo["end_s"] == pytest.approx(approach_end + 4.0)
    rig.mo["tracking_now_rad"] = 0.01
    _run(rig, approach_end + 2.001)
    (cycle,) = rig.event_rows(Event.GAIT_CYCLE)
    assert (cycle["a"], cycle["b"]) == (1, 0.01)
    assert (rig.mo["gait_cycles_done"], rig.mo["tracking_last_rad"]) == (1, 0.01)
    assert rig.mo["tracking_now_rad"] == 0.0
    _run(rig, approach_end + 4.0)
    assert [int(r["a"]) for r in rig.event_rows(Event.GAIT_CYCLE)] == [1, 2]
    (done,) = rig.event_rows(Event.MOTION_DONE)
    assert done["a"] == Motion.GAIT
    assert (rig.c["state"], rig.mo["kind"]) == (State.ENABLED, Motion.NONE)
    assert rig.ctl.traj[0] == HOLD and rig.ctl.traj[1] == rig.p["gait_entry_rad"]


def test_a_jog_and_a_stop_end_in_a_hold_at_their_target(rig: Rig) -> None:
    rig.c["state"] = State.ENABLED
    _command(rig, Command.JOG, 0.5, 1.0, t_s=0.0)
    rig.ctl.out[O_Z1] = -0.002
    _run(rig, rig.mo["end_s"])
    (done,) = rig.event_rows(Event.MOTION_DONE)
    assert (done["a"], done["b"]) == (Motion.JOG, 0.002)
    assert rig.c["state"] == State.ENABLED and tuple(rig.ctl.traj[:2]) == (HOLD, 0.5)
    rig.c["state"] = State.RUNNING
    _command(rig, Command.STOP, t_s=3.0)
    _run(rig, rig.mo["end_s"])
    assert rig.c["state"] == State.ENABLED and rig.ctl.traj[0] == HOLD
    assert len(rig.event_rows(Event.MOTION_DONE)) == 1  # a stop is no motion done


# --- control, the torque sent ---------------------------------------------------------------


def _control(rig: Rig, state: State, got: int, t_s: float = 0.01) -> None:
    rig.c["state"] = state
    rig.o["torque_on"] = state in (State.ENABLED, State.RUNNING, State.STOPPING)
    rig.m["got"] = got
    # what measure decides: this SYNC's angle and velocity not both in, or a disagreement
    rig.m["stale"] = (got & (GOT_SENSOR | GOT_TPDO2)) != GOT_SENSOR | GOT_TPDO2 or bool(
        rig.m["disagreement_run"] > 0
    )
    stages.control(rig.m, rig.c, rig.mo, rig.o, rig.ctl, t_s)


def test_control_steps_on_this_syncs_readings_and_holds_without_them(rig: Rig) -> None:
    rig.m["angle_rad"] = 0.3  # held at 0: a torque pushes back
    _control(rig, State.ENABLED, GOT_ALL)
    u = rig.o["u_nm"]
    assert u == rig.ctl.out[O_U] and u < 0 and rig.o["z1_rad"] == pytest.approx(0.3)
    assert rig.o["desired_rad"] == rig.ctl.out[O_X1D]
    rig.m["angle_rad"] = 0.5
    _control(rig, State.ENABLED, GOT_TPDO1 | GOT_TPDO2)  # no angle this SYNC
    assert rig.o["u_nm"] == u and rig.c["held_cycles"] == 1
    # the tracking error goes on from the newest angle (the check must see a stall grow)
    assert rig.o["z1_rad"] == pytest.approx(0.5 - rig.ctl.out[O_X1D])
    rig.m["disagreement_run"] = 1  # the two angles disagree: which is wrong is not known
    _control(rig, State.ENABLED, GOT_ALL)
    assert rig.o["u_nm"] == u and rig.c["held_cycles"] == 2
    _control(rig, State.READY, GOT_ALL)
    assert (rig.o["u_nm"], rig.o["z1_rad"], rig.o["desired_rad"]) == (0.0, 0.0, 0.5)


def test_control_records_saturation_and_the_gaits_tracking(rig: Rig) -> None:
    rig.m["angle_rad"] = 1.0  # far from the hold at 0: saturated
    rig.mo["kind"] = Motion.GAIT
    _control(rig, State.RUNNING, GOT_ALL)
    assert rig.c["saturated_cycles"] == 1
    assert rig.mo["tracking_now_rad"] == pytest.approx(1.0)


@pytest.mark.parametrize(
    ("u_nm", "expected"),
    [(0.0, 0), (0.25, 0), (-0.74, -1), (1e9, None), (-1e9, None), (1e300, None)],
)
def test_torque_output_rounds_to_per_mille_and_never_exceeds_the_limit(
    rig: Rig, u_nm: float, expected: int | None
) -> None:
    p = rig.p
    per_pm = p["nm_per_permille"]
    rig.o["u_nm"] = u_nm * per_pm if abs(u_nm) < 1e6 else u_nm
    permille = stages.torque_output(p, rig.o, rig.ctl.out)
    top = int(p["max_permille"])
    assert permille == (expected if expected is not None else top * np.sign(u_nm))
    assert abs(permille) <= top and abs(rig.o["torque_nm"]) <= rig.cfg.limits.torque_max_nm
    assert rig.o["permille"] == permille and rig.o["torque_nm"] == permille * per_pm
    assert rig.o["non_finite"] == 0


@pytest.mark.parametrize("u_nm", [math.nan, math.inf, -math.inf])
def test_a_torque_that_is_not_finite_is_sent_as_0(rig: Rig, u_nm: float) -> None:
    """numba's round(nan) is -2**63: clamped after the rounding it was -max (about -60 N·m)."""
    rig.o["u_nm"] = u_nm
    assert stages.torque_output(rig.p, rig.o, rig.ctl.out) == 0
    assert (rig.o["permille"], rig.o["torque_nm"], rig.o["non_finite"]) == (0, 0.0, 1)


def _nan_in(rig: Rig, where: str, value: float) -> None:
    if where == "angle":
        rig.m["angle_rad"] = value
    elif where == "velocity":
        rig.m["velocity_rad_s"] = value
    elif where == "time":
        rig.ctl.traj[:] = value  # the desired trajectory
    elif where == "filter_state":
        rig.ctl.filter_state[S_X2D] = value
        rig.ctl.filter_state[S_INITIALISED] = 1.0
    elif where == "weights":
        rig.ctl.w[:] = value
    elif where == "torque_before":  # the slew limit's reference
        rig.ctl.filter_state[S_U_PREV] = value


NON_FINITE_INPUTS = ["angle", "velocity", "time", "filter_state", "weights", "torque_before"]


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf], ids=["nan", "inf", "-inf"])
@pytest.mark.parametrize("where", NON_FINITE_INPUTS)
def test_a_value_not_finite_anywhere_in_the_controller_sends_0(
    rig: Rig, where: str, value: float
) -> None:
    rig.m["angle_rad"] = 0.3
    _nan_in(rig, where, value)
    _control(rig, State.ENABLED, GOT_ALL)
    permille = stages.torque_output(rig.p, rig.o, rig.ctl.out)
    assert permille == 0 and rig.o["torque_nm"] == 0.0
    assert rig.o["non_finite"] != 0, (where, rig.o["u_nm"], rig.ctl.out)


def _fresh_readings(rig: Rig, now_ns: int, counts: int = 0) -> None:
    """This SYNC's three PDOs and live heartbeats, of a drive in OPERATION ENABLED."""
    rx = rig.rx
    _readings(rig, GOT_ALL, counts, 0)
    rx["drive_heartbeat_ns"] = rx["sensor_heartbeat_ns"] = now_ns
    rx["drive_nmt"] = rx["sensor_nmt"] = 0x05


def test_a_nan_in_the_controllers_state_sends_0_and_faults_in_the_same_cycle(rig: Rig) -> None:
    """The cycle's stages in their order (stages.run_stages, what loop.run_loop calls)."""
    now = 10**9
    rig.c["state"] = State.ENABLED
    rig.c["state_cycles"] = 10
    _fresh_readings(rig, now)
    permille = stages.run_stages(rig.p, rig.mb, rig.records, rig.ctl, now, 0.01, rig.events)
    assert rig.c["state"] == State.ENABLED and rig.o["non_finite"] == 0  # healthy first
    rig.ctl.w[:] = math.nan  # the learned weights
    _fresh_readings(rig, now)
    permille = stages.run_stages(rig.p, rig.mb, rig.records, rig.ctl, now, 0.011, rig.events)
    assert permille == 0 and rig.o["permille"] == 0
    assert rig.c["state"] == State.FAULT and rig.c["fault_code"] == Fault.NON_FINITE
    assert rig.c["fault_value"] == 1  # u (from f̂, the weights' sum: NaN too) the first named
    (event,) = rig.event_rows(Event.FAULT)
    assert event["a"] == Fault.NON_FINITE
    # the next cycle: quick stop, torque off, and 0 still
    _fresh_readings(rig, now)
    permille = stages.run_stages(rig.p, rig.mb, rig.records, rig.ctl, now, 0.012, rig.events)
    assert permille == 0 and not rig.o["torque_on"]
    assert rig.o["controlword"] == cia402.CW_QUICK_STOP


# --- bookkeeping, telemetry, status -------------------------------------------------------------


def test_count_cycle_makes_a_state_event_and_restarts_the_states_count(rig: Rig) -> None:
    rig.c["state"] = State.READY
    rig.c["state_cycles"] = 5
    stages.count_cycle(rig.c, int(State.READY), 0.1, rig.events)
    assert (rig.c["state_cycles"], rig.c["cycles"]) == (6, 1)
    rig.c["state"] = State.ENABLING
    stages.count_cycle(rig.c, int(State.READY), 0.2, rig.events)
    (event,) = rig.event_rows(Event.STATE)
    assert (event["a"], event["b"], event["t_s"]) == (State.READY, State.ENABLING, 0.2)
    assert (rig.c["state_cycles"], rig.c["cycles"]) == (0, 2)


def test_a_full_event_ring_counts_the_drops(cfg: Config) -> None:
    rig = Rig(cfg, events=2)
    for i in range(5):
        stages.push_event(rig.events, 0.0, Event.NMT, i, 0.0, 0, 0.0)
    head = rig.events.head[0]
    assert (head["written"], head["dropped"]) == (2, 3)
    head["consumed"] = 2
    stages.push_event(rig.events, 0.0, Event.NMT, 9, 0.0, 0, 0.0)
    assert rig.events.rows[0]["a"] == 9  # the ring wraps


def _publish(rig: Rig) -> None:
    stages.publish(rig.rx, rig.m, rig.c, rig.mo, rig.o, rig.tm, rig.ctl, rig.shared)


def test_publish_writes_the_telemetry_row_and_a_consistent_status(rig: Rig) -> None:
    rig.c["state"], rig.c["cycles"] = State.RUNNING, 42
    rig.m["angle_rad"], rig.m["statusword"], rig.m["got"] = math.radians(12), 0x0237, GOT_SENSOR
    rig.o["torque_on"], rig.o["u_nm"], rig.o["permille"] = True, 3.5, 100
    rig.tm["cycle"], rig.tm["time_s"], rig.tm["work_ns"] = 41, 0.041, 150_000
    rig.ctl.out[O_X1D] = math.radians(11)
    _publish(rig)
    row = rig.telemetry.rows[0]
    assert (row["cycle"], row["state"], row["statusword"], row["missing"]) == (
        41,
        State.RUNNING,
        0x0237,
        GOT_TPDO1 | GOT_TPDO2,
    )
    assert row["actual_deg"] == pytest.approx(12) and row["desired_deg"] == pytest.approx(11)
    assert (row["u_nm"], row["work_us"]) == (3.5, 150.0)
    st = rig.status[0]
    assert st["seq"] == 2  # even: consistent
    assert st["cycle"]["cycles"] == 42 and st["output"]["permille"] == 100
    reply = status_reply(st)
    assert (reply["state"], reply["loop_cycles"], reply["statusword"]) == (
        "RUNNING",
        42,
        "0x0237",
    )
    assert reply["angle_deg"] == pytest.approx(12) and reply["last_work_us"] == 150.0


def test_a_full_telemetry_ring_drops_the_row_and_counts_it(cfg: Config) -> None:
    rig = Rig(cfg, telemetry=1)
    _publish(rig)
    _publish(rig)
    head = rig.telemetry.head[0]
    assert (head["written"], head["dropped"]) == (1, 1)
    assert rig.status[0]["seq"] == 4  # the status is written whatever the ring


def test_the_last_status_says_stopped(rig: Rig) -> None:
    rig.c["state"] = State.SHUTTING_DOWN
    _publish(rig)
    stages.publish_stopped(rig.shared)
    st = rig.status[0]
    assert st["seq"] == 4 and st["cycle"]["state"] == State.STOPPED


def test_start_receiving_clears_what_was_heard(rig: Rig) -> None:
    rig.rx["seen"] = GOT_ALL
    stages.start_receiving(rig.rx, 1234)
    assert rig.rx[["drive_nmt", "sensor_nmt", "drive_emcy", "sensor_emcy"]].tolist() == (
        -1,
        -1,
        -1,
        -1,
    )
    assert (rig.rx["seen"], rig.rx["drive_heartbeat_ns"], rig.rx["sensor_heartbeat_ns"]) == (
        0,
        1234,
        1234,
    )


# --- the parameters (moved from test_loop_units.py) ---------------------------------------------


def test_loop_parameters_follow_the_config(cfg: Config) -> None:
    from kneectl.bus.frames import WIRE_UDP_MULTICAST
    from kneectl.daemon.engine import loop_parameters

    lp = loop_parameters(cfg, WIRE_UDP_MULTICAST, 99, 16)[0]
    assert lp["period_ns"] == 1_000_000
    assert lp["fd"] == 99
    per_pm = cfg.drive.joint_torque_per_permille_nm
    assert lp["max_permille"] == math.floor(cfg.limits.torque_max_nm / per_pm)
    assert lp["max_permille"] * per_pm <= cfg.limits.torque_max_nm
    assert lp["velocity_rad_s_per_unit"] == pytest.approx(2 * math.pi / 60 / 50)
    assert lp["encoder_rad_per_count"] == pytest.approx(2 * math.pi / (4096 * 50))
    assert math.degrees(lp["gait_entry_rad"]) == pytest.approx(3.0, abs=0.1)
    # integers are integers
    assert lp.dtype["period_ns"] == np.int64 and lp.dtype["max_permille"] == np.int64


def test_the_walk_table_names_a_controlword_for_every_daemon_state() -> None:
    assert set(stages.WALKS) == set(State)
    assert stages.CONTROLWORDS.shape == (len(State), len(cia402.STATE_NAMES))
    assert set(np.unique(stages.CONTROLWORDS)) <= {0x00, 0x02, 0x06, 0x07, 0x0F, 0x80}


def test_records_handed_in_the_wrong_place_do_not_compile(rig: Rig) -> None:
    """Each record is a type of its own: a swap fails numba's typing (which reports the field
    the wrong record lacks as a KeyError), not a wrong value at run time."""
    from numba.core.errors import TypingError

    with pytest.raises((KeyError, TypingError), match="sensor_counts"):
        stages.measure(rig.p, rig.m, rig.rx, 0)  # measurement and rx swapped
    with pytest.raises((KeyError, TypingError), match="state"):
        stages.count_cycle(rig.mo, 0, 0.0, rig.events)  # motion for cycle


def test_the_status_reply_has_the_keys_it_always_had() -> None:
    from kneectl.daemon.layout import STATUS

    keys = set(status_reply(np.zeros(1, STATUS)[0]))
    service_keys = {"fault", "telemetry_drops", "telemetry_file", "uptime_s", "bus", "version"}
    assert keys | service_keys == {
        "state", "motion", "fault", "angle_deg", "desired_deg", "target_deg", "velocity_dps",
        "torque_nm", "torque_actual_nm", "encoder_angle_deg", "loop_cycles", "loop_overruns",
        "loop_missed_cycles", "last_wake_latency_us", "last_work_us", "telemetry_drops",
        "telemetry_file", "tracking_max_abs_error_deg", "gait_cycles_done", "gait_cycles_total",
        "drive_state", "statusword", "drive_nmt", "sensor_nmt", "emcy_count", "malformed_frames",
        "saturated_cycles", "held_cycles", "uptime_s", "loop_time_s", "bus", "version",
    }  # fmt: skip
    assert not keys & service_keys


# --- the torque watchers: following (0x6077) and oscillation ------------------------------------


def test_torque_following_compares_0x6077_with_the_torque_sent_two_periods_before(
    rig: Rig,
) -> None:
    p, m, o = rig.p, rig.m, rig.o
    per_pm = p["nm_per_permille"]
    sent = []
    for k in range(8):  # what RPDO1 carried, cycle by cycle
        o["u_nm"] = (100 + 50 * k) * per_pm
        o["torque_on"] = True
        sent.append(stages.torque_output(p, o, rig.ctl.out))
        if k >= 1:  # at cycle k + 1, the drive reports what was sent at k - 1
            m["got"] = GOT_ALL
            m["torque_actual_nm"] = sent[k - 1] * per_pm
            stages.follow_torque(p, m, o, int(State.RUNNING))
            assert m["following_error_nm"] == pytest.approx(0.0, abs=1e-9), k
    # a drive that ignores the command: off by more than the band, K cycles in a row
    band, k_cycles = p["following_band_nm"], int(p["following_cycles"])
    for i in range(k_cycles):
        m["torque_actual_nm"] = o["permille_before"] * per_pm + band + 1.0
        stages.follow_torque(p, m, o, int(State.RUNNING))
        assert m["following_run"] == i + 1
    m["got"] = GOT_SENSOR  # no TPDO1 this SYNC: no verdict, the run goes on
    stages.follow_torque(p, m, o, int(State.RUNNING))
    assert m["following_run"] == k_cycles
    stages.follow_torque(p, m, o, int(State.READY))  # no torque, nothing to follow
    assert m["following_run"] == 0


def _reversals(rig: Rig, torques_nm: np.ndarray) -> list[int]:
    counts = []
    for u in torques_nm:
        rig.o["u_nm"] = u
        stages.torque_output(rig.p, rig.o, rig.ctl.out)
        counts.append(int(rig.o["reversals_in_window"]))
    return counts


def test_full_scale_reversals_are_counted_in_the_window_and_small_ones_not(rig: Rig) -> None:
    big = 0.9 * rig.cfg.limits.torque_max_nm
    counts = _reversals(rig, np.array([big, -big] * 10))
    assert counts[:4] == [0, 1, 2, 3] and max(counts) == 19
    small = 0.3 * rig.cfg.limits.torque_max_nm  # below the fraction: a gait's, not a swing
    rig2 = Rig(rig.cfg)
    assert max(_reversals(rig2, np.array([small, -small] * 10))) == 0
    # forgotten after the window
    assert _reversals(rig, np.zeros(int(rig.p["window_cycles"])))[-1] == 0


def test_a_high_gain_limit_cycle_trips_the_oscillation_watch_and_the_shipped_gait_not(
    cfg: Config,
) -> None:
    """The controller in closed loop with the leg (kneectl simulate, one period of bus
    delay): c2 = 3000 N·m·s/rad without the slew limit chatters between ±60 N·m; its torque,
    sent as the daemon sends it, trips the watch. The shipped gains' gait does not."""
    from kneectl.config import SOURCE_TREE_CONFIG, edited_yaml, parse_config
    from kneectl.daemon.safety import Check, evaluate_checks
    from kneectl.simulate import run_simulation

    high = parse_config(
        edited_yaml(
            SOURCE_TREE_CONFIG,
            {"controller.c2_nms_per_rad": 3000.0, "controller.torque_slew_nm_per_ms": 120.0},
        )
    )
    most = cfg.limits.torque_reversals_in_window_max
    for config, trips in ((high, True), (cfg, False)):
        torque = run_simulation(config, cycles=2, speed_kph=1.0, subject="A").column("torque_nm")
        rig = Rig(cfg)
        counts = _reversals(rig, torque)
        assert (max(counts) > most) == trips, max(counts)
        if trips:  # the cycle after the (N+1)th reversal in the window: its row trips
            first = next(i for i, n in enumerate(counts) if n > most)
            rig = Rig(cfg)
            _reversals(rig, torque[: first + 1])
            rig.c["state"] = State.RUNNING
            evaluate_checks(rig.p, rig.rx, rig.m, rig.c, rig.o, 0, rig.records.checks)
            assert rig.records.checks[Check.OSCILLATION]["tripped"]
