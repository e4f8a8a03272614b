"""tools/soak.py's worst runs and windows of missing PDOs, per node."""

from __future__ import annotations

import numpy as np

from kneectl.daemon.layout import GOT_SENSOR as SENSOR
from kneectl.daemon.layout import GOT_TPDO1 as DRIVE_TPDO1
from kneectl.daemon.layout import GOT_TPDO2 as DRIVE_TPDO2
from tests.tools import tool_module


def test_runs_and_windows_are_counted_per_node() -> None:
    soak = tool_module("soak")
    missing = np.zeros(100, np.int8)
    missing[10:13] = DRIVE_TPDO1  # a run of 3 drive rows
    missing[13] = DRIVE_TPDO2  # ...4: either drive TPDO
    missing[40] = missing[45] = DRIVE_TPDO1 | SENSOR  # apart: runs of 1
    missing[90:92] = SENSOR
    margins = soak.missing_margins(missing, window=10)
    assert margins["drive"] == {"longest_run": 4, "longest_run_row": 10, "most_in_window": 4}
    assert margins["sensor"] == {"longest_run": 2, "longest_run_row": 90, "most_in_window": 2}
    assert soak.missing_margins(missing, window=40)["drive"]["most_in_window"] == 6


def test_nothing_missing_and_a_run_shorter_than_the_window() -> None:
    soak = tool_module("soak")
    assert soak.missing_margins(np.zeros(5, np.int8), window=62)["drive"] == {
        "longest_run": 0,
        "longest_run_row": -1,
        "most_in_window": 0,
    }
    short = np.full(5, SENSOR, np.int8)
    assert soak.missing_margins(short, window=62)["sensor"] == {
        "longest_run": 5,
        "longest_run_row": 0,
        "most_in_window": 5,
    }


def test_the_simulator_log_is_read_for_stalls_and_counters() -> None:
    soak = tool_module("soak")
    log = (
        "firmware-sim: stall: the cycle woke 56.2 ms after its deadline at t 109.301 s "
        "(CLOCK_MONOTONIC 24345.764 s)\n"
        "firmware-sim: stall: 12 SYNCs were queued behind a newer one (not answered) at t "
        "109.302 s (CLOCK_MONOTONIC 24345.765 s)\n"
        "firmware-sim: counters: SYNCs 10 (stale 12), frames in 5\n"
    )
    stalls, counters = soak.simulator_report(log)
    assert stalls[0] == {
        "what": "the cycle woke 56.2 ms after its deadline",
        "ms": 56.2,
        "mono_s": 24345.764,
    }
    assert stalls[1]["ms"] is None and stalls[1]["what"].startswith("12 SYNCs")
    assert counters == "SYNCs 10 (stale 12), frames in 5"
    assert soak.simulator_report("killed\n") == ([], None)
    for s in stalls:
        s["t_s"] = s["mono_s"] - 24000.0
    assert soak.stalls_near(stalls, 345.0, 1.0) == stalls
    assert soak.stalls_near(stalls, 347.0, 1.0) == []


def test_the_hosts_udp_counters_are_read() -> None:
    counters = tool_module("soak").udp_counters()
    assert {"InDatagrams", "RcvbufErrors", "SndbufErrors"} <= counters.keys()


def test_steal_is_read_and_taken_between_the_samples_around_a_time() -> None:
    soak = tool_module("soak")
    assert soak.steal_s() >= 0.0
    samples = [{"t_s": t, "steal_s": s} for t, s in ((1.0, 5.0), (2.0, 5.5), (3.0, 7.0))]
    assert soak.steal_near(samples, 2.4) == 1.5
    assert soak.steal_near(samples, 3.5) is None
