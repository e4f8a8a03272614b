"""The simulator's cyclic path: one numba function that runs until it is stopped, GIL
released, on its own thread (SCHED_FIFO where permitted: firmware_sim/runtime.py).

Each pass:

1. a request in the mailbox from the Python side (an SDO write, an NMT command, new PDO
   tables: ``execute``), and the frames it wants sent (SDO answers, boot-up);
2. every frame waiting in the socket (kneectl.bus.native, decoded by kneectl.bus.frames):
   a SYNC is answered at once (below), an RPDO kept for the next SYNC, a heartbeat arms the
   consumer, an NMT command changes the state (a reset is finished by the Python side), an
   SDO request goes to the Python side through a ring;
3. the timers: the SYNC-lost watch, the idle physics tick, the heartbeats produced and
   watched (0x1017, 0x1016: the drive stops by itself when the master's heartbeat is gone),
   event-driven TPDOs;
4. the frames whose time on the wire has come (firmware_sim/wire.py) to the socket;
5. ``ppoll`` on the socket and the wake-up eventfd until the next of those deadlines.

Around it the stall watch (firmware_sim/stalls.py) times the pass, the wake-up against its
deadline, and the gap between SYNCs, so that the simulator tells when it did not run as
firmware would.

At a SYNC: the leg is integrated to the SYNC's time, the live objects are read from it, the
synchronous TPDOs are packed as the master mapped them and queued, and only then do the
RPDOs received since the previous SYNC take effect and the drive computes the torque for
the next period (so an RPDO sent after SYNC k acts from SYNC k+1 and shows in the TPDO of
SYNC k+2).

A SYNC with another SYNC already queued behind it is stale: the process fell behind the
bus (short of CPU, or stopped by the machine), and answering it now would hand the master
an old SYNC's TPDOs as this one's and apply its torque periods late, every period until the
queue drains (measured in a soak: 27-39 periods behind for half a second). A real drive
answers every SYNC within its cycle or not at all; so on reading a SYNC the cycle reads
what is queued behind it and answers only the newest SYNC, handling every other frame in
order (``stale_syncs`` counts the skipped ones).

On udp_multicast a bus receives its own frames: the cycle drops every frame whose COB-ID one
of its nodes transmits, and delivers its own frames to its other node itself, as a real bus
would (node 1 hears node 2's heartbeat).

Nothing here allocates, takes a lock or touches a Python object.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numba import types

from firmware_sim import device, drive, heartbeat, pdo, stalls
from firmware_sim.frames import (
    NMT_ENTER_PRE_OPERATIONAL,
    NMT_RESET_COMMUNICATION,
    NMT_RESET_NODE,
    NMT_START,
    NMT_STOP,
    STATE_BOOTUP,
    STATE_OPERATIONAL,
    STATE_PRE_OPERATIONAL,
    STATE_STOPPED,
)
from firmware_sim.layout import (
    ARRIVED,
    CATCH_UP_FRAMES,
    DRIVE,
    FRAME_WORDS,
    KIND_PYTHON,
    NEVER_NS,
    NODES,
    O_CYCLE_PERIOD_US,
    O_ERROR_REGISTER,
    O_HEARTBEAT_MS,
    QUEUE_ROWS,
    RING_ROWS,
    ROUTE_HEARTBEAT,
    ROUTE_OWN,
    ROUTE_PYTHON,
    ROUTE_RPDO,
    ROUTE_SYNC,
    RX_COB,
    RX_DATA,
    RX_DLC,
    RX_TIME_NS,
    SCRATCH_EVENTFD,
    TX_COB,
    TX_DATA,
    TX_DLC,
    TX_NODE,
    SimArrays,
    cyclic,
)
from firmware_sim.physics import advance_leg
from firmware_sim.wire import due, enqueue, heard, wake_ns
from kneectl.bus import frames as fr
from kneectl.bus.layout import HEARTBEAT_BASE, NMT_COB
from kneectl.bus.native import (
    c_ppoll,
    clock_offset_ns,
    now_ns,
    received_at_ns,
    recv_bytes,
    send_bytes,
)

__all__ = [
    "COMMAND_ENTER_BOOTUP",
    "COMMAND_NMT",
    "COMMAND_REFRESH",
    "COMMAND_RESET_APPLICATION",
    "COMMAND_TABLES",
    "COMMAND_WRITE",
    "execute",
    "run_cycle",
]

# --- the mailbox's commands (runtime.py's Link sends them) -----------------------------------
COMMAND_WRITE = 1  # node, slot, value, arg = device.SOURCE_*: store an object, the device reacts
COMMAND_REFRESH = 2  # node: the leg to now, the live objects read
COMMAND_NMT = 3  # node, arg = new state; value 1: the first heartbeat one period from now
COMMAND_ENTER_BOOTUP = 4  # node: an NMT reset begins
COMMAND_RESET_APPLICATION = 5  # node: NMT reset node, the device restarts
COMMAND_TABLES = 6  # node: take its staged PDO tables and 0x1016 entries, and the routes

_i32, _intp, _uintp, _vp = types.int32, types.intp, types.uintp, types.voidptr
c_read: Any = types.ExternalFunction("read", _intp(_i32, _vp, _uintp))
c_write: Any = types.ExternalFunction("write", _intp(_i32, _vp, _uintp))

MAX_WAIT_NS = 50_000_000  # longest sleep: how soon a stop request is seen at the latest
POLL_SOCKET_REVENTS = 6  # struct pollfd: int fd, short events, short revents
POLL_WAKE_REVENTS = 14
ROUTE_SYNC_ANY = ROUTE_SYNC | (ROUTE_SYNC << 1)


# --- small helpers --------------------------------------------------------------------------


@cyclic
def _clock(a: SimArrays) -> int:  # pragma: no cover - jitted
    """CLOCK_MONOTONIC, ns. Also a compiler barrier: stores before a call to libc are not
    moved after it (the other thread reads them in this order)."""
    t: int = now_ns(a.scratch)
    return t


@cyclic
def _notify(a: SimArrays) -> None:  # pragma: no cover - jitted
    """Wake the Python side (an eventfd: the counter adds up, one read clears it)."""
    fd = a.cycle[0].notify_fd
    if fd >= 0:
        a.scratch[SCRATCH_EVENTFD] = 1
        c_write(fd, a.scratch[SCRATCH_EVENTFD:].ctypes.data, 8)


@cyclic
def _data_word(frame: np.ndarray) -> int:  # pragma: no cover - jitted
    word = 0
    for i in range(8):
        word |= (frame[fr.F_DATA + i] & 0xFF) << (8 * i)
    return word


# --- NMT ----------------------------------------------------------------------------------


@cyclic
def set_nmt(a: SimArrays, node: int, state: int, now_ns: int) -> None:  # pragma: no cover
    """A new NMT state. Leaving OPERATIONAL: pending RPDOs and queued TPDOs are forgotten,
    and the drive stops as 0x605A says (drive.nmt_changed)."""
    n = a.nodes[node]
    old = n.nmt
    if old == state:
        return
    n.nmt = state
    if state != STATE_OPERATIONAL:
        pdo.stop_pdos(a, node)
    device.nmt_changed(a, node, old, state, now_ns)


@cyclic
def _enter_bootup(a: SimArrays, node: int, now_ns: int) -> None:  # pragma: no cover - jitted
    """An NMT reset begins: the node is silent until the Python side has restored its
    parameters and sends the boot-up."""
    set_nmt(a, node, STATE_BOOTUP, now_ns)
    a.nodes[node].heartbeat_next_ns = NEVER_NS
    heartbeat.disarm(a, node)


@cyclic
def _nmt_command(a: SimArrays, dlc: int, word: int, now_ns: int) -> None:  # pragma: no cover
    """An NMT module-control frame, in order with the frames around it (a SYNC right after an
    NMT start is answered): the state changes here; a reset goes on to the Python side."""
    if dlc != 2:
        return
    command = word & 0xFF
    target = (word >> 8) & 0xFF
    for node in range(NODES):
        if target != 0 and target != a.nodes[node].node_id:
            continue
        if command == NMT_START:
            set_nmt(a, node, STATE_OPERATIONAL, now_ns)
        elif command == NMT_STOP:
            set_nmt(a, node, STATE_STOPPED, now_ns)
        elif command == NMT_ENTER_PRE_OPERATIONAL:
            set_nmt(a, node, STATE_PRE_OPERATIONAL, now_ns)
        elif command in (NMT_RESET_NODE, NMT_RESET_COMMUNICATION):
            _enter_bootup(a, node, now_ns)


# --- the mailbox -------------------------------------------------------------------------------


@cyclic
def execute(a: SimArrays, now_ns: int) -> int:  # pragma: no cover - jitted
    """Carry out the mailbox's request; its result."""
    mb = a.mailbox[0]
    node = mb.node
    command = mb.command
    n = a.nodes[node]
    if command == COMMAND_WRITE:
        return 1 if device.write_object(a, node, mb.slot, mb.value, mb.arg, now_ns) else 0
    if command == COMMAND_REFRESH:
        device.refresh_now(a, node, now_ns)
        return 1
    if command == COMMAND_NMT:
        set_nmt(a, node, mb.arg, now_ns)
        if mb.value:
            period_ns = int(a.obj[node, O_HEARTBEAT_MS]) * 1_000_000
            n.heartbeat_next_ns = now_ns + period_ns if period_ns > 0 else NEVER_NS
        return 1
    if command == COMMAND_ENTER_BOOTUP:
        _enter_bootup(a, node, now_ns)
        return 1
    if command == COMMAND_RESET_APPLICATION:
        a.obj[node, O_ERROR_REGISTER] = 0.0
        device.reset_application(a, node)
        return 1
    if command == COMMAND_TABLES:
        pdo.take_tables(a, node)
        heartbeat.take_consumers(a, node)
        for cob in range(a.routes.shape[0]):
            a.routes[cob] = a.routes_staged[cob]
        return 1
    return 0


