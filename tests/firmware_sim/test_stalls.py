"""The stall watch (firmware_sim/stalls.py): each kind of stall is measured, kept at its
worst, and reported once it reaches the threshold; below it, or with the watch off, nothing
is reported."""

from __future__ import annotations

import re
import time

from firmware_sim import stalls
from firmware_sim.faults import parse_injection
from tests.firmware_sim.rig import CFG, SYNC, Rig, tpdos

DRIVE, SENSOR = CFG.bus.drive_node_id, CFG.bus.sensor_node_id
ONE_ANSWER = sorted([0x180 + DRIVE, 0x180 + SENSOR, 0x280 + DRIVE])

MS = 1_000_000


def watched(rig: Rig) -> list[str]:
    lines: list[str] = []
    rig.sim.on_stall = lines.append
    return lines


def test_a_gap_between_syncs_is_reported_with_its_length() -> None:
    with Rig() as rig:
        lines = watched(rig)
        rig.sim.arrays.cycle[0]["stall_report_ns"] = 20 * MS  # above a loaded machine's step
        rig.send(SYNC)
        rig.step()
        time.sleep(0.040)
        rig.send(SYNC)
        rig.step()
        assert rig.sim.counters()["sync_gap_max_ns"] >= 40 * MS
        assert len(lines) == 1, lines
        match = re.search(r"no SYNC heard for ([\d.]+) ms at t [\d.]+ s", lines[0])
        assert match and float(match[1]) >= 40.0, lines
        rig.send(SYNC)  # right behind it: no stall
        rig.step()
        assert len(lines) == 1, lines
        assert rig.sim.counters()["stalls"] == 1


def test_syncs_queued_behind_each_other_are_reported_when_they_stand_for_5_ms() -> None:
    with Rig() as rig:
        lines = watched(rig)
        for _ in range(2):  # a SYNC period measured: ~1 ms, more on a loaded machine
            rig.send(SYNC)
            rig.step()
            time.sleep(0.001)
        # the threshold at 2.5 measured periods (5 ms at 1 ms), so that a slow machine's
        # longer period does not move the two cases below across it
        period_ns = float(rig.sim.arrays.cycle[0]["sync_period_ns"])
        rig.sim.arrays.cycle[0]["stall_report_ns"] = int(2.5 * period_ns)
        queued = [line for line in lines if "queued behind" in line]
        for _ in range(3):  # two stale: two periods behind the bus, under the threshold
            rig.send(SYNC)
        rig.step()
        assert rig.sim.counters()["stale_syncs"] == 2
        assert [line for line in lines if "queued behind" in line] == queued
        for _ in range(6):  # five stale: five periods behind
            rig.send(SYNC)
        rig.step()
        assert rig.sim.counters()["stale_syncs"] == 7
        assert [line for line in lines if "5 SYNCs were queued behind a newer one" in line]


def test_a_late_wake_and_a_long_pass_are_reported() -> None:
    with Rig() as rig:
        lines = watched(rig)
        a = rig.sim.arrays
        stalls.woke(a, 1_000 * MS, 1_007 * MS)
        stalls.passed(a, 2_000 * MS, 2_006 * MS)
        stalls.woke(a, 3_000 * MS, 3_001 * MS)  # 1 ms: kept as the worst only if it is
        rig.step()
        counters = rig.sim.counters()
        assert counters["wake_late_max_ns"] == 7 * MS
        assert counters["pass_max_ns"] >= 6 * MS
        assert counters["stalls"] == 2
        assert any("the cycle woke 7.0 ms after its deadline" in line for line in lines), lines
        assert any("one pass of the cycle took 6.0 ms" in line for line in lines), lines


def test_nothing_is_reported_with_the_watch_off_but_the_worst_is_kept() -> None:
    with Rig() as rig:
        lines = watched(rig)
        a = rig.sim.arrays
        a.cycle[0]["stall_report_ns"] = 0
        stalls.woke(a, 1_000 * MS, 1_050 * MS)
        for _ in range(3):
            rig.send(SYNC)
        rig.step()
        assert lines == []
        assert rig.sim.counters()["stalls"] == 0
        assert rig.sim.counters()["wake_late_max_ns"] == 50 * MS


def test_the_counters_line_names_each_figure() -> None:
    counters = dict.fromkeys(stalls.COUNTERS, 0) | {"wake_late_max_ns": 56_200_000, "stalls": 2}
    line = stalls.format_counters(counters, stalls.STALL_REPORT_NS)
    assert "stalls of 5 ms or more 2" in line and "late wake 56.20 ms" in line


def test_answers_late_sync_after_sync_are_reported_when_the_run_ends() -> None:
    """The drive's TPDOs held 900 µs after each SYNC (fault injection), past the daemon's
    0.8 ms window: every answer is late although the simulator runs; reported as one run
    once an answer is on time again. The sensor's TPDO goes at once: the answer is out only
    with the last of the SYNC's TPDOs, whatever their order."""
    with Rig() as rig:
        lines = watched(rig)
        rig.sim.inject(parse_injection("drive.delay_tpdos_us=900"))
        for _ in range(7):
            rig.send(SYNC)
            assert sorted(tpdos(rig.step())) == ONE_ANSWER
        counters = rig.sim.counters()
        assert counters["late_answers"] == 7
        assert counters["answer_max_ns"] >= 900_000
        assert not [line for line in lines if "answered late" in line]  # the run goes on
        rig.sim.inject(parse_injection("drive.delay_tpdos_us=0"))
        rig.send(SYNC)
        rig.step()
        counters = rig.sim.counters()
        assert counters["late_answers"] == 7 and counters["late_run_max"] == 7
        assert [line for line in lines if "7 SYNCs in a row answered late" in line], lines
        rig.send(SYNC)  # on time again: no new report
        rig.step()
        assert len([line for line in lines if "answered late" in line]) == 1


def test_answers_on_time_are_not_late() -> None:
    with Rig(wire_time=True) as rig:  # 325 µs of wire time: inside the window
        lines = watched(rig)
        for _ in range(5):
            rig.send(SYNC)
            rig.step()
        counters = rig.sim.counters()
        assert counters["late_answers"] == 0
        assert 300_000 <= counters["answer_max_ns"] < 800_000
        assert not [line for line in lines if "answered late" in line]
