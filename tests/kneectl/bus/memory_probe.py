"""Run the control cycle (no nodes on its bus) as the daemon does, locked as the daemon locks
it, and report which of its pages are locked in RAM: one JSON object on stdout.

    python -m tests.kneectl.bus.memory_probe GROUP [--no-lock]

Run in a process of its own by tests/kneectl/bus/test_memory_lock.py: mlockall applies to a
whole process, which pytest's must not be.
"""

from __future__ import annotations

import ctypes
import json
import sys
import time
from pathlib import Path

import numpy as np

from kneectl.bus import native
from kneectl.bus.spec import BusSpec
from kneectl.config import load_config
from kneectl.daemon.engine import ControlLoop

PAGE = 4096
_libc = ctypes.CDLL(None, use_errno=True)
_libc.mincore.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_void_p]
_libc.mincore.restype = ctypes.c_int


def locked_vmas() -> list[tuple[int, int]]:
    """(start, end) of every mapping whose VmFlags say VM_LOCKED ("lo")."""
    out = []
    start = end = 0
    for line in Path("/proc/self/smaps").read_text().splitlines():
        head = line.split(maxsplit=1)[0]
        if "-" in head and not head.endswith(":"):
            a, b = head.split("-")
            start, end = int(a, 16), int(b, 16)
        elif line.startswith("VmFlags:") and " lo" in f" {line[8:]}":
            out.append((start, end))
    return out


def unlocked_pages(address: int, nbytes: int) -> int:
    """How many pages of the range are not resident or not in a VM_LOCKED mapping."""
    first = address // PAGE * PAGE
    n = (address + nbytes - first + PAGE - 1) // PAGE
    resident = np.zeros(n, np.uint8)
    if _libc.mincore(first, n * PAGE, resident.ctypes.data) != 0:
        raise OSError(ctypes.get_errno(), "mincore failed")
    vmas = locked_vmas()
    bad = 0
    for i in range(n):
        page = first + i * PAGE
        in_locked = any(a <= page < b for a, b in vmas)
        bad += int(not (resident[i] & 1) or not in_locked)
    return bad


def main() -> int:
    group = sys.argv[1]
    lock = "--no-lock" not in sys.argv
    stacks: list[tuple[int, int]] = []
    if lock:
        real = native.lock_thread_stack

        def recording(nbytes: int = native.CYCLE_STACK_BYTES) -> int:
            low, size = native.thread_stack()
            stacks.append((low + size - nbytes, nbytes))
            return real(nbytes)

        native.lock_thread_stack = recording
        assert native.lock_memory() == 0, "mlockall failed"
    else:
        native.lock_arrays = lambda arrays: 0
        native.lock_thread_stack = lambda nbytes=0: 0
    loop = ControlLoop(load_config(), native.open_bus_socket(BusSpec("udp_multicast", group)))
    loop.compile()
    loop.start()
    try:
        time.sleep(0.3)
        cycles = int(loop.snapshot()["cycle"]["cycles"])
        arrays = {
            "status": loop.status,  # written every cycle
            "telemetry ring": loop.telemetry.rows,  # a row a cycle, the first pass ahead
            "events": loop.events.rows,
            "mailbox": loop.mailbox,
        }
        report = {
            "cycles": cycles,
            "warnings": loop.realtime.warnings,
            "unlocked_pages": {
                name: unlocked_pages(a.ctypes.data, a.nbytes) for name, a in arrays.items()
            },
            "pages": {name: -(-a.nbytes // PAGE) for name, a in arrays.items()},
            "stack_unlocked_pages": [unlocked_pages(a, n) for a, n in stacks],
        }
    finally:
        loop.stop_now()
        loop.join(2.0)
        loop.sock.close()
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
