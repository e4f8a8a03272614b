"""The fault check (kneectl/daemon/safety.py) on plain arrays: every row of CHECKS trips on
its own, with its value and limit, in exactly the states it applies in; of every pair that
trips at once, the upper row is latched; over random readings, each row trips exactly when
the rule of BRIEF §4 it implements says, and the first that applies is latched."""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from kneectl.bus import cia402
from kneectl.config import Config, load_config
from kneectl.daemon import safety, stages
from kneectl.daemon.layout import GOT_ALL, GOT_SENSOR, GOT_TPDO1, Event, State
from kneectl.daemon.safety import (
    CHECK_STATES,
    CHECKS,
    FAULT_TABLE,
    FAULTS,
    REASON_KEYS,
    Check,
    Fault,
    check_faults,
    describe_fault,
    evaluate_checks,
    first_tripped,
)
from tests.kneectl.daemon.cycle_rig import Rig

NOW = 10**12
ROWS = {row.check: row for row in CHECKS}
ORDER = [row.check for row in CHECKS]


@pytest.fixture(scope="module")
def cfg() -> Config:
    return load_config()


def healthy(rig: Rig, state: State) -> None:
    """Readings that trip no check in any state."""
    rx, m, c = rig.rx, rig.m, rig.c
    rx["drive_emcy"] = rx["sensor_emcy"] = -1
    rx["drive_heartbeat_ns"] = rx["sensor_heartbeat_ns"] = NOW
    rx["drive_nmt"] = rx["sensor_nmt"] = 0x05
    m["got"] = m["seen"] = GOT_ALL
    m["statusword"] = 0x0237
    m["drive_state"] = cia402.OPERATION_ENABLED
    m["angle_rad"] = m["encoder_angle_rad"] = math.radians(30)
    m["encoder_referenced"] = True
    m["seen_operational"] = 3
    c["state"] = state
    c["state_cycles"] = 0


def active(check: Check, state: State) -> bool:
    return bool((int(CHECK_STATES[check]) >> state) & 1)


def timeout_cycles(rig: Rig) -> int:
    factor = 3 if rig.c["state"] == State.STARTING else 1
    return int(rig.p["state_timeout_cycles"]) * factor


def _late(rig: Rig, never: int = 0) -> None:
    """The state timed out; the PDOs ``never`` never came (so none came this cycle either)."""
    rig.c["state_cycles"] = max(int(rig.c["state_cycles"]), 3 * 3 * timeout_cycles(rig))
    rig.m["seen"] = rig.m["seen"] & ~never
    rig.m["got"] = rig.m["got"] & rig.m["seen"]


def _left_operation(rig: Rig) -> None:
    rig.c["state_cycles"] = max(int(rig.c["state_cycles"]), 3)
    rig.m["drive_state"] = cia402.SWITCHED_ON


def _heartbeat(rig: Rig, node: str) -> None:
    p = rig.p
    lost = int(p["heartbeat_lost_periods"]) * int(p[f"{node}_heartbeat_ns"])
    rig.rx[f"{node}_heartbeat_ns"] = NOW - lost - 1_000_000  # 1 ms too long


def _held(rig: Rig) -> None:
    rig.m["stale"] = True
    rig.m["held_run"] = rig.p["held_cycles_max"] + 1


def _following(rig: Rig) -> None:
    rig.m["following_run"] = rig.p["following_cycles"]
    rig.m["following_error_nm"] = 7.0


