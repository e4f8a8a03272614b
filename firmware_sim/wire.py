"""The CAN wire model: a frame occupies the bus for its bit time, and only one at a time.

udp_multicast and vcan deliver a frame in microseconds; a real bus at 1 Mbit/s takes about
a tenth of a millisecond per frame, and a cycle's SYNC, three TPDOs and RPDO1 take about
0.48 ms (BRIEF §3). So that the simulator's timing is a real bus's, every frame it sends goes
through this model (on by default; ``firmware-sim --no-wire-time`` turns it off):

* a frame's time on the wire is its **worst-case bit count** at ``bus.bitrate``: 55 + 10·n
  bits for a standard frame with n data bytes, 80 + 10·n for an extended one
  (kneectl/bus/timing.py, BRIEF §3). Worst case rather than the stuffing the data actually
  needs: it is the bound a bus's timing is designed against, it does not depend on the
  data, and it makes the cycle's wire time a constant the config check, the tests and the
  benchmark can use (``cycle_wire_ns``);
* the bus is free again when the last frame's bits end (``bus_free_ns``); every frame heard
  (received from another node: SYNC, RPDOs, heartbeats, anything) had the bus until it
  arrived, as a receiver on a real bus gets a frame with its last bit: it ended when it came,
  or, if a frame of ours was still on the (modelled) wire, one bit time after that one. Not
  from its arrival on: the transport (udp_multicast ~100-150 µs a datagram here) already
  delivered it late, and counting its bits again after that could put the master's RPDO1
  into the next SYNC's time, each late answer making the next one late (one cause of the
  bursts of late answers of issue 12; docs/firmware_sim.md has the before/after). Where the
  transport is faster than the wire (vcan, a few µs), a frame heard on an idle bus is taken
  to have started up to its bit time before it was sent: the model is optimistic by at most
  that, on received frames only. "Arrived" is the kernel's receive time of the frame where
  the socket has one (firmware_sim/cycle.py ``_arrived``), so frames read in one go after
  a stall count from when each came, not one after the other from the read;
* frames waiting to be sent arbitrate as on CAN: when the bus becomes free, the lowest
  COB-ID among those ready goes next (equal COB-IDs in the order queued), and once it has
  started nothing pre-empts it. It is handed to the socket when its last bit would have
  been sent, so a receiver sees it when a real bus would have delivered it.

With the model off, frames go to the socket as soon as they are ready (lowest COB-ID first
among those ready at once); the bus time is still counted for ``--monitor``'s bus load.
"""

from __future__ import annotations

import numpy as np

from firmware_sim.layout import NEVER_NS, QUEUE_ROWS, cyclic
from kneectl.bus.timing import BITS_PER_BYTE, EXTENDED_BITS, STANDARD_BITS

__all__ = [
    "cycle_wire_ns",
    "drop_pdos",
    "due",
    "enqueue",
    "frame_bits",
    "frame_ns",
    "heard",
    "wake_ns",
]

CAN_SFF_MASK = 0x7FF


@cyclic
def frame_bits(dlc: int, extended: bool) -> int:  # pragma: no cover - jitted
    """kneectl.bus.timing.frame_bits, for the cycle."""
    n = min(max(dlc, 0), 8)
    return (EXTENDED_BITS if extended else STANDARD_BITS) + BITS_PER_BYTE * n


