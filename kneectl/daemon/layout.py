"""The memory the native cycle shares with the Python side of the daemon, and the cycle's
own named state.

Every array here is a numpy structured array: named, typed fields (counts, codes and times
in ns are int64, measures float64, flags bool). The cycle (numba) reads and writes them by
name, and numba types each dtype apart, so a record handed where another is expected does
not compile. Each field is written once, in a table below; the dtypes, the status reply and
the telemetry file's columns are derived from the tables.

The cycle's state is six records (:class:`CycleRecords`), each written by its stages
(kneectl/daemon/stages.py): ``rx`` (the frames' values), ``measurement``, ``cycle`` (the
daemon's state machine, the fault latch, the counters), ``motion``, ``output`` (what RPDO1
carries) and ``timing`` (the schedule's figures). The status is a copy of all six under a
seqlock, so every field of them is in the status; the status reply shows those that have
a reply key. Adding a status field is one row in one of those tables (and the stage that
sets it).

The arrays shared with Python threads each have one writer:

* ``params``: Python, before the loop starts; constant while it runs.
* ``mailbox``: Python writes the command fields, then ``seq``; the cycle takes the command
  and answers with ``result``, then ``ack_seq``.
* ``status``: the cycle, every cycle, under a seqlock (``seq`` odd while writing).
* the telemetry and event rings: the cycle writes a row, then advances ``written``; the
  reader advances ``consumed``. A full ring: the row is dropped and counted (``dropped``).

x86-64 keeps stores in program order and the cycle's stores before a seq or head update are
fenced from the compiler (:func:`compiler_barrier`); every cycle calls into libc (sleep,
send, receive), which the compiler cannot see through, so it cannot cache the mailbox
across cycles either. No lock is shared with the cycle.

The IntEnums (State, Command, Motion, Event) are constants to the cycle; numba compares
them with and stores them into integer fields, and casts none to a float: event payloads
that carry one (``a``, ``c``) are integer.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from enum import IntEnum
from typing import Any, NamedTuple, cast

import numpy as np

from kneectl.bus.cia402 import STATE_NAMES as DRIVE_STATE_NAMES
from kneectl.bus.nmt import state_name as nmt_state_name
from kneectl.jit import intrinsic, numba_types, typeof

I8 = np.int64
F8 = np.float64
B1 = np.bool_

# A record of one of the dtypes below, as a stage sees it: fields by attribute (the type
# the annotations of jitted code use; Python code indexes np.void records by field name).
Record = np.record


# --- daemon states, commands, motions, events ----------------------------------------------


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


def state_mask(states: Iterable[int]) -> int:
    """Bit s set for each state s: what the cycle tests with ``(mask >> state) & 1``."""
    return sum(1 << s for s in set(states))


TORQUE_STATE_MASK = state_mask(TORQUE_STATES)
# the states that ask the drive for torque (ENABLING too: the drive may be enabled before the
# daemon sees it); after them, the torque is off only once the drive says so (Event.TORQUE_OFF)
TORQUE_ASKED_MASK = state_mask((State.ENABLING, *TORQUE_STATES))


class Command(IntEnum):
    NONE = 0
    ENABLE = 1
    DISABLE = 2
    GAIT = 3  # arg0 cycle_s, arg1 cycles
    JOG = 4  # arg0 target rad, arg1 speed rad/s
    STOP = 5
    RESET = 6
    SHUTDOWN = 7  # the daemon's own (SIGTERM): safe stop, then leave the loop
    RESTORE_FAULT = 8  # the daemon's own, at start-up: arg0 fault code, arg1 value (persist.py)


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
    Command.RESTORE_FAULT: (State.READY,),
}
DAEMON_COMMANDS = (Command.SHUTDOWN, Command.RESTORE_FAULT)  # not on the control socket
COMMAND_NAMES: dict[int, str] = {c: c.name.lower() for c in ALLOWED_IN}
SOCKET_COMMANDS = {c.name.lower(): c for c in ALLOWED_IN if c not in DAEMON_COMMANDS}
ALLOWED_MASKS = np.array([state_mask(ALLOWED_IN.get(c, ())) for c in Command], np.int64)

RESULT_ACCEPTED = 1
RESULT_REFUSED_STATE = 2  # not allowed in the state the cycle was in when it took it
RESULT_REFUSED_TARGET = 3  # a jog or gait whose arguments the cycle's own limits refuse


class Motion(IntEnum):
    """What a RUNNING (or STOPPING) state is doing."""

    NONE = 0
    JOG = 1
    APPROACH = 2  # jogging to the gait's entry angle
    GAIT = 3


MOTION_NAMES: dict[int, str | None] = {
    m: (m.name.lower() if m != Motion.NONE else None) for m in Motion
}


class Event(IntEnum):
    """The kinds of event rows, and what their payload (a, b, c, d) holds."""

    STATE = 1  # a: old state, b: new state
    FAULT = 2  # a: fault code, b: value, c: error code, d: limit (NaN: none)
    COMMAND = 3  # a: command, b: result, c: state after taking it
    EMCY = 4  # a: node, b: code, c: raw bytes 0-3, d: raw bytes 4-7 (little-endian)
    NMT = 5  # a: node, b: heartbeat state byte
    GAIT_CYCLE = 6  # a: cycle index (1-based), b: max |z1| rad in it
    MOTION_DONE = 7  # a: motion kind, b: final |e| rad
    # the torque of an enable is off: the drive's statusword says torque-free and no state
    # asks for torque (stages.note_torque_off); a: the cycle's enable count it ends (the
    # torque marker of that enable may go), b: the drive's CiA 402 state
    TORQUE_OFF = 8


# which PDOs of this cycle's window are in (rx.got, rx.seen, measurement.got)
GOT_TPDO1 = 1
GOT_TPDO2 = 2
GOT_SENSOR = 4
GOT_ALL = GOT_TPDO1 | GOT_TPDO2 | GOT_SENSOR
GOT_DRIVE = GOT_TPDO1 | GOT_TPDO2
# the controller's inputs: the angle sensor's angle and the drive's velocity (TPDO2)
GOT_CONTROL_INPUTS = GOT_SENSOR | GOT_TPDO2


# --- the field tables ------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Field:
    """One field of a record; ``reply``: its key in the status reply ("" = not shown), with
    ``show`` turning the raw value into the reply's (default: the plain int/float/bool)."""

    name: str
    kind: type
    reply: str = ""
    show: Callable[[Any], object] | None = None


