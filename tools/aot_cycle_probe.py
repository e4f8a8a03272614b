#!/usr/bin/env python3
"""Probe for issue 16: the daemon's cycle built ahead of time with numba.pycc, and what a
process that loads only that build costs. An experiment, not part of the daemon.

    .venv/bin/python tools/aot_cycle_probe.py [--out DIR]

1. Builds ``kneectl.daemon.loop.run_loop`` for the arrays the daemon gives it (a
   socket-less ControlLoop, as kneectl.warm builds) into a CPython extension in DIR
   (default: a temporary directory). pycc's wrapper holds the GIL unless told otherwise
   (its ``Flags().release_gil`` is False), which would stop every Python thread of the
   daemon while the cycle runs: the probe sets it, and says so.
2. In a fresh interpreter: the time to import that extension, and whether numba was loaded.
3. In another: the extension's ``run_loop`` on a thread for 0.5 s on a fresh udp_multicast
   group (no drive: the cycle sends SYNC and waits), the main thread ticking every 10 ms
   beside it (a cycle that held the GIL would leave it at 0), then stopped by the mailbox.

Needs a C compiler and setuptools (pycc's). Prints one JSON line per step.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MODULE = "kneectl_cycle_aot"

BUILD = """
import socket, sys, time, warnings
sys.path.insert(0, {root!r})
warnings.simplefilter("ignore")
import numba, numpy as np
from numba.pycc import CC
import numba.pycc.compiler as pycc_compiler
from kneectl.bus import native
from kneectl.bus.frames import WIRE_UDP_MULTICAST
from kneectl.config import load_config
from kneectl.daemon.engine import ControlLoop
from kneectl.daemon.loop import run_loop

class ReleasingFlags(pycc_compiler.Flags):
    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.release_gil = True

pycc_compiler.Flags = ReleasingFlags
sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
addr, pollfd = np.zeros(16, np.uint8), np.zeros(8, np.uint8)
bus = native.BusSocket(sock, WIRE_UDP_MULTICAST, addr, pollfd, "aot")
loop = ControlLoop(load_config(), bus)
cc = CC({module!r})
cc.output_dir = {out!r}
cc.export("run_loop", numba.types.int64(*(numba.typeof(a) for a in loop._args())))(run_loop.py_func)
t0 = time.perf_counter()
cc.compile()
print(round(time.perf_counter() - t0, 2))
"""

IMPORT = """
import sys, time
sys.path.insert(0, {out!r})
t0 = time.perf_counter()
import {module}
print(round(time.perf_counter() - t0, 4), "numba" in sys.modules)
"""

RUN = """
import sys, threading, time
sys.path.insert(0, {root!r}); sys.path.insert(0, {out!r})
import {module} as aot
from kneectl.bus import native
from kneectl.bus.spec import BusSpec
from kneectl.config import load_config
from kneectl.daemon.engine import ControlLoop
loop = ControlLoop(load_config(), native.open_bus_socket(BusSpec("udp_multicast", "239.77.1.2")))
result = {{}}
thread = threading.Thread(target=lambda: result.update(cycles=int(aot.run_loop(*loop._args()))),
                          daemon=True)
t0 = time.perf_counter()
thread.start()
ticks = 0
while time.perf_counter() < t0 + 0.5:
    time.sleep(0.01)
    ticks += 1
loop.stop_now()
thread.join(2.0)
print(ticks, result.get("cycles"), thread.is_alive(), round(time.perf_counter() - t0, 3))
"""


def run(code: str, timeout_s: float) -> str:
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=timeout_s, cwd=tempfile.gettempdir())
    if proc.returncode != 0:
        raise SystemExit(f"step failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return proc.stdout.strip().splitlines()[-1]


def main() -> int:
    p = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    p.add_argument("--out", type=Path, help="where the extension goes (default: a temporary dir)")
    args = p.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="kneectl-aot-"))
    out.mkdir(parents=True, exist_ok=True)
    names = {"root": str(ROOT), "out": str(out), "module": MODULE}
    t0 = time.perf_counter()
    compile_s = float(run(BUILD.format(**names), 900))
    built = next(out.glob(f"{MODULE}*.so"))
    print(json.dumps({"step": "build", "pycc_compile_s": compile_s,
                      "with_imports_s": round(time.perf_counter() - t0, 1),
                      "extension": str(built), "bytes": built.stat().st_size,
                      "release_gil": "set by this probe (pycc's default holds the GIL)"}))
    import_s, numba_loaded = run(textwrap.dedent(IMPORT.format(**names)), 60).split()
    print(json.dumps({"step": "import", "import_s": float(import_s),
                      "numba_loaded": numba_loaded == "True"}))
    ticks, cycles, alive, took = run(textwrap.dedent(RUN.format(**names)), 60).split()
    print(json.dumps({"step": "run", "main_thread_ticks_in_0.5_s": int(ticks),
                      "cycles": None if cycles == "None" else int(cycles),
                      "loop_still_running": alive == "True", "seconds": float(took)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
