"""The safety table of BRIEF §4: fault codes, what they mean, and the cycle's fault check.

Every violation puts the daemon in FAULT (latched, cleared only by ``reset``): the cycle
commands a quick stop, then disables the drive's voltage (torque off). The fault carries a
code, the measured value, the limit it crossed and, for drive and sensor faults, the
device's error code.

Two tables: ``FAULT_TABLE`` says what each fault code means; ``CHECKS`` lists the checks in
their priority order, each with the fault it latches and the daemon states it is checked
in. The jitted :func:`check_faults` evaluates every check into a row of its own
(tripped, value, limit, error code) and walks ``CHECKS``'s order: the first tripped row of
a check that applies in this state is the fault latched. A new check is a row in
``CHECKS`` and the few lines of :func:`evaluate_checks` that fill its row.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from kneectl.bus import cia402
from kneectl.bus.emcy import describe_error_code
from kneectl.bus.nmt import NmtState
from kneectl.daemon.layout import (
    GOT_SENSOR,
    GOT_TPDO1,
    TORQUE_STATES,
    Record,
    State,
    check_rows_type,
    state_mask,
)
from kneectl.jit import njit

__all__ = [
    "CHECKS",
    "FAULTS",
    "FAULT_TABLE",
    "NON_FINITE_NAMES",
    "REASON_KEYS",
    "STARTUP_FAULTS",
    "Check",
    "Fault",
    "check_faults",
    "describe_fault",
    "evaluate_checks",
    "first_tripped",
]


class Fault(IntEnum):
    """Fault codes; a fault's reason key is its name in lower case."""

    NONE = 0
    ANGLE_LIMIT = 1
    VELOCITY_LIMIT = 2
    ENCODER_DISAGREEMENT = 3
    DRIVE_PDO_MISSING = 4
    SENSOR_PDO_MISSING = 5
    DRIVE_FAULT = 6
    DRIVE_EMCY = 7
    SENSOR_EMCY = 8
    DRIVE_HEARTBEAT_LOST = 9
    SENSOR_HEARTBEAT_LOST = 10
    TRACKING_ERROR = 11
    LOOP_OVERRUNS = 12
    DRIVE_STATE_TIMEOUT = 13
    DRIVE_NMT_STATE = 14
    SENSOR_NMT_STATE = 15
    BUS_SEND_FAILED = 16
    DRIVE_LEFT_OPERATION = 17
    NON_FINITE = 18
    TORQUE_HELD = 19
    TORQUE_FOLLOWING = 20
    TORQUE_OSCILLATION = 21
    # not the cycle's: found at start-up in the state directory (kneectl/daemon/persist.py)
    UNCLEAN_SHUTDOWN = 64


@dataclass(frozen=True, slots=True)
class FaultRow:
    fault: Fault
    text: str  # what the status and the log say
    unit: str  # of the value the fault carries
    config_key: str = ""  # the configured limit, if one

    @property
    def reason(self) -> str:
        return self.fault.name.lower()