def record(fields: Iterable[Field]) -> np.dtype[np.void]:
    return np.dtype([(f.name, f.kind) for f in fields], align=True)


def _deg(digits: int) -> Callable[[Any], object]:
    return lambda v: round(math.degrees(float(v)), digits)


def _rounded(digits: int) -> Callable[[Any], object]:
    return lambda v: round(float(v), digits)


def _us(digits: int) -> Callable[[Any], object]:
    return lambda ns: round(int(ns) * 1e-3, digits)


def _drive_state(v: Any) -> str | None:
    return DRIVE_STATE_NAMES[int(v)] if 0 <= int(v) < len(DRIVE_STATE_NAMES) else None


def _tracking(v: Any) -> float | None:
    return round(math.degrees(float(v)), 4) if v >= 0 else None


PARAMS_FIELDS = (
    Field("period_ns", I8),
    Field("rx_window_ns", I8),  # after SYNC, how long the cycle waits for this cycle's TPDOs
    Field("wire", I8),
    Field("fd", I8),
    Field("addr_len", I8),
    Field("drive_id", I8),
    Field("sensor_id", I8),
    Field("master_id", I8),
    Field("master_heartbeat_ns", I8),
    Field("drive_heartbeat_ns", I8),  # producer time configured on the drive
    Field("sensor_heartbeat_ns", I8),
    Field("heartbeat_lost_periods", I8),
    Field("pdo_missing_cycles", I8),
    Field("angle_min_rad", F8),
    Field("angle_max_rad", F8),
    Field("velocity_max_rad_s", F8),
    Field("nm_per_permille", F8),  # joint torque of one per mille of 0x6076
    Field("max_permille", I8),
    Field("encoder_rad_per_count", F8),  # motor increments -> joint rad
    Field("velocity_rad_s_per_unit", F8),  # 0x606C unit (motor rpm) -> joint rad/s
    Field("sensor_counts_per_turn", I8),  # 0x6001
    Field("sensor_offset_rad", F8),  # mounting offset: reading = joint angle + offset
    Field("disagreement_rad", F8),
    Field("disagreement_cycles", I8),  # readings over disagreement_rad in a row that fault
    # N of M: more than *_in_window_max of the last window_cycles cycles fault (stages.measure)
    Field("window_cycles", I8),  # M ≤ 62: one int64 of history per rule
    Field("pdo_missing_in_window_max", I8),
    Field("disagreement_in_window_max", I8),
    Field("held_cycles_max", I8),  # torque cycles held in a row allowed
    Field("held_in_window_max", I8),
    Field("following_band_nm", F8),  # |0x6077 - the torque sent two periods before| allowed
    Field("following_cycles", I8),  # that many in a row outside the band fault
    Field("reversal_nm", F8),  # a torque reversal: from above this to below minus it
    Field("reversals_in_window_max", I8),  # more than these in window_cycles fault
    Field("tracking_error_rad", F8),
    Field("overruns_in_row", I8),
    Field("state_timeout_cycles", I8),  # the drive must follow a 402 command within these
    Field("stop_duration_s", F8),
    Field("standstill_rad_s", F8),  # a quick stop's torque goes off below this joint speed
    Field("torque_free_cycles", I8),  # after the fault's torque off, the drive must be free
    Field("soft_min_rad", F8),
    Field("soft_max_rad", F8),
    Field("approach_speed_rad_s", F8),  # the jog to a gait's entry angle
    Field("gait_entry_phase_rad", F8),  # a phase of the gait where ẋ1d = 0 (docs/daemon.md)
    Field("gait_entry_rad", F8),  # x1d at that phase
)

