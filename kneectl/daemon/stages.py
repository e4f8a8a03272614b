"""The stages of the 1 kHz cycle: jitted functions of the cycle's named records.

kneectl/daemon/loop.py calls :func:`take_frame`, then :func:`run_stages` (2-8), then
:func:`count_cycle` and :func:`publish`, between its schedule and its I/O:

1. :func:`take_frame` for each frame received (PDO values, heartbeats, EMCY into ``rx``);
2. :func:`measure`: this SYNC's readings (angles, velocity, the drive's state, what is
   missing, the encoder against the sensor);
3. :func:`take_command`: the mailbox's command, checked against the commands table;
4. :func:`kneectl.daemon.safety.check_faults`, then :func:`latch_fault` on a fault;
5. :func:`drive_state_machine`: the controlword, from the table of daemon state × drive
   state, and the daemon's state transitions that follow the drive;
6. :func:`run_motion`: the ends of jogs, gaits and stops;
7. :func:`control`: one controller step (kneectl/control/kernel.py) when torque is on;
8. :func:`torque_output`: u → the per mille that RPDO1 carries (0, and FAULT, if anything
   it comes from is not finite);
9. :func:`count_cycle`, :func:`note_torque_off` and :func:`publish`: the state event, the
   end of an enable's torque, telemetry and status.

Records (kneectl/daemon/layout.py): ``p`` params, ``rx``, ``m`` measurement, ``c`` cycle,
``mo`` motion, ``o`` output, ``tm`` timing; ``ctl`` the controller's arrays. Each stage is
tested on plain arrays in tests/kneectl/daemon/test_stages.py. Nothing here allocates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from kneectl.bus import cia402, layout
from kneectl.bus.frames import (
    F_DATA,
    F_DLC,
    F_FLAGS,
    F_ID,
    FLAG_ERROR,
    FLAG_EXTENDED,
    FLAG_REMOTE,
    frame_u16,
    frame_u32,
    read_field,
)
from kneectl.bus.nmt import STATE_MASK, NmtCommand, NmtState
from kneectl.control.kernel import (
    I_ANGLE_RAD,
    I_TIME_S,
    I_VELOCITY_RAD_S,
    O_DDX1D,
    O_DX1D,
    O_F_HAT,
    O_SATURATED,
    O_U,
    O_W_NORM,
    O_X1D,
    O_Z1,
    O_Z2,
    control_step,
    reset_controller,
)
from kneectl.control.trajectory import (
    evaluate,
    minimum_jerk_time_s,
    write_gait,
    write_hold,
    write_quintic,
)
from kneectl.daemon.layout import (
    ALLOWED_MASKS,
    GOT_ALL,
    GOT_CONTROL_INPUTS,
    GOT_DRIVE,
    GOT_SENSOR,
    GOT_TPDO1,
    GOT_TPDO2,
    RESULT_ACCEPTED,
    RESULT_REFUSED_STATE,
    RESULT_REFUSED_TARGET,
    TORQUE_ASKED_MASK,
    TORQUE_STATE_MASK,
    Command,
    Controller,
    CycleRecords,
    Event,
    Motion,
    Record,
    Ring,
    Shared,
    State,
    compiler_barrier,
    events_type,
    state_mask,
)
from kneectl.daemon.safety import CHECK_FAULTS, check_faults
from kneectl.jit import njit

__all__ = [
    "control",
    "count_cycle",
    "drive_state_machine",
    "follow_torque",
    "latch_fault",
    "measure",
    "note_torque_off",
    "publish",
    "push_event",
    "run_motion",
    "run_stages",
    "take_command",
    "take_frame",
    "torque_output",
]

MIN_MOTION_S = 0.2  # the shortest jog or approach


# one signature (its callers pass ints and floats, enum members and plain ints): compiled
# once, not once per mix of argument types
@njit(
    signature=lambda t: t.void(
        events_type(), t.float64, t.int64, t.int64, t.float64, t.int64, t.float64
    ),
    cache=True,
    nogil=True,
)
def push_event(  # pragma: no cover - jitted
    events: Ring, t_s: float, kind: int, a: int, b: float, c: int, d: float
) -> None:
    """One event row (layout.Event says what a-d hold); a full ring counts a drop."""
    head = events.head[0]
    capacity = events.rows.shape[0]
    if head.written - head.consumed >= capacity:
        head.dropped += 1
        return
    row = events.rows[head.written % capacity]
    row.t_s = t_s
    row.kind = kind
    row.a = a
    row.b = b
    row.c = c
    row.d = d
    compiler_barrier()  # the row before the count that hands it over
    head.written += 1


# --- 1. frames ----------------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def take_frame(  # pragma: no cover - jitted
    p: Record,
    frame: np.ndarray,
    rx: Record,
    now_ns: int,
    in_window: bool,
    events: Ring,
    t_s: float,
) -> None:
    """Take one decoded frame into ``rx``: PDO values, heartbeats, EMCY (bus layout table)."""
    if frame[F_FLAGS] & FLAG_ERROR:
        rx.bus_errors += 1
        return
    if frame[F_FLAGS] & (FLAG_EXTENDED | FLAG_REMOTE):
        return
    cob = frame[F_ID]
    dlc = frame[F_DLC]
    drive_tpdo1 = layout.DRIVE_TPDO1_BASE + p.drive_id
    drive_tpdo2 = layout.DRIVE_TPDO2_BASE + p.drive_id
    if cob in (drive_tpdo1, drive_tpdo2, layout.SENSOR_TPDO1_BASE + p.sensor_id):
        if not in_window:
            rx.late += 1  # the last cycle's, too late to use
            return
        if cob == drive_tpdo1:
            if dlc != layout.DRIVE_TPDO1_DLC:
                rx.malformed += 1  # counts as missing
                return
            rx.statusword = read_field(frame, layout.STATUSWORD)
            rx.position = read_field(frame, layout.POSITION_ACTUAL)
            rx.torque_permille = read_field(frame, layout.TORQUE_ACTUAL)
            rx.got |= GOT_TPDO1
        elif cob == drive_tpdo2:
            if dlc != layout.DRIVE_TPDO2_DLC:
                rx.malformed += 1
                return
            rx.velocity = read_field(frame, layout.VELOCITY_ACTUAL)
            rx.got |= GOT_TPDO2
        else:
            if dlc != layout.SENSOR_TPDO1_DLC:
                rx.malformed += 1
                return
            rx.sensor_counts = read_field(frame, layout.SENSOR_POSITION)
            rx.got |= GOT_SENSOR
        rx.seen |= rx.got
    elif cob in (layout.HEARTBEAT_BASE + p.drive_id, layout.HEARTBEAT_BASE + p.sensor_id):
        if dlc != layout.HEARTBEAT_DLC:
            rx.malformed += 1
            return
        state = frame[F_DATA] & STATE_MASK
        node = cob - layout.HEARTBEAT_BASE
        if node == p.drive_id:
            if state != rx.drive_nmt:
                push_event(events, t_s, Event.NMT, node, state, 0, 0.0)
            rx.drive_nmt = state
            rx.drive_heartbeat_ns = now_ns
        else:
            if state != rx.sensor_nmt:
                push_event(events, t_s, Event.NMT, node, state, 0, 0.0)
            rx.sensor_nmt = state
            rx.sensor_heartbeat_ns = now_ns
    elif cob in (layout.EMCY_BASE + p.drive_id, layout.EMCY_BASE + p.sensor_id):
        if dlc != layout.EMCY_DLC:
            rx.malformed += 1
            return
        code = frame_u16(frame, 0)
        node = cob - layout.EMCY_BASE
        rx.emcy_count += 1
        rx.last_emcy = code
        push_event(events, t_s, Event.EMCY, node, code, frame_u32(frame, 0), frame_u32(frame, 4))
        if code != 0:  # 0x0000: error reset / no error
            if node == p.drive_id:
                rx.drive_emcy = code
            else:
                rx.sensor_emcy = code


@njit(cache=True, nogil=True)
def start_receiving(rx: Record, origin_ns: int) -> None:  # pragma: no cover - jitted
    """The receive state as the loop starts: heartbeat timers from now, nothing heard yet."""
    rx.drive_heartbeat_ns = origin_ns
    rx.sensor_heartbeat_ns = origin_ns
    rx.drive_nmt = -1
    rx.sensor_nmt = -1
    rx.drive_emcy = -1
    rx.sensor_emcy = -1
    rx.seen = 0


# --- 2. measurements ------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def sensor_angle_rad(p: Record, counts: int) -> float:  # pragma: no cover - jitted
    """CiA 406 position value -> joint angle, wrapped to (-π, π]."""
    angle = counts * (2.0 * math.pi / p.sensor_counts_per_turn) - p.sensor_offset_rad
    turns = math.floor((angle + math.pi) / (2.0 * math.pi))
    angle -= turns * 2.0 * math.pi  # now in [-π, π)
    if angle == -math.pi:
        angle = math.pi
    return float(angle)


@njit(cache=True, nogil=True)
def disagreement_rad(  # pragma: no cover - jitted
    encoder_referenced: bool, got: int, encoder_angle_rad: float, sensor_angle_rad: float
) -> float:
    """|motor encoder − angle sensor|, from two readings of the same SYNC only.

    A cycle without one of the two PDOs holds the last value of the other: compared with a
    fresh one, a moving leg looks like a disagreement of its velocity × the gap (measured in
    a soak: docs/reliability.md). Missing PDOs are the PDO-missing check's to judge; a
    sensor stuck while it still sends is caught here."""
    both = GOT_TPDO1 | GOT_SENSOR
    if not encoder_referenced or (got & both) != both:
        return 0.0
    return abs(encoder_angle_rad - sensor_angle_rad)


@njit(cache=True, nogil=True)
def slide(  # pragma: no cover - jitted
    history: int, count: int, bit: bool, cycles: int
) -> tuple[int, int]:
    """One cycle of an N-of-M window: the history (bit i: i cycles ago) with this cycle's
    bit in and the one ``cycles`` ago out, and the count of bits set in it."""
    new = 1 if bit else 0
    gone = (history >> (cycles - 1)) & 1
    history = ((history << 1) | new) & ((1 << cycles) - 1)
    return history, count + new - gone


@njit(cache=True, nogil=True)
def measure(p: Record, rx: Record, m: Record, state: int) -> None:  # pragma: no cover
    """This SYNC's readings into ``m``; a value not received this cycle is held.

    Each rule that a streak alone would let through counts in an N-of-M window too (BRIEF
    §4): missing PDOs, disagreeing pairs, held torque cycles. PDOs missing every other cycle
    never make a streak of two, but fill a window (docs/daemon.md)."""
    got = rx.got
    m.got = got
    m.seen = rx.seen
    cycles = p.window_cycles
    missing = False
    if got & GOT_SENSOR:
        m.angle_rad = sensor_angle_rad(p, rx.sensor_counts)
        m.missing_sensor = 0
    elif rx.seen & GOT_SENSOR or state != State.STARTING:
        m.missing_sensor += 1
        missing = True
    m.sensor_missing_history, m.sensor_missing_in_window = slide(
        m.sensor_missing_history, m.sensor_missing_in_window, missing, cycles
    )
    if got & GOT_TPDO2:
        m.velocity_rad_s = rx.velocity * p.velocity_rad_s_per_unit
    missing = False
    if (got & GOT_DRIVE) == GOT_DRIVE:
        m.missing_drive = 0
    elif rx.seen & GOT_DRIVE or state != State.STARTING:
        m.missing_drive += 1
        missing = True
    m.drive_missing_history, m.drive_missing_in_window = slide(
        m.drive_missing_history, m.drive_missing_in_window, missing, cycles
    )
    m.statusword = rx.statusword
    m.drive_state = cia402.decode_state(rx.statusword)
    encoder_angle = rx.position * p.encoder_rad_per_count + m.encoder_offset_rad
    if not m.encoder_referenced and (got & GOT_SENSOR) and (got & GOT_TPDO1):
        m.encoder_offset_rad = m.angle_rad - rx.position * p.encoder_rad_per_count
        encoder_angle = m.angle_rad
        m.encoder_referenced = True
    m.encoder_angle_rad = encoder_angle
    apart = disagreement_rad(m.encoder_referenced, got, encoder_angle, m.angle_rad)
    m.disagreement_rad = apart
    # one reading of the pair may be old (udp delivered a TPDO sent before a machine stall
    # into the next window: docs/reliability.md). It faults after disagreement_cycles in a
    # row, or more than disagreement_in_window_max in the window; a cycle before that holds
    # the torque (control). A cycle without the pair (a gap) neither ends the run nor counts
    over = apart > p.disagreement_rad
    pair = (got & (GOT_TPDO1 | GOT_SENSOR)) == (GOT_TPDO1 | GOT_SENSOR)
    if over:
        m.disagreement_run += 1
    elif pair:
        m.disagreement_run = 0
    m.disagreement_history, m.disagreement_in_window = slide(
        m.disagreement_history, m.disagreement_in_window, over, cycles
    )
    confirmed = (
        m.disagreement_run >= p.disagreement_cycles
        or m.disagreement_in_window > p.disagreement_in_window_max
    )
    m.confirmed_disagreement_rad = apart if confirmed and over else 0.0
    # the torque this cycle is held (control) when the controller's inputs are not all of
    # this SYNC or the pair disagrees; that many in a row, or in the window, fault
    stale = (got & GOT_CONTROL_INPUTS) != GOT_CONTROL_INPUTS or m.disagreement_run > 0
    m.stale = stale
    held = stale and (TORQUE_STATE_MASK >> state) & 1 != 0
    m.held_run = m.held_run + 1 if held else 0
    m.held_history, m.held_in_window = slide(m.held_history, m.held_in_window, held, cycles)
    m.torque_actual_nm = rx.torque_permille * p.nm_per_permille
    if rx.drive_nmt == NmtState.OPERATIONAL:
        m.seen_operational |= 1
    if rx.sensor_nmt == NmtState.OPERATIONAL:
        m.seen_operational |= 2


@njit(cache=True, nogil=True)
def follow_torque(p: Record, m: Record, o: Record, state: int) -> None:  # pragma: no cover
    """Does the drive do what it is told? This SYNC's 0x6077 against the torque RPDO1 carried
    two periods before (sent after SYNC k-2, applied at SYNC k-1, reported at SYNC k:
    firmware_sim/cycle.py's order, and the EPOS4's), in torque states, on a fresh TPDO1."""
    if (TORQUE_STATE_MASK >> state) & 1 == 0:
        m.following_run = 0
        m.following_error_nm = 0.0
        return
    if (m.got & GOT_TPDO1) == 0:
        return  # no verdict without this SYNC's reading; the run goes on
    off = abs(m.torque_actual_nm - o.permille_before * p.nm_per_permille)
    m.following_error_nm = off
    m.following_run = m.following_run + 1 if off > p.following_band_nm else 0


# --- 3. commands ----------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def command_allowed(cmd: int, state: int) -> bool:  # pragma: no cover - jitted
    """The commands table (layout.ALLOWED_IN), as the cycle reads it."""
    if cmd < 0 or cmd >= len(ALLOWED_MASKS):
        return False
    return bool((ALLOWED_MASKS[cmd] >> state) & 1)


@njit(cache=True, nogil=True)
def target_allowed(p: Record, cmd: int, arg0: float, arg1: float) -> bool:  # pragma: no cover
    """The cycle's own check of a motion's arguments, whatever the socket let through: a jog
    to inside the soft limits at a speed above 0 and at most the velocity limit; a gait of a
    positive, finite cycle time and at least one cycle (NaN fails every comparison)."""
    if cmd == Command.JOG:
        return bool(
            p.soft_min_rad <= arg0 <= p.soft_max_rad and 0.0 < arg1 <= p.velocity_max_rad_s
        )
    if cmd == Command.GAIT:
        return bool(0.0 < arg0 < np.inf and 1.0 <= arg1 < np.inf)
    return True


@njit(cache=True, nogil=True)
def _move_to(  # pragma: no cover - jitted
    mo: Record, ctl: Controller, t_s: float, target_rad: float, speed_rad_s: float
) -> None:
    """A minimum-jerk move from where the desired angle is now, to rest at the target."""
    start = ctl.out[O_X1D]
    duration = minimum_jerk_time_s(target_rad - start, speed_rad_s, MIN_MOTION_S)
    write_quintic(ctl.traj, t_s, duration, start, target_rad, 0.0, 0.0)
    mo.target_rad = target_rad
    mo.end_s = t_s + duration


@njit(cache=True, nogil=True)
def _smooth_stop(  # pragma: no cover - jitted
    p: Record, c: Record, mo: Record, ctl: Controller, t_s: float
) -> None:
    """The ``stop`` run-out: from the desired angle and speed now to rest within
    stop_duration_s, at an angle inside the soft limits."""
    c.state = State.STOPPING
    mo.kind = Motion.NONE
    x0 = ctl.out[O_X1D]
    v0 = ctl.out[O_DX1D]
    duration = p.stop_duration_s
    target = min(max(x0 + 0.5 * v0 * duration, p.soft_min_rad), p.soft_max_rad)
    write_quintic(ctl.traj, t_s, duration, x0, target, v0, ctl.out[O_DDX1D])
    mo.target_rad = target
    mo.end_s = t_s + duration


@njit(cache=True, nogil=True)
def take_command(  # pragma: no cover - jitted
    p: Record,
    mb: Record,
    c: Record,
    m: Record,
    rx: Record,
    mo: Record,
    ctl: Controller,
    now_ns: int,
    t_s: float,
    events: Ring,
) -> None:
    """A new command in the mailbox: if the commands table allows it in this state, do what
    it says (layout.Command says what its arguments are); answer either way."""
    seq = mb.seq
    if seq == c.last_seq:
        return
    c.last_seq = seq
    cmd = mb.cmd
    arg0 = mb.arg0
    arg1 = mb.arg1
    result = RESULT_REFUSED_STATE
    if command_allowed(cmd, c.state) and not target_allowed(p, cmd, arg0, arg1):
        result = RESULT_REFUSED_TARGET
    elif command_allowed(cmd, c.state):
        result = RESULT_ACCEPTED
        if cmd == Command.ENABLE:
            c.state = State.ENABLING
            c.state_cycles = 0
            c.enables += 1
            c.torque_asked = True  # until the drive says torque-free (note_torque_off)
        elif cmd == Command.DISABLE:
            c.state = State.DISABLING
            c.state_cycles = 0
            mo.kind = Motion.NONE
        elif cmd == Command.JOG:
            _move_to(mo, ctl, t_s, arg0, arg1)
            c.state = State.RUNNING
            mo.kind = Motion.JOG
        elif cmd == Command.GAIT:
            mo.gait_cycle_s = arg0
            mo.gait_cycles = int(arg1)
            mo.gait_cycles_done = 0
            _move_to(mo, ctl, t_s, p.gait_entry_rad, p.approach_speed_rad_s)
            c.state = State.RUNNING
            mo.kind = Motion.APPROACH
        elif cmd == Command.STOP:
            _smooth_stop(p, c, mo, ctl, t_s)
        elif cmd == Command.RESET:
            if c.master_silent:  # the drive was cut off: heartbeat again, back to OPERATIONAL
                c.master_silent = False
                c.nmt_command = NmtCommand.START
                m.seen_operational &= ~1  # its NMT check waits for OPERATIONAL again
            c.state = State.RESETTING
            c.state_cycles = 0
            c.reset_step = 0
            c.fault_code = 0
            c.fault_value = 0.0
            c.fault_limit = 0.0
            c.fault_error_code = 0
            c.overrun_streak = 0
            c.send_errors = 0  # at the limit it stops clearing itself (loop.py): a reset does
            rx.drive_emcy = -1
            rx.sensor_emcy = -1
            rx.drive_heartbeat_ns = now_ns
            rx.sensor_heartbeat_ns = now_ns
            m.missing_drive = 0
            m.missing_sensor = 0
            m.drive_missing_history = m.drive_missing_in_window = 0
            m.sensor_missing_history = m.sensor_missing_in_window = 0
            m.disagreement_history = m.disagreement_in_window = 0
            m.disagreement_run = 0
            m.held_history = m.held_in_window = m.held_run = 0
            m.encoder_referenced = False
        elif cmd == Command.SHUTDOWN:
            # a motion under way comes to its smooth stop first (run_motion then shuts down)
            c.shutdown_requested = True
            if c.state == State.RUNNING:
                _smooth_stop(p, c, mo, ctl, t_s)
            elif c.state != State.STOPPING:
                c.state = State.SHUTTING_DOWN
                c.state_cycles = 0
                mo.kind = Motion.NONE
        elif cmd == Command.RESTORE_FAULT:  # latched before a restart (kneectl/daemon/persist.py)
            c.state = State.FAULT
            c.state_cycles = 0
            c.fault_phase = 0
            mo.kind = Motion.NONE
            c.fault_code = int(arg0)
            c.fault_value = arg1
            c.fault_limit = np.nan
            c.fault_error_code = 0
            c.fault_time_s = t_s
            push_event(events, t_s, Event.FAULT, c.fault_code, arg1, 0, np.nan)
    mb.result = result
    compiler_barrier()  # the result before the acknowledgement the caller waits for
    mb.ack_seq = seq
    push_event(events, t_s, Event.COMMAND, cmd, result, c.state, 0.0)


# --- 4. a fault -------------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def latch_fault(  # pragma: no cover - jitted
    c: Record, mo: Record, rx: Record, row: Record, check: int, t_s: float, events: Ring
) -> None:
    """Latch the fault of check ``check`` (its ``row`` of the check scratch): FAULT."""
    fault = CHECK_FAULTS[check]
    push_event(events, t_s, Event.FAULT, fault, row.value, row.error_code, row.limit)
    c.state = State.FAULT
    c.state_cycles = 0
    c.fault_phase = 0
    mo.kind = Motion.NONE
    c.fault_code = fault
    c.fault_value = row.value
    c.fault_limit = row.limit
    c.fault_error_code = row.error_code
    c.fault_time_s = t_s
    rx.drive_emcy = -1
    rx.sensor_emcy = -1


# --- 5. the controlword -----------------------------------------------------------------------


@dataclass(frozen=True)
class Walk:
    """In one daemon state: the controlword to send, by the drive's CiA 402 state (default
    for those not named), and the drive states that move the daemon to another state."""

    controlword: int
    by_drive_state: dict[int, int] = field(default_factory=dict)
    next_state: dict[int, State] = field(default_factory=dict)


DRIVE_STATES = range(len(cia402.STATE_NAMES))
# BRIEF §3's controlwords. Sequenced steps a table cannot say are in drive_state_machine:
# STARTING waits for the drive's first TPDO and both nodes OPERATIONAL; FAULT quick-stops,
# then takes the voltage away; RESETTING makes the fault reset's rising edge; SHUTTING_DOWN
# gives up waiting after the state timeout.
WALKS: dict[State, Walk] = {
    State.STARTING: Walk(
        cia402.CW_SWITCH_ON,
        {
            cia402.NOT_READY: cia402.CW_SHUTDOWN,
            cia402.SWITCH_ON_DISABLED: cia402.CW_SHUTDOWN,
            cia402.FAULT: cia402.CW_DISABLE_VOLTAGE,
        },
        {cia402.SWITCHED_ON: State.READY},
    ),
    State.READY: Walk(cia402.CW_SWITCH_ON),
    State.ENABLING: Walk(cia402.CW_ENABLE_OPERATION, {}, {cia402.OPERATION_ENABLED: State.ENABLED}),
    State.ENABLED: Walk(cia402.CW_ENABLE_OPERATION),
    State.RUNNING: Walk(cia402.CW_ENABLE_OPERATION),
    State.STOPPING: Walk(cia402.CW_ENABLE_OPERATION),
    State.DISABLING: Walk(cia402.CW_SWITCH_ON, {}, {cia402.SWITCHED_ON: State.READY}),
    State.FAULT: Walk(cia402.CW_QUICK_STOP),  # then CW_DISABLE_VOLTAGE (fault_phase 1)
    State.RESETTING: Walk(
        cia402.CW_DISABLE_VOLTAGE,
        {
            cia402.FAULT: cia402.CW_FAULT_RESET,  # every other pair of cycles: the edge again
            cia402.NOT_READY: cia402.CW_SHUTDOWN,
            cia402.SWITCH_ON_DISABLED: cia402.CW_SHUTDOWN,
            cia402.READY_TO_SWITCH_ON: cia402.CW_SWITCH_ON,
            cia402.SWITCHED_ON: cia402.CW_SWITCH_ON,
        },
        {cia402.SWITCHED_ON: State.READY},
    ),
    State.SHUTTING_DOWN: Walk(  # a quick stop first; stopped once the drive is torque-free
        cia402.CW_SHUTDOWN,
        {
            cia402.OPERATION_ENABLED: cia402.CW_QUICK_STOP,
            cia402.QUICK_STOP_ACTIVE: cia402.CW_QUICK_STOP,  # until standstill (the machine)
        },
        {
            ds: State.STOPPED
            for ds in DRIVE_STATES
            if ds not in (cia402.OPERATION_ENABLED, cia402.QUICK_STOP_ACTIVE)
        },
    ),
    State.STOPPED: Walk(cia402.CW_SWITCH_ON),
}
# a quick stop is done (the drive is torque-free or stopped) in these drive states
QUICK_STOP_DONE = state_mask(
    (cia402.QUICK_STOP_ACTIVE, cia402.SWITCH_ON_DISABLED, cia402.FAULT, cia402.NOT_READY)
)
QUICK_STOP_MAX_CYCLES = 3  # then torque off whatever the drive says
# the drive states without torque (the power stage off)
TORQUE_FREE = state_mask(
    (
        cia402.NOT_READY,
        cia402.SWITCH_ON_DISABLED,
        cia402.READY_TO_SWITCH_ON,
        cia402.SWITCHED_ON,
        cia402.FAULT,
    )
)


def _tables() -> tuple[np.ndarray, np.ndarray]:
    controlwords = np.zeros((len(State), len(DRIVE_STATES)), np.int64)
    next_states = np.full((len(State), len(DRIVE_STATES)), -1, np.int64)
    for state, walk in WALKS.items():
        for ds in DRIVE_STATES:
            controlwords[state, ds] = walk.by_drive_state.get(ds, walk.controlword)
            next_states[state, ds] = walk.next_state.get(ds, -1)
    return controlwords, next_states


CONTROLWORDS, NEXT_STATES = _tables()


@njit(cache=True, nogil=True)
def hold_here(angle_rad: float, mo: Record, ctl: Controller) -> None:  # pragma: no cover
    """Torque just came on: the controller starts afresh, holding the present angle."""
    reset_controller(ctl.filter_state, ctl.w)
    write_hold(ctl.traj, angle_rad)
    ctl.out[O_X1D] = angle_rad
    ctl.out[O_DX1D] = 0.0
    ctl.out[O_DDX1D] = 0.0
    mo.target_rad = angle_rad


@njit(cache=True, nogil=True)
def _stopped(p: Record, m: Record, c: Record, ds: int) -> bool:  # pragma: no cover - jitted
    """May the torque go off now? The drive torque-free already; braking in QUICK STOP
    ACTIVE until the joint is at rest (below standstill_rad_s) or state_timeout_s has
    passed; a drive that does not even start the quick stop: after QUICK_STOP_MAX_CYCLES."""
    if ds == cia402.QUICK_STOP_ACTIVE:
        resting: bool = abs(m.velocity_rad_s) < p.standstill_rad_s
        return resting or bool(c.state_cycles >= p.state_timeout_cycles)
    return bool((QUICK_STOP_DONE >> ds) & 1) or c.state_cycles >= QUICK_STOP_MAX_CYCLES


@njit(cache=True, nogil=True)
def drive_state_machine(  # pragma: no cover - jitted
    p: Record, m: Record, c: Record, mo: Record, o: Record, ctl: Controller
) -> None:
    """The controlword for this cycle (``o``) and the transitions the drive's state makes."""
    state = c.state
    ds = m.drive_state
    controlword = CONTROLWORDS[state, ds]
    next_state = NEXT_STATES[state, ds]
    if state == State.STARTING:
        if (m.seen & GOT_TPDO1) == 0:
            controlword = cia402.CW_DISABLE_VOLTAGE  # nothing heard of the drive yet
            next_state = -1
        elif next_state == State.READY and (m.seen_operational & 3) != 3:
            next_state = -1  # both nodes OPERATIONAL first
    elif state == State.FAULT:
        if c.fault_phase == 0 and _stopped(p, m, c, ds):
            c.fault_phase = 1
            c.fault_phase_cycles = c.state_cycles
        if c.fault_phase >= 1:
            controlword = cia402.CW_DISABLE_VOLTAGE
            if c.shutdown_requested:  # SIGTERM during the fault's stop: on out, torque off
                next_state = State.SHUTTING_DOWN
        # evidence, not silence: this SYNC's statusword says it still has torque (a drive
        # that sends nothing, e.g. one sent to PRE-OPERATIONAL, is the PDO checks' case)
        has_torque = (m.got & GOT_TPDO1) != 0 and (TORQUE_FREE >> ds) & 1 == 0
        late = c.state_cycles - c.fault_phase_cycles >= p.torque_free_cycles
        if c.fault_phase == 1 and has_torque and late:
            # it does not obey: no more master heartbeat (its consumer stops it), NMT stop
            c.fault_phase = 2
            c.master_silent = True
            c.nmt_command = NmtCommand.STOP
    elif state == State.SHUTTING_DOWN and ds == cia402.QUICK_STOP_ACTIVE:
        if _stopped(p, m, c, ds):
            controlword = cia402.CW_DISABLE_VOLTAGE  # at rest (or the time is up): torque off
    elif state == State.RESETTING:
        if c.reset_step < 2:  # bit 7 low, then high: the rising edge
            controlword = cia402.CW_FAULT_RESET if c.reset_step else cia402.CW_DISABLE_VOLTAGE
            c.reset_step += 1
            next_state = -1
        elif ds == cia402.FAULT and c.state_cycles % 4 >= 2:
            controlword = cia402.CW_DISABLE_VOLTAGE
    elif state == State.SHUTTING_DOWN:
        if c.state_cycles > p.state_timeout_cycles:
            next_state = State.STOPPED
    elif state == State.ENABLING and next_state == State.ENABLED:
        hold_here(m.angle_rad, mo, ctl)
        # the torque watchers start afresh with the torque
        o.large_sign = o.reversal_history = o.reversals_in_window = 0
        m.following_run = 0
    o.controlword = controlword
    o.torque_on = bool((TORQUE_STATE_MASK >> state) & 1)
    if next_state >= 0:
        c.state = next_state


