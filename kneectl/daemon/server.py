"""The control socket: a Unix stream socket, JSON lines, many clients, one thread.

A client that sends garbage gets an error reply per line; one that floods is answered at
the rate the daemon chooses and cut off when its unread replies pile up; one that hangs up
mid-line is forgotten. None of that can reach the cycle, which shares no lock and no thread
with this server.
"""

from __future__ import annotations

import contextlib
import grp
import os
import pwd
import selectors
import socket
import stat
import struct
from collections.abc import Callable
from pathlib import Path

from kneectl.daemon.protocol import MAX_LINE_BYTES, reply_error

__all__ = ["ControlServer", "SocketInUseError"]

MAX_PENDING_OUTPUT = 256 * 1024  # a client that does not read its replies is cut off
MAX_REQUESTS_PER_TICK = 64  # per client and poll; the rest waits in the kernel buffer


class SocketInUseError(RuntimeError):
    pass


def peer_credentials(sock: socket.socket) -> tuple[int, int, int]:
    """(pid, uid, gid) of the process at the other end (SO_PEERCRED)."""
    raw = sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
    pid, uid, gid = struct.unpack("3i", raw)
    return pid, uid, gid


def peer_allowed(uid: int, gid: int, group: str) -> bool:
    """Root, the daemon's own user, or (when a group is configured) a member of it."""
    if uid in (0, os.geteuid()):
        return True
    if not group:
        return False
    try:
        allowed = grp.getgrnam(group).gr_gid
    except KeyError:
        return False
    if gid == allowed:
        return True
    try:
        name = pwd.getpwuid(uid).pw_name
    except KeyError:
        return False
    return allowed in os.getgrouplist(name, gid)


class _Client:
    __slots__ = ("discarding", "inbuf", "outbuf", "sock")

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.inbuf = bytearray()
        self.outbuf = bytearray()
        self.discarding = False  # inside a line that was too long: drop up to its newline


class ControlServer:
    """Serves ``handle(line) -> reply bytes`` on a Unix socket."""

    def __init__(self, path: str, mode: int, group: str, handle: Callable[[bytes], bytes]) -> None:
        self.path = Path(path)
        self.group = group
        self.handle = handle
        self.peers_refused = 0
        self.selector = selectors.DefaultSelector()
        self.clients: dict[int, _Client] = {}
        self.listener = self._listen(mode, group)
        self.selector.register(self.listener, selectors.EVENT_READ, None)
        self.requests_served = 0
        self.clients_dropped = 0

    def _listen(self, mode: int, group: str) -> socket.socket:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.exists() or self.path.is_symlink():
            if not stat.S_ISSOCK(self.path.lstat().st_mode):
                raise SocketInUseError(f"{self.path} exists and is not a socket")
            probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            try:
                probe.connect(str(self.path))
            except OSError:
                self.path.unlink()  # stale: its daemon is gone
            else:
                raise SocketInUseError(f"another kneectl daemon is serving {self.path}")
            finally:
                probe.close()
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        sock.bind(str(self.path))
        os.chmod(self.path, mode)
        # the socket is born with the daemon's own group: chown only to another one (under
        # systemd the unit's system-call filter refuses chown, and its Group= is this one)
        if group and grp.getgrnam(group).gr_gid != os.getegid():
            os.chown(self.path, -1, grp.getgrnam(group).gr_gid)
        sock.listen(16)
        sock.setblocking(False)
        return sock

    def poll(self, timeout_s: float) -> None:
        """Serve whatever is ready within ``timeout_s``."""
        backlog = [c for c in self.clients.values() if b"\n" in c.inbuf]
        for waiting in backlog:  # lines left over from the last poll
            if waiting.sock.fileno() in self.clients:
                self._serve_lines(waiting)
        if backlog:
            timeout_s = 0.0
        for key, events in self.selector.select(timeout_s):
            if key.data is None:
                self._accept()
                continue
            client: _Client = key.data
            if events & selectors.EVENT_READ:
                self._read(client)
            if events & selectors.EVENT_WRITE and client.sock.fileno() in self.clients:
                self._flush(client)

    def _accept(self) -> None:
        try:
            sock, _ = self.listener.accept()
        except OSError:
            return
        _pid, uid, gid = peer_credentials(sock)
        if not peer_allowed(uid, gid, self.group):
            self.peers_refused += 1
            with contextlib.suppress(OSError):
                sock.sendall(
                    reply_error(
                        "forbidden", f"uid {uid} may not command this daemon (not in its group)"
                    )
                )
            sock.close()
            return
        sock.setblocking(False)
        client = _Client(sock)
        self.clients[sock.fileno()] = client
        self.selector.register(sock, selectors.EVENT_READ, client)

    def _drop(self, client: _Client) -> None:
        fd = client.sock.fileno()
        if fd in self.clients:
            del self.clients[fd]
            self.selector.unregister(client.sock)
        client.sock.close()

    def _read(self, client: _Client) -> None:
        try:
            data = client.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._drop(client)
            return
        if not data:  # hung up (a half line in the buffer is forgotten)
            self._drop(client)
            return
        client.inbuf += data
        self._serve_lines(client)

    def _serve_lines(self, client: _Client) -> None:
        """Answer the complete lines in the client's buffer, at most MAX_REQUESTS_PER_TICK
        now (the rest on the next poll: one client cannot keep the others waiting)."""
        served = 0
        while served < MAX_REQUESTS_PER_TICK:
            newline = client.inbuf.find(b"\n")
            if newline < 0:
                if len(client.inbuf) > MAX_LINE_BYTES and not client.discarding:
                    self._reply(
                        client,
                        reply_error("too_long", f"request longer than {MAX_LINE_BYTES} bytes"),
                    )
                    client.discarding = True
                if client.discarding:
                    client.inbuf.clear()
                break
            line = bytes(client.inbuf[:newline]).rstrip(b"\r")
            del client.inbuf[: newline + 1]
            if client.discarding:  # the tail of a line already refused
                client.discarding = False
                continue
            if len(line) > MAX_LINE_BYTES:
                self._reply(
                    client, reply_error("too_long", f"request longer than {MAX_LINE_BYTES} bytes")
                )
            else:
                self._reply(client, self.handle(line))
            self.requests_served += 1
            served += 1
            if client.sock.fileno() not in self.clients:
                return  # cut off for not reading its replies
        if client.sock.fileno() in self.clients:
            self._flush(client)

    def _reply(self, client: _Client, reply: bytes) -> None:
        client.outbuf += reply
        if len(client.outbuf) > MAX_PENDING_OUTPUT:
            self.clients_dropped += 1
            self._drop(client)

    def _flush(self, client: _Client) -> None:
        if client.sock.fileno() not in self.clients:
            return
        if client.outbuf:
            try:
                sent = client.sock.send(client.outbuf)
                del client.outbuf[:sent]
            except (BlockingIOError, InterruptedError):
                pass
            except OSError:
                self._drop(client)
                return
        events = selectors.EVENT_READ | (selectors.EVENT_WRITE if client.outbuf else 0)
        self.selector.modify(client.sock, events, client)

    def close(self) -> None:
        for client in list(self.clients.values()):
            self._drop(client)
        self.selector.close()
        self.listener.close()
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()