MAILBOX_FIELDS = (
    Field("seq", I8),  # Python increments it after writing the command fields
    Field("cmd", I8),
    Field("arg0", F8),
    Field("arg1", F8),
    Field("ack_seq", I8),  # the cycle copies seq here when it has taken the command
    Field("result", I8),  # RESULT_* of the last command taken
    Field("stop_loop", I8),  # 1: leave the loop at once (after a quick stop, see loop.py)
)

RX_FIELDS = (  # written by stages.take_frame only
    Field("statusword", I8),
    Field("position", I8),  # 0x6064, increments
    Field("torque_permille", I8),  # 0x6077
    Field("velocity", I8),  # 0x606C
    Field("sensor_counts", I8),  # 0x6004
    Field("got", I8),  # GOT_* received in this cycle's window
    Field("seen", I8),  # GOT_* ever received
    Field("drive_heartbeat_ns", I8),  # when the last came
    Field("sensor_heartbeat_ns", I8),
    Field("drive_nmt", I8, "drive_nmt", nmt_state_name),  # last heartbeat's state (-1: none)
    Field("sensor_nmt", I8, "sensor_nmt", nmt_state_name),
    Field("drive_emcy", I8),  # pending error code (-1: none)
    Field("sensor_emcy", I8),
    Field("malformed", I8, "malformed_frames"),
    Field("late", I8),  # PDOs of the last cycle, after its window
    Field("emcy_count", I8, "emcy_count"),
    Field("last_emcy", I8),
    Field("bus_errors", I8),  # error frames
)