# --- 6. motions ------------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def _motion_done(  # pragma: no cover - jitted
    c: Record, mo: Record, ctl: Controller, t_s: float, events: Ring
) -> None:
    done = mo.kind
    write_hold(ctl.traj, mo.target_rad)
    mo.kind = Motion.NONE
    c.state = State.ENABLED
    push_event(events, t_s, Event.MOTION_DONE, done, abs(ctl.out[O_Z1]), 0, 0.0)


@njit(cache=True, nogil=True)
def run_motion(  # pragma: no cover - jitted
    p: Record, c: Record, mo: Record, ctl: Controller, t_s: float, events: Ring
) -> None:
    """The approach's end starts the gait; gait cycles are counted; motions end in a hold."""
    if c.state == State.RUNNING and mo.kind == Motion.APPROACH and t_s >= mo.end_s:
        mo.kind = Motion.GAIT
        mo.gait_start_s = t_s
        phase_t = p.gait_entry_phase_rad / (2.0 * math.pi) * mo.gait_cycle_s
        write_gait(ctl.traj, ctl.gait_template, t_s - phase_t, mo.gait_cycle_s)
        mo.end_s = t_s + mo.gait_cycles * mo.gait_cycle_s
        mo.tracking_now_rad = 0.0
    if c.state == State.RUNNING and mo.kind == Motion.GAIT:
        done = int((t_s - mo.gait_start_s) / mo.gait_cycle_s)
        if t_s >= mo.end_s:
            done = mo.gait_cycles  # the last cycle ends with the motion, rounding or not
        if done > mo.gait_cycles_done:
            mo.gait_cycles_done = done
            mo.tracking_last_rad = mo.tracking_now_rad
            push_event(events, t_s, Event.GAIT_CYCLE, done, mo.tracking_now_rad, 0, 0.0)
            mo.tracking_now_rad = 0.0
        if t_s >= mo.end_s:
            mo.target_rad = p.gait_entry_rad
            _motion_done(c, mo, ctl, t_s, events)
    if c.state == State.RUNNING and mo.kind == Motion.JOG and t_s >= mo.end_s:
        _motion_done(c, mo, ctl, t_s, events)
    if c.state == State.STOPPING and t_s >= mo.end_s:
        write_hold(ctl.traj, mo.target_rad)
        c.state = State.SHUTTING_DOWN if c.shutdown_requested else State.ENABLED