# a reading that trips each check (and writes no field another one writes differently)
TRIP: dict[Check, Callable[[Rig], None]] = {
    Check.NON_FINITE: lambda r: r.o.__setitem__("non_finite", 3),  # z2
    Check.DRIVE_EMCY: lambda r: r.rx.__setitem__("drive_emcy", 0x2310),
    Check.SENSOR_EMCY: lambda r: r.rx.__setitem__("sensor_emcy", 0x7300),
    Check.DRIVE_FAULT_BIT: lambda r: r.m.__setitem__("statusword", 0x0218),
    Check.DRIVE_PDO_MISSING: lambda r: r.m.__setitem__("missing_drive", r.p["pdo_missing_cycles"]),
    Check.SENSOR_PDO_MISSING: lambda r: r.m.__setitem__(
        "missing_sensor", r.p["pdo_missing_cycles"]
    ),
    Check.DRIVE_HEARTBEAT: lambda r: _heartbeat(r, "drive"),
    Check.SENSOR_HEARTBEAT: lambda r: _heartbeat(r, "sensor"),
    Check.DRIVE_NMT: lambda r: r.rx.__setitem__("drive_nmt", 0x7F),
    Check.SENSOR_NMT: lambda r: r.rx.__setitem__("sensor_nmt", 0x04),
    Check.OVERRUNS: lambda r: r.c.__setitem__("overrun_streak", r.p["overruns_in_row"]),
    Check.SEND_FAILED: lambda r: r.c.__setitem__("send_errors", r.p["pdo_missing_cycles"]),
    Check.ANGLE: lambda r: r.m.__setitem__("angle_rad", math.radians(70)),
    Check.VELOCITY: lambda r: r.m.__setitem__("velocity_rad_s", math.radians(-250)),
    Check.DISAGREEMENT: lambda r: r.m.__setitem__("confirmed_disagreement_rad", math.radians(4)),
    Check.TRACKING: lambda r: None,  # z1, see z1_of
    Check.HELD: lambda r: _held(r),
    Check.TORQUE_FOLLOWING: lambda r: _following(r),
    Check.OSCILLATION: lambda r: r.o.__setitem__(
        "reversals_in_window", r.p["reversals_in_window_max"] + 1
    ),
    Check.DRIVE_LEFT_OPERATION: _left_operation,
    Check.NO_DRIVE_PDO_YET: lambda r: _late(r, never=GOT_TPDO1),
    Check.NO_SENSOR_PDO_YET: lambda r: _late(r, never=GOT_SENSOR),
    Check.STATE_TIMEOUT: _late,
}
TRACKING_Z1_RAD = math.radians(-11)
# rows a trip necessarily trips too: a PDO that never came is a state timeout as well
IMPLIED = {
    Check.NO_DRIVE_PDO_YET: {Check.STATE_TIMEOUT},
    Check.NO_SENSOR_PDO_YET: {Check.STATE_TIMEOUT},
}


def expected(rig: Rig, check: Check) -> tuple[float, float, int]:
    """(value, limit, error code) the row of ``check`` carries after TRIP[check]."""
    p, m, c, rx = rig.p, rig.m, rig.c, rig.rx
    nan = math.nan
    lost_ms = {
        n: p["heartbeat_lost_periods"] * p[f"{n}_heartbeat_ns"] * 1e-6 for n in ("drive", "sensor")
    }
    return {
        Check.NON_FINITE: (3, nan, 0),
        Check.DRIVE_EMCY: (0x2310, nan, 0x2310),
        Check.SENSOR_EMCY: (0x7300, nan, 0x7300),
        Check.DRIVE_FAULT_BIT: (0x0218, nan, int(rx["last_emcy"])),
        Check.DRIVE_PDO_MISSING: (p["pdo_missing_cycles"], p["pdo_missing_cycles"], 0),
        Check.SENSOR_PDO_MISSING: (p["pdo_missing_cycles"], p["pdo_missing_cycles"], 0),
        Check.DRIVE_HEARTBEAT: (lost_ms["drive"] + 1.0, lost_ms["drive"], 0),
        Check.SENSOR_HEARTBEAT: (lost_ms["sensor"] + 1.0, lost_ms["sensor"], 0),
        Check.DRIVE_NMT: (0x7F, nan, 0),
        Check.SENSOR_NMT: (0x04, nan, 0),
        Check.OVERRUNS: (p["overruns_in_row"], p["overruns_in_row"], 0),
        Check.SEND_FAILED: (p["pdo_missing_cycles"], p["pdo_missing_cycles"], 0),
        Check.ANGLE: (70.0, math.degrees(p["angle_max_rad"]), 0),
        Check.VELOCITY: (-250.0, math.degrees(p["velocity_max_rad_s"]), 0),
        Check.DISAGREEMENT: (4.0, math.degrees(p["disagreement_rad"]), 0),
        Check.TRACKING: (11.0, math.degrees(p["tracking_error_rad"]), 0),
        Check.HELD: (p["held_cycles_max"] + 1, p["held_cycles_max"], 0),
        Check.TORQUE_FOLLOWING: (7.0, p["following_band_nm"], 0),
        Check.OSCILLATION: (p["reversals_in_window_max"] + 1, p["reversals_in_window_max"], 0),
        Check.DRIVE_LEFT_OPERATION: (int(m["statusword"]), nan, int(rx["last_emcy"])),
        Check.NO_DRIVE_PDO_YET: (int(c["state_cycles"]), timeout_cycles(rig), 0),
        Check.NO_SENSOR_PDO_YET: (int(c["state_cycles"]), timeout_cycles(rig), 0),
        Check.STATE_TIMEOUT: (int(m["statusword"]), nan, 0),
    }[check]


