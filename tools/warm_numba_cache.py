#!/usr/bin/env python3
"""Compile every numba kernel the daemon and firmware_sim run into numba's cache, no bus
(also run by the bus tests before their first firmware_sim: tests/busutil.py).

    NUMBA_CACHE_DIR=.vcan-vm/numba-cache NUMBA_CPU_NAME=generic \\
        .venv/bin/python tools/warm_numba_cache.py

What for: under emulation (tools/vcan-vm) numba compiles 24-58x slower than here
(docs/vcan.md), so a daemon starting on a cold cache in the VM spends minutes compiling
before READY. numba keys its cache on the CPU it compiles for; with ``NUMBA_CPU_NAME=generic``
on both sides the code compiled here is valid, and found, in the guest (which sees this
file system, same paths and file stamps). Prints what it compiled and how long it took.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def main() -> int:
    t0 = time.perf_counter()
    import numpy as np

    from kneectl.config import load_config
    from kneectl.plant import advance, plant_vector
    from kneectl.warm import warm_daemon

    cfg = load_config()
    imported_s = time.perf_counter() - t0
    loop_s = warm_daemon()
    t1 = time.perf_counter()
    advance(plant_vector(cfg, "A", drive_train=True), np.zeros(2), 0.0, 1e-4, 1)
    plant_s = time.perf_counter() - t1
    t2 = time.perf_counter()
    from firmware_sim.runtime import Simulator

    sim = Simulator(cfg, "A")  # its mailbox's requests compile while it is built
    sim_s = time.perf_counter() - t2 + sim.compile()
    sim.link.close()
    print(
        f"numba cache {os.environ['NUMBA_CACHE_DIR']}, "
        f"cpu {os.environ.get('NUMBA_CPU_NAME', '(host)')}: imports {imported_s:.1f} s, "
        f"control cycle {loop_s:.1f} s, plant {plant_s:.1f} s, firmware_sim's cycle {sim_s:.1f} s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
