"""The 1 kHz cycle: one numba function that runs until the daemon stops it, GIL released.

Each cycle, on an absolute CLOCK_MONOTONIC schedule (deadline k = start + k·period, so the
schedule never drifts):

1. sleep to the deadline; take what queued up while asleep (heartbeats, EMCY; a PDO that
   comes now belongs to the last cycle and is counted late, its value not used);
2. send SYNC (and the master heartbeat when it is due);
3. receive until this cycle's drive TPDO1, TPDO2 and sensor TPDO1 are in, or the receive
   window ends;
4. measurements, the safety checks of BRIEF §4, the state machine, one fused controller
   step (kneectl/control/kernel.py) when torque is on;
5. RPDO1 out (controlword + target torque): it acts at the next SYNC;
6. a telemetry row into the ring, the status snapshot, events.

Nothing here allocates, logs, locks or touches a Python object; the layout of the shared
arrays is in kneectl/daemon/layout.py, the daemon's states in docs/daemon.md.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from kneectl.bus import cia402 as C
from kneectl.bus import frames as fr
from kneectl.bus import layout as bl
from kneectl.bus.native import now_ns, recv_bytes, send_bytes, sleep_until_ns, wait_readable_ns
from kneectl.bus.nmt import STATE_MASK, NmtState
from kneectl.control import kernel as K
from kneectl.control.trajectory import (
    evaluate,
    minimum_jerk_time_s,
    write_gait,
    write_hold,
    write_quintic,
)
from kneectl.daemon import layout as L
from kneectl.daemon import safety as S
from kneectl.daemon.layout import (
    ALLOWED_MASKS,
    TORQUE_STATE_MASK,
    Command,
    Event,
    Motion,
    State,
)
from kneectl.daemon.safety import Fault

__all__ = ["RX_SIZE", "run_loop"]

# --- receive state (int64 vector rx), written by the frame dispatcher ---------------------------
RX_STATUSWORD = 0
RX_POSITION = 1
RX_TORQUE_PERMILLE = 2
RX_VELOCITY = 3
RX_SENSOR_COUNTS = 4
RX_GOT = 5  # bits: GOT_* received in this cycle's window
RX_SEEN = 6  # bits: GOT_* ever received
RX_DRIVE_HB_NS = 7
RX_SENSOR_HB_NS = 8
RX_DRIVE_NMT = 9
RX_SENSOR_NMT = 10
RX_DRIVE_EMCY = 11  # pending error code (-1: none)
RX_SENSOR_EMCY = 12
RX_MALFORMED = 13
RX_LATE = 14
RX_EMCY_COUNT = 15
RX_LAST_EMCY = 16
RX_BUS_ERRORS = 17
RX_SIZE = 18

GOT_TPDO1 = 1
GOT_TPDO2 = 2
GOT_SENSOR = 4
GOT_ALL = 7
# the controller's inputs: the angle sensor's angle and the drive's velocity (TPDO2)
GOT_CONTROL_INPUTS = GOT_SENSOR | GOT_TPDO2

START_TIMEOUT_CYCLES_FACTOR = 3  # STARTING may take this many state timeouts


@njit(cache=True, nogil=True)
def _push_event(  # pragma: no cover - jitted
    events: np.ndarray,
    head: np.ndarray,
    st: np.ndarray,
    t_s: float,
    kind: int,
    a: float,
    b: float,
    c: float,
    d: float,
) -> None:
    capacity = events.shape[0]
    if head[0] - head[1] >= capacity:
        st[L.ST_EVENT_DROPS] += 1.0
        return
    row = events[head[0] % capacity]
    row[L.EV_T] = t_s
    row[L.EV_KIND] = kind + 0  # + 0: an IntEnum member as an int (numba casts no enum to float)
    row[L.EV_A] = a + 0
    row[L.EV_B] = b + 0
    row[L.EV_C] = c + 0
    row[L.EV_D] = d + 0
    head[0] += 1


@njit(cache=True, nogil=True)
def _dispatch(  # pragma: no cover - jitted
    lp: np.ndarray,
    frame: np.ndarray,
    rx: np.ndarray,
    now: int,
    in_window: bool,
    events: np.ndarray,
    events_head: np.ndarray,
    st: np.ndarray,
    t_s: float,
) -> None:
    """Take one decoded frame into ``rx``: PDO values, heartbeats, EMCY."""
    if frame[fr.F_FLAGS] & fr.FLAG_ERROR:
        rx[RX_BUS_ERRORS] += 1
        return
    if frame[fr.F_FLAGS] & (fr.FLAG_EXTENDED | fr.FLAG_REMOTE):
        return
    cob = frame[fr.F_ID]
    dlc = frame[fr.F_DLC]
    drive = int(lp[L.LP_DRIVE_ID])
    sensor = int(lp[L.LP_SENSOR_ID])
    drive_tpdo1 = bl.DRIVE_TPDO1_BASE + drive
    drive_tpdo2 = bl.DRIVE_TPDO2_BASE + drive
    if cob in (drive_tpdo1, drive_tpdo2, bl.SENSOR_TPDO1_BASE + sensor):
        if not in_window:
            rx[RX_LATE] += 1  # the last cycle's, too late to use
            return
        if cob == drive_tpdo1:
            if dlc != bl.DRIVE_TPDO1_DLC:
                rx[RX_MALFORMED] += 1  # counts as missing
                return
            rx[RX_STATUSWORD] = fr.read_field(frame, bl.STATUSWORD)
            rx[RX_POSITION] = fr.read_field(frame, bl.POSITION_ACTUAL)
            rx[RX_TORQUE_PERMILLE] = fr.read_field(frame, bl.TORQUE_ACTUAL)
            rx[RX_GOT] |= GOT_TPDO1
        elif cob == drive_tpdo2:
            if dlc != bl.DRIVE_TPDO2_DLC:
                rx[RX_MALFORMED] += 1
                return
            rx[RX_VELOCITY] = fr.read_field(frame, bl.VELOCITY_ACTUAL)
            rx[RX_GOT] |= GOT_TPDO2
        else:
            if dlc != bl.SENSOR_TPDO1_DLC:
                rx[RX_MALFORMED] += 1
                return
            rx[RX_SENSOR_COUNTS] = fr.read_field(frame, bl.SENSOR_POSITION)
            rx[RX_GOT] |= GOT_SENSOR
        rx[RX_SEEN] |= rx[RX_GOT]
    elif cob == bl.HEARTBEAT_BASE + drive or cob == bl.HEARTBEAT_BASE + sensor:
        if dlc != bl.HEARTBEAT_DLC:
            rx[RX_MALFORMED] += 1
            return
        state = frame[fr.F_DATA] & STATE_MASK
        from_drive = cob == bl.HEARTBEAT_BASE + drive
        slot = RX_DRIVE_NMT if from_drive else RX_SENSOR_NMT
        if state != rx[slot]:
            _push_event(
                events, events_head, st, t_s, Event.NMT, cob - bl.HEARTBEAT_BASE, state, 0.0, 0.0
            )
        rx[slot] = state
        rx[RX_DRIVE_HB_NS if from_drive else RX_SENSOR_HB_NS] = now
    elif cob == bl.EMCY_BASE + drive or cob == bl.EMCY_BASE + sensor:
        if dlc != bl.EMCY_DLC:
            rx[RX_MALFORMED] += 1
            return
        code = fr.frame_u16(frame, 0)
        lo = fr.frame_u32(frame, 0)
        hi = fr.frame_u32(frame, 4)
        rx[RX_EMCY_COUNT] += 1
        rx[RX_LAST_EMCY] = code
        _push_event(events, events_head, st, t_s, Event.EMCY, cob - bl.EMCY_BASE, code, lo, hi)
        if code != 0:  # 0x0000: error reset / no error
            rx[RX_DRIVE_EMCY if cob == bl.EMCY_BASE + drive else RX_SENSOR_EMCY] = code


@njit(cache=True, nogil=True)
def _receive_pending(  # pragma: no cover - jitted
    lp: np.ndarray,
    rxbuf: np.ndarray,
    frame: np.ndarray,
    rx: np.ndarray,
    ts: np.ndarray,
    in_window: bool,
    events: np.ndarray,
    events_head: np.ndarray,
    st: np.ndarray,
    t_s: float,
) -> None:
    """Take every frame waiting in the socket, without blocking."""
    fd = int(lp[L.LP_FD])
    wire = int(lp[L.LP_WIRE])
    while True:
        n = recv_bytes(fd, rxbuf)
        if n < 0:
            return
        if fr.decode_frame(wire, rxbuf, n, frame) != fr.DECODED:
            rx[RX_MALFORMED] += 1
            continue
        _dispatch(lp, frame, rx, now_ns(ts), in_window, events, events_head, st, t_s)


@njit(cache=True, nogil=True)
def _send(  # pragma: no cover - jitted
    lp: np.ndarray,
    addr: np.ndarray,
    txbuf: np.ndarray,
    txdata: np.ndarray,
    cob: int,
    dlc: int,
) -> bool:
    n = fr.encode_frame(int(lp[L.LP_WIRE]), cob, dlc, txdata, txbuf)
    return send_bytes(int(lp[L.LP_FD]), txbuf, n, addr, int(lp[L.LP_ADDR_LEN]))


@njit(cache=True, nogil=True)
def _disagreement_rad(  # pragma: no cover - jitted
    encoder_ref_set: bool, got: int, encoder_angle_rad: float, sensor_angle_rad: float
) -> float:
    """|motor encoder − angle sensor|, from two readings of the same SYNC only.

    A cycle without one of the two PDOs holds the last value of the other: compared with a
    fresh one, a moving leg looks like a disagreement of its velocity × the gap (a 60-min
    soak with the test config's PDO limit of 25 faulted with 4.8° in a gait). Missing PDOs
    are the PDO-missing check's to judge; a sensor stuck while it still sends is caught
    here."""
    if not encoder_ref_set or (got & (GOT_TPDO1 | GOT_SENSOR)) != (GOT_TPDO1 | GOT_SENSOR):
        return 0.0
    return abs(encoder_angle_rad - sensor_angle_rad)


@njit(cache=True, nogil=True)
def _sensor_angle_rad(lp: np.ndarray, counts: int) -> float:  # pragma: no cover - jitted
    """CiA 406 position value -> joint angle, wrapped to (-π, π]."""
    angle = counts * (2.0 * math.pi / lp[L.LP_SENSOR_RESOLUTION]) - lp[L.LP_SENSOR_OFFSET_RAD]
    turns = math.floor((angle + math.pi) / (2.0 * math.pi))
    angle -= turns * 2.0 * math.pi  # now in [-π, π)
    if angle == -math.pi:
        angle = math.pi
    return float(angle)


@njit(cache=True, nogil=True)
def _command_allowed(cmd: int, state: int) -> bool:  # pragma: no cover - jitted
    """The table layout.ALLOWED_IN, as the cycle reads it."""
    if cmd < 0 or cmd >= len(ALLOWED_MASKS):
        return False
    return bool((ALLOWED_MASKS[cmd] >> state) & 1)


@njit(cache=True, nogil=True)
def _is_torque_state(state: int) -> bool:  # pragma: no cover - jitted
    return bool((TORQUE_STATE_MASK >> state) & 1)


@njit(cache=True, nogil=True)
def run_loop(
    lp: np.ndarray,
    addr: np.ndarray,
    pollfd: np.ndarray,
    rxbuf: np.ndarray,
    txbuf: np.ndarray,
    txdata: np.ndarray,
    frame: np.ndarray,
    ts: np.ndarray,
    rx: np.ndarray,
    p: np.ndarray,
    traj: np.ndarray,
    inputs: np.ndarray,
    cstate: np.ndarray,
    w: np.ndarray,
    basis: np.ndarray,
    out: np.ndarray,
    gait_template: np.ndarray,
    mb: np.ndarray,
    st: np.ndarray,
    ring: np.ndarray,
    ring_head: np.ndarray,
    events: np.ndarray,
    events_head: np.ndarray,
) -> int:
    """Run cycles until told to stop (mailbox). Returns the number of cycles run."""
    period = int(lp[L.LP_PERIOD_NS])
    rx_window = int(lp[L.LP_RX_WINDOW_NS])
    rpdo1_cob = bl.DRIVE_RPDO1_BASE + int(lp[L.LP_DRIVE_ID])
    master_hb = int(lp[L.LP_MASTER_HEARTBEAT_NS])
    pdo_limit = int(lp[L.LP_PDO_MISSING_CYCLES])
    timeout_cycles = int(lp[L.LP_STATE_TIMEOUT_CYCLES])
    overrun_limit = int(lp[L.LP_OVERRUNS_IN_ROW])
    nm_per_pm = lp[L.LP_NM_PER_PERMILLE]
    max_pm = lp[L.LP_MAX_PERMILLE]
    ring_capacity = ring.shape[0]

    # what queued up before the loop started (start-up traffic, heartbeats while the
    # cycle compiled) is old: drop it, or the first cycle would spend milliseconds on it
    fd = int(lp[L.LP_FD])
    while recv_bytes(fd, rxbuf) >= 0:
        pass
    origin = now_ns(ts) + period  # first SYNC one period from now
    k = 0
    next_hb = origin
    rx[RX_DRIVE_HB_NS] = origin  # heartbeat timers start with the loop
    rx[RX_SENSOR_HB_NS] = origin
    rx[RX_DRIVE_NMT] = -1
    rx[RX_SENSOR_NMT] = -1
    rx[RX_DRIVE_EMCY] = -1
    rx[RX_SENSOR_EMCY] = -1
    rx[RX_SEEN] = 0

    state: int = State.STARTING + 0  # + 0: ints, not enum members (they go into float slots)
    motion: int = Motion.NONE + 0
    state_cycles = 0  # cycles in the present state
    fault_phase = 0
    missing_drive = 0
    missing_sensor = 0
    overrun_streak = 0
    overruns = 0
    missed = 0
    saturated_cycles = 0
    held_cycles = 0  # torque cycles without this SYNC's readings: torque held (4e)
    disagreement_run = 0  # cycles in a row the two angle readings disagree (4a, 4c, 4e)
    disagreement_limit = int(lp[L.LP_DISAGREEMENT_CYCLES])
    send_errors = 0
    cycles = 0
    seen_operational = 0  # bit 0 drive, bit 1 sensor
    encoder_ref_set = False
    encoder_offset = 0.0
    angle = 0.0
    velocity = 0.0
    last_seq = mb[L.MB_SEQ]
    motion_end_s = 0.0
    target = 0.0
    gait_cycle_s = 1.0
    gait_start_s = 0.0
    gait_cycles = 0
    gait_done = 0
    gait_cmd_cycle_s = 1.0
    gait_cmd_cycles = 0
    track_now = 0.0
    track_last = -1.0
    reset_step = 0
    u = 0.0
    z1 = 0.0

    while True:
        deadline = origin + k * period
        old_state = state
        sleep_until_ns(ts, deadline)
        woke = now_ns(ts)
        t_s = (deadline - origin) * 1e-9

        # 1. what queued up while asleep (a PDO now is the last cycle's: late)
        _receive_pending(lp, rxbuf, frame, rx, ts, False, events, events_head, st, t_s)

        # 2. SYNC, and the master heartbeat when due
        sync_ns = now_ns(ts)
        if not _send(lp, addr, txbuf, txdata, bl.SYNC_COB, bl.SYNC_DLC):
            send_errors += 1
        if sync_ns >= next_hb:
            txdata[0] = NmtState.OPERATIONAL
            master_cob = bl.HEARTBEAT_BASE + int(lp[L.LP_MASTER_ID])
            if not _send(lp, addr, txbuf, txdata, master_cob, bl.HEARTBEAT_DLC):
                send_errors += 1
            next_hb += master_hb
            if next_hb < sync_ns:
                next_hb = sync_ns + master_hb

        # 3. this cycle's TPDOs, until all are in or the window ends
        rx[RX_GOT] = 0
        window_end = sync_ns + rx_window
        while True:
            _receive_pending(lp, rxbuf, frame, rx, ts, True, events, events_head, st, t_s)
            if rx[RX_GOT] == GOT_ALL:
                break
            remaining = window_end - now_ns(ts)
            if remaining <= 0:
                break
            wait_readable_ns(pollfd, ts, remaining)
        now = now_ns(ts)

        # 4a. measurements
        got = rx[RX_GOT]
        if got & GOT_SENSOR:
            angle = _sensor_angle_rad(lp, rx[RX_SENSOR_COUNTS])
            missing_sensor = 0
        elif rx[RX_SEEN] & GOT_SENSOR or state != State.STARTING:
            missing_sensor += 1
        if got & GOT_TPDO2:
            velocity = rx[RX_VELOCITY] * lp[L.LP_VELOCITY_RAD_S_PER_UNIT]
        if (got & (GOT_TPDO1 | GOT_TPDO2)) == (GOT_TPDO1 | GOT_TPDO2):
            missing_drive = 0
        elif rx[RX_SEEN] & (GOT_TPDO1 | GOT_TPDO2) or state != State.STARTING:
            missing_drive += 1
        statusword = int(rx[RX_STATUSWORD])
        drive_state = C.decode_state(statusword)
        encoder_angle = rx[RX_POSITION] * lp[L.LP_ENCODER_RAD_PER_COUNT] + encoder_offset
        if not encoder_ref_set and (got & GOT_SENSOR) and (got & GOT_TPDO1):
            encoder_offset = angle - rx[RX_POSITION] * lp[L.LP_ENCODER_RAD_PER_COUNT]
            encoder_angle = angle
            encoder_ref_set = True
        disagreement = _disagreement_rad(encoder_ref_set, got, encoder_angle, angle)
        # one reading of the pair may be old: on udp a TPDO sent before a machine stall was
        # delivered after it, into the next window (a soak: the sensor 6.6° behind the
        # encoder for one cycle, then both agreed again). Faults after
        # limits.encoder_disagreement_cycles in a row; a cycle before that holds the torque
        disagreement_run = disagreement_run + 1 if disagreement > lp[L.LP_DISAGREEMENT_RAD] else 0
        confirmed_disagreement = disagreement if disagreement_run >= disagreement_limit else 0.0
        torque_actual = rx[RX_TORQUE_PERMILLE] * nm_per_pm
        if rx[RX_DRIVE_NMT] == NmtState.OPERATIONAL:
            seen_operational |= 1
        if rx[RX_SENSOR_NMT] == NmtState.OPERATIONAL:
            seen_operational |= 2

        # 4b. commands (the mailbox), checked against the state the cycle is in
        seq = mb[L.MB_SEQ]
        if seq != last_seq:
            last_seq = seq
            cmd = int(mb[L.MB_CMD])
            result = L.RESULT_ACCEPTED if _command_allowed(cmd, state) else L.RESULT_REFUSED_STATE
            if result == L.RESULT_ACCEPTED:
                if cmd == Command.ENABLE:
                    state = State.ENABLING
                    state_cycles = 0
                elif cmd == Command.DISABLE:
                    state = State.DISABLING
                    state_cycles = 0
                    motion = Motion.NONE
                elif cmd == Command.JOG:
                    target = mb[L.MB_ARG0]
                    start = out[K.O_X1D]
                    duration = minimum_jerk_time_s(target - start, mb[L.MB_ARG1], 0.2)
                    write_quintic(traj, t_s, duration, start, target, 0.0, 0.0)
                    motion_end_s = t_s + duration
                    state = State.RUNNING
                    motion = Motion.JOG
                elif cmd == Command.GAIT:
                    gait_cmd_cycle_s = mb[L.MB_ARG0]
                    gait_cmd_cycles = int(mb[L.MB_ARG1])
                    target = lp[L.LP_GAIT_ENTRY_RAD]
                    start = out[K.O_X1D]
                    duration = minimum_jerk_time_s(
                        target - start, lp[L.LP_APPROACH_SPEED_RAD_S], 0.2
                    )
                    write_quintic(traj, t_s, duration, start, target, 0.0, 0.0)
                    motion_end_s = t_s + duration
                    state = State.RUNNING
                    motion = Motion.APPROACH
                    gait_done = 0
                    st[L.ST_GAIT_CYCLES_DONE] = 0.0
                    st[L.ST_GAIT_CYCLES_TOTAL] = gait_cmd_cycles
                elif cmd == Command.STOP:
                    state = State.STOPPING
                    motion = Motion.NONE
                    x0 = out[K.O_X1D]
                    v0 = out[K.O_DX1D]
                    a0 = out[K.O_DDX1D]
                    duration = lp[L.LP_STOP_DURATION_S]
                    target = x0 + 0.5 * v0 * duration
                    target = min(max(target, lp[L.LP_SOFT_MIN_RAD]), lp[L.LP_SOFT_MAX_RAD])
                    write_quintic(traj, t_s, duration, x0, target, v0, a0)
                    motion_end_s = t_s + duration
                elif cmd == Command.RESET:
                    state = State.RESETTING
                    state_cycles = 0
                    reset_step = 0
                    st[L.ST_FAULT_CODE] = 0.0
                    st[L.ST_FAULT_VALUE] = 0.0
                    st[L.ST_FAULT_ERROR_CODE] = 0.0
                    rx[RX_DRIVE_EMCY] = -1
                    rx[RX_SENSOR_EMCY] = -1
                    missing_drive = 0
                    missing_sensor = 0
                    overrun_streak = 0
                    encoder_ref_set = False
                    rx[RX_DRIVE_HB_NS] = now
                    rx[RX_SENSOR_HB_NS] = now
                elif cmd == Command.SHUTDOWN:
                    state = State.SHUTTING_DOWN
                    state_cycles = 0
                    motion = Motion.NONE
            mb[L.MB_RESULT] = result
            mb[L.MB_ACK_SEQ] = seq
            _push_event(events, events_head, st, t_s, Event.COMMAND, cmd, result, state, 0.0)

        # 4c. safety (BRIEF §4): the first violation latches a fault
        fault: int = Fault.NONE + 0
        fault_value = 0.0
        error_code = 0
        if state != State.FAULT and state != State.SHUTTING_DOWN:
            if rx[RX_DRIVE_EMCY] > 0:
                fault = Fault.DRIVE_EMCY
                error_code = int(rx[RX_DRIVE_EMCY])
                fault_value = error_code
            elif rx[RX_SENSOR_EMCY] > 0:
                fault = Fault.SENSOR_EMCY
                error_code = int(rx[RX_SENSOR_EMCY])
                fault_value = error_code
            elif (got & GOT_TPDO1) and (statusword & C.SW_FAULT_BIT) and state != State.RESETTING:
                fault = Fault.DRIVE_FAULT
                fault_value = statusword
                error_code = int(rx[RX_LAST_EMCY])
            elif missing_drive >= pdo_limit:
                fault = Fault.DRIVE_PDO_MISSING
                fault_value = missing_drive
            elif missing_sensor >= pdo_limit:
                fault = Fault.SENSOR_PDO_MISSING
                fault_value = missing_sensor
            elif (
                now - rx[RX_DRIVE_HB_NS]
                > lp[L.LP_HEARTBEAT_LOST_PERIODS] * lp[L.LP_DRIVE_HEARTBEAT_NS]
            ):
                fault = Fault.DRIVE_HEARTBEAT_LOST
                fault_value = (now - rx[RX_DRIVE_HB_NS]) * 1e-6
            elif (
                now - rx[RX_SENSOR_HB_NS]
                > lp[L.LP_HEARTBEAT_LOST_PERIODS] * lp[L.LP_SENSOR_HEARTBEAT_NS]
            ):
                fault = Fault.SENSOR_HEARTBEAT_LOST
                fault_value = (now - rx[RX_SENSOR_HB_NS]) * 1e-6
            elif (seen_operational & 1) and rx[RX_DRIVE_NMT] != NmtState.OPERATIONAL:
                fault = Fault.DRIVE_NMT_STATE
                fault_value = rx[RX_DRIVE_NMT]
            elif (seen_operational & 2) and rx[RX_SENSOR_NMT] != NmtState.OPERATIONAL:
                fault = Fault.SENSOR_NMT_STATE
                fault_value = rx[RX_SENSOR_NMT]
            elif overrun_streak >= overrun_limit:
                fault = Fault.LOOP_OVERRUNS
                fault_value = overrun_streak
            elif send_errors >= pdo_limit:
                fault = Fault.BUS_SEND_FAILED
                fault_value = send_errors
            elif rx[RX_SEEN] & GOT_SENSOR:
                fault, fault_value = S.check_motion(lp, angle, velocity, confirmed_disagreement)
            if fault == Fault.NONE and _is_torque_state(state):
                z1_now = abs(out[K.O_Z1])
                if z1_now > lp[L.LP_TRACKING_ERROR_RAD]:
                    fault = Fault.TRACKING_ERROR
                    fault_value = math.degrees(z1_now)
            if (
                fault == Fault.NONE
                and _is_torque_state(state)
                and state_cycles > 2
                and (got & GOT_TPDO1)
                and drive_state != C.OPERATION_ENABLED
            ):
                fault = Fault.DRIVE_LEFT_OPERATION
                fault_value = statusword
                error_code = int(rx[RX_LAST_EMCY])
            if fault == Fault.NONE and state in (
                State.STARTING,
                State.ENABLING,
                State.DISABLING,
                State.RESETTING,
            ):
                limit = timeout_cycles * (
                    START_TIMEOUT_CYCLES_FACTOR if state == State.STARTING else 1
                )
                if state_cycles > limit:
                    if (rx[RX_SEEN] & GOT_TPDO1) == 0:
                        fault = Fault.DRIVE_PDO_MISSING
                        fault_value = state_cycles
                    elif (rx[RX_SEEN] & GOT_SENSOR) == 0:
                        fault = Fault.SENSOR_PDO_MISSING
                        fault_value = state_cycles
                    else:
                        fault = Fault.DRIVE_STATE_TIMEOUT
                        fault_value = statusword
        if fault != Fault.NONE:
            _push_event(
                events, events_head, st, t_s, Event.FAULT, fault, fault_value, error_code, 0.0
            )
            state = State.FAULT
            state_cycles = 0
            fault_phase = 0
            motion = Motion.NONE
            st[L.ST_FAULT_CODE] = fault
            st[L.ST_FAULT_VALUE] = fault_value
            st[L.ST_FAULT_ERROR_CODE] = error_code
            st[L.ST_FAULT_TIME_S] = t_s
            rx[RX_DRIVE_EMCY] = -1
            rx[RX_SENSOR_EMCY] = -1

        # 4d. the state machine: controlword, torque, trajectory
        controlword = C.CW_SWITCH_ON
        torque_on = False
        if state == State.STARTING:
            if (rx[RX_SEEN] & GOT_TPDO1) == 0 or drive_state == C.FAULT:
                controlword = C.CW_DISABLE_VOLTAGE
            elif drive_state in (C.SWITCH_ON_DISABLED, C.NOT_READY):
                controlword = C.CW_SHUTDOWN
            elif drive_state == C.READY_TO_SWITCH_ON:
                controlword = C.CW_SWITCH_ON
            elif drive_state == C.SWITCHED_ON and (seen_operational & 3) == 3:
                state = State.READY
            elif drive_state == C.OPERATION_ENABLED:
                controlword = C.CW_SWITCH_ON  # disable operation: no torque until enabled
        elif state == State.READY:
            controlword = C.CW_SWITCH_ON
        elif state == State.ENABLING:
            controlword = C.CW_ENABLE_OPERATION
            if drive_state == C.OPERATION_ENABLED:
                K.reset_controller(cstate, w)
                write_hold(traj, angle)
                out[K.O_X1D] = angle
                out[K.O_DX1D] = 0.0
                out[K.O_DDX1D] = 0.0
                target = angle
                state = State.ENABLED
        elif _is_torque_state(state):
            controlword = C.CW_ENABLE_OPERATION
            torque_on = True
        elif state == State.DISABLING:
            controlword = C.CW_SWITCH_ON
            if drive_state == C.SWITCHED_ON:
                state = State.READY
        elif state == State.FAULT:
            # quick stop first, then take the voltage away (torque off) once it is stopped
            if fault_phase == 0:
                controlword = C.CW_QUICK_STOP
                if (
                    drive_state in (C.QUICK_STOP_ACTIVE, C.SWITCH_ON_DISABLED, C.FAULT, C.NOT_READY)
                    or state_cycles >= 3
                ):
                    fault_phase = 1
            if fault_phase == 1:
                controlword = C.CW_DISABLE_VOLTAGE
        elif state == State.RESETTING:
            if reset_step == 0:
                controlword = C.CW_DISABLE_VOLTAGE  # bit 7 low before the rising edge
                reset_step = 1
            elif reset_step == 1:
                controlword = C.CW_FAULT_RESET
                reset_step = 2
            elif drive_state == C.FAULT:
                controlword = C.CW_FAULT_RESET if state_cycles % 4 < 2 else C.CW_DISABLE_VOLTAGE
            elif drive_state in (C.SWITCH_ON_DISABLED, C.NOT_READY):
                controlword = C.CW_SHUTDOWN
            elif drive_state == C.READY_TO_SWITCH_ON:
                controlword = C.CW_SWITCH_ON
            elif drive_state == C.SWITCHED_ON:
                controlword = C.CW_SWITCH_ON
                state = State.READY
            else:
                controlword = C.CW_DISABLE_VOLTAGE
        elif state == State.SHUTTING_DOWN:
            controlword = C.CW_SHUTDOWN
            if drive_state != C.OPERATION_ENABLED or state_cycles > timeout_cycles:
                state = State.STOPPED

        # motions: their ends, and the gait's cycles
        if state == State.RUNNING and motion == Motion.APPROACH and t_s >= motion_end_s:
            motion = Motion.GAIT
            gait_cycle_s = gait_cmd_cycle_s
            gait_cycles = gait_cmd_cycles
            gait_start_s = t_s
            phase_t = lp[L.LP_GAIT_ENTRY_PHASE] / (2.0 * math.pi) * gait_cycle_s
            write_gait(traj, gait_template, t_s - phase_t, gait_cycle_s)
            motion_end_s = t_s + gait_cycles * gait_cycle_s
            track_now = 0.0
        if state == State.RUNNING and motion == Motion.GAIT:
            done = int((t_s - gait_start_s) / gait_cycle_s)
            if t_s >= motion_end_s:
                done = gait_cycles  # the last cycle ends with the motion, rounding or not
            if done > gait_done:
                gait_done = done
                track_last = track_now
                _push_event(
                    events, events_head, st, t_s, Event.GAIT_CYCLE, gait_done, track_now, 0.0, 0.0
                )
                track_now = 0.0
                st[L.ST_GAIT_CYCLES_DONE] = gait_done
            if t_s >= motion_end_s:
                target = lp[L.LP_GAIT_ENTRY_RAD]
                write_hold(traj, target)
                motion = Motion.NONE
                state = State.ENABLED
                _push_event(
                    events,
                    events_head,
                    st,
                    t_s,
                    Event.MOTION_DONE,
                    Motion.GAIT,
                    abs(out[K.O_Z1]),
                    0.0,
                    0.0,
                )
        if state == State.RUNNING and motion == Motion.JOG and t_s >= motion_end_s:
            write_hold(traj, target)
            motion = Motion.NONE
            state = State.ENABLED
            final_error = abs(out[K.O_Z1])
            _push_event(
                events, events_head, st, t_s, Event.MOTION_DONE, Motion.JOG, final_error, 0.0, 0.0
            )
        if state == State.STOPPING and t_s >= motion_end_s:
            write_hold(traj, target)
            state = State.ENABLED

        # 4e. control, on this SYNC's readings only. In a cycle without them (a PDO missing:
        # the third in a row faults) the previous torque is held and nothing adapts: the
        # held angle against a desired angle that moves on is no tracking error, and the
        # controller would drive into it (a soak's 80 ms stall: -60 N·m on 8.6° of stale
        # error, docs/reliability.md). So is a cycle whose two angles disagree (4a): one of
        # them is wrong, and which is not known
        if torque_on and _is_torque_state(state):
            if (got & GOT_CONTROL_INPUTS) != GOT_CONTROL_INPUTS or disagreement_run > 0:
                held_cycles += 1  # u and z1 stay the last cycle's
                evaluate(traj, t_s, out)  # the desired angle in telemetry and status moves on
            else:
                inputs[K.I_TIME_S] = t_s
                inputs[K.I_ANGLE_RAD] = angle
                inputs[K.I_VELOCITY_RAD_S] = velocity
                K.control_step(p, traj, inputs, cstate, w, basis, out)
                u = out[K.O_U]
                z1 = out[K.O_Z1]
                if out[K.O_SATURATED] != 0.0:
                    saturated_cycles += 1
                if motion == Motion.GAIT and abs(z1) > track_now:
                    track_now = abs(z1)
        else:
            u = 0.0
            z1 = 0.0

        # 5. RPDO1: controlword + target torque in per mille, never above the limits
        permille = round(u / nm_per_pm)
        if permille > max_pm:
            permille = max_pm
        elif permille < -max_pm:
            permille = -max_pm
        fr.write_field(txdata, bl.CONTROLWORD, controlword)
        fr.write_field(txdata, bl.TARGET_TORQUE, int(permille))
        if not _send(lp, addr, txbuf, txdata, rpdo1_cob, bl.DRIVE_RPDO1_DLC):
            send_errors += 1
        else:
            send_errors = 0 if send_errors < pdo_limit else send_errors
        rpdo_ns = now_ns(ts)

        # 6. bookkeeping: overruns, telemetry, status, events
        late = rpdo_ns > deadline + period
        if late:
            overruns += 1
            overrun_streak += 1
        else:
            overrun_streak = 0
            st[L.ST_LAST_CYCLE_OK_NS] = rpdo_ns
        if old_state != state:
            _push_event(events, events_head, st, t_s, Event.STATE, old_state, state, 0.0, 0.0)
            state_cycles = 0
        else:
            state_cycles += 1
        cycles += 1

        if ring_head[0] - ring_head[1] < ring_capacity:
            row = ring[ring_head[0] % ring_capacity]
            row[L.TEL_T] = t_s
            row[L.TEL_CYCLE] = k
            row[L.TEL_STATE] = state
            row[L.TEL_DESIRED] = math.degrees(out[K.O_X1D])
            row[L.TEL_ACTUAL] = math.degrees(angle)
            row[L.TEL_VELOCITY] = math.degrees(velocity)
            row[L.TEL_Z1] = math.degrees(z1)
            row[L.TEL_Z2] = out[K.O_Z2] if torque_on else 0.0
            row[L.TEL_U] = u
            row[L.TEL_F_HAT] = out[K.O_F_HAT] if torque_on else 0.0
            row[L.TEL_W_NORM] = out[K.O_W_NORM]
            row[L.TEL_STATUSWORD] = statusword
            row[L.TEL_TORQUE_ACTUAL] = torque_actual
            row[L.TEL_ENCODER] = math.degrees(encoder_angle)
            row[L.TEL_WAKE_US] = (woke - deadline) * 1e-3
            row[L.TEL_SYNC_LATE_US] = (sync_ns - deadline) * 1e-3
            row[L.TEL_RX_US] = (now - sync_ns) * 1e-3
            row[L.TEL_WORK_US] = (rpdo_ns - sync_ns) * 1e-3
            row[L.TEL_MISSING] = GOT_ALL & ~got
            ring_head[0] += 1
        else:
            st[L.ST_TELEMETRY_DROPS] += 1.0

        st[L.ST_SEQ] += 1.0  # odd: being written
        st[L.ST_STATE] = state
        st[L.ST_MOTION] = motion
        st[L.ST_ANGLE_RAD] = angle
        st[L.ST_VELOCITY_RAD_S] = velocity
        st[L.ST_TORQUE_NM] = permille * nm_per_pm
        st[L.ST_TORQUE_ACTUAL_NM] = torque_actual
        st[L.ST_DESIRED_RAD] = out[K.O_X1D] if torque_on else angle
        st[L.ST_ENCODER_ANGLE_RAD] = encoder_angle
        st[L.ST_STATUSWORD] = statusword
        st[L.ST_DRIVE_STATE] = drive_state
        st[L.ST_DRIVE_NMT] = rx[RX_DRIVE_NMT]
        st[L.ST_SENSOR_NMT] = rx[RX_SENSOR_NMT]
        st[L.ST_CYCLES] = cycles
        st[L.ST_OVERRUNS] = overruns
        st[L.ST_OVERRUN_STREAK] = overrun_streak
        st[L.ST_MISSED_CYCLES] = missed
        st[L.ST_TRACKING_MAX_LAST_RAD] = track_last
        st[L.ST_TRACKING_MAX_NOW_RAD] = track_now
        st[L.ST_TARGET_RAD] = target
        st[L.ST_LAST_WAKE_LATENCY_NS] = woke - deadline
        st[L.ST_LAST_WORK_NS] = rpdo_ns - sync_ns
        st[L.ST_MALFORMED_FRAMES] = rx[RX_MALFORMED]
        st[L.ST_EMCY_COUNT] = rx[RX_EMCY_COUNT]
        st[L.ST_LAST_EMCY_CODE] = rx[RX_LAST_EMCY]
        st[L.ST_SATURATED_CYCLES] = saturated_cycles
        st[L.ST_HELD_CYCLES] = held_cycles
        st[L.ST_TIME_S] = t_s
        st[L.ST_SEND_ERRORS] = send_errors
        st[L.ST_BUS_ERROR_FRAMES] = rx[RX_BUS_ERRORS]
        st[L.ST_SEQ] += 1.0  # even: consistent

        if mb[L.MB_STOP_LOOP] != 0.0 and state != State.STOPPED:
            # told to leave at once: never leave the drive with torque on
            fr.write_field(txdata, bl.CONTROLWORD, C.CW_QUICK_STOP)
            fr.write_field(txdata, bl.TARGET_TORQUE, 0)
            _send(lp, addr, txbuf, txdata, rpdo1_cob, bl.DRIVE_RPDO1_DLC)
        if state == State.STOPPED or mb[L.MB_STOP_LOOP] != 0.0:
            st[L.ST_SEQ] += 1.0
            st[L.ST_STATE] = State.STOPPED + 0
            st[L.ST_SEQ] += 1.0
            return cycles

        # the next deadline; if this cycle ran past it, skip the missed ones (no burst)
        k += 1
        after = now_ns(ts)
        if after >= origin + k * period:
            skipped = (after - origin) // period + 1 - k
            k += skipped
            missed += skipped
            overruns += skipped  # a stall of n periods is n overruns in a row
            overrun_streak += skipped