# --- 7. control, 8. the torque sent ---------------------------------------------------------


@njit(cache=True, nogil=True)
def control(  # pragma: no cover - jitted
    m: Record, c: Record, mo: Record, o: Record, ctl: Controller, t_s: float
) -> None:
    """One controller step on this SYNC's readings only, with torque on.

    In a cycle without them (``m.stale``; a PDO missing: the third in a row faults, and
    limits.held_cycles_max in a row or held_in_window_max in the window) the last torque is
    held and nothing adapts: the held angle against a desired angle that moves on is no
    tracking error, and the controller would drive into it (docs/reliability.md: a soak's
    stall). So is a cycle whose two angles disagree (measure): one of them is wrong, and
    which is not known."""
    if o.torque_on and (TORQUE_STATE_MASK >> c.state) & 1:
        if m.stale:
            c.held_cycles += 1  # u stays the last cycle's
            evaluate(ctl.traj, t_s, ctl.out)  # the desired angle in telemetry moves on
            # the tracking error (eq. 21) from the newest angle, so its check goes on
            o.z1_rad = m.angle_rad - ctl.out[O_X1D]
        else:
            ctl.inputs[I_TIME_S] = t_s
            ctl.inputs[I_ANGLE_RAD] = m.angle_rad
            ctl.inputs[I_VELOCITY_RAD_S] = m.velocity_rad_s
            control_step(ctl.p, ctl.traj, ctl.inputs, ctl.filter_state, ctl.w, ctl.basis, ctl.out)
            out = ctl.out
            o.u_nm = out[O_U]
            o.z1_rad = out[O_Z1]
            if out[O_SATURATED] != 0.0:
                c.saturated_cycles += 1
            error = abs(out[O_Z1])
            if mo.kind == Motion.GAIT and error > mo.tracking_now_rad:
                mo.tracking_now_rad = error
    else:
        o.u_nm = 0.0
        o.z1_rad = 0.0
    o.desired_rad = ctl.out[O_X1D] if o.torque_on else m.angle_rad