# The one table of faults; the maps below are derived from it.
FAULT_TABLE = (
    FaultRow(
        Fault.ANGLE_LIMIT, "joint angle outside the hard limits", "deg", "limits.angle_min/max_deg"
    ),
    FaultRow(
        Fault.VELOCITY_LIMIT, "joint velocity above the limit", "deg/s", "limits.velocity_max_dps"
    ),
    FaultRow(
        Fault.ENCODER_DISAGREEMENT,
        "angle sensor and motor encoder disagree",
        "deg",
        "limits.encoder_disagreement_deg",
    ),
    FaultRow(
        Fault.DRIVE_PDO_MISSING,
        "drive PDO missing",
        "cycles",
        "limits.pdo_missing_cycles (in a row) / pdo_missing_in_window_max",
    ),
    FaultRow(
        Fault.SENSOR_PDO_MISSING,
        "angle sensor PDO missing",
        "cycles",
        "limits.pdo_missing_cycles (in a row) / pdo_missing_in_window_max",
    ),
    FaultRow(Fault.DRIVE_FAULT, "drive reports a fault (statusword)", "statusword"),
    FaultRow(Fault.DRIVE_EMCY, "drive emergency message", "error code"),
    FaultRow(Fault.SENSOR_EMCY, "angle sensor emergency message", "error code"),
    FaultRow(
        Fault.DRIVE_HEARTBEAT_LOST,
        "drive heartbeat lost",
        "ms since the last",
        "limits.heartbeat_lost_periods",
    ),
    FaultRow(
        Fault.SENSOR_HEARTBEAT_LOST,
        "angle sensor heartbeat lost",
        "ms since the last",
        "limits.heartbeat_lost_periods",
    ),
    FaultRow(
        Fault.TRACKING_ERROR,
        "tracking error too large (controller divergence)",
        "deg",
        "limits.tracking_error_deg",
    ),
    FaultRow(
        Fault.LOOP_OVERRUNS,
        "control loop overran its period",
        "cycles in a row",
        "limits.overruns_in_row",
    ),
    FaultRow(Fault.DRIVE_STATE_TIMEOUT, "drive did not follow the CiA 402 command", "statusword"),
    FaultRow(Fault.DRIVE_NMT_STATE, "drive left NMT operational", "heartbeat state"),
    FaultRow(Fault.SENSOR_NMT_STATE, "angle sensor left NMT operational", "heartbeat state"),
    FaultRow(Fault.BUS_SEND_FAILED, "sending on the bus failed", "frames"),
    FaultRow(Fault.DRIVE_LEFT_OPERATION, "drive left OPERATION ENABLED on its own", "statusword"),
    FaultRow(Fault.NON_FINITE, "a controller value is not finite (torque sent: 0)", "quantity"),
    FaultRow(
        Fault.TORQUE_HELD,
        "torque held without fresh readings too often",
        "cycles",
        "limits.held_cycles_max (in a row) / held_in_window_max",
    ),
    FaultRow(
        Fault.TORQUE_FOLLOWING,
        "the drive's torque does not follow the command (0x6077)",
        "N·m off",
        "limits.torque_following_band_nm",
    ),
    FaultRow(
        Fault.TORQUE_OSCILLATION,
        "the torque oscillates (full-scale reversals)",
        "reversals in the window",
        "limits.torque_reversals_in_window_max",
    ),
    FaultRow(
        Fault.UNCLEAN_SHUTDOWN,
        "the last run ended while torque was on (kill -9, crash, power loss)",
        "s of torque on before the last sign of life",
    ),
)
# what a non_finite fault's value names (output.non_finite, stages.torque_output)
NON_FINITE_NAMES = ("", "u", "z1", "z2", "f_hat", "w_norm")
# code -> (reason, unit of the value, configured limit's name)
FAULTS: dict[int, tuple[str, str, str]] = {
    row.fault: (row.text, row.unit, row.config_key) for row in FAULT_TABLE
}
REASON_KEYS: dict[int, str] = {row.fault: row.reason for row in FAULT_TABLE}
# faults no check of the cycle latches: found at start-up (kneectl/daemon/persist.py)
STARTUP_FAULTS = (Fault.UNCLEAN_SHUTDOWN,)


def describe_fault(
    code: int, value: float, error_code: int, limit: float = math.nan
) -> dict[str, object]:
    """The fault as the status reply and the log show it."""
    reason, unit, limit_key = FAULTS.get(code, ("unknown fault", "", ""))
    text = reason
    if code in (Fault.DRIVE_EMCY, Fault.SENSOR_EMCY, Fault.DRIVE_FAULT) and error_code:
        text = f"{reason}: {describe_error_code(error_code)}"
    elif unit and unit not in ("error code", "statusword", "heartbeat state", "quantity"):
        text = f"{reason} ({value:.6g} {unit})"
    elif unit == "statusword":
        text = f"{reason} (statusword 0x{int(value):04X})"
    elif unit == "quantity":
        name = NON_FINITE_NAMES[int(value)] if 0 < value < len(NON_FINITE_NAMES) else "?"
        text = f"{reason}: {name}"
    elif unit == "heartbeat state":
        text = f"{reason} (state 0x{int(value):02X})"
    return {
        "reason": REASON_KEYS.get(code, f"fault_{code}"),
        "text": text,
        "value": value,
        "unit": unit,
        "limit": limit_key or None,
        "limit_value": limit if math.isfinite(limit) else None,
        "code": (f"0x{error_code:04X}" if error_code else None),
    }


