"""The CAN wire model (firmware_sim/wire.py, kneectl/bus/timing.py): frame times, one frame
on the bus at a time, arbitration by COB-ID; the stage on plain arrays, then the cycle."""

from __future__ import annotations

import time

import numpy as np
import pytest

from firmware_sim import wire
from firmware_sim.layout import CYCLE_DT, KIND_PDO, NEVER_NS, QUEUE_DT, QUEUE_ROWS
from kneectl.bus.timing import cycle_answer_wire_s, frame_bits
from tests.firmware_sim.rig import CFG, SYNC, Rig

US = 1000  # ns


def test_worst_case_frame_bits_and_the_cycle_of_the_brief() -> None:
    assert [frame_bits(n) for n in (0, 1, 4, 8)] == [55, 65, 95, 135]
    assert frame_bits(8, extended=True) == 160
    # BRIEF §3: SYNC, RPDO1, TPDO1, TPDO2, sensor TPDO1 = 475 µs per cycle at 1 Mbit/s
    bits = sum(frame_bits(n) for n in (0, 4, 8, 4, 4))
    assert bits / 1_000_000 == pytest.approx(475e-6)
    assert cycle_answer_wire_s(1_000_000) == pytest.approx(380e-6)


class Bus:
    """The model's arrays, as the cycle holds them, at 1 Mbit/s."""

    def __init__(self, model: bool = True) -> None:
        self.cycle = np.zeros(1, CYCLE_DT)
        self.cycle[0]["bitrate"] = 1_000_000
        self.cycle[0]["wire_model"] = int(model)
        self.cycle[0]["active"] = -1
        self.queue = np.zeros(QUEUE_ROWS, QUEUE_DT)

    def queue_frame(self, cob: int, dlc: int, ready_ns: int) -> None:
        assert wire.enqueue(self.cycle, self.queue, 0, KIND_PDO, cob, dlc, 0, ready_ns)

    def drain(self, start_ns: int) -> list[tuple[int, int]]:
        """(COB-ID, time handed to the socket) of every queued frame, waking when asked."""
        out = []
        now = start_ns
        while any(self.queue["used"]):
            row = wire.due(self.cycle, self.queue, now)
            if row >= 0:
                out.append((int(self.queue[row]["cob"]), now))
                self.queue[row]["used"] = 0
                continue
            wake = wire.wake_ns(self.cycle, self.queue)
            assert now < wake < NEVER_NS
            now = wake
        return out


def test_a_sync_answered_leaves_in_cob_id_order_each_after_its_bit_time() -> None:
    bus = Bus()
    wire.heard(bus.cycle, 0, 0, False)  # the SYNC arrived at t = 0: 55 µs on the wire
    for cob, dlc in ((0x281, 4), (0x181, 8), (0x182, 4)):  # queued by the nodes in this order
        bus.queue_frame(cob, dlc, 10 * US)
    assert bus.drain(10 * US) == [(0x181, 190 * US), (0x182, 285 * US), (0x281, 380 * US)]
    assert bus.cycle[0]["bus_busy_ns"] == 380 * US


def test_a_frame_heard_meanwhile_takes_the_bus_after_the_one_on_it() -> None:
    bus = Bus()
    bus.queue_frame(0x181, 8, 0)
    assert wire.due(bus.cycle, bus.queue, 0) == -1  # on the wire until 135 µs
    wire.heard(bus.cycle, 50 * US, 4, False)  # RPDO1 from the master, sent meanwhile
    bus.queue_frame(0x182, 4, 60 * US)
    assert bus.drain(60 * US) == [(0x181, 135 * US), (0x182, 325 * US)]  # 135 + 95 + 95


def test_a_frame_heard_on_an_idle_bus_had_it_before_it_came() -> None:
    """A receiver gets a frame with its last bit: a SYNC that comes when the bus has long been
    free ended then, and the answer starts at once (not after the SYNC's 55 µs once more: the
    transport delivered it late already)."""
    bus = Bus()
    wire.heard(bus.cycle, 5000 * US, 0, False)  # the bus idle since t = 0
    assert bus.cycle[0]["bus_free_ns"] == 5000 * US
    bus.queue_frame(0x181, 8, 5000 * US)
    assert bus.drain(5000 * US) == [(0x181, 5135 * US)]


def test_a_late_rpdo_does_not_push_the_next_syncs_answer() -> None:
    """The master's RPDO1 heard 950 µs after a SYNC, the next SYNC 100 µs later: the answer
    to it starts at that SYNC, as on a real bus (the RPDO was over when it came)."""
    bus = Bus()
    wire.heard(bus.cycle, 950 * US, 4, False)  # RPDO1, late
    wire.heard(bus.cycle, 1050 * US, 0, False)  # the next SYNC
    bus.queue_frame(0x181, 8, 1050 * US)
    assert bus.drain(1050 * US) == [(0x181, 1185 * US)]


def test_a_late_cycle_sends_at_once_on_the_times_the_bus_would_have_had() -> None:
    bus = Bus()
    wire.heard(bus.cycle, 0, 0, False)
    bus.queue_frame(0x181, 8, 0)
    bus.queue_frame(0x182, 4, 0)
    # the process was stopped for a millisecond: both are overdue, nothing waits more
    assert bus.drain(1000 * US) == [(0x181, 1000 * US), (0x182, 1000 * US)]
    assert bus.cycle[0]["bus_free_ns"] == 285 * US


