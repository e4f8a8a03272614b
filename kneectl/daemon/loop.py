"""The 1 kHz cycle: one numba function that runs until the daemon stops it, GIL released.

:func:`run_loop` keeps the schedule and the I/O; what a cycle decides is in the stages of
kneectl/daemon/stages.py. Each cycle, on an absolute CLOCK_MONOTONIC schedule (deadline
k = start + k·period, so the schedule never drifts):

1. sleep to the deadline; take what queued up while asleep (heartbeats, EMCY; a PDO that
   comes now belongs to the last cycle and is counted late, its value not used);
2. send SYNC (and the master heartbeat when it is due);
3. receive until this cycle's drive TPDO1, TPDO2 and sensor TPDO1 are in, or the receive
   window ends;
4. the stages: measure, take a command, check faults (BRIEF §4), the controlword, motion,
   control (kneectl/control/kernel.py), the torque to send;
5. RPDO1 out (controlword + target torque): it acts at the next SYNC;
6. overruns; the state event, a telemetry row, the status.

Nothing here allocates, logs, locks or touches a Python object; the records are described
in kneectl/daemon/layout.py, the daemon's states in docs/daemon.md.
"""

from __future__ import annotations

import numpy as np

from kneectl.bus import cia402, layout
from kneectl.bus.frames import DECODED, decode_frame, encode_frame, write_field
from kneectl.bus.native import now_ns, recv_bytes, send_bytes, sleep_until_ns, wait_readable_ns
from kneectl.bus.nmt import NmtState
from kneectl.daemon import stages
from kneectl.daemon.layout import (
    GOT_ALL,
    Controller,
    CycleRecords,
    Io,
    Record,
    Ring,
    Shared,
    State,
)
from kneectl.jit import njit

__all__ = ["run_loop"]


@njit(cache=True, nogil=True)
def _receive_pending(  # pragma: no cover - jitted
    p: Record, io: Io, rx: Record, in_window: bool, events: Ring, t_s: float
) -> None:
    """Take every frame waiting in the socket, without blocking."""
    while True:
        n = recv_bytes(p.fd, io.rxbuf)
        if n < 0:
            return
        if decode_frame(p.wire, io.rxbuf, n, io.frame) != DECODED:
            rx.malformed += 1
            continue
        stages.take_frame(p, io.frame, rx, now_ns(io.ts), in_window, events, t_s)


@njit(cache=True, nogil=True)
def _send(p: Record, io: Io, cob: int, dlc: int) -> bool:  # pragma: no cover - jitted
    n = encode_frame(p.wire, cob, dlc, io.txdata, io.txbuf)
    return send_bytes(p.fd, io.txbuf, n, io.addr, p.addr_len)


@njit(cache=True, nogil=True)
def _send_rpdo1(p: Record, io: Io, controlword: int, permille: int) -> bool:  # pragma: no cover
    write_field(io.txdata, layout.CONTROLWORD, controlword)
    write_field(io.txdata, layout.TARGET_TORQUE, permille)
    return _send(p, io, layout.DRIVE_RPDO1_BASE + p.drive_id, layout.DRIVE_RPDO1_DLC)


