"""``firmware-sim --monitor``: one status line on stderr for a person watching a run.

The line is written from the Python side's timer (default 5 Hz), one ``write`` of under
200 bytes per refresh, from the cycle's counters (SYNCs, the bus time of the frames heard
and sent): the cycle itself does nothing for it. On a terminal the
line is redrawn in place; into a file or pipe each refresh is a line of its own.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TextIO

__all__ = ["Monitor", "Snapshot", "format_line"]


@dataclass(frozen=True, slots=True)
class Snapshot:
    time_s: float
    drive_nmt: str
    sensor_nmt: str
    state_402: str
    error_code: int
    angle_deg: float
    torque_nm: float
    torque_permille: int
    sync_hz: float
    sync_lost: bool
    bus_load: float  # fraction of the time the bus carried a frame (wire.py's bit times)
    wire_model: bool
    faults: tuple[str, ...]


def format_line(s: Snapshot) -> str:
    state = s.state_402 + (f" 0x{s.error_code:04X}" if s.error_code else "")
    sync = "SYNC lost" if s.sync_lost else f"SYNC {s.sync_hz:6.1f} Hz"
    faults = " inject " + ",".join(s.faults) if s.faults else ""
    bus = f"bus {s.bus_load:4.0%}" + ("" if s.wire_model else " (no wire time)")
    return (
        f"t {s.time_s:7.1f} s | drive {s.drive_nmt} {state} | sensor {s.sensor_nmt} | "
        f"angle {s.angle_deg:7.2f}° | torque {s.torque_nm:6.2f} N·m ({s.torque_permille:+5d}‰) "
        f"| {sync} | {bus}{faults}"
    )


class Monitor:
    def __init__(self, stream: TextIO, period_s: float) -> None:
        self.stream = stream
        self.period_s = period_s
        self._tty = stream.isatty()

    def write(self, snapshot: Snapshot) -> None:
        line = format_line(snapshot)
        try:
            if self._tty:
                self.stream.write("\r" + line + "\x1b[K")
            else:
                self.stream.write(line + "\n")
            self.stream.flush()
        except (OSError, ValueError):
            pass  # a closed terminal must not stop the drive

    def close(self) -> None:
        if self._tty:
            try:
                self.stream.write("\n")
                self.stream.flush()
            except (OSError, ValueError):
                pass