# pairs no reading trips together: a statusword's fault bit is this SYNC's TPDO1, so one came;
# before the sensor's first TPDO there is no angle to judge
IMPOSSIBLE = {(Check.DRIVE_FAULT_BIT, Check.NO_DRIVE_PDO_YET)} | {
    (motion, Check.NO_SENSOR_PDO_YET)
    for motion in (Check.ANGLE, Check.VELOCITY, Check.DISAGREEMENT)
}


def z1_of(checks: set[Check]) -> float:
    return TRACKING_Z1_RAD if Check.TRACKING in checks else 0.0


def run_checks(rig: Rig, z1_rad: float = 0.0) -> int:
    rig.o["z1_rad"] = z1_rad  # the last cycle's tracking error
    return int(check_faults(rig.p, rig.rx, rig.m, rig.c, rig.o, NOW, rig.records.checks))


def tripped_rows(rig: Rig) -> set[Check]:
    return {Check(i) for i, row in enumerate(rig.records.checks) if row["tripped"]}


def test_the_check_table_has_every_check_once_and_every_fault_a_check() -> None:
    assert sorted(ORDER) == list(Check)
    cycle_faults = {row.fault for row in FAULT_TABLE} - set(safety.STARTUP_FAULTS)
    assert {row.fault for row in CHECKS} == cycle_faults
    assert set(TRIP) == set(Check)


@pytest.mark.parametrize("check", ORDER, ids=lambda c: c.name)
def test_every_row_trips_on_its_own_with_value_and_limit_in_its_states_only(
    cfg: Config, check: Check
) -> None:
    for state in State:
        rig = Rig(cfg)
        healthy(rig, state)
        rig.rx["last_emcy"] = 0x5113
        TRIP[check](rig)
        latched = run_checks(rig, z1_of({check}))
        if not active(check, state):
            assert latched == -1, (check, state)
            continue
        assert latched == check, (check, state)
        assert tripped_rows(rig) == {check} | IMPLIED.get(check, set())
        row = rig.records.checks[check]
        value, limit, error_code = expected(rig, check)
        assert row["value"] == pytest.approx(value), (check, state)
        assert row["limit"] == pytest.approx(limit, nan_ok=True), (check, state)
        assert row["error_code"] == error_code
        # latched: FAULT with the row's code, value, limit and error code, and an event
        stages.latch_fault(rig.c, rig.mo, rig.rx, row, latched, 2.5, rig.events)
        c = rig.c
        assert (c["state"], c["fault_code"], c["state_cycles"], c["fault_phase"]) == (
            State.FAULT,
            ROWS[check].fault,
            0,
            0,
        )
        assert (c["fault_value"], c["fault_error_code"], c["fault_time_s"]) == (
            row["value"],
            row["error_code"],
            2.5,
        )
        assert (rig.rx["drive_emcy"], rig.rx["sensor_emcy"]) == (-1, -1)  # taken
        (event,) = rig.event_rows(Event.FAULT)
        assert (event["a"], event["b"], event["c"]) == (
            ROWS[check].fault,
            row["value"],
            row["error_code"],
        )