@njit(cache=True, nogil=True)
def first_non_finite(o: Record, out: np.ndarray) -> int:  # pragma: no cover - jitted
    """0, or which of u, z1, z2, f̂, ‖Ŵ‖ is not finite (safety.NON_FINITE_NAMES); the
    controller's own values count while torque is on (off, u is 0 and they are not used)."""
    if not math.isfinite(o.u_nm):
        return 1
    if o.torque_on:
        if not math.isfinite(o.z1_rad):
            return 2
        if not math.isfinite(out[O_Z2]):
            return 3
        if not math.isfinite(out[O_F_HAT]):
            return 4
        if not math.isfinite(out[O_W_NORM]):
            return 5
    return 0


@njit(cache=True, nogil=True)
def torque_output(p: Record, o: Record, out: np.ndarray) -> int:  # pragma: no cover - jitted
    """u → the per mille RPDO1 carries, never above the limits; 0 if anything the torque
    comes from is not finite (``o.non_finite`` says which; BRIEF §4).

    The limit is applied to the float before it becomes an integer: numba's round(nan) is
    −2⁶³ and round(inf) overflows, so an integer clamp after it would send −max (about
    −60 N·m) for a NaN."""
    bad = first_non_finite(o, out)
    o.non_finite = bad
    permille = 0
    if bad == 0:
        top = float(p.max_permille)
        x = o.u_nm / p.nm_per_permille
        x = top if x > top else (-top if x < -top else x)
        permille = round(x)
    o.permille_before = o.permille
    o.permille = permille
    o.torque_nm = torque_nm = permille * p.nm_per_permille
    # the oscillation watch: a sign change between two torques beyond ±reversal_nm
    reversed_now = False
    if abs(torque_nm) > p.reversal_nm:
        sign = 1 if torque_nm > 0 else -1
        reversed_now = o.large_sign != 0 and sign != o.large_sign
        o.large_sign = sign
    o.reversal_history, o.reversals_in_window = slide(
        o.reversal_history, o.reversals_in_window, reversed_now, p.window_cycles
    )
    return permille