# --- the checks, in priority order ----------------------------------------------------------


class Check(IntEnum):
    """One per row of CHECKS (its row in the check scratch)."""

    DRIVE_EMCY = 0
    SENSOR_EMCY = 1
    DRIVE_FAULT_BIT = 2
    DRIVE_PDO_MISSING = 3
    SENSOR_PDO_MISSING = 4
    DRIVE_HEARTBEAT = 5
    SENSOR_HEARTBEAT = 6
    DRIVE_NMT = 7
    SENSOR_NMT = 8
    OVERRUNS = 9
    SEND_FAILED = 10
    ANGLE = 11
    VELOCITY = 12
    DISAGREEMENT = 13
    TRACKING = 14
    DRIVE_LEFT_OPERATION = 15
    NO_DRIVE_PDO_YET = 16
    NO_SENSOR_PDO_YET = 17
    STATE_TIMEOUT = 18
    NON_FINITE = 19
    HELD = 20
    TORQUE_FOLLOWING = 21
    OSCILLATION = 22


@dataclass(frozen=True, slots=True)
class CheckRow:
    check: Check
    fault: Fault
    states: tuple[State, ...]  # the daemon states it is checked in
    trips: str  # what trips it


# In FAULT there is nothing more to latch; SHUTTING_DOWN is on its way out.
CHECKED = tuple(s for s in State if s not in (State.FAULT, State.SHUTTING_DOWN))
# the states that walk the drive through CiA 402 and wait for it to follow (a timeout)
WALKING = (State.STARTING, State.ENABLING, State.DISABLING, State.RESETTING)
START_TIMEOUT_FACTOR = 3  # STARTING may take this many state timeouts

