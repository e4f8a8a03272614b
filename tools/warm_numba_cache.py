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

``--whole-second-mtimes`` first sets each source file of kneectl and firmware_sim to the
whole second of its modification time. UML's hostfs shows the guest whole seconds only, so
numba's stamp of a source file (and kneectl.numba_cache's digest of the tree) differed
between here and the guest, and CI's UML stage compiled the daemon's and firmware_sim's
cycles again inside UML (~270 s for the daemon's alone, 2026-12-23). With whole seconds on
both sides the cache warmed here is the one the guest finds (tools/test-vcan does this).
``--mtimes-only`` sets them and compiles nothing: .ci/run does that first, on the fresh
clone, so that the native tests already fill the cache the UML stage uses (otherwise its
warm-up compiled both cycles once more for the rounded tree: 95 s in CI, 2026-12-23).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
PACKAGES = ("kneectl", "firmware_sim")  # as kneectl.numba_cache digests them


def whole_second_mtimes(root: Path) -> int:
    """Each package source's modification time down to its whole second; how many moved.
    (Python's byte code records whole seconds: it stays valid.)"""
    moved = 0
    for package in PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            st = path.stat()
            whole_ns = st.st_mtime_ns - st.st_mtime_ns % 1_000_000_000
            if whole_ns != st.st_mtime_ns:
                os.utime(path, ns=(st.st_atime_ns, whole_ns))
                moved += 1
    return moved


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--whole-second-mtimes",
        action="store_true",
        help="first set the sources' modification times to whole seconds (UML's hostfs)",
    )
    parser.add_argument(
        "--mtimes-only",
        action="store_true",
        help="with --whole-second-mtimes: set the times, compile nothing",
    )
    args = parser.parse_args(argv)
    if args.mtimes_only and not args.whole_second_mtimes:
        parser.error("--mtimes-only goes with --whole-second-mtimes")
    if args.whole_second_mtimes:  # before kneectl's first import: it digests the tree then
        moved = whole_second_mtimes(ROOT)
        print(f"modification times of {moved} source files set to their whole second")
        if args.mtimes_only:
            return 0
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
