"""The stall watch: when the simulator did not run as firmware would, and for how long.

A drive's firmware answers every SYNC within its cycle; this simulator is a process that the
machine can stop (another process on its CPU, the hypervisor, a page fault). When the master
then faults on missing PDOs, the question is whose stall it was: the simulator's (it woke
late, or a pass of its loop took long), the master's or the transport's (no SYNC arrived
for a while), the bus's backlog (SYNCs queued behind each other, answered only the newest:
cycle.py's catch-up), or none of these and yet the answers left late, SYNC after SYNC
(the last TPDO of a SYNC out later than the daemon's receive window, ``daemon.rx_window_s``,
after the SYNC came: a CPU given in slices shorter than a stall, or the wire model's queue).
The cycle measures all five at no cost worth counting (a clock read per pass, vDSO, ~25 ns;
an order number compared per frame sent), keeps the worst of each in its counters, and
hands each one of ``stall_report_ns`` or more (default :data:`STALL_REPORT_NS`; for stale
SYNCs and late answers, that many SYNC periods of them) to the Python side through the
event ring, which writes a line of it on stderr with its time (:func:`describe_stall`); at
exit the simulator writes its counters (:func:`format_counters`). tools/soak.py puts both
in its report.
"""

from __future__ import annotations

from collections.abc import Mapping

from firmware_sim.events import push_event
from firmware_sim.layout import EV_STALL, SimArrays, cyclic

__all__ = [
    "STALL_LATE_ANSWERS",
    "STALL_PASS",
    "STALL_REPORT_NS",
    "STALL_STALE_SYNCS",
    "STALL_SYNC_GAP",
    "STALL_WAKE",
    "answer_queued",
    "describe_stall",
    "format_counters",
    "frame_sent",
    "passed",
    "stale",
    "sync_gap",
    "woke",
]

STALL_WAKE = 1  # woke this long after its deadline: the thread was not run (CPU, machine)
STALL_PASS = 2  # one pass of the loop took this long: stopped in the middle of it
STALL_SYNC_GAP = 3  # this long between two SYNCs heard: the master's or the transport's stall
STALL_STALE_SYNCS = 4  # this many SYNCs queued behind a newer one (skipped, not answered)
STALL_LATE_ANSWERS = 5  # this many SYNCs in a row whose TPDOs left after ``answer_late_ns``
STALL_REPORT_NS = 5_000_000  # 5 SYNC periods, a fifth of the bench profile's PDO-missing limit

COUNTERS = (
    "syncs",
    "stale_syncs",
    "frames_in",
    "frames_out",
    "send_errors",
    "receive_errors",
    "python_drops",
    "queue_drops",
    "stalls",
    "wake_late_max_ns",
    "pass_max_ns",
    "sync_gap_max_ns",
    "late_answers",
    "late_run_max",
    "answer_max_ns",
)


@cyclic
def _report(a: SimArrays, kind: int, amount: int, at_ns: int) -> None:  # pragma: no cover
    a.cycle[0].stalls += 1
    push_event(a, EV_STALL, kind, amount, at_ns)


@cyclic
def _over(a: SimArrays, amount_ns: int) -> bool:  # pragma: no cover - jitted
    limit = a.cycle[0].stall_report_ns
    return bool(limit > 0 and amount_ns >= limit)


@cyclic
def _measured(
    a: SimArrays, kind: int, amount_ns: int, worst_ns: int, at_ns: int
) -> int:  # pragma: no cover - jitted
    """Report ``amount_ns`` if it reaches the threshold; the new worst."""
    if _over(a, amount_ns):
        _report(a, kind, amount_ns, at_ns)
    return max(worst_ns, amount_ns)


@cyclic
def woke(a: SimArrays, deadline_ns: int, now_ns: int) -> None:  # pragma: no cover - jitted
    """The cycle's wait for ``deadline_ns`` ended at ``now_ns``."""
    c = a.cycle[0]
    c.wake_late_max_ns = _measured(a, STALL_WAKE, now_ns - deadline_ns, c.wake_late_max_ns, now_ns)


@cyclic
def passed(a: SimArrays, start_ns: int, end_ns: int) -> None:  # pragma: no cover - jitted
    """One pass of the loop (mailbox, receive, timers, transmit) ran from start to end."""
    c = a.cycle[0]
    c.pass_max_ns = _measured(a, STALL_PASS, end_ns - start_ns, c.pass_max_ns, end_ns)


