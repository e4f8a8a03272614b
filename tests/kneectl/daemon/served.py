"""A ControlServer served from a thread, for the socket's tests."""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

from kneectl.daemon.protocol import reply_ok
from kneectl.daemon.server import ControlServer, Peer


class Served:
    def __init__(self, path: Path, group: str = "", mode: int = 0o660, **limits: Any) -> None:
        self.seen: list[bytes] = []
        self.closed: list[Peer] = []
        self.logged: list[str] = []
        self.server = ControlServer(
            str(path),
            mode,
            group,
            self.handle,
            on_close=self.closed.append,
            log=lambda msg, _fields: self.logged.append(msg),
            **limits,
        )
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.run, daemon=True)
        self.thread.start()

    def handle(self, line: bytes, peer: Peer) -> bytes:
        self.seen.append(line)
        return reply_ok({"echo": line.decode(errors="replace")})

    def run(self) -> None:
        while not self.stop.is_set():
            self.server.poll(0.01)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2)
        self.server.close()