MEASUREMENT_FIELDS = (  # written by stages.measure (and the reset command)
    Field("got", I8),  # this cycle's rx.got
    Field("seen", I8),  # rx.seen
    Field("angle_rad", F8, "angle_deg", _deg(4)),  # the angle sensor's, held when missing
    Field("velocity_rad_s", F8, "velocity_dps", _deg(3)),  # the drive's, through the gear
    Field("encoder_angle_rad", F8, "encoder_angle_deg", _deg(4)),
    Field("torque_actual_nm", F8, "torque_actual_nm", _rounded(3)),
    Field("statusword", I8, "statusword", lambda v: f"0x{int(v):04X}"),
    Field("drive_state", I8, "drive_state", _drive_state),  # cia402 state
    Field("disagreement_rad", F8),  # |encoder - sensor| of this SYNC's readings
    Field("disagreement_run", I8),  # cycles in a row over the limit
    Field("confirmed_disagreement_rad", F8),  # after disagreement_cycles in a row, else 0
    Field("missing_drive", I8),  # cycles in a row without the drive's TPDOs
    Field("missing_sensor", I8),
    # the N-of-M windows: bit i of *_history is the cycle i cycles ago; *_in_window its count
    Field("drive_missing_history", I8),
    Field("drive_missing_in_window", I8),
    Field("sensor_missing_history", I8),
    Field("sensor_missing_in_window", I8),
    Field("disagreement_history", I8),  # a pair of this SYNC over the limit
    Field("disagreement_in_window", I8),
    # a torque cycle without this SYNC's angle and velocity, or whose pair disagrees: the
    # torque is held (stages.control); counted in torque states only
    Field("stale", B1),
    Field("held_run", I8),
    Field("held_history", I8),
    Field("held_in_window", I8),
    # torque following: 0x6077 of this SYNC against the torque sent two periods before
    Field("following_error_nm", F8),
    Field("following_run", I8),  # cycles in a row outside the band
    Field("encoder_referenced", B1),  # the encoder's offset is set from the sensor
    Field("encoder_offset_rad", F8),
    Field("seen_operational", I8),  # bit 0 drive, bit 1 sensor: heartbeat said OPERATIONAL
)

CYCLE_FIELDS = (  # the daemon's state machine (stages.take_command, drive_state_machine, ...)
    Field("state", I8, "state", lambda v: STATE_NAMES[int(v)]),
    Field("state_cycles", I8),  # cycles in the present state
    Field("fault_code", I8),  # the latched fault (status reply: "fault")
    Field("fault_value", F8),
    Field("fault_limit", F8),  # NaN: a fault without a numeric limit
    Field("fault_error_code", I8),  # the drive/sensor error code (EMCY, 0x603F) behind it
    Field("fault_time_s", F8),
    Field("fault_phase", I8),  # 0: quick stop, 1: torque off
    Field("reset_step", I8),  # the fault reset's rising edge: 0, 1, then 2
    Field("last_seq", I8),  # the mailbox's last seq taken
    Field("cycles", I8, "loop_cycles"),
    Field("overruns", I8, "loop_overruns"),
    Field("overrun_streak", I8),
    Field("missed_cycles", I8, "loop_missed_cycles"),
    Field("send_errors", I8),
    Field("saturated_cycles", I8, "saturated_cycles"),
    Field("held_cycles", I8, "held_cycles"),  # torque cycles without this SYNC's readings
    Field("shutdown_requested", B1),  # SIGTERM: after the motion's smooth stop, shut down
    Field("fault_phase_cycles", I8),  # state_cycles when the fault's phase began
    # a drive not torque-free after the fault's torque off (phase 2): the master heartbeat
    # is withheld, so that its own consumer (0x1016) stops it; cleared by reset
    Field("master_silent", B1),
    Field("nmt_command", I8),  # an NMT command for the drive, sent this cycle (0: none)
    Field("enables", I8),  # ENABLE commands taken
    Field("torque_asked", B1),  # since the last one, the drive not yet seen torque-free
)

MOTION_FIELDS = (  # stages.take_command and run_motion
    Field("kind", I8, "motion", lambda v: MOTION_NAMES.get(int(v))),
    Field("end_s", F8),
    Field("target_rad", F8, "target_deg", _deg(4)),  # where the present motion ends
    Field("gait_cycle_s", F8),
    Field("gait_start_s", F8),
    Field("gait_cycles", I8, "gait_cycles_total"),
    Field("gait_cycles_done", I8, "gait_cycles_done"),
    Field("tracking_now_rad", F8),  # max |z1| so far in the gait cycle under way
    # max |z1| over the last completed gait cycle (-1: none yet)
    Field("tracking_last_rad", F8, "tracking_max_abs_error_deg", _tracking),
)