def test_healthy_readings_trip_nothing_in_any_state(cfg: Config) -> None:
    for state in State:
        rig = Rig(cfg)
        healthy(rig, state)
        assert run_checks(rig) == -1
        assert not tripped_rows(rig) or state in (State.FAULT, State.SHUTTING_DOWN)


PAIRS = list(itertools.combinations(ORDER, 2))  # (upper, lower) in priority order
EXCLUSIVE = {
    (upper, lower)
    for upper in (
        Check.HELD,
        Check.TORQUE_FOLLOWING,
        Check.OSCILLATION,
        Check.TRACKING,
        Check.DRIVE_LEFT_OPERATION,
    )
    for lower in (Check.NO_DRIVE_PDO_YET, Check.NO_SENSOR_PDO_YET, Check.STATE_TIMEOUT)
}  # torque states against the states that wait for the drive: never checked in one state


@pytest.mark.parametrize(("upper", "lower"), PAIRS, ids=lambda c: c.name)
def test_of_two_faults_at_once_the_upper_row_is_latched(
    cfg: Config, upper: Check, lower: Check
) -> None:
    common = [s for s in State if active(upper, s) and active(lower, s)]
    if not common:
        assert (upper, lower) in EXCLUSIVE
        return
    assert (upper, lower) not in EXCLUSIVE
    for state in common:
        for first, second in ((upper, lower), (lower, upper)):
            rig = Rig(cfg)
            healthy(rig, state)
            TRIP[first](rig)
            TRIP[second](rig)
            latched = run_checks(rig, z1_of({upper, lower}))
            if (upper, lower) in IMPOSSIBLE:
                assert not {upper, lower} <= tripped_rows(rig)
                continue
            assert {upper, lower} <= tripped_rows(rig), (state, first)
            assert latched == upper, (state, first)


def test_the_walk_latches_the_upper_of_any_two_rows_in_every_state(cfg: Config) -> None:
    rows = Rig(cfg).records.checks
    for upper, lower in PAIRS:
        for state in State:
            rows["tripped"] = False
            rows[upper]["tripped"] = rows[lower]["tripped"] = True
            want = upper if active(upper, state) else lower if active(lower, state) else -1
            assert first_tripped(rows, int(state)) == want, (upper, lower, state)


# --- random readings: each row is BRIEF §4's rule, the first that applies is latched ------------


