"""The client side of the control socket, for the CLI and the tests."""

from __future__ import annotations

import json
import socket
import subprocess
import time
from collections.abc import Collection
from pathlib import Path
from typing import Any

__all__ = ["Client", "DaemonUnavailableError", "connect_when_up", "request"]


class DaemonUnavailableError(ConnectionError):
    pass


class Client:
    """One connection; requests answered in order."""

    def __init__(self, path: str, timeout_s: float = 5.0) -> None:
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.settimeout(timeout_s)
        try:
            self.sock.connect(path)
        except (FileNotFoundError, ConnectionRefusedError) as exc:
            self.sock.close()
            raise DaemonUnavailableError(path) from exc
        except PermissionError:
            self.sock.close()
            raise PermissionError(
                f"not allowed to use the control socket {path}: members of the daemon's group "
                "may (under systemd: usermod -aG kneectl NAME, then log in again)"
            ) from None
        self._buffer = b""

    def request(self, body: dict[str, Any]) -> dict[str, Any]:
        """The daemon's reply; DaemonUnavailableError when the daemon closed or reset the
        connection (it stopped, or is stopping) before it answered."""
        try:
            self.sock.sendall((json.dumps(body) + "\n").encode())
            while b"\n" not in self._buffer:
                chunk = self.sock.recv(65536)
                if not chunk:
                    raise DaemonUnavailableError(f"{self.path}: the daemon closed the connection")
                self._buffer += chunk
        except (ConnectionResetError, BrokenPipeError) as exc:
            raise DaemonUnavailableError(
                f"{self.path}: the daemon closed the connection ({exc.strerror})"
            ) from exc
        line, self._buffer = self._buffer.split(b"\n", 1)
        reply: dict[str, Any] = json.loads(line)
        return reply

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()


def request(path: str, body: dict[str, Any], timeout_s: float = 5.0) -> dict[str, Any]:
    with Client(path, timeout_s) as client:
        return client.request(body)


def connect_when_up(
    path: str,
    proc: subprocess.Popen[bytes],
    timeout_s: float,
    *,
    states: Collection[str] = ("READY", "FAULT"),
    log_path: Path | None = None,
) -> Client:
    """A connection to the daemon ``proc`` is starting, once its status is one of ``states``
    (it has booted the bus: READY, or FAULT when a node did not answer). Raises RuntimeError
    when ``proc`` exits first (with the end of ``log_path`` in the message) or after
    ``timeout_s``: a daemon's start-up compiles the kernels, so its socket appears late."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if proc.poll() is not None:
            log = "" if log_path is None else "; its log:\n" + _tail(log_path)
            raise RuntimeError(f"the daemon exited with {proc.returncode}{log}")
        try:
            client = Client(path)
        except (DaemonUnavailableError, OSError):
            time.sleep(0.1)
            continue
        try:
            if client.request({"cmd": "status"})["status"]["state"] in states:
                return client
        except (DaemonUnavailableError, OSError):
            pass
        client.close()
        time.sleep(0.1)
    log = "" if log_path is None else "; its log:\n" + _tail(log_path)
    raise RuntimeError(f"the daemon did not come up in {timeout_s:g} s{log}")


def _tail(log_path: Path, chars: int = 4000) -> str:
    try:
        return log_path.read_text(errors="replace")[-chars:]
    except OSError as exc:
        return f"(unreadable: {exc})"
