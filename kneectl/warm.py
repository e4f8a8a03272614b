"""Compile the daemon's numba kernels into numba's cache without a bus.

    NUMBA_CACHE_DIR=/var/cache/kneectl/numba python -m kneectl.warm [--config FILE]

tools/install runs it as the service's user, into the cache directory of the unit, so that
the first start of the daemon loads the cycle (0.02 s) instead of compiling it (15-25 s
here). numba keys its cache on the source files and the CPU it compiles for: an upgrade or
another CPU compiles again, once. tools/warm_numba_cache.py adds firmware_sim's plant, for
the VM tests.
"""

from __future__ import annotations

import argparse
import os
import socket
import sys
import time
from pathlib import Path

__all__ = ["warm_daemon"]


def warm_daemon(config: Path | None = None) -> float:
    """Compile the cycle for the arrays the daemon would give it; seconds it took."""
    import numpy as np

    from kneectl.bus import native
    from kneectl.bus.frames import WIRE_UDP_MULTICAST
    from kneectl.config import load_config
    from kneectl.daemon.engine import ControlLoop

    cfg = load_config(config)
    # a socket only for its descriptor: nothing is sent, bound or joined
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    bus = native.BusSocket(
        sock, WIRE_UDP_MULTICAST, np.zeros(16, np.uint8), np.zeros(8, np.uint8), "warm-up"
    )
    try:
        return ControlLoop(cfg, bus).compile()
    finally:
        sock.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m kneectl.warm", description=__doc__)
    parser.add_argument("--config", type=Path, help="config file (default: as kneectl run)")
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    loop_s = warm_daemon(args.config)
    print(
        f"numba cache {os.environ['NUMBA_CACHE_DIR']}, "
        f"cpu {os.environ.get('NUMBA_CPU_NAME', '(this one)')}: control cycle {loop_s:.1f} s "
        f"({time.perf_counter() - t0:.1f} s with the imports)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