def reference(rig: Rig, z1_rad: float) -> dict[Check, bool]:
    """BRIEF §4's rules, restated in Python from the config's limits."""
    cfg = rig.cfg
    lim, dm = cfg.limits, cfg.daemon
    rx, m, c = rig.rx, rig.m, rig.c
    p = rig.p  # the limits in the cycle's units, to compare like with like at the boundary
    timeout = max(1, round(dm.state_timeout_s / cfg.loop.period_s))
    late = c["state_cycles"] > timeout * (3 if c["state"] == State.STARTING else 1)
    angle = m["angle_rad"]
    sensor = bool(m["seen"] & GOT_SENSOR)
    hb = lim.heartbeat_lost_periods * 1_000_000
    return {
        Check.NON_FINITE: rig.o["non_finite"] != 0,
        Check.DRIVE_EMCY: rx["drive_emcy"] > 0,
        Check.SENSOR_EMCY: rx["sensor_emcy"] > 0,
        Check.DRIVE_FAULT_BIT: bool(m["got"] & GOT_TPDO1) and bool(m["statusword"] & 0x0008),
        Check.DRIVE_PDO_MISSING: m["missing_drive"] >= lim.pdo_missing_cycles
        or m["drive_missing_in_window"] > lim.pdo_missing_in_window_max,
        Check.SENSOR_PDO_MISSING: m["missing_sensor"] >= lim.pdo_missing_cycles
        or m["sensor_missing_in_window"] > lim.pdo_missing_in_window_max,
        Check.DRIVE_HEARTBEAT: NOW - rx["drive_heartbeat_ns"] > hb * dm.drive_heartbeat_ms,
        Check.SENSOR_HEARTBEAT: NOW - rx["sensor_heartbeat_ns"] > hb * dm.sensor_heartbeat_ms,
        Check.DRIVE_NMT: bool(m["seen_operational"] & 1) and rx["drive_nmt"] != 0x05,
        Check.SENSOR_NMT: bool(m["seen_operational"] & 2) and rx["sensor_nmt"] != 0x05,
        Check.OVERRUNS: c["overrun_streak"] >= lim.overruns_in_row,
        Check.SEND_FAILED: c["send_errors"] >= lim.pdo_missing_cycles,
        Check.ANGLE: (sensor and not p["angle_min_rad"] <= angle <= p["angle_max_rad"])
        or (
            bool(m["encoder_referenced"])
            and not p["angle_min_rad"] <= m["encoder_angle_rad"] <= p["angle_max_rad"]
        ),
        Check.VELOCITY: sensor and abs(m["velocity_rad_s"]) > p["velocity_max_rad_s"],
        Check.DISAGREEMENT: sensor and m["confirmed_disagreement_rad"] > p["disagreement_rad"],
        Check.TRACKING: abs(z1_rad) > p["tracking_error_rad"],
        Check.HELD: m["held_run"] > lim.held_cycles_max
        or m["held_in_window"] > lim.held_in_window_max,
        Check.TORQUE_FOLLOWING: m["following_run"] >= lim.torque_following_cycles,
        Check.OSCILLATION: rig.o["reversals_in_window"] > lim.torque_reversals_in_window_max,
        Check.DRIVE_LEFT_OPERATION: c["state_cycles"] > 2
        and bool(m["got"] & GOT_TPDO1)
        and cia402.decode_state(int(m["statusword"])) != cia402.OPERATION_ENABLED,
        Check.NO_DRIVE_PDO_YET: late and not m["seen"] & GOT_TPDO1,
        Check.NO_SENSOR_PDO_YET: late and not m["seen"] & GOT_SENSOR,
        Check.STATE_TIMEOUT: late,
    }


def _near(limit: float, spread: float) -> st.SearchStrategy[float]:
    """Floats around a limit: both sides, and the limit itself."""
    return st.floats(limit - spread, limit + spread) | st.just(limit)


@st.composite
def readings(draw: Any, cfg: Config) -> dict[str, Any]:
    lim, dm = cfg.limits, cfg.daemon
    timeout = round(dm.state_timeout_s / cfg.loop.period_s)
    hb_ns = lim.heartbeat_lost_periods * dm.drive_heartbeat_ms * 1_000_000
    codes = st.sampled_from([-1, 0, 0x2310, 0x8130]) | st.integers(-1, 0xFFFF)
    counts = st.integers(0, 3 * max(lim.pdo_missing_cycles, lim.overruns_in_row))
    windows = st.integers(0, lim.window_cycles)
    return {
        "state": draw(st.sampled_from(list(State))),
        "state_cycles": draw(st.sampled_from([0, 2, 3]) | st.integers(0, 4 * timeout)),
        "drive_emcy": draw(codes),
        "sensor_emcy": draw(codes),
        "last_emcy": draw(codes),
        "statusword": draw(
            st.sampled_from([0x0237, 0x0233, 0x0218, 0x0250]) | st.integers(0, 0xFFFF)
        ),
        "got": draw(st.integers(0, GOT_ALL)),
        "seen": draw(st.integers(0, GOT_ALL)),
        "missing_drive": draw(counts),
        "missing_sensor": draw(counts),
        "drive_age_ns": draw(st.integers(0, 2 * hb_ns)),
        "sensor_age_ns": draw(st.integers(0, 2 * hb_ns)),
        "drive_nmt": draw(st.sampled_from([-1, 0x00, 0x04, 0x05, 0x7F])),
        "sensor_nmt": draw(st.sampled_from([-1, 0x00, 0x04, 0x05, 0x7F])),
        "seen_operational": draw(st.integers(0, 3)),
        "overrun_streak": draw(counts),
        "send_errors": draw(counts),
        "angle_deg": draw(_near(lim.angle_max_deg, 20) | _near(lim.angle_min_deg, 20)),
        "velocity_dps": draw(_near(lim.velocity_max_dps, 50) | _near(-lim.velocity_max_dps, 50)),
        "apart_deg": draw(st.just(0.0) | _near(lim.encoder_disagreement_deg, 2)),
        "missing_drive_in_window": draw(windows),
        "missing_sensor_in_window": draw(windows),
        "held_run": draw(st.integers(0, 2 * lim.held_cycles_max + 2)),
        "held_in_window": draw(windows),
        "encoder_referenced": draw(st.booleans()),
        "encoder_deg": draw(_near(lim.angle_max_deg, 20) | _near(lim.angle_min_deg, 20)),
        "following_run": draw(st.integers(0, 2 * lim.torque_following_cycles)),
        "following_error_nm": draw(st.floats(0, 20)),
        "reversals": draw(st.integers(0, 2 * lim.torque_reversals_in_window_max)),
        "non_finite": draw(st.sampled_from([0, 0, 0, 1, 2, 3, 4, 5])),
        "z1_deg": draw(_near(lim.tracking_error_deg, 5) | _near(-lim.tracking_error_deg, 5)),
    }