@cyclic
def sync_gap(a: SimArrays, gap_ns: int, now_ns: int) -> None:  # pragma: no cover - jitted
    """A SYNC heard ``gap_ns`` after the one before it."""
    c = a.cycle[0]
    c.sync_gap_max_ns = _measured(a, STALL_SYNC_GAP, gap_ns, c.sync_gap_max_ns, now_ns)


@cyclic
def stale(a: SimArrays, count: int, now_ns: int) -> None:  # pragma: no cover - jitted
    """``count`` SYNCs were read queued behind a newer one and skipped: reported when they
    stand for ``stall_report_ns`` or more of the measured SYNC period."""
    if count > 0 and _over(a, int(count * a.cycle[0].sync_period_ns)):
        _report(a, STALL_STALE_SYNCS, count, now_ns)


@cyclic
def _answered(a: SimArrays, latency_ns: int, now_ns: int) -> None:  # pragma: no cover
    c = a.cycle[0]
    c.answer_max_ns = max(c.answer_max_ns, latency_ns)
    if c.answer_late_ns > 0 and latency_ns > c.answer_late_ns:
        c.late_answers += 1
        c.late_run += 1
        c.late_run_max = max(c.late_run_max, c.late_run)
        return
    if c.late_run > 0 and _over(a, int(c.late_run * c.sync_period_ns)):
        _report(a, STALL_LATE_ANSWERS, c.late_run, now_ns)
    c.late_run = 0


@cyclic
def answer_queued(a: SimArrays, queued_before: int, now_ns: int) -> None:  # pragma: no cover
    """A SYNC was handled: its TPDOs are the frames queued since ``queued_before`` (the
    queue's order counter); an answer to the SYNC before still not out is a late one."""
    c = a.cycle[0]
    if c.answer_open:
        _answered(a, now_ns - c.answer_sync_ns, now_ns)
    c.answer_open = c.queued - queued_before
    c.answer_first = queued_before + 1
    c.answer_last = c.queued
    c.answer_sync_ns = now_ns


@cyclic
def frame_sent(a: SimArrays, order: int, now_ns: int) -> None:  # pragma: no cover - jitted
    """The frame of queue order ``order`` went to the socket; the last of the SYNC's TPDOs
    (whatever order arbitration or a delay gave them): the answer is out."""
    c = a.cycle[0]
    if c.answer_open > 0 and c.answer_first <= order <= c.answer_last:
        c.answer_open -= 1
        if c.answer_open == 0:
            _answered(a, now_ns - c.answer_sync_ns, now_ns)


def describe_stall(kind: int, amount: int, at_ns: int, started_ns: int) -> str:
    """One line for the log: what, how much, when (since start-up, and CLOCK_MONOTONIC so
    that another process's log can be matched against it)."""
    ms = amount / 1e6
    what = {
        STALL_WAKE: f"the cycle woke {ms:.1f} ms after its deadline",
        STALL_PASS: f"one pass of the cycle took {ms:.1f} ms",
        STALL_SYNC_GAP: f"no SYNC heard for {ms:.1f} ms",
        STALL_STALE_SYNCS: f"{amount} SYNC{'s were' if amount != 1 else ' was'} queued behind "
        "a newer one (not answered)",
        STALL_LATE_ANSWERS: f"{amount} SYNCs in a row answered late (their TPDOs out after "
        "the daemon's receive window)",
    }.get(kind, f"stall of kind {kind}, {amount}")
    return (
        f"stall: {what} at t {(at_ns - started_ns) / 1e9:.3f} s "
        f"(CLOCK_MONOTONIC {at_ns / 1e9:.3f} s)"
    )


def format_counters(counters: Mapping[str, int], report_ns: int) -> str:
    """The cycle's counters at exit, one line."""
    c = counters
    return (
        f"counters: SYNCs {c['syncs']} (stale {c['stale_syncs']}), frames in "
        f"{c['frames_in']} out {c['frames_out']}, send errors {c['send_errors']}, receive "
        f"errors {c['receive_errors']}, ring drops {c['python_drops']}, queue drops "
        f"{c['queue_drops']}; stalls of {report_ns / 1e6:g} ms or more {c['stalls']}; "
        f"longest: late wake {c['wake_late_max_ns'] / 1e6:.2f} ms, pass "
        f"{c['pass_max_ns'] / 1e6:.2f} ms, SYNC gap {c['sync_gap_max_ns'] / 1e6:.2f} ms; "
        f"SYNCs answered late {c['late_answers']} (most in a row {c['late_run_max']}), "
        f"slowest answer {c['answer_max_ns'] / 1e6:.2f} ms"
    )