@cyclic
def _mailbox(a: SimArrays, now_ns: int) -> None:  # pragma: no cover - jitted
    mb = a.mailbox[0]
    seq = mb.seq
    if seq == mb.ack:
        return
    _clock(a)  # barrier: the request's fields are read after its sequence number
    mb.result = execute(a, now_ns)
    _clock(a)  # barrier: the result is stored before the acknowledgement
    mb.ack = seq
    _notify(a)


@cyclic
def _take_tx_ring(a: SimArrays, now_ns: int) -> None:  # pragma: no cover - jitted
    """Frames the Python side sends (SDO answers, boot-up), onto the transmit queue."""
    head = a.tx_head
    while head[1] < head[0]:
        free = 0
        for i in range(QUEUE_ROWS):
            if not a.queue[i].used:
                free += 1
        if free == 0:
            return  # the queue is full: they wait in the ring
        row = a.tx_ring[head[1] % RING_ROWS]
        enqueue(
            a.cycle, a.queue, row[TX_NODE], KIND_PYTHON, row[TX_COB], row[TX_DLC],
            row[TX_DATA], now_ns,
        )
        head[1] += 1


# --- receive --------------------------------------------------------------------------------


@cyclic
def _control(a: SimArrays, now_ns: int) -> None:  # pragma: no cover - jitted
    drive.control(a, now_ns)
    a.cycle[0].last_tick_ns = now_ns
    for node in range(NODES):
        device.refresh(a, node)
        pdo.event_tpdos(a, node, now_ns)


