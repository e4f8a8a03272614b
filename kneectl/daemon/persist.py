"""What the daemon keeps across restarts in its state directory (BRIEF §4): the latched fault
and the torque marker.

``fault.json``: the first fault the cycle latched since the last reset (code, reason, value,
limit, error code, times), written when the event pump sees it, later ones in its ``also``
(service.with_later_fault), removed when a reset has brought the drive back to READY.
``torque-on.json``: written (and synced) before an enable is handed to the cycle, removed
only when the cycle has seen that enable's torque off (the drive torque-free, not braking:
Event.TORQUE_OFF), never because a fault latched. At start-up a fault file means FAULT with
its reason; a marker means the last run ended while torque was on (kill -9, power loss, a
crash): ``unclean_shutdown``, the fault or beside the one in the file. An unreadable
directory or a file that is not what this module wrote is a :class:`StateDirError`: the
daemon refuses to start rather than start as if nothing had happened.

Every write is atomic: a temporary file in the same directory, fsync, rename over the old
one, fsync of the directory (so the rename itself survives a power loss). None of this runs
on the cycle; the event pump of kneectl/daemon/service.py calls it.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import time
from pathlib import Path
from typing import Any

__all__ = ["FAULT_FILE", "TORQUE_MARKER", "StateDir", "StateDirError", "write_atomic"]

FAULT_FILE = "fault.json"
TORQUE_MARKER = "torque-on.json"
LOCK_FILE = "lock"  # held (flock) by the one daemon that uses the directory
FORMAT = 1  # the files' "format": a file of another one is refused, not guessed at


class StateDirError(RuntimeError):
    """The state directory cannot be used; the message names the path and why."""


def _fsync_dir(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomic(path: Path, data: bytes) -> None:
    """``path`` holds ``data`` or what it held before, never a part of it, after a crash or
    a power loss at any point."""
    tmp = path.with_name(f".{path.name}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o640)
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view) :]
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def utc_text(unix_s: float) -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(unix_s))


class StateDir:
    """The daemon's state directory: created if missing, refused if it cannot be written or
    another daemon holds it (its lock is held until :meth:`close` or the process ends)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        try:
            path.mkdir(parents=True, exist_ok=True)
            probe = path / ".probe"
            write_atomic(probe, b"kneectl\n")
            probe.unlink()
            self._lock_fd = os.open(path / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o640)
        except OSError as exc:
            raise StateDirError(
                f"state directory {path} is not writable ({exc.strerror or exc}): the daemon "
                "could not keep a fault across a restart (daemon.state_dir; under systemd the "
                "unit's StateDirectory=)"
            ) from None
        try:
            fcntl.flock(self._lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(self._lock_fd)
            raise StateDirError(f"another kneectl daemon uses the state directory {path}") from None

    def close(self) -> None:
        os.close(self._lock_fd)  # the lock goes with it

    @property
    def fault_path(self) -> Path:
        return self.path / FAULT_FILE

    @property
    def marker_path(self) -> Path:
        return self.path / TORQUE_MARKER

    def _read(self, path: Path) -> dict[str, Any] | None:
        try:
            text = path.read_bytes()
        except FileNotFoundError:
            return None
        except OSError as exc:
            raise StateDirError(f"cannot read {path}: {exc.strerror or exc}") from None
        try:
            body = json.loads(text)
        except (ValueError, UnicodeDecodeError) as exc:
            raise StateDirError(
                f"{path} is corrupt ({exc}); it says whether the last run ended in a fault or "
                "with torque on: look at it, then remove it to start"
            ) from None
        if not isinstance(body, dict) or body.get("format") != FORMAT:
            raise StateDirError(
                f"{path} is not a kneectl state file of format {FORMAT}: look at it, then "
                "remove it to start"
            )
        return body

    def _write(self, path: Path, body: dict[str, Any]) -> None:
        write_atomic(path, (json.dumps({"format": FORMAT, **body}, indent=1) + "\n").encode())

    def _remove(self, path: Path) -> None:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()
            _fsync_dir(self.path)

    # --- the latched fault ------------------------------------------------------------------

    def read_fault(self) -> dict[str, Any] | None:
        body = self._read(self.fault_path)
        if body is not None and not isinstance(body.get("fault_code"), int):
            raise StateDirError(f"{self.fault_path} has no fault_code: remove it to start")
        return body

    def write_fault(self, fault: dict[str, Any]) -> None:
        self._write(self.fault_path, fault)

    def clear_fault(self) -> None:
        self._remove(self.fault_path)

    # --- the torque marker ------------------------------------------------------------------

    def read_marker(self) -> dict[str, Any] | None:
        body = self._read(self.marker_path)
        if body is not None:
            with contextlib.suppress(OSError):  # the last sign of life: touch_marker's mtime
                body["last_alive_unix_s"] = self.marker_path.stat().st_mtime
        return body

    def mark_torque_on(self, pid: int) -> None:
        now = time.time()
        self._write(self.marker_path, {"pid": pid, "torque_on_unix_s": now})

    def touch_marker(self) -> None:
        """While torque is on, now and then: the marker's mtime says when the daemon was
        last alive (not synced: a hint of when an unclean end came, not a guarantee)."""
        with contextlib.suppress(FileNotFoundError):
            os.utime(self.marker_path)

    def clear_marker(self) -> None:
        self._remove(self.marker_path)