OUTPUT_FIELDS = (  # stages.drive_state_machine, control, torque_output
    Field("controlword", I8),
    Field("torque_on", B1),
    Field("u_nm", F8),  # the torque asked: the controller's, held, or 0
    Field("z1_rad", F8),
    Field("permille", I8),  # what RPDO1 carries
    Field("torque_nm", F8, "torque_nm", _rounded(3)),  # = permille · nm_per_permille
    Field("desired_rad", F8, "desired_deg", _deg(4)),  # x1d with torque on, else the angle
    # 0, or the first of u, z1, z2, f̂, ‖Ŵ‖ (1-5: stages.NON_FINITE_NAMES) not finite this
    # cycle: the torque sent is then 0 and the fault non_finite is latched
    Field("non_finite", I8),
    Field("permille_before", I8),  # what RPDO1 carried the cycle before (stages.torque_output)
    # the oscillation watch: the sign of the last torque beyond ±reversal_nm, and the
    # reversals (a sign change between two such torques) in the window
    Field("large_sign", I8),
    Field("reversal_history", I8),
    Field("reversals_in_window", I8),
)

TIMING_FIELDS = (  # the schedule (loop.run_loop)
    Field("cycle", I8),  # k: deadline k = start + k · period
    Field("time_s", F8, "loop_time_s", _rounded(6)),
    Field("wake_latency_ns", I8, "last_wake_latency_us", _us(1)),
    Field("sync_late_ns", I8),
    Field("rx_ns", I8),  # SYNC sent -> this cycle's TPDOs all in (or the window over)
    Field("work_ns", I8, "last_work_us", _us(1)),  # SYNC sent -> RPDO sent
    Field("last_cycle_ok_ns", I8),  # monotonic time of the last cycle that met its deadline
)

CHECK_ROW_FIELDS = (  # the fault check's scratch, one row per check (kneectl/daemon/safety.py)
    Field("tripped", B1),
    Field("value", F8),
    Field("limit", F8),
    Field("error_code", I8),
)

PARAMS = record(PARAMS_FIELDS)
MAILBOX = record(MAILBOX_FIELDS)
RX = record(RX_FIELDS)
MEASUREMENT = record(MEASUREMENT_FIELDS)
CYCLE = record(CYCLE_FIELDS)
MOTION = record(MOTION_FIELDS)
OUTPUT = record(OUTPUT_FIELDS)
TIMING = record(TIMING_FIELDS)
CHECK_ROW = record(CHECK_ROW_FIELDS)

# the status: a seq and a copy of the cycle's records, in the order the reply lists them
STATUS_PARTS: tuple[tuple[str, tuple[Field, ...], np.dtype[np.void]], ...] = (
    ("cycle", CYCLE_FIELDS, CYCLE),
    ("motion", MOTION_FIELDS, MOTION),
    ("measurement", MEASUREMENT_FIELDS, MEASUREMENT),
    ("output", OUTPUT_FIELDS, OUTPUT),
    ("timing", TIMING_FIELDS, TIMING),
    ("rx", RX_FIELDS, RX),
)
STATUS = np.dtype([("seq", I8)] + [(name, dt) for name, _f, dt in STATUS_PARTS], align=True)


def _plain(value: Any) -> object:
    return value.item() if isinstance(value, np.generic) else value


def status_reply(status: Any) -> dict[str, object]:
    """The status reply's fields that come from the status record (a snapshot's), by key."""
    return {
        f.reply: (f.show or _plain)(status[part][f.name])
        for part, fields, _dt in STATUS_PARTS
        for f in fields
        if f.reply
    }


# --- telemetry ring rows, event rows, ring heads ------------------------------------------------


@dataclass(frozen=True, slots=True)
class Column:
    name: str
    kind: type
    fmt: str = ""  # printf format in the CSV file (default: %d for integers, else %.6g)

    @property
    def format(self) -> str:
        return self.fmt or ("%d" if np.issubdtype(self.kind, np.integer) else "%.6g")