@cyclic
def _sync_seen(a: SimArrays, now_ns: int) -> None:  # pragma: no cover - jitted
    c = a.cycle[0]
    c.syncs += 1
    if c.last_sync_ns >= 0:
        stalls.sync_gap(a, now_ns - c.last_sync_ns, now_ns)
        interval = float(now_ns - c.last_sync_ns)
        if c.sync_period_ns == 0.0:
            c.sync_period_ns = interval
        elif interval < 4.0 * c.sync_period_ns:  # a gap is not a new period
            c.sync_period_ns = 0.9 * c.sync_period_ns + 0.1 * interval
    c.last_sync_ns = now_ns
    if a.drive[0].sync_lost:
        drive.set_sync_lost(a, False)


@cyclic
def _on_sync(a: SimArrays, route: int, now_ns: int) -> None:  # pragma: no cover - jitted
    advance_leg(a.plant, a.leg, a.leg_state, now_ns)
    queued_before = a.cycle[0].queued
    for node in range(NODES):
        if route & (ROUTE_SYNC << node):
            device.refresh(a, node)
            pdo.sync_tpdos(a, node, now_ns)
    stalls.answer_queued(a, queued_before, now_ns)
    _sync_seen(a, now_ns)
    for node in range(NODES):
        if route & (ROUTE_SYNC << node):
            pdo.apply_pending(a, node, now_ns)
    _control(a, now_ns)