def test_a_delayed_frame_does_not_hold_up_a_ready_one() -> None:
    bus = Bus()
    bus.queue_frame(0x181, 8, 30_000 * US)  # a TPDO delayed by fault injection
    bus.queue_frame(0x701, 1, 0)  # a heartbeat, ready now
    assert bus.drain(0) == [(0x701, 65 * US), (0x181, 30_135 * US)]


def test_without_the_model_frames_leave_at_once_lowest_cob_id_first() -> None:
    bus = Bus(model=False)
    for cob in (0x281, 0x181, 0x182):
        bus.queue_frame(cob, 8, 0)
    assert bus.drain(5 * US) == [(0x181, 5 * US), (0x182, 5 * US), (0x281, 5 * US)]
    assert bus.cycle[0]["bus_busy_ns"] == 3 * 135 * US  # still counted for the bus load


@pytest.mark.parametrize("wire_time", [True, False])
def test_the_cycle_answers_a_sync_no_sooner_than_the_wire_allows(wire_time: bool) -> None:
    with Rig(wire_time=wire_time) as rig:
        answers = []
        for _ in range(5):
            rig.send(SYNC)
            t0 = time.perf_counter()
            sent = rig.step()
            answers.append((time.perf_counter() - t0, [s.cob_id for s in sent]))
        for took_s, cobs in answers:
            assert cobs == [0x181, 0x182, 0x281]
            if wire_time:  # a lower bound: no earlier than the three TPDOs' bits take (the
                # SYNC's were on the wire before it came)
                assert took_s >= wire.cycle_wire_ns(1_000_000, (8, 4, 4)) * 1e-9


def test_frames_read_at_once_after_a_stall_push_the_answer_back_by_their_bit_time() -> None:
    """The model's cost of a stall where frames have no receive time of their own (an AF_UNIX
    pair; udp and SocketCAN had none in the model before 2026-12-24, docs/reliability.md):
    7 stale SYNCs and the master's 7 RPDO1s, read in one catch-up with the newest SYNC, are
    counted one after the other from the moment they were read, so the answer to the
    newest SYNC leaves 1.05 ms late: past the window, for this cycle and, by the backlog,
    the next; not longer."""
    bus = Bus()
    t0 = 10_000 * US
    for _ in range(7):
        wire.heard(bus.cycle, t0, 0, False)  # a stale SYNC
        wire.heard(bus.cycle, t0, 4, False)  # the RPDO1 sent after it
    wire.heard(bus.cycle, t0, 0, False)  # the newest SYNC
    assert bus.cycle[0]["bus_free_ns"] == t0 + (6 * 55 + 7 * 95 + 55) * US
    for cob, dlc in ((0x181, 8), (0x182, 4), (0x281, 4)):
        bus.queue_frame(cob, dlc, t0)
    assert bus.drain(t0)[-1] == (0x281, t0 + 1375 * US)


def pile_up_and_answer(rig: Rig) -> dict[str, int]:
    """What the simulator's stall does to the next answer: the master's SYNC and RPDO1 every
    ms for 7 ms while the cycle is not run (a stopped process), then the newest SYNC."""
    rig.send(SYNC)
    rig.step()  # one answer first: the SYNC period is measured
    rpdo1 = 0x200 + rig.sim.cfg.bus.drive_node_id
    for _ in range(7):
        rig.send(SYNC)
        rig.send(rpdo1, bytes(4))
        time.sleep(0.001)
    rig.send(SYNC)
    rig.step()
    return rig.sim.counters()


def test_heard_frames_counted_from_their_arrival_do_not_stack() -> None:
    """The same 7 ms as above, each frame counted from when it came (the kernel's receive
    time): the bus is free at the newest SYNC, and its answer leaves after its own 325 µs of
    wire time, not 1375 µs."""
    bus = Bus()
    t0 = 10_000 * US
    for k in range(7, 0, -1):
        wire.heard(bus.cycle, t0 - k * 1000 * US, 0, False)  # a SYNC every ms
        wire.heard(bus.cycle, t0 - k * 1000 * US + 200 * US, 4, False)  # its RPDO1
    wire.heard(bus.cycle, t0, 0, False)  # the newest SYNC
    assert bus.cycle[0]["bus_free_ns"] == t0
    for cob, dlc in ((0x181, 8), (0x182, 4), (0x281, 4)):
        bus.queue_frame(cob, dlc, t0)
    assert bus.drain(t0)[-1] == (0x281, t0 + 325 * US)


def test_frames_read_after_a_stall_count_from_their_arrival() -> None:
    """The simulator on loopback UDP (receive times, as on udp_multicast and SocketCAN): the
    master's SYNC and RPDO1 every ms for 7 ms while the cycle is not run, then the newest
    SYNC; its answer leaves within the daemon's window (here 387 µs after the read, and
    1403 µs on an AF_UNIX pair, which has no receive times: 2026-12-24, this machine)."""
    with Rig(wire_time=True, udp=True) as rig:
        assert rig.sim.arrays.cycle[0]["receive_times"] == 1
        counters = pile_up_and_answer(rig)
    assert counters["stale_syncs"] == 7
    assert counters["answer_max_ns"] < round(CFG.daemon.rx_window_s * 1e9), counters
    assert counters["late_answers"] == 0
    with Rig(wire_time=True) as rig:
        assert rig.sim.arrays.cycle[0]["receive_times"] == 0  # the pair: none to be had
