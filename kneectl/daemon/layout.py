"""The memory the native cycle shares with the Python side of the daemon.

The cycle (kneectl/daemon/loop.py) runs in numba with the GIL released; it and the Python
threads share preallocated numpy arrays and nothing else. Each array has one writer:

* ``lp`` loop parameters: written by Python before the loop starts, constant while it runs.
* ``mailbox``: Python writes the command fields, then ``MB_SEQ``; the cycle takes the command
  and answers with ``MB_RESULT`` and ``MB_ACK_SEQ``.
* ``status``: the cycle, every cycle, under a seqlock (``ST_SEQ`` odd while writing).
* ``ring`` + ``ring_head``: the cycle writes rows, then the head count; the telemetry writer
  reads them and advances its own count. A full ring: the sample is dropped and counted.
* ``events`` + ``events_head``: as the ring, read by the daemon's main thread for the log.

x86-64 keeps stores in program order, and every cycle calls into libc (sleep, send,
receive) through opaque function pointers, so the compiler can neither cache the mailbox
across cycles nor hold back the cycle's stores: what one side wrote is in memory when the
other side reads it. No lock is shared with the cycle.
"""

from __future__ import annotations

from collections.abc import Iterable
from enum import IntEnum

import numpy as np

# --- loop parameters (float64 vector lp) ------------------------------------------------------
LP_PERIOD_NS = 0
LP_RX_WINDOW_NS = 1  # after SYNC, how long the cycle waits for this cycle's TPDOs
LP_WIRE = 2
LP_FD = 3
LP_ADDR_LEN = 4
LP_DRIVE_ID = 5
LP_SENSOR_ID = 6
LP_MASTER_ID = 7
LP_MASTER_HEARTBEAT_NS = 8
LP_DRIVE_HEARTBEAT_NS = 9  # producer time configured on the drive
LP_SENSOR_HEARTBEAT_NS = 10
LP_HEARTBEAT_LOST_PERIODS = 11
LP_PDO_MISSING_CYCLES = 12
LP_ANGLE_MIN_RAD = 13
LP_ANGLE_MAX_RAD = 14
LP_VELOCITY_MAX_RAD_S = 15
LP_TORQUE_MAX_NM = 16
LP_NM_PER_PERMILLE = 17
LP_MAX_PERMILLE = 18
LP_ENCODER_RAD_PER_COUNT = 19  # motor increments -> joint rad
LP_VELOCITY_RAD_S_PER_UNIT = 20  # 0x606C unit (motor rpm) -> joint rad/s
LP_SENSOR_RESOLUTION = 21  # counts per turn (0x6001)
LP_SENSOR_OFFSET_RAD = 22  # mounting offset: reading = joint angle + offset
LP_DISAGREEMENT_RAD = 23
LP_TRACKING_ERROR_RAD = 24
LP_OVERRUNS_IN_ROW = 25
LP_STATE_TIMEOUT_CYCLES = 26  # the drive must follow a 402 command within this many cycles
LP_STOP_DURATION_S = 27
LP_SOFT_MIN_RAD = 28
LP_SOFT_MAX_RAD = 29
LP_APPROACH_SPEED_RAD_S = 30  # the jog to a gait's entry angle
LP_GAIT_ENTRY_PHASE = 31  # rad: a phase of the gait where ẋ1d = 0 (docs/daemon.md)
LP_GAIT_ENTRY_RAD = 32  # x1d at that phase
LP_ARRIVED_RAD = 33  # |e| below this at the end of a jog: arrived
LP_DISAGREEMENT_CYCLES = 34  # readings over LP_DISAGREEMENT_RAD in a row that fault
LP_SIZE = 35

# --- mailbox (float64) ---------------------------------------------------------------------
MB_SEQ = 0  # Python increments after writing the command fields
MB_CMD = 1
MB_ARG0 = 2
MB_ARG1 = 3
MB_ARG2 = 4
MB_ACK_SEQ = 5  # the cycle copies MB_SEQ here when it has taken the command
MB_RESULT = 6  # RESULT_* of the last command taken
MB_STOP_LOOP = 7  # 1.0: leave the loop at once (after the drive is torque-free, see loop)
MB_SIZE = 8

RESULT_ACCEPTED = 1
RESULT_REFUSED_STATE = 2  # not allowed in the state the cycle was in when it took it


class State(IntEnum):
    """The daemon's states (docs/daemon.md)."""

    STARTING = 0  # walking the drive to SWITCHED ON
    READY = 1  # switched on, no torque
    ENABLING = 2
    ENABLED = 3  # operation enabled, holding
    RUNNING = 4  # gait or jog
    STOPPING = 5  # a smooth stop to a hold
    DISABLING = 6
    FAULT = 7
    RESETTING = 8
    SHUTTING_DOWN = 9
    STOPPED = 10  # the loop has ended


STATE_NAMES = tuple(s.name for s in State)
TORQUE_STATES = (State.ENABLED, State.RUNNING, State.STOPPING)


def state_mask(states: Iterable[State]) -> int:
    """Bit s set for each state s: what the cycle tests with ``(mask >> state) & 1``."""
    return sum(1 << s for s in set(states))


TORQUE_STATE_MASK = state_mask(TORQUE_STATES)


class Command(IntEnum):
    NONE = 0
    ENABLE = 1
    DISABLE = 2
    GAIT = 3  # arg0 cycle_s, arg1 cycles
    JOG = 4  # arg0 target rad, arg1 speed rad/s
    STOP = 5
    RESET = 6
    SHUTDOWN = 7  # the daemon's own (SIGTERM): safe stop, then leave the loop