@cyclic
def _deliver(
    a: SimArrays, route: int, cob: int, dlc: int, word: int, skip_node: int, now_ns: int
) -> None:  # pragma: no cover - jitted
    """RPDOs and heartbeats to the nodes that consume them (not to ``skip_node``)."""
    for node in range(NODES):
        if node == skip_node:
            continue
        if route & (ROUTE_RPDO << node):
            k = pdo.find_rpdo(a, node, cob)
            if k >= 0:
                pdo.receive_rpdo(a, node, k, dlc, word, now_ns)
        if route & (ROUTE_HEARTBEAT << node):
            heartbeat.heard(a, node, cob - HEARTBEAT_BASE, now_ns)


@cyclic
def _to_python(
    a: SimArrays, cob: int, dlc: int, word: int, now_ns: int
) -> None:  # pragma: no cover - jitted
    head = a.rx_head
    if head[0] - head[1] >= RING_ROWS:
        a.cycle[0].python_drops += 1
        return
    row = a.rx_ring[head[0] % RING_ROWS]
    row[RX_COB] = cob
    row[RX_DLC] = dlc
    row[RX_DATA] = word
    row[RX_TIME_NS] = now_ns
    _clock(a)  # barrier: the row before the head
    head[0] += 1
    _notify(a)


@cyclic
def _route(a: SimArrays, frame: np.ndarray) -> int:  # pragma: no cover - jitted
    """The route of a decoded frame; 0 for what no node takes (error, extended, remote)."""
    if frame[fr.F_FLAGS]:
        return 0
    return int(a.routes[frame[fr.F_ID] & 0x7FF])


@cyclic
def _clock_offset(a: SimArrays) -> int:  # pragma: no cover - jitted
    """The real-time clock's offset for :func:`_arrived` (0 where the socket has no receive
    times: not needed, not read)."""
    return clock_offset_ns(a.scratch) if a.cycle[0].receive_times else 0


@cyclic
def _arrived(a: SimArrays, now_ns: int, offset_ns: int) -> int:  # pragma: no cover - jitted
    """When the frame just read reached the socket: the kernel's receive time where the
    socket has them, else ``now_ns``. What the wire model counts a heard frame from: frames
    read in one go after a stall came one by one, and counting each from the moment of the
    read stacked their bit times behind it (1.05 ms for 7 SYNC-RPDO pairs, test_wire.py).
    One system call per frame (the clocks' offset is read once per pass)."""
    c = a.cycle[0]
    if c.receive_times == 0:
        return now_ns
    return received_at_ns(c.fd, a.scratch, now_ns, offset_ns)


@cyclic
def _dispatch(
    a: SimArrays, frame: np.ndarray, now_ns: int, arrived_ns: int
) -> None:  # pragma: no cover - jitted
    flags = frame[fr.F_FLAGS]
    if flags & fr.FLAG_ERROR:
        return  # python-can's error frames are no frames on the wire
    dlc = int(frame[fr.F_DLC])
    route = _route(a, frame)
    if route & ROUTE_OWN:
        return  # our own frame back (udp_multicast): it had its wire time when sent
    heard(a.cycle, arrived_ns, dlc, (flags & fr.FLAG_EXTENDED) != 0)
    if route == 0:
        return
    cob = int(frame[fr.F_ID])
    word = _data_word(frame)
    if route & ROUTE_SYNC_ANY:
        _on_sync(a, route, now_ns)
        return
    if cob == NMT_COB:
        _nmt_command(a, dlc, word, now_ns)
    if route & ROUTE_PYTHON:
        _to_python(a, cob, dlc, word, now_ns)
    _deliver(a, route, cob, dlc, word, -1, now_ns)


