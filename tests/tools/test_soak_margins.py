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
    assert margins["drive"] == {"longest_run": 4, "most_in_window": 4}
    assert margins["sensor"] == {"longest_run": 2, "most_in_window": 2}
    assert soak.missing_margins(missing, window=40)["drive"]["most_in_window"] == 6


def test_nothing_missing_and_a_run_shorter_than_the_window() -> None:
    soak = tool_module("soak")
    assert soak.missing_margins(np.zeros(5, np.int8), window=62)["drive"] == {
        "longest_run": 0,
        "most_in_window": 0,
    }
    short = np.full(5, SENSOR, np.int8)
    assert soak.missing_margins(short, window=62)["sensor"] == {
        "longest_run": 5,
        "most_in_window": 5,
    }