TELEMETRY_TABLE = (
    Column("t_s", F8, "%.9f"),
    Column("cycle", I8),
    Column("state", I8),
    Column("desired_deg", F8),
    Column("actual_deg", F8),
    Column("velocity_dps", F8),
    Column("z1_deg", F8),
    Column("z2_rad_s", F8),
    Column("u_nm", F8),
    Column("f_hat_nm", F8),
    Column("w_norm", F8),
    Column("statusword", I8),
    Column("torque_actual_nm", F8),
    Column("encoder_angle_deg", F8),
    Column("wake_latency_us", F8, "%.3f"),  # woke up this long after the deadline
    Column("sync_late_us", F8, "%.3f"),  # SYNC went out this long after the deadline
    Column("rx_us", F8, "%.3f"),  # SYNC sent -> this cycle's TPDOs all in (or window over)
    Column("work_us", F8, "%.3f"),  # SYNC sent -> RPDO sent
    Column("missing", I8),  # bit 0 drive TPDO1, bit 1 drive TPDO2, bit 2 sensor TPDO1 missing
)
TELEMETRY = np.dtype([(c.name, c.kind) for c in TELEMETRY_TABLE], align=True)
TELEMETRY_COLUMNS = tuple(c.name for c in TELEMETRY_TABLE)

EVENT = record(
    (
        Field("t_s", F8),
        Field("kind", I8),  # Event
        Field("a", I8),
        Field("b", F8),
        Field("c", I8),
        Field("d", F8),
    )
)
HEAD = record((Field("written", I8), Field("consumed", I8), Field("dropped", I8)))


# --- the groups of arrays the cycle takes (named, so that no two can be swapped) -----------------


class Ring(NamedTuple):
    rows: np.ndarray  # TELEMETRY or EVENT rows
    head: np.ndarray  # one HEAD


def events_ring(rows: int) -> Ring:
    return Ring(np.zeros(rows, EVENT), np.zeros(1, HEAD))


def telemetry_ring(rows: int) -> Ring:
    return Ring(np.zeros(rows, TELEMETRY), np.zeros(1, HEAD))


# numba's types of an event ring and of the check rows, for the explicit signatures of the
# two functions called with many mixes of argument types (stages.push_event, safety._put);
# only where numba is (kneectl/jit.py)
def events_type() -> Any:
    return typeof(events_ring(1))


def check_rows_type() -> Any:
    return typeof(np.zeros(1, CHECK_ROW))


class Shared(NamedTuple):
    """What the cycle shares with Python threads."""

    mailbox: np.ndarray  # one MAILBOX
    status: np.ndarray  # one STATUS
    telemetry: Ring
    events: Ring


class CycleRecords(NamedTuple):
    """The cycle's own state, one record each (a status copies all but ``checks``)."""

    rx: np.ndarray
    measurement: np.ndarray
    cycle: np.ndarray
    motion: np.ndarray
    output: np.ndarray
    timing: np.ndarray
    checks: np.ndarray  # CHECK_ROW per check: the fault check's scratch


class Io(NamedTuple):
    """The socket's buffers and the clock's scratch (the descriptor is in params)."""

    addr: np.ndarray  # uint8 sockaddr of the udp group
    pollfd: np.ndarray  # uint8 struct pollfd
    rxbuf: np.ndarray  # uint8, one datagram or can_frame
    txbuf: np.ndarray  # uint8
    txdata: np.ndarray  # uint8[8], a frame's data
    frame: np.ndarray  # int64, a decoded frame (kneectl/bus/frames.py F_*)
    ts: np.ndarray  # int64[2], a struct timespec


class Controller(NamedTuple):
    """The controller's arrays (kneectl/control/kernel.py) and the trajectories it follows."""

    p: np.ndarray
    traj: np.ndarray
    inputs: np.ndarray
    filter_state: np.ndarray  # the kernel's state vector (x2d of eq. 23)
    w: np.ndarray
    basis: np.ndarray
    out: np.ndarray
    gait_template: np.ndarray  # the gait's shape, for trajectory.write_gait


@intrinsic
def _compiler_barrier(typingctx: Any) -> Any:  # pragma: no cover - compiled into the cycle
    from llvmlite import ir  # type: ignore[import-untyped]

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        builder.asm(ir.FunctionType(ir.VoidType(), []), "", "~{memory}", [], side_effect=True)
        return context.get_dummy_value()

    return numba_types().void(), codegen


# No memory access moves across this point at compile time (an empty asm with a memory
# clobber; it costs no instruction). x86-64 does not reorder stores with stores, so the
# order of a seqlock's or a ring's stores holds. Called from jitted code only.
compiler_barrier = cast(Callable[[], None], _compiler_barrier)