def _apply(rig: Rig, r: dict[str, Any]) -> None:
    rx, m, c = rig.rx, rig.m, rig.c
    c["state"], c["state_cycles"] = r["state"], r["state_cycles"]
    c["overrun_streak"], c["send_errors"] = r["overrun_streak"], r["send_errors"]
    for name in ("drive_emcy", "sensor_emcy", "last_emcy", "drive_nmt", "sensor_nmt"):
        rx[name] = r[name]
    rx["drive_heartbeat_ns"] = NOW - r["drive_age_ns"]
    rx["sensor_heartbeat_ns"] = NOW - r["sensor_age_ns"]
    for name in ("statusword", "got", "seen", "missing_drive", "missing_sensor"):
        m[name] = r[name]
    m["seen_operational"] = r["seen_operational"]
    m["drive_state"] = cia402.decode_state(r["statusword"])
    m["angle_rad"] = math.radians(r["angle_deg"])
    m["velocity_rad_s"] = math.radians(r["velocity_dps"])
    m["confirmed_disagreement_rad"] = math.radians(r["apart_deg"])
    rig.o["non_finite"] = r["non_finite"]
    m["following_run"], m["following_error_nm"] = r["following_run"], r["following_error_nm"]
    rig.o["reversals_in_window"] = r["reversals"]
    m["drive_missing_in_window"] = r["missing_drive_in_window"]
    m["sensor_missing_in_window"] = r["missing_sensor_in_window"]
    m["held_run"], m["held_in_window"] = r["held_run"], r["held_in_window"]
    m["stale"] = r["held_run"] > 0
    m["encoder_referenced"] = r["encoder_referenced"]
    m["encoder_angle_rad"] = math.radians(r["encoder_deg"])


CFG = load_config()


@settings(max_examples=400, deadline=None)
@given(r=readings(CFG))
def test_random_readings_trip_the_rules_and_latch_the_first_that_applies(r: dict[str, Any]) -> None:
    rig = Rig(CFG)
    _apply(rig, r)
    z1_rad = math.radians(r["z1_deg"])
    rules = reference(rig, z1_rad)
    rig.o["z1_rad"] = z1_rad
    evaluate_checks(rig.p, rig.rx, rig.m, rig.c, rig.o, NOW, rig.records.checks)
    assert {c for c in Check if rig.records.checks[c]["tripped"]} == {
        c for c, t in rules.items() if t
    }
    state = State(r["state"])
    want = next((c for c in ORDER if rules[c] and active(c, state)), -1)
    assert run_checks(rig, z1_rad) == want
    if want != -1:
        row = rig.records.checks[want]
        assert np.isfinite(row["value"])


# --- moved from test_loop_units.py ----------------------------------------------------------


