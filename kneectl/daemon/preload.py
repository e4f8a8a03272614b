"""numba's share of the daemon's start-up, on a thread of its own while the bus comes up.

Importing numpy and numba, numba's initialisation of its CPU target (its typing and lowering
registries, on the first cached function) and the cycle's machine code from the cache are
most of a warm start-up (docs/deployment.md, "RSS, start-up, the numba cache"). None of it
needs the bus, and the bus's side needs none of it until the cycle is built: `kneectl run`
starts this thread once the config has loaded, and the main thread imports python-can,
canopen and structlog, opens the control socket and brings the drive and the sensor up
meanwhile (on an EPOS4 the boot after the NMT reset alone takes longer than all of this).
Both threads share the GIL: what overlaps is the bus's waits and LLVM's work (llvmlite's
calls release it).

:meth:`CyclePreload.join` is called before the cycle is built (Daemon.start): the cycle
never starts while this thread runs. The thread touches no bus and writes nothing but
numba's cache; a config refused before the bus never starts it.
"""

from __future__ import annotations

import threading
import time

from kneectl.config import Config

__all__ = ["CyclePreload"]


class CyclePreload:
    """Imports kneectl.daemon.engine and compiles the cycle (kneectl.daemon.engine
    .compile_cycle: numba's cache) on a thread, from :meth:`start` to :meth:`join`."""

    def __init__(self, cfg: Config) -> None:
        self._cfg = cfg
        self._error: BaseException | None = None
        self.seconds = 0.0  # how long the thread took (for the log)
        # not a daemon thread: a start-up that fails before the join still waits for it at
        # exit, rather than the interpreter finalising under a half-done import
        self._thread = threading.Thread(target=self._run, name="kneectl-preload")

    def start(self) -> CyclePreload:
        self._thread.start()
        return self

    def _run(self) -> None:
        t0 = time.perf_counter()
        try:
            from kneectl.daemon.engine import compile_cycle

            compile_cycle(self._cfg)
        except BaseException as exc:  # handed to the main thread by join()
            self._error = exc
        self.seconds = time.perf_counter() - t0

    def join(self) -> float:
        """Wait for the thread; seconds it ran. Raises what it raised (the main thread's
        own import or compile would raise the same)."""
        self._thread.join()
        if self._error is not None:
            raise self._error
        return self.seconds