# The priority order: when two rows trip in one cycle, the upper one is latched.
CHECKS = (
    CheckRow(
        Check.NON_FINITE,
        Fault.NON_FINITE,
        CHECKED,
        "u, z1, z2, f̂ or ‖Ŵ‖ not finite (stages.torque_output sent 0 instead)",
    ),
    CheckRow(Check.DRIVE_EMCY, Fault.DRIVE_EMCY, CHECKED, "an EMCY from the drive, code not 0"),
    CheckRow(Check.SENSOR_EMCY, Fault.SENSOR_EMCY, CHECKED, "an EMCY from the sensor"),
    CheckRow(
        Check.DRIVE_FAULT_BIT,
        Fault.DRIVE_FAULT,
        tuple(s for s in CHECKED if s != State.RESETTING),
        "this SYNC's statusword has the fault bit",
    ),
    CheckRow(
        Check.DRIVE_PDO_MISSING,
        Fault.DRIVE_PDO_MISSING,
        CHECKED,
        "drive TPDO1 or TPDO2 missing pdo_missing_cycles in a row, or in more than "
        "pdo_missing_in_window_max of the last window_cycles",
    ),
    CheckRow(
        Check.SENSOR_PDO_MISSING,
        Fault.SENSOR_PDO_MISSING,
        CHECKED,
        "sensor TPDO1 missing pdo_missing_cycles in a row, or in more than "
        "pdo_missing_in_window_max of the last window_cycles",
    ),
    CheckRow(
        Check.DRIVE_HEARTBEAT,
        Fault.DRIVE_HEARTBEAT_LOST,
        CHECKED,
        "no drive heartbeat for heartbeat_lost_periods of its period",
    ),
    CheckRow(
        Check.SENSOR_HEARTBEAT,
        Fault.SENSOR_HEARTBEAT_LOST,
        CHECKED,
        "no sensor heartbeat for heartbeat_lost_periods of its period",
    ),
    CheckRow(
        Check.DRIVE_NMT,
        Fault.DRIVE_NMT_STATE,
        CHECKED,
        "the drive's heartbeat, once OPERATIONAL, says another state",
    ),
    CheckRow(
        Check.SENSOR_NMT,
        Fault.SENSOR_NMT_STATE,
        CHECKED,
        "the sensor's heartbeat, once OPERATIONAL, says another state",
    ),
    CheckRow(Check.OVERRUNS, Fault.LOOP_OVERRUNS, CHECKED, "overruns_in_row overruns in a row"),
    CheckRow(Check.SEND_FAILED, Fault.BUS_SEND_FAILED, CHECKED, "pdo_missing_cycles sends failed"),
    CheckRow(
        Check.ANGLE,
        Fault.ANGLE_LIMIT,
        CHECKED,
        "the sensor's angle, or the motor encoder's once referenced, outside the limits",
    ),
    CheckRow(Check.VELOCITY, Fault.VELOCITY_LIMIT, CHECKED, "|velocity| above the limit"),
    CheckRow(
        Check.DISAGREEMENT,
        Fault.ENCODER_DISAGREEMENT,
        CHECKED,
        "sensor and encoder over the limit apart, disagreement_cycles in a row or more than "
        "disagreement_in_window_max of the last window_cycles (a gap does not end a run)",
    ),
    CheckRow(
        Check.HELD,
        Fault.TORQUE_HELD,
        TORQUE_STATES,
        "this cycle's torque held: more than held_cycles_max in a row, or more than "
        "held_in_window_max of the last window_cycles",
    ),
    CheckRow(
        Check.TORQUE_FOLLOWING,
        Fault.TORQUE_FOLLOWING,
        TORQUE_STATES,
        "this SYNC's 0x6077 off the torque sent two periods before by more than the band, "
        "torque_following_cycles in a row",
    ),
    CheckRow(
        Check.OSCILLATION,
        Fault.TORQUE_OSCILLATION,
        TORQUE_STATES,
        "more than torque_reversals_in_window_max sign changes between torques beyond "
        "±torque_reversal_fraction × torque_max_nm in the last window_cycles",
    ),
    CheckRow(
        Check.TRACKING,
        Fault.TRACKING_ERROR,
        TORQUE_STATES,
        "|z1| of the last cycle above the limit",
    ),
    CheckRow(
        Check.DRIVE_LEFT_OPERATION,
        Fault.DRIVE_LEFT_OPERATION,
        TORQUE_STATES,
        "the drive, enabled for more than 2 cycles, reports another CiA 402 state",
    ),
    CheckRow(
        Check.NO_DRIVE_PDO_YET,
        Fault.DRIVE_PDO_MISSING,
        WALKING,
        "the state timed out and no drive TPDO1 ever came",
    ),
    CheckRow(
        Check.NO_SENSOR_PDO_YET,
        Fault.SENSOR_PDO_MISSING,
        WALKING,
        "the state timed out and no sensor TPDO1 ever came",
    ),
    CheckRow(
        Check.STATE_TIMEOUT,
        Fault.DRIVE_STATE_TIMEOUT,
        WALKING,
        "the drive did not follow within state_timeout_s (3 × in STARTING)",
    ),
)

# what the jitted check reads, derived from the table
PRIORITY = np.array([row.check for row in CHECKS], np.int64)
CHECK_FAULTS = np.zeros(len(Check), np.int64)
CHECK_STATES = np.zeros(len(Check), np.int64)
for _row in CHECKS:
    CHECK_FAULTS[_row.check] = _row.fault
    CHECK_STATES[_row.check] = state_mask(_row.states)
ANY_CHECK_STATES = state_mask(s for row in CHECKS for s in row.states)
del _row


