"""The cycle's pure pieces, called directly: frame dispatch, angle decoding, command rules,
the motion checks, and the loop parameters built from the config."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from kneectl.bus import frames as fr
from kneectl.config import Config, load_config
from kneectl.daemon import layout as L
from kneectl.daemon import loop as lo
from kneectl.daemon import safety as S
from kneectl.daemon.engine import loop_parameters
from kneectl.daemon.layout import Command, Event, State
from kneectl.daemon.safety import Fault


@pytest.fixture(scope="module")
def cfg() -> Config:
    return load_config()


@pytest.fixture(scope="module")
def lp(cfg: Config) -> np.ndarray:
    return loop_parameters(cfg, fr.WIRE_UDP_MULTICAST, 99, 16)


def frame(cob: int, data: bytes) -> np.ndarray:
    f = np.zeros(fr.FRAME_SIZE, np.int64)
    f[fr.F_ID] = cob
    f[fr.F_DLC] = len(data)
    f[fr.F_DATA : fr.F_DATA + len(data)] = np.frombuffer(data, np.uint8)
    return f


class Dispatch:
    def __init__(self, lp: np.ndarray) -> None:
        self.lp = lp
        self.rx = np.zeros(lo.RX_SIZE, np.int64)
        self.rx[lo.RX_DRIVE_EMCY] = -1
        self.rx[lo.RX_SENSOR_EMCY] = -1
        self.rx[lo.RX_DRIVE_NMT] = -1
        self.events = np.zeros((16, L.EV_SIZE))
        self.head = np.zeros(2, np.int64)
        self.st = np.zeros(L.ST_SIZE)

    def __call__(self, cob: int, data: bytes, in_window: bool = True, now: int = 123) -> None:
        lo._dispatch(
            self.lp, frame(cob, data), self.rx, now, in_window, self.events, self.head, self.st, 0.5
        )


def test_pdos_in_the_window_set_values_and_flags(lp: np.ndarray) -> None:
    d = Dispatch(lp)
    d(
        0x181,
        (0x0237).to_bytes(2, "little")
        + (-1000).to_bytes(4, "little", signed=True)
        + (-25).to_bytes(2, "little", signed=True),
    )
    d(0x281, (-1500).to_bytes(4, "little", signed=True))
    d(0x182, (40000).to_bytes(4, "little"))
    assert d.rx[lo.RX_GOT] == lo.GOT_ALL
    assert d.rx[lo.RX_STATUSWORD] == 0x0237
    assert d.rx[lo.RX_POSITION] == -1000
    assert d.rx[lo.RX_TORQUE_PERMILLE] == -25
    assert d.rx[lo.RX_VELOCITY] == -1500
    assert d.rx[lo.RX_SENSOR_COUNTS] == 40000


def test_a_pdo_of_the_wrong_length_counts_as_missing(lp: np.ndarray) -> None:
    d = Dispatch(lp)
    d(0x181, bytes(7))
    d(0x281, bytes(3))
    d(0x182, bytes(8))
    assert d.rx[lo.RX_GOT] == 0
    assert d.rx[lo.RX_MALFORMED] == 3


def test_a_pdo_outside_the_window_is_late_and_not_used(lp: np.ndarray) -> None:
    d = Dispatch(lp)
    d(0x182, (777).to_bytes(4, "little"), in_window=False)
    assert d.rx[lo.RX_GOT] == 0 and d.rx[lo.RX_SENSOR_COUNTS] == 0
    assert d.rx[lo.RX_LATE] == 1


def test_emcy_is_pending_with_its_code_and_raw_bytes_in_an_event(lp: np.ndarray) -> None:
    d = Dispatch(lp)
    d(0x081, bytes([0x10, 0x23, 0x01, 0xAA, 0xBB, 0xCC, 0xDD, 0xEE]))
    assert d.rx[lo.RX_DRIVE_EMCY] == 0x2310
    row = d.events[0]
    assert row[L.EV_KIND] == Event.EMCY and row[L.EV_B] == 0x2310
    raw = int(row[L.EV_C]).to_bytes(4, "little") + int(row[L.EV_D]).to_bytes(4, "little")
    assert raw == bytes([0x10, 0x23, 0x01, 0xAA, 0xBB, 0xCC, 0xDD, 0xEE])
    d(0x081, bytes(8))  # error reset: no new pending fault
    assert d.rx[lo.RX_DRIVE_EMCY] == 0x2310
    d(0x082, bytes([0x00, 0x73, 0, 0, 0, 0, 0, 0]))
    assert d.rx[lo.RX_SENSOR_EMCY] == 0x7300


def test_heartbeat_records_time_and_state_changes(lp: np.ndarray) -> None:
    d = Dispatch(lp)
    d(0x701, bytes([0x7F]), now=1000)
    d(0x701, bytes([0x05]), now=2000)
    d(0x701, bytes([0x05]), now=3000)
    assert d.rx[lo.RX_DRIVE_HB_NS] == 3000 and d.rx[lo.RX_DRIVE_NMT] == 0x05
    kinds = [int(r[L.EV_KIND]) for r in d.events[: d.head[0]]]
    assert kinds == [Event.NMT, Event.NMT]  # one per change, not per heartbeat
    d(0x701, bytes([0x05, 0x00]))
    assert d.rx[lo.RX_MALFORMED] == 1


def test_frames_of_others_and_error_frames_are_ignored(lp: np.ndarray) -> None:
    d = Dispatch(lp)
    for cob in (0x080, 0x201, 0x77F, 0x183, 0x601, 0x581):  # ours, or not for us
        d(cob, bytes(8))
    assert not d.rx.any() or d.rx[lo.RX_GOT] == 0
    err = frame(0x181, bytes(8))
    err[fr.F_FLAGS] = fr.FLAG_ERROR
    lo._dispatch(lp, err, d.rx, 0, True, d.events, d.head, d.st, 0.0)
    assert d.rx[lo.RX_BUS_ERRORS] == 1 and d.rx[lo.RX_GOT] == 0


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
    lp: np.ndarray, counts: int, expected_deg: float
) -> None:
    assert math.degrees(lo._sensor_angle_rad(lp, counts)) == pytest.approx(expected_deg, abs=1e-3)


@pytest.mark.parametrize(
    ("cmd", "allowed"),
    [
        (Command.ENABLE, {State.READY}),
        (Command.DISABLE, {State.ENABLING, State.ENABLED, State.RUNNING, State.STOPPING}),
        (Command.GAIT, {State.ENABLED}),
        (Command.JOG, {State.ENABLED}),
        (Command.STOP, {State.RUNNING}),
        (Command.RESET, {State.FAULT}),
        (Command.SHUTDOWN, set(range(len(L.STATE_NAMES)))),
    ],
)
def test_command_rules(cmd: int, allowed: set[int]) -> None:
    assert {s for s in range(len(L.STATE_NAMES)) if lo._command_allowed(cmd, s)} == allowed


def test_motion_checks_in_their_order(lp: np.ndarray) -> None:
    assert S.check_motion(lp, math.radians(30), 0.0, 0.0) == (Fault.NONE, 0.0)
    code, value = S.check_motion(lp, math.radians(66), math.radians(500), 1.0)
    assert code == Fault.ANGLE_LIMIT and value == pytest.approx(66.0)
    code, value = S.check_motion(lp, math.radians(-6), 0.0, 0.0)
    assert code == Fault.ANGLE_LIMIT
    code, value = S.check_motion(lp, 0.5, math.radians(-201), 0.0)
    assert code == Fault.VELOCITY_LIMIT and value == pytest.approx(-201.0)
    code, value = S.check_motion(lp, 0.5, 0.0, math.radians(3.1))
    assert code == Fault.ENCODER_DISAGREEMENT and value == pytest.approx(3.1)


def test_loop_parameters_follow_the_config(cfg: Config, lp: np.ndarray) -> None:
    assert lp[L.LP_PERIOD_NS] == 1_000_000
    assert lp[L.LP_FD] == 99
    per_pm = cfg.drive.joint_torque_per_permille_nm
    assert lp[L.LP_MAX_PERMILLE] == math.floor(cfg.limits.torque_max_nm / per_pm)
    assert lp[L.LP_MAX_PERMILLE] * per_pm <= cfg.limits.torque_max_nm
    assert lp[L.LP_VELOCITY_RAD_S_PER_UNIT] == pytest.approx(2 * math.pi / 60 / 50)
    assert lp[L.LP_ENCODER_RAD_PER_COUNT] == pytest.approx(2 * math.pi / (4096 * 50))
    assert math.degrees(lp[L.LP_GAIT_ENTRY_RAD]) == pytest.approx(3.0, abs=0.1)


def test_fault_descriptions_name_reason_value_and_meaning() -> None:
    d = S.describe_fault(Fault.DRIVE_EMCY, 0x2310, 0x2310)
    assert d["reason"] == "drive_emcy" and d["code"] == "0x2310"
    assert "over-current" in str(d["text"])
    d = S.describe_fault(Fault.ANGLE_LIMIT, 70.2, 0)
    assert d["reason"] == "angle_limit" and "70.2 deg" in str(d["text"]) and d["code"] is None
    assert set(S.REASON_KEYS) == set(S.FAULTS)


@settings(max_examples=500, deadline=None)
@given(
    cob=st.sampled_from([0x181, 0x281, 0x182, 0x081, 0x082, 0x701, 0x702]) | st.integers(0, 0x7FF),
    data=st.binary(min_size=0, max_size=8),
    flags=st.sampled_from([0, fr.FLAG_EXTENDED, fr.FLAG_REMOTE, fr.FLAG_ERROR]),
    in_window=st.booleans(),
)
def test_dispatch_takes_any_frame_and_only_well_formed_pdos(
    lp: np.ndarray, cob: int, data: bytes, flags: int, in_window: bool
) -> None:
    d = Dispatch(lp)
    f = frame(cob, data)
    f[fr.F_FLAGS] = flags
    lo._dispatch(lp, f, d.rx, 7, in_window, d.events, d.head, d.st, 0.0)
    got = int(d.rx[lo.RX_GOT])
    expected_length = {0x181: 8, 0x281: 4, 0x182: 4}
    well_formed_pdo = (
        flags == 0 and in_window and expected_length.get(cob, -1) == len(data)
    )
    assert bool(got) == well_formed_pdo  # taken exactly when it is a well-formed PDO
    pending = {0x081: d.rx[lo.RX_DRIVE_EMCY], 0x082: d.rx[lo.RX_SENSOR_EMCY]}
    for emcy_cob, code in pending.items():
        if cob == emcy_cob and flags == 0 and len(data) == 8 and data[:2] != b"\0\0":
            assert code == int.from_bytes(data[:2], "little")  # an EMCY's code is pending
        elif code != -1:
            assert cob == emcy_cob and len(data) == 8  # nothing else makes one pending
    assert d.head[0] <= 1  # at most one event per frame


def test_disagreement_compares_readings_of_the_same_sync_only() -> None:
    both = lo.GOT_TPDO1 | lo.GOT_SENSOR
    assert lo._disagreement_rad(True, both, 0.30, 0.20) == pytest.approx(0.10)
    assert lo._disagreement_rad(True, lo.GOT_ALL, 0.20, 0.30) == pytest.approx(0.10)
    # one of the two PDOs missing this cycle: the held value is not compared
    assert lo._disagreement_rad(True, lo.GOT_TPDO1 | lo.GOT_TPDO2, 0.30, 0.20) == 0.0
    assert lo._disagreement_rad(True, lo.GOT_SENSOR, 0.30, 0.20) == 0.0
    # before the encoder is referenced to the sensor
    assert lo._disagreement_rad(False, both, 0.30, 0.20) == 0.0