@cyclic
def frame_ns(bitrate: int, bits: int) -> int:  # pragma: no cover - jitted
    return (bits * 1_000_000_000 + bitrate // 2) // bitrate


def cycle_wire_ns(bitrate: int, data_bytes: tuple[int, ...]) -> int:
    """The wire time of standard frames with these data lengths, back to back."""
    return sum(int(frame_ns(bitrate, int(frame_bits(n, False)))) for n in data_bytes)


@cyclic
def heard(cycle: np.ndarray, now_ns: int, dlc: int, extended: bool) -> None:  # pragma: no cover
    """A frame from another node arrived: its last bit was on the wire by now, or, if one of
    ours held the bus then, right after that one's."""
    c = cycle[0]
    t = frame_ns(c.bitrate, frame_bits(dlc, extended))
    c.bus_busy_ns += t
    if c.wire_model:
        c.bus_free_ns = max(c.bus_free_ns + t, now_ns)


@cyclic
def enqueue(
    cycle: np.ndarray,
    queue: np.ndarray,
    node: int,
    kind: int,
    cob: int,
    dlc: int,
    data: int,
    ready_ns: int,
) -> bool:  # pragma: no cover - jitted
    """Queue a frame for the bus; False (counted) if the queue is full."""
    c = cycle[0]
    for i in range(QUEUE_ROWS):
        r = queue[i]
        if not r.used:
            c.queued += 1
            r.used = 1
            r.order = c.queued
            r.ready_ns = ready_ns
            r.cob = cob
            r.dlc = dlc
            r.data = data
            r.node = node
            r.kind = kind
            return True
    c.queue_drops += 1
    return False


@cyclic
def _winner(queue: np.ndarray, by_ns: int) -> int:  # pragma: no cover - jitted
    """Arbitration: the lowest COB-ID (then the oldest) of the frames ready by ``by_ns``."""
    best = -1
    for i in range(QUEUE_ROWS):
        r = queue[i]
        if r.used and r.ready_ns <= by_ns and (
            best < 0
            or r.cob < queue[best].cob
            or (r.cob == queue[best].cob and r.order < queue[best].order)
        ):
            best = i
    return best


@cyclic
def _earliest_ready(queue: np.ndarray) -> int:  # pragma: no cover - jitted
    earliest = NEVER_NS
    for i in range(QUEUE_ROWS):
        if queue[i].used and queue[i].ready_ns < earliest:
            earliest = queue[i].ready_ns
    return earliest


@cyclic
def due(cycle: np.ndarray, queue: np.ndarray, now_ns: int) -> int:  # pragma: no cover - jitted
    """The queue row to hand to the socket now, or -1 (``wake_ns`` says when to ask again).
    The caller sends it and frees the row (``used = 0``)."""
    c = cycle[0]
    if c.active >= 0:
        if now_ns < c.active_end_ns:
            return -1
        row = c.active
        c.active = -1
        return int(row)
    if not c.wire_model:
        row = _winner(queue, now_ns)
        if row >= 0:
            r = queue[row]
            c.bus_busy_ns += frame_ns(c.bitrate, frame_bits(r.dlc, r.cob > CAN_SFF_MASK))
        return row
    start = max(c.bus_free_ns, _earliest_ready(queue))
    if start > now_ns:
        return -1  # the bus is busy, or nothing is ready yet
    row = _winner(queue, start)
    r = queue[row]
    t = frame_ns(c.bitrate, frame_bits(r.dlc, r.cob > CAN_SFF_MASK))
    end = start + t
    c.bus_free_ns = end
    c.bus_busy_ns += t
    if end <= now_ns:
        return row
    c.active = row
    c.active_end_ns = end
    return -1


@cyclic
def wake_ns(cycle: np.ndarray, queue: np.ndarray) -> int:  # pragma: no cover - jitted
    """When the queue needs the cycle next (NEVER_NS when it is empty)."""
    c = cycle[0]
    if c.active >= 0:
        return int(c.active_end_ns)
    earliest = _earliest_ready(queue)
    if earliest >= NEVER_NS or not c.wire_model:
        return earliest
    return int(max(c.bus_free_ns, earliest))


@cyclic
def drop_pdos(
    cycle: np.ndarray, queue: np.ndarray, node: int, kind: int
) -> None:  # pragma: no cover - jitted
    """Forget a node's queued frames of one kind that are not on the wire yet (NMT: a node
    that leaves OPERATIONAL sends no more PDOs)."""
    c = cycle[0]
    for i in range(QUEUE_ROWS):
        r = queue[i]
        if r.used and r.node == node and r.kind == kind and i != c.active:
            r.used = 0
