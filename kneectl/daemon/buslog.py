"""``kneectl run --bus-log FILE``: every frame on the bus into a candump ``.log`` or a Vector
``.asc`` file (python-can's writers), so that any CAN tool can open a run.

The log is a listener of its own on the bus (a second socket: on SocketCAN the kernel hands
it the frames of every socket of the host, on udp_multicast it is one more member of the
group), drained by python-can's Notifier thread at nice 10. The 1 kHz cycle is not changed
at all: it neither copies a frame nor knows the log exists (docs/trials.md, "The bus log").
Time stamps: on SocketCAN the kernel's, as the frame reached the listener's socket; on
udp_multicast the sender's clock, as python-can's datagram carries it.
"""

from __future__ import annotations

import contextlib
import os
import threading
from pathlib import Path

import can

from kneectl.bus.spec import BusSpec, open_bus

__all__ = ["SUFFIXES", "BusLog", "BusLogError"]

SUFFIXES = (".log", ".asc")  # candump -l; Vector ASCII
LISTENER_NICE = 10


class BusLogError(ValueError):
    pass


class _Nice(can.Listener):
    """Lowers the Notifier thread's priority at its first frame (it runs in that thread)."""

    def __init__(self) -> None:
        self.done = False

    def on_message_received(self, msg: can.Message) -> None:
        if not self.done:
            self.done = True
            with contextlib.suppress(OSError):
                os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), LISTENER_NICE)

    def on_error(self, exc: Exception) -> None:
        pass  # a datagram that is no frame: the writer never sees it


def check_path(path: Path) -> None:
    if path.suffix not in SUFFIXES:
        raise BusLogError(
            f"--bus-log {path}: the name must end in {' or '.join(SUFFIXES)} "
            "(candump log, Vector ASCII)"
        )
    if not path.parent.is_dir():
        raise BusLogError(f"--bus-log {path}: no directory {path.parent}")


class BusLog:
    def __init__(self, spec: BusSpec, path: Path) -> None:
        check_path(path)
        self.path = path
        self.bus = open_bus(spec)
        self.writer = can.Logger(path)
        self.notifier = can.Notifier(self.bus, [_Nice(), self.writer], timeout=0.2)

    def close(self) -> None:
        self.notifier.stop()
        self.writer.stop()
        self.bus.shutdown()