@cyclic
def _is_sync(a: SimArrays, frame: np.ndarray) -> bool:  # pragma: no cover - jitted
    route = _route(a, frame)
    return (route & ROUTE_SYNC_ANY) != 0 and not route & ROUTE_OWN


@cyclic
def _catch_up(
    a: SimArrays, first_ns: int, first_arrived_ns: int, offset_ns: int
) -> None:  # pragma: no cover - jitted
    """``a.frame`` is a SYNC: read what is queued behind it without waiting, answer only the
    newest SYNC of them, handle every other frame in order."""
    c = a.cycle[0]
    batch = a.batch
    for i in range(FRAME_WORDS):
        batch[0, i] = a.frame[i]
    batch[0, ARRIVED] = first_arrived_ns
    count = 1
    newest = 0
    while count < CATCH_UP_FRAMES:
        n = recv_bytes(c.fd, a.io)
        if n < 0:
            break
        row = batch[count, :FRAME_WORDS]
        if fr.decode_frame(c.wire, a.io, n, row) != fr.DECODED:
            c.receive_errors += 1
            continue
        c.frames_in += 1
        batch[count, ARRIVED] = _arrived(a, _clock(a), offset_ns)
        if _is_sync(a, row):
            newest = count
        count += 1
    skipped = 0
    for i in range(count):
        row = batch[i, :FRAME_WORDS]
        now = first_ns if i == 0 else _clock(a)
        arrived = min(int(batch[i, ARRIVED]), now)
        if i < newest and _is_sync(a, row):
            skipped += 1
            heard(a.cycle, arrived, int(row[fr.F_DLC]), False)
        else:
            _dispatch(a, row, now, arrived)
    c.stale_syncs += skipped
    stalls.stale(a, skipped, first_ns)


@cyclic
def _receive(a: SimArrays) -> None:  # pragma: no cover - jitted
    """Every frame waiting in the socket, without blocking."""
    c = a.cycle[0]
    offset = 0
    first = True
    while True:
        n = recv_bytes(c.fd, a.io)
        if n < 0:
            return
        now = _clock(a)
        if fr.decode_frame(c.wire, a.io, n, a.frame) != fr.DECODED:
            c.receive_errors += 1  # e.g. a datagram on the port that is no frame
            continue
        c.frames_in += 1
        if first:
            offset = _clock_offset(a)
            first = False
        arrived = _arrived(a, now, offset)
        if _is_sync(a, a.frame):
            _catch_up(a, now, arrived, offset)
        else:
            _dispatch(a, a.frame, now, arrived)


# --- timers ---------------------------------------------------------------------------------


@cyclic
def _sync_lost_at(a: SimArrays) -> int:  # pragma: no cover - jitted
    c = a.cycle[0]
    cycle_us = a.obj[DRIVE, O_CYCLE_PERIOD_US]
    period_ns = cycle_us * 1000.0 if cycle_us else c.sync_period_ns
    if c.last_sync_ns < 0 or period_ns <= 0.0 or a.drive[0].sync_lost:
        return NEVER_NS
    return int(c.last_sync_ns + c.sync_lost_periods * period_ns)


@cyclic
def _service(a: SimArrays, now_ns: int) -> None:  # pragma: no cover - jitted
    c = a.cycle[0]
    if now_ns >= _sync_lost_at(a):
        drive.set_sync_lost(a, True)
    if now_ns >= c.last_tick_ns + c.idle_tick_ns:
        advance_leg(a.plant, a.leg, a.leg_state, now_ns)
        _control(a, now_ns)
    for node in range(NODES):
        heartbeat.produce(a, node, now_ns)
        heartbeat.check(a, node, now_ns)
        if now_ns >= pdo.next_event_ns(a, node):
            device.refresh(a, node)
            pdo.event_tpdos(a, node, now_ns)


@cyclic
def _next_deadline(a: SimArrays) -> int:  # pragma: no cover - jitted
    c = a.cycle[0]
    deadline: int = min(c.last_tick_ns + c.idle_tick_ns, _sync_lost_at(a))
    deadline = min(deadline, wake_ns(a.cycle, a.queue))
    for node in range(NODES):
        deadline = min(deadline, a.nodes[node].heartbeat_next_ns)
        deadline = min(deadline, heartbeat.next_check_ns(a, node))
        deadline = min(deadline, pdo.next_event_ns(a, node))
    return deadline