# one signature for the rows' mix of int and float values: compiled once
@njit(
    signature=lambda t: t.void(
        check_rows_type(), t.int64, t.boolean, t.float64, t.float64, t.int64
    ),
    cache=True,
    nogil=True,
)
def _put(  # pragma: no cover - jitted
    rows: np.ndarray, check: int, tripped: bool, value: float, limit: float, error_code: int
) -> None:
    row = rows[check]
    row.tripped = tripped
    row.value = value
    row.limit = limit
    row.error_code = error_code


@njit(cache=True, nogil=True)
def _streak_or_window(  # pragma: no cover - jitted
    rows: np.ndarray,
    check: int,
    streak_over: bool,
    streak: int,
    streak_limit: int,
    in_window: int,
    window_max: int,
) -> None:
    """A rule of two parts (BRIEF §4: N in a row, and N of M): the row carries the part that
    tripped (the streak if both), or the streak."""
    if not streak_over and in_window > window_max:
        _put(rows, check, True, in_window, window_max, 0)
    else:
        _put(rows, check, streak_over, streak, streak_limit, 0)


@njit(cache=True, nogil=True)
def evaluate_checks(  # pragma: no cover - jitted
    p: Record, rx: Record, m: Record, c: Record, o: Record, now_ns: int, rows: np.ndarray
) -> None:
    """Fill every check's row from this cycle's readings (whether or not it applies now).

    ``p`` params, ``rx`` receive state, ``m`` measurement, ``c`` cycle, ``o`` the output so
    far (the last cycle's tracking error, or this cycle's non-finite value) (kneectl/daemon/
    layout.py); values and limits in the unit of the fault's row in FAULT_TABLE."""
    nan = math.nan
    _put(rows, Check.NON_FINITE, o.non_finite != 0, o.non_finite, nan, 0)
    _put(rows, Check.DRIVE_EMCY, rx.drive_emcy > 0, rx.drive_emcy, nan, rx.drive_emcy)
    _put(rows, Check.SENSOR_EMCY, rx.sensor_emcy > 0, rx.sensor_emcy, nan, rx.sensor_emcy)
    fault_bit = (m.got & GOT_TPDO1) != 0 and (m.statusword & cia402.SW_FAULT_BIT) != 0
    _put(rows, Check.DRIVE_FAULT_BIT, fault_bit, m.statusword, nan, rx.last_emcy)
    limit = p.pdo_missing_cycles
    _streak_or_window(
        rows,
        Check.DRIVE_PDO_MISSING,
        m.missing_drive >= limit,
        m.missing_drive,
        limit,
        m.drive_missing_in_window,
        p.pdo_missing_in_window_max,
    )
    _streak_or_window(
        rows,
        Check.SENSOR_PDO_MISSING,
        m.missing_sensor >= limit,
        m.missing_sensor,
        limit,
        m.sensor_missing_in_window,
        p.pdo_missing_in_window_max,
    )
    since = now_ns - rx.drive_heartbeat_ns
    lost = p.heartbeat_lost_periods * p.drive_heartbeat_ns
    _put(rows, Check.DRIVE_HEARTBEAT, since > lost, since * 1e-6, lost * 1e-6, 0)
    since = now_ns - rx.sensor_heartbeat_ns
    lost = p.heartbeat_lost_periods * p.sensor_heartbeat_ns
    _put(rows, Check.SENSOR_HEARTBEAT, since > lost, since * 1e-6, lost * 1e-6, 0)
    left = (m.seen_operational & 1) != 0 and rx.drive_nmt != NmtState.OPERATIONAL
    _put(rows, Check.DRIVE_NMT, left, rx.drive_nmt, nan, 0)
    left = (m.seen_operational & 2) != 0 and rx.sensor_nmt != NmtState.OPERATIONAL
    _put(rows, Check.SENSOR_NMT, left, rx.sensor_nmt, nan, 0)
    streak = c.overrun_streak
    _put(rows, Check.OVERRUNS, streak >= p.overruns_in_row, streak, p.overruns_in_row, 0)
    fails = c.send_errors
    _put(rows, Check.SEND_FAILED, fails >= limit, fails, limit, 0)

    sensor = (m.seen & GOT_SENSOR) != 0  # the motion checks need an angle to judge
    angle = m.angle_rad
    outside = sensor and not p.angle_min_rad <= angle <= p.angle_max_rad
    encoder = m.encoder_angle_rad  # a second opinion, once referenced to the sensor
    if not outside and m.encoder_referenced:
        outside = not p.angle_min_rad <= encoder <= p.angle_max_rad
        angle = encoder
    crossed = p.angle_min_rad if angle < p.angle_min_rad else p.angle_max_rad
    _put(rows, Check.ANGLE, outside, math.degrees(angle), math.degrees(crossed), 0)
    velocity = m.velocity_rad_s
    fast = abs(velocity) > p.velocity_max_rad_s
    top = math.degrees(p.velocity_max_rad_s)
    _put(rows, Check.VELOCITY, sensor and fast, math.degrees(velocity), top, 0)
    apart = m.confirmed_disagreement_rad
    over = apart > p.disagreement_rad
    most = math.degrees(p.disagreement_rad)
    _put(rows, Check.DISAGREEMENT, sensor and over, math.degrees(apart), most, 0)
    _streak_or_window(
        rows,
        Check.HELD,
        m.held_run > p.held_cycles_max,
        m.held_run,
        p.held_cycles_max,
        m.held_in_window,
        p.held_in_window_max,
    )
    off = m.following_error_nm
    follows = m.following_run >= p.following_cycles
    _put(rows, Check.TORQUE_FOLLOWING, follows, off, p.following_band_nm, 0)
    reversals = o.reversals_in_window
    most = p.reversals_in_window_max
    _put(rows, Check.OSCILLATION, reversals > most, reversals, most, 0)
    error = abs(o.z1_rad)
    most = math.degrees(p.tracking_error_rad)
    _put(rows, Check.TRACKING, error > p.tracking_error_rad, math.degrees(error), most, 0)
    left = (
        c.state_cycles > 2
        and (m.got & GOT_TPDO1) != 0
        and m.drive_state != cia402.OPERATION_ENABLED
    )
    _put(rows, Check.DRIVE_LEFT_OPERATION, left, m.statusword, nan, rx.last_emcy)

    timeout = p.state_timeout_cycles * (START_TIMEOUT_FACTOR if c.state == State.STARTING else 1)
    late = c.state_cycles > timeout
    no_drive = late and (m.seen & GOT_TPDO1) == 0
    _put(rows, Check.NO_DRIVE_PDO_YET, no_drive, c.state_cycles, timeout, 0)
    no_sensor = late and (m.seen & GOT_SENSOR) == 0
    _put(rows, Check.NO_SENSOR_PDO_YET, no_sensor, c.state_cycles, timeout, 0)
    _put(rows, Check.STATE_TIMEOUT, late, m.statusword, nan, 0)


@njit(cache=True, nogil=True)
def first_tripped(rows: np.ndarray, state: int) -> int:  # pragma: no cover - jitted
    """The first check in CHECKS's order that tripped and applies in ``state``, or -1."""
    for i in range(len(PRIORITY)):
        check = PRIORITY[i]
        if rows[check].tripped and (CHECK_STATES[check] >> state) & 1:
            return int(check)
    return -1


@njit(cache=True, nogil=True)
def check_faults(  # pragma: no cover - jitted
    p: Record, rx: Record, m: Record, c: Record, o: Record, now_ns: int, rows: np.ndarray
) -> int:
    """The check to latch this cycle (a Check: its row in ``rows``), or -1: none."""
    if not (ANY_CHECK_STATES >> c.state) & 1:
        return -1
    evaluate_checks(p, rx, m, c, o, now_ns, rows)
    return first_tripped(rows, c.state)