# Which command the cycle takes in which state: the one table. The cycle checks against it
# when it takes a command (it alone knows the state for sure); the control socket refuses
# from it beforehand with the allowed states in the message.
ALLOWED_IN: dict[Command, tuple[State, ...]] = {
    Command.ENABLE: (State.READY,),
    Command.DISABLE: (State.ENABLING, State.ENABLED, State.RUNNING, State.STOPPING),
    Command.GAIT: (State.ENABLED,),
    Command.JOG: (State.ENABLED,),
    Command.STOP: (State.RUNNING,),
    Command.RESET: (State.FAULT,),
    Command.SHUTDOWN: tuple(State),
}
COMMAND_NAMES: dict[int, str] = {c: c.name.lower() for c in ALLOWED_IN}
SOCKET_COMMANDS = {c.name.lower(): c for c in ALLOWED_IN if c != Command.SHUTDOWN}
ALLOWED_MASKS = np.array([state_mask(ALLOWED_IN.get(c, ())) for c in Command], np.int64)


class Motion(IntEnum):
    """What a RUNNING (or STOPPING) state is doing."""

    NONE = 0
    JOG = 1
    APPROACH = 2  # jogging to the gait's entry angle
    GAIT = 3


MOTION_NAMES: dict[int, str | None] = {
    m: (m.name.lower() if m != Motion.NONE else None) for m in Motion
}

# --- status (float64, seqlock) -----------------------------------------------------------------
ST_SEQ = 0
ST_STATE = 1
ST_MOTION = 2
ST_FAULT_CODE = 3
ST_FAULT_VALUE = 4
ST_FAULT_ERROR_CODE = 5  # the drive/sensor error code (EMCY, 0x603F) behind a fault, or 0
ST_FAULT_TIME_S = 6
ST_ANGLE_RAD = 7
ST_VELOCITY_RAD_S = 8
ST_TORQUE_NM = 9  # commanded
ST_TORQUE_ACTUAL_NM = 10
ST_DESIRED_RAD = 11
ST_ENCODER_ANGLE_RAD = 12
ST_STATUSWORD = 13
ST_DRIVE_STATE = 14  # cia402 state
ST_DRIVE_NMT = 15  # last heartbeat state byte
ST_SENSOR_NMT = 16
ST_CYCLES = 17
ST_OVERRUNS = 18
ST_OVERRUN_STREAK = 19
ST_MISSED_CYCLES = 20
ST_TELEMETRY_DROPS = 21
ST_EVENT_DROPS = 22
ST_GAIT_CYCLES_DONE = 23
ST_GAIT_CYCLES_TOTAL = 24
ST_TRACKING_MAX_LAST_RAD = 25  # max |z1| over the last completed gait cycle (-1: none yet)
ST_TRACKING_MAX_NOW_RAD = 26
ST_TARGET_RAD = 27  # where the present motion ends
ST_LAST_WAKE_LATENCY_NS = 28
ST_LAST_WORK_NS = 29
ST_LAST_CYCLE_OK_NS = 30  # monotonic time of the last cycle that met its deadline
ST_MALFORMED_FRAMES = 31
ST_EMCY_COUNT = 32
ST_LAST_EMCY_CODE = 33
ST_SATURATED_CYCLES = 34
ST_TIME_S = 35  # loop time of this status
ST_SEND_ERRORS = 36
ST_BUS_ERROR_FRAMES = 37
ST_HELD_CYCLES = 38  # torque cycles without this SYNC's angle and velocity: torque held
ST_SIZE = 39

# --- telemetry ring (float64 rows) ---------------------------------------------------------------
TELEMETRY_COLUMNS = (
    "t_s",
    "cycle",
    "state",
    "desired_deg",
    "actual_deg",
    "velocity_dps",
    "z1_deg",
    "z2_rad_s",
    "u_nm",
    "f_hat_nm",
    "w_norm",
    "statusword",
    "torque_actual_nm",
    "encoder_angle_deg",
    "wake_latency_us",  # woke up this long after the deadline
    "sync_late_us",  # SYNC went out this long after the deadline
    "rx_us",  # SYNC sent -> this cycle's TPDOs all in (or the receive window over)
    "work_us",  # SYNC sent -> RPDO sent
    "missing",  # bit 0 drive TPDO1, bit 1 drive TPDO2, bit 2 sensor TPDO1 not received
)
TEL_T, TEL_CYCLE, TEL_STATE, TEL_DESIRED, TEL_ACTUAL, TEL_VELOCITY, TEL_Z1, TEL_Z2 = range(8)
TEL_U, TEL_F_HAT, TEL_W_NORM, TEL_STATUSWORD, TEL_TORQUE_ACTUAL, TEL_ENCODER = range(8, 14)
TEL_WAKE_US, TEL_SYNC_LATE_US, TEL_RX_US, TEL_WORK_US, TEL_MISSING = range(14, 19)
TEL_SIZE = len(TELEMETRY_COLUMNS)

# --- events (float64 rows: time, kind, a, b, c, d) ----------------------------------------------
EV_T, EV_KIND, EV_A, EV_B, EV_C, EV_D = range(6)
EV_SIZE = 6


class Event(IntEnum):
    """The kinds of event rows."""

    STATE = 1  # a: old state, b: new state
    FAULT = 2  # a: fault code, b: value, c: error code
    COMMAND = 3  # a: command, b: result, c: state after taking it
    EMCY = 4  # a: node, b: code, c: raw bytes 0-3, d: raw bytes 4-7 (little-endian)
    NMT = 5  # a: node, b: heartbeat state byte
    GAIT_CYCLE = 6  # a: cycle index (1-based), b: max |z1| rad in it
    MOTION_DONE = 7  # a: motion kind, b: final |e| rad
