"""CiA 301 heartbeat (7.2.8.3.2), in the compiled cycle: the producer (0x1017) and the
consumer (0x1016) of each node.

Producer: a heartbeat (0x700 + node-id, the NMT state) every 0x1017 ms; a new time takes
effect at once (device.write_object); after a stall no burst, the next one period after now.
Consumer: monitoring of a node starts at its first heartbeat (CiA 301); a timeout is one
event (the application's ``heartbeat_lost``: the drive's reaction is 0x6007), then it waits
for the next heartbeat. The entries are parsed by the Python side (node.py) and taken by
the cycle with the PDO tables.
"""

from __future__ import annotations

from firmware_sim.device import heartbeat_lost
from firmware_sim.layout import (
    KIND_HEARTBEAT,
    MAX_CONSUMERS,
    NEVER_NS,
    O_HEARTBEAT_MS,
    O_HEARTBEAT_SILENT,
    O_SILENT,
    SCRATCH_CONSUMERS,
    SimArrays,
    cyclic,
)
from firmware_sim.wire import enqueue
from kneectl.bus.layout import HEARTBEAT_BASE

__all__ = ["check", "disarm", "heard", "next_check_ns", "produce", "take_consumers"]



@cyclic
def produce(a: SimArrays, node: int, now_ns: int) -> None:  # pragma: no cover - jitted
    n = a.nodes[node]
    if now_ns < n.heartbeat_next_ns:
        return
    if not (a.obj[node, O_SILENT] or a.obj[node, O_HEARTBEAT_SILENT]):
        cob = HEARTBEAT_BASE + n.node_id
        enqueue(a.cycle, a.queue, node, KIND_HEARTBEAT, cob, 1, n.nmt, now_ns)
    period_ns = int(a.obj[node, O_HEARTBEAT_MS]) * 1_000_000
    if period_ns <= 0:
        n.heartbeat_next_ns = NEVER_NS
        return
    n.heartbeat_next_ns += period_ns
    if n.heartbeat_next_ns <= now_ns:  # fell behind (stall): no burst of heartbeats
        n.heartbeat_next_ns = now_ns + period_ns


@cyclic
def heard(a: SimArrays, node: int, node_id: int, now_ns: int) -> None:  # pragma: no cover
    """A heartbeat (or boot-up) of ``node_id``: (re)arms the monitoring of it."""
    for i in range(MAX_CONSUMERS):
        e = a.consumers[node, i]
        if e.node_id == node_id and e.timeout_ns > 0:
            e.seen_ns = now_ns


@cyclic
def check(a: SimArrays, node: int, now_ns: int) -> None:  # pragma: no cover - jitted
    for i in range(MAX_CONSUMERS):
        e = a.consumers[node, i]
        if e.seen_ns >= 0 and now_ns >= e.seen_ns + e.timeout_ns:
            e.seen_ns = -1  # waits for the next heartbeat
            heartbeat_lost(a, node, e.node_id, now_ns)


@cyclic
def next_check_ns(a: SimArrays, node: int) -> int:  # pragma: no cover - jitted
    deadline = NEVER_NS
    for i in range(MAX_CONSUMERS):
        e = a.consumers[node, i]
        if e.seen_ns >= 0:
            deadline = min(deadline, e.seen_ns + e.timeout_ns)
    return deadline


@cyclic
def take_consumers(a: SimArrays, node: int) -> None:  # pragma: no cover - jitted
    """The staged 0x1016 entries become the ones in use; a node still monitored stays armed."""
    seen = a.scratch[SCRATCH_CONSUMERS : SCRATCH_CONSUMERS + MAX_CONSUMERS]
    for i in range(MAX_CONSUMERS):
        new = a.consumers_staged[node, i]
        seen[i] = -1
        for j in range(MAX_CONSUMERS):
            old = a.consumers[node, j]
            if new.timeout_ns > 0 and old.node_id == new.node_id and old.seen_ns >= 0:
                seen[i] = old.seen_ns
    for i in range(MAX_CONSUMERS):
        a.consumers[node, i] = a.consumers_staged[node, i]
        a.consumers[node, i].seen_ns = seen[i]


@cyclic
def disarm(a: SimArrays, node: int) -> None:  # pragma: no cover - jitted
    for i in range(MAX_CONSUMERS):
        a.consumers[node, i].seen_ns = -1
