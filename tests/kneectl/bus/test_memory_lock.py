"""The pages the cycle writes are locked in RAM, without locking the whole process.

The probe (memory_probe.py) runs the real cycle in a process of its own, locked the way the
daemon locks it (kneectl/bus/native.py: mlockall with MCL_ONFAULT, then the cycle's arrays
and the top of its stack faulted in and locked), and checks every page with mincore and the
VM_LOCKED flag of /proc/self/smaps.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from tests.busutil import REPO_ROOT


def probe(*args: str) -> dict[str, Any]:
    group = f"239.205.{(os.getpid() >> 8) & 0xFF}.{os.getpid() & 0xFF}"
    proc = subprocess.run(
        [sys.executable, "-m", "tests.kneectl.bus.memory_probe", group, *args],
        capture_output=True,
        text=True,
        timeout=240,  # a cold numba cache compiles the cycle first
        cwd=REPO_ROOT,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    report: dict[str, Any] = json.loads(proc.stdout.splitlines()[-1])
    return report


@pytest.mark.skipif(os.geteuid() != 0, reason="locks more than an unprivileged RLIMIT_MEMLOCK")
def test_every_page_of_the_cycles_arrays_and_stack_top_is_locked() -> None:
    report = probe()
    assert report["cycles"] > 0, report
    assert not any("not locked" in w for w in report["warnings"]), report
    assert report["pages"]["telemetry ring"] > 100  # large enough to be its own mapping
    assert report["unlocked_pages"] == {name: 0 for name in report["pages"]}, report
    assert report["stack_unlocked_pages"] == [0], report


def test_without_the_lock_the_ring_ahead_of_the_cycle_is_not_in_ram() -> None:
    """The check can fail: unlocked, the ring's pages the cycle has not reached yet are not
    resident (np.zeros maps them lazily) and none is VM_LOCKED."""
    report = probe("--no-lock")
    assert report["cycles"] > 0, report
    assert report["unlocked_pages"]["telemetry ring"] > 0, report
    assert report["unlocked_pages"]["status"] > 0, report


def mapped_kb(name: str) -> int:
    """Resident kB of this process's read-only mappings of the library ``name``."""
    total = 0
    current = False
    for line in Path("/proc/self/smaps").read_text().splitlines():
        fields = line.split()
        if fields and "-" in fields[0] and not fields[0].endswith(":"):
            current = len(fields) == 6 and Path(fields[5]).name == name and "w" not in fields[1]
        elif current and line.startswith("Rss:"):
            total += int(fields[1])
    return total


def test_llvms_code_is_dropped_after_start_up_and_comes_back_when_needed() -> None:
    from numba import njit

    from kneectl.bus import native

    @njit(cache=False)
    def add(a: float, b: float) -> float:  # pragma: no cover - jitted
        return a + b

    add(1.0, 2.0)  # LLVM at work: its code is resident
    before = mapped_kb("libllvmlite.so")
    assert before > 1024, before
    assert native.release_library("libllvmlite.so") > 0
    assert mapped_kb("libllvmlite.so") < before / 4
    assert add(1, 2) == 3  # a new signature: compiled again, the code faulted back in
