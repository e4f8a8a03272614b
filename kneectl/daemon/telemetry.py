"""Telemetry: every cycle's sample, from the cycle's ring to one CSV file per run.

The writer thread drains the ring (kneectl/daemon/layout.py) a few times a second and
appends whole lines; it flushes every ``FLUSH_PERIOD_S``, so a killed daemon leaves a file
that reads back, with numpy (``np.genfromtxt(f, delimiter=",", names=True)``) or pandas
(``pd.read_csv(f)``), up to its last flushed sample. The cycle never waits for the writer:
when the ring is full it drops the sample and counts it (status ``telemetry_drops``).
"""

from __future__ import annotations

import contextlib
import io
import os
import threading
import time
from pathlib import Path

import numpy as np

from kneectl.daemon.engine import ControlLoop
from kneectl.daemon.layout import TELEMETRY_COLUMNS, TELEMETRY_TABLE

__all__ = ["TelemetryWriter", "telemetry_path"]

DRAIN_PERIOD_S = 0.05
FLUSH_PERIOD_S = 0.5
WRITER_NICE = 10

# column formats (layout.TELEMETRY_TABLE): integers as integers, times to the ns or µs
ROW_FORMAT = ",".join(column.format for column in TELEMETRY_TABLE)


def telemetry_path(directory: Path, started: float | None = None) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(started or time.time()))
    return directory / f"kneectl-{stamp}-{os.getpid()}.csv"


class TelemetryWriter:
    """Drains the cycle's ring into ``path`` on its own thread."""

    def __init__(self, loop: ControlLoop, path: Path) -> None:
        self.loop = loop
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        self._file = path.open("w", encoding="ascii", buffering=1 << 20)
        self._file.write(",".join(TELEMETRY_COLUMNS) + "\n")
        self._file.flush()
        self.rows_written = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="kneectl-telemetry", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _write(self, rows: np.ndarray) -> None:
        if len(rows):
            buf = io.StringIO()
            np.savetxt(buf, rows, fmt=ROW_FORMAT, delimiter=",")
            self._file.write(buf.getvalue())
            self.rows_written += len(rows)

    def _run(self) -> None:
        # Never urgent (the ring holds daemon.telemetry_ring_s of samples): let anything
        # else on the machine go first. Formatting CSV is the daemon's biggest CPU burst.
        with contextlib.suppress(OSError):
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), WRITER_NICE)
        last_flush = time.monotonic()
        while not self._stop.wait(DRAIN_PERIOD_S):
            self._write(self.loop.drain_telemetry())
            if time.monotonic() - last_flush >= FLUSH_PERIOD_S:
                self._file.flush()
                last_flush = time.monotonic()

    def close(self) -> None:
        """Write what is left, flush and close (after the cycle has stopped)."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
        self._write(self.loop.drain_telemetry())
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