@njit(cache=True, nogil=True)
def run_loop(  # pragma: no cover - jitted
    params: np.ndarray, io: Io, records: CycleRecords, ctl: Controller, shared: Shared
) -> int:
    """Run cycles until told to stop (mailbox). Returns the number of cycles run."""
    p = params[0]
    rx = records.rx[0]
    m = records.measurement[0]
    c = records.cycle[0]
    mo = records.motion[0]
    o = records.output[0]
    tm = records.timing[0]
    mb = shared.mailbox[0]
    events = shared.events
    period = p.period_ns
    master_heartbeat_cob = layout.HEARTBEAT_BASE + p.master_id

    # what queued up before the loop started (start-up traffic, heartbeats while the
    # cycle compiled) is old: drop it, or the first cycle would spend milliseconds on it
    while recv_bytes(p.fd, io.rxbuf) >= 0:
        pass
    origin = now_ns(io.ts) + period  # first SYNC one period from now
    k = 0
    next_heartbeat = origin
    stages.start_receiving(rx, origin)  # heartbeat timers start with the loop
    c.last_seq = mb.seq

    while True:
        deadline = origin + k * period
        old_state = c.state
        sleep_until_ns(io.ts, deadline)
        woke = now_ns(io.ts)
        t_s = (deadline - origin) * 1e-9

        # 1. what queued up while asleep (a PDO now is the last cycle's: late)
        _receive_pending(p, io, rx, False, events, t_s)

        # 2. SYNC, and the master heartbeat when due
        sync_ns = now_ns(io.ts)
        if not _send(p, io, layout.SYNC_COB, layout.SYNC_DLC):
            c.send_errors += 1
        if sync_ns >= next_heartbeat and not c.master_silent:
            io.txdata[0] = NmtState.OPERATIONAL
            if not _send(p, io, master_heartbeat_cob, layout.HEARTBEAT_DLC):
                c.send_errors += 1
            next_heartbeat += p.master_heartbeat_ns
            if next_heartbeat < sync_ns:
                next_heartbeat = sync_ns + p.master_heartbeat_ns

        # 3. this cycle's TPDOs, until all are in or the window ends
        rx.got = 0
        window_end = sync_ns + p.rx_window_ns
        while True:
            _receive_pending(p, io, rx, True, events, t_s)
            if rx.got == GOT_ALL:
                break
            remaining = window_end - now_ns(io.ts)
            if remaining <= 0:
                break
            wait_readable_ns(io.pollfd, io.ts, remaining)
        now = now_ns(io.ts)

        # 4. the stages (kneectl/daemon/stages.py)
        permille = stages.run_stages(p, mb, records, ctl, now, t_s, events)

        # 5. RPDO1: controlword + target torque
        if not _send_rpdo1(p, io, o.controlword, permille):
            c.send_errors += 1
        elif c.send_errors < p.pdo_missing_cycles:
            c.send_errors = 0
        rpdo_ns = now_ns(io.ts)

        if c.nmt_command != 0:  # e.g. NMT stop to a drive that does not obey (stages)
            io.txdata[0] = c.nmt_command
            io.txdata[1] = p.drive_id
            if not _send(p, io, layout.NMT_COB, layout.NMT_DLC):
                c.send_errors += 1
            c.nmt_command = 0

        # 6. bookkeeping: overruns, the state event, telemetry, status
        if rpdo_ns > deadline + period:
            c.overruns += 1
            c.overrun_streak += 1
        else:
            c.overrun_streak = 0
            tm.last_cycle_ok_ns = rpdo_ns
        stages.count_cycle(c, old_state, t_s, events)
        stages.note_torque_off(m, c, t_s, events)
        tm.cycle = k
        tm.time_s = t_s
        tm.wake_latency_ns = woke - deadline
        tm.sync_late_ns = sync_ns - deadline
        tm.rx_ns = now - sync_ns
        tm.work_ns = rpdo_ns - sync_ns
        stages.publish(rx, m, c, mo, o, tm, ctl, shared)

        if mb.stop_loop != 0 and c.state != State.STOPPED:
            # told to leave at once: never leave the drive with torque on
            _send_rpdo1(p, io, cia402.CW_QUICK_STOP, 0)
        if c.state == State.STOPPED or mb.stop_loop != 0:
            stages.publish_stopped(shared)
            return int(c.cycles)

        # the next deadline; if this cycle ran past it, skip the missed ones (no burst)
        k += 1
        after = now_ns(io.ts)
        if after >= origin + k * period:
            skipped = (after - origin) // period + 1 - k
            k += skipped
            c.missed_cycles += skipped
            c.overruns += skipped  # a stall of n periods is n overruns in a row
            c.overrun_streak += skipped
