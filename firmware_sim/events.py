"""The event ring, cycle to Python: what the cycle cannot do itself because it needs a Python
object (0x1003's error history) or a file (the stall report), passed on as rows of int64
(firmware_sim/layout.py: EV_*) that the Python side drains (runtime.Simulator)."""

from __future__ import annotations

from firmware_sim.layout import EV_A, EV_B, EV_KIND, EV_NODE, RING_ROWS, SimArrays, cyclic

__all__ = ["push_event"]


@cyclic
def push_event(
    a: SimArrays, kind: int, node: int, value: int, value_b: int
) -> None:  # pragma: no cover - jitted
    head = a.events_head
    if head[0] - head[1] >= RING_ROWS:
        return  # Python has not drained 256 events: it is gone or stuck; the bus goes on
    row = a.events[head[0] % RING_ROWS]
    row[EV_KIND] = kind
    row[EV_NODE] = node
    row[EV_A] = value
    row[EV_B] = value_b
    head[0] += 1