# --- the stages in order -----------------------------------------------------------------------


@njit(cache=True, nogil=True)
def run_stages(  # pragma: no cover - jitted
    p: Record,
    mb: Record,
    records: CycleRecords,
    ctl: Controller,
    now_ns: int,
    t_s: float,
    events: Ring,
) -> int:
    """Stages 2-8 of a cycle, on the frames ``take_frame`` left in ``records.rx``: the per
    mille for RPDO1 (its controlword is ``records.output``'s)."""
    rx = records.rx[0]
    m = records.measurement[0]
    c = records.cycle[0]
    mo = records.motion[0]
    o = records.output[0]
    measure(p, rx, m, c.state)
    follow_torque(p, m, o, c.state)
    take_command(p, mb, c, m, rx, mo, ctl, now_ns, t_s, events)
    check = check_faults(p, rx, m, c, o, now_ns, records.checks)
    if check >= 0:
        latch_fault(c, mo, rx, records.checks[check], check, t_s, events)
    drive_state_machine(p, m, c, mo, o, ctl)
    run_motion(p, c, mo, ctl, t_s, events)
    control(m, c, mo, o, ctl, t_s)
    permille = torque_output(p, o, ctl.out)
    if o.non_finite != 0:  # finite or fault: 0 goes out with this RPDO1, FAULT from now
        check = check_faults(p, rx, m, c, o, now_ns, records.checks)
        if check >= 0:
            latch_fault(c, mo, rx, records.checks[check], check, t_s, events)
    return permille