def _motion(
    rig: Rig, angle_rad: float, velocity_rad_s: float, apart_rad: float
) -> tuple[int, float]:
    healthy(rig, State.ENABLED)
    rig.m["angle_rad"] = rig.m["encoder_angle_rad"] = angle_rad
    rig.m["velocity_rad_s"] = velocity_rad_s
    rig.m["confirmed_disagreement_rad"] = apart_rad
    check = run_checks(rig)
    if check < 0:
        return Fault.NONE, 0.0
    return ROWS[Check(check)].fault, float(rig.records.checks[check]["value"])


def test_motion_checks_in_their_order(cfg: Config) -> None:
    rig = Rig(cfg)
    assert _motion(rig, math.radians(30), 0.0, 0.0) == (Fault.NONE, 0.0)
    code, value = _motion(rig, math.radians(66), math.radians(500), 1.0)
    assert code == Fault.ANGLE_LIMIT and value == pytest.approx(66.0)
    code, value = _motion(rig, math.radians(-6), 0.0, 0.0)
    assert code == Fault.ANGLE_LIMIT
    assert rig.records.checks[Check.ANGLE]["limit"] == pytest.approx(cfg.limits.angle_min_deg)
    code, value = _motion(rig, 0.5, math.radians(-201), 0.0)
    assert code == Fault.VELOCITY_LIMIT and value == pytest.approx(-201.0)
    code, value = _motion(rig, 0.5, 0.0, math.radians(3.1))
    assert code == Fault.ENCODER_DISAGREEMENT and value == pytest.approx(3.1)


def test_the_encoder_angle_is_checked_against_the_angle_limits_too(cfg: Config) -> None:
    rig = Rig(cfg)
    healthy(rig, State.RUNNING)
    rig.m["encoder_angle_rad"] = math.radians(67)  # the sensor says 30°
    assert run_checks(rig) == Check.ANGLE
    assert rig.records.checks[Check.ANGLE]["value"] == pytest.approx(67)
    rig.m["encoder_referenced"] = False  # not yet a second opinion
    assert run_checks(rig) == -1


@pytest.mark.parametrize(
    ("check", "run", "window"),
    [
        (Check.DRIVE_PDO_MISSING, "missing_drive", "drive_missing_in_window"),
        (Check.SENSOR_PDO_MISSING, "missing_sensor", "sensor_missing_in_window"),
        (Check.HELD, "held_run", "held_in_window"),
    ],
)
def test_the_window_part_of_a_rule_carries_its_count_and_its_n(
    cfg: Config, check: Check, run: str, window: str
) -> None:
    lim = cfg.limits
    n = lim.held_in_window_max if check == Check.HELD else lim.pdo_missing_in_window_max
    rig = Rig(cfg)
    healthy(rig, State.RUNNING)
    rig.m[run] = 1  # no streak
    rig.m["stale"] = True
    rig.m[window] = n
    assert run_checks(rig) == -1  # at most N
    rig.m[window] = n + 1
    assert run_checks(rig) == check
    row = rig.records.checks[check]
    assert (row["value"], row["limit"]) == (n + 1, n)


def test_fault_descriptions_name_reason_value_and_meaning() -> None:
    d = describe_fault(Fault.DRIVE_EMCY, 0x2310, 0x2310)
    assert d["reason"] == "drive_emcy" and d["code"] == "0x2310"
    assert "over-current" in str(d["text"])
    d = describe_fault(Fault.ANGLE_LIMIT, 70.2, 0)
    assert d["reason"] == "angle_limit" and "70.2 deg" in str(d["text"]) and d["code"] is None
    assert set(REASON_KEYS) == set(FAULTS)
    d = describe_fault(Fault.ANGLE_LIMIT, 70.2, 0, 65.0)
    assert (d["limit"], d["limit_value"]) == ("limits.angle_min/max_deg", 65.0)
    assert describe_fault(Fault.DRIVE_NMT_STATE, 0x7F, 0)["limit_value"] is None
    d = describe_fault(Fault.NON_FINITE, 4, 0)
    assert d["reason"] == "non_finite" and str(d["text"]).endswith(": f_hat")