# --- transmit -------------------------------------------------------------------------------


@cyclic
def _send_frame(a: SimArrays, cob: int, dlc: int, word: int) -> None:  # pragma: no cover
    c = a.cycle[0]
    for i in range(8):
        a.tx_bytes[i] = (word >> (8 * i)) & 0xFF
    n = fr.encode_frame(c.wire, cob, dlc, a.tx_bytes, a.io_out)
    if send_bytes(c.fd, a.io_out, n, a.send_addr, c.addr_len):
        c.frames_out += 1
    else:
        c.send_errors += 1


@cyclic
def _transmit(a: SimArrays, now_ns: int) -> None:  # pragma: no cover - jitted
    while True:
        row = due(a.cycle, a.queue, now_ns)
        if row < 0:
            return
        r = a.queue[row]
        cob, dlc, word, sender, order = r.cob, r.dlc, r.data, r.node, r.order
        r.used = 0
        _send_frame(a, cob, dlc, word)
        stalls.frame_sent(a, order, now_ns)
        route = int(a.routes[cob & 0x7FF])
        _deliver(a, route, cob, dlc, word, sender, now_ns)  # node 1 hears node 2


# --- the loop -------------------------------------------------------------------------------


@cyclic
def _wait(a: SimArrays, timeout_ns: int) -> None:  # pragma: no cover - jitted
    """Until a frame comes, the Python side wakes us, or ``timeout_ns`` passed (at most
    MAX_WAIT_NS)."""
    c = a.cycle[0]
    ts = a.scratch
    timeout_ns = max(0, min(timeout_ns, MAX_WAIT_NS))
    ts[0] = timeout_ns // 1_000_000_000
    ts[1] = timeout_ns % 1_000_000_000
    p = a.pollfds
    p[POLL_SOCKET_REVENTS] = p[POLL_SOCKET_REVENTS + 1] = 0
    p[POLL_WAKE_REVENTS] = p[POLL_WAKE_REVENTS + 1] = 0
    nfds = 2 if c.wake_fd >= 0 else 1
    if c_ppoll(p.ctypes.data, nfds, ts.ctypes.data, 0) > 0 and p[POLL_WAKE_REVENTS]:
        c_read(c.wake_fd, a.scratch[SCRATCH_EVENTFD:].ctypes.data, 8)


@cyclic
def _idle(a: SimArrays) -> bool:  # pragma: no cover - jitted
    """Nothing to do but wait for a timer (the in-process tests' end of a step)."""
    if a.mailbox[0].seq != a.mailbox[0].ack or a.tx_head[1] < a.tx_head[0]:
        return False
    for i in range(QUEUE_ROWS):
        if a.queue[i].used:
            return False
    p = a.pollfds
    p[POLL_SOCKET_REVENTS] = p[POLL_SOCKET_REVENTS + 1] = 0
    a.scratch[0] = a.scratch[1] = 0
    return bool(c_ppoll(p.ctypes.data, 1, a.scratch.ctypes.data, 0) == 0)


@cyclic
def run_cycle(a: SimArrays) -> int:  # pragma: no cover - jitted
    """Run until ``cycle.stop`` is set (or, with ``cycle.until_idle``, until nothing waits);
    the number of passes."""
    c = a.cycle[0]
    passes = 0
    woken_by = -1  # the deadline of the last wait (-1: it did not wait)
    while not c.stop:
        start = _clock(a)
        if woken_by >= 0:
            stalls.woke(a, woken_by, start)
        _mailbox(a, start)
        _take_tx_ring(a, start)
        _receive(a)
        now = _clock(a)
        _service(a, now)
        _transmit(a, now)
        now = _clock(a)
        stalls.passed(a, start, now)
        passes += 1
        if c.until_idle and _idle(a):
            break
        wait = min(_next_deadline(a) - now, MAX_WAIT_NS)
        woken_by = -1
        if wait > 0:
            woken_by = now + wait
            _wait(a, wait)
    return passes