# --- 9. bookkeeping ---------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def count_cycle(  # pragma: no cover - jitted
    c: Record, old_state: int, t_s: float, events: Ring
) -> None:
    """A state change is an event and restarts the state's cycle count."""
    if old_state != c.state:
        push_event(events, t_s, Event.STATE, old_state, c.state, 0, 0.0)
        c.state_cycles = 0
    else:
        c.state_cycles += 1
    c.cycles += 1


@njit(cache=True, nogil=True)
def note_torque_off(  # pragma: no cover - jitted
    m: Record, c: Record, t_s: float, events: Ring
) -> None:
    """The end of an enable's torque, once: no state asks for torque any more and the drive's
    statusword of this SYNC says torque-free (not QUICK STOP ACTIVE: it brakes with torque).
    Until this event the torque marker stays (kneectl/daemon/persist.py): a FAULT braking the
    leg, or a shutdown that gave up on a drive still enabled, has not taken the torque off.
    A statusword held from an earlier TPDO1 is no evidence: a cycle without this SYNC's TPDO1
    leaves the marker (m.drive_state is decoded from the last one received, however old)."""
    if (
        c.torque_asked
        and (m.got & GOT_TPDO1) != 0
        and (TORQUE_ASKED_MASK >> c.state) & 1 == 0
        and (TORQUE_FREE >> m.drive_state) & 1 != 0
    ):
        c.torque_asked = False
        push_event(events, t_s, Event.TORQUE_OFF, c.enables, m.drive_state, 0, 0.0)


@njit(cache=True, nogil=True)
def publish(  # pragma: no cover - jitted
    rx: Record,
    m: Record,
    c: Record,
    mo: Record,
    o: Record,
    tm: Record,
    ctl: Controller,
    shared: Shared,
) -> None:
    """The cycle's telemetry row, then the status: a copy of its records under the seqlock."""
    ring = shared.telemetry
    head = ring.head[0]
    capacity = ring.rows.shape[0]
    if head.written - head.consumed < capacity:
        row = ring.rows[head.written % capacity]
        row.t_s = tm.time_s
        row.cycle = tm.cycle
        row.state = c.state
        row.desired_deg = math.degrees(ctl.out[O_X1D])
        row.actual_deg = math.degrees(m.angle_rad)
        row.velocity_dps = math.degrees(m.velocity_rad_s)
        row.z1_deg = math.degrees(o.z1_rad)
        row.z2_rad_s = ctl.out[O_Z2] if o.torque_on else 0.0
        row.u_nm = o.u_nm
        row.f_hat_nm = ctl.out[O_F_HAT] if o.torque_on else 0.0
        row.w_norm = ctl.out[O_W_NORM]
        row.statusword = m.statusword
        row.torque_actual_nm = m.torque_actual_nm
        row.encoder_angle_deg = math.degrees(m.encoder_angle_rad)
        row.wake_latency_us = tm.wake_latency_ns * 1e-3
        row.sync_late_us = tm.sync_late_ns * 1e-3
        row.rx_us = tm.rx_ns * 1e-3
        row.work_us = tm.work_ns * 1e-3
        row.missing = GOT_ALL & ~m.got
        compiler_barrier()
        head.written += 1
    else:
        head.dropped += 1

    st = shared.status[0]
    st.seq += 1  # odd: being written
    compiler_barrier()
    st.cycle = c
    st.measurement = m
    st.rx = rx
    st.motion = mo
    st.output = o
    st.timing = tm
    compiler_barrier()
    st.seq += 1  # even: consistent


@njit(cache=True, nogil=True)
def publish_stopped(shared: Shared) -> None:  # pragma: no cover - jitted
    """The last status: the loop has ended."""
    st = shared.status[0]
    st.seq += 1
    compiler_barrier()
    st.cycle.state = State.STOPPED
    compiler_barrier()
    st.seq += 1
