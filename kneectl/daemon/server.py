"""The control socket: a Unix stream socket, JSON lines, many clients, one thread.

A client that sends garbage gets an error reply per line; one that floods is answered at
the rate the daemon chooses, read no faster than it is answered (a bounded input buffer, and
no more of its lines read or served while OUTPUT_HIGH_WATER of replies wait), and cut off when
its replies wait OUTPUT_STALL_S without a byte taken; one that hangs up mid-line is forgotten; one
that leaves half a line for ``partial_line_s`` or says nothing for ``idle_s`` is cut off.
At most ``max_clients`` at once: the next one gets a ``busy`` reply and is closed. When
the process runs out of file descriptors (EMFILE, ENFILE) the listener is left alone for a
back-off instead of being retried in a spin, and that is logged once per episode. None of
that can reach the cycle, which shares no lock and no thread with this server.
"""

from __future__ import annotations

import contextlib
import errno
import grp
import itertools
import os
import pwd
import selectors
import socket
import stat
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from kneectl.daemon.protocol import MAX_LINE_BYTES, reply_error

__all__ = ["ControlServer", "Peer", "SocketInUseError"]

MAX_PENDING_OUTPUT = 256 * 1024  # a client that does not read its replies is cut off
# replies waiting to be sent: no more of the client's lines are read or served until they
# have gone (a client that reads slowly is slowed down, not cut off)
OUTPUT_HIGH_WATER = 64 * 1024
OUTPUT_STALL_S = 2.0  # replies waiting that long without a byte taken: the client is cut off
MAX_REQUESTS_PER_TICK = 64  # per client and poll; the rest waits in the kernel buffer
MAX_INPUT_BYTES = 4 * MAX_LINE_BYTES  # read no more of a client than this ahead of its replies
MAX_CLIENTS = 16
IDLE_S = 120.0  # a connection without a request for this long is closed
PARTIAL_LINE_S = 5.0  # a line begun and not ended within this is refused, the client closed
ACCEPT_BACKOFF_S = (0.05, 1.0)  # out of descriptors: the first pause, doubled up to the last
OUT_OF_DESCRIPTORS = (errno.EMFILE, errno.ENFILE, errno.ENOBUFS, errno.ENOMEM)


@dataclass(frozen=True, slots=True)
class Peer:
    """One connection: ``id`` is unique for the server's life (file descriptors are not);
    ``pid``/``uid`` from SO_PEERCRED when it connected."""

    id: int
    pid: int
    uid: int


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
    __slots__ = (
        "discarding",
        "inbuf",
        "last_request_s",
        "outbuf",
        "output_stalled_since_s",
        "partial_since_s",
        "peer",
        "sock",
    )

    def __init__(self, sock: socket.socket, peer: Peer, now_s: float) -> None:
        self.sock = sock
        self.peer = peer
        self.inbuf = bytearray()
        self.outbuf = bytearray()
        self.output_stalled_since_s: float | None = None  # replies wait, none taken since
        self.discarding = False  # inside a line that was too long: drop up to its newline
        self.last_request_s = now_s
        self.partial_since_s: float | None = None  # when the unfinished line in inbuf began


Handler = Callable[[bytes, Peer], bytes]


class ControlServer:
    """Serves ``handle(line, peer) -> reply bytes`` on a Unix socket; ``on_close(peer)`` is
    called when a connection ends, whichever end closed it."""

    def __init__(
        self,
        path: str,
        mode: int,
        group: str,
        handle: Handler,
        *,
        on_close: Callable[[Peer], None] | None = None,
        log: Callable[[str, dict[str, object]], None] | None = None,
        max_clients: int = MAX_CLIENTS,
        idle_s: float = IDLE_S,
        partial_line_s: float = PARTIAL_LINE_S,
    ) -> None:
        self.path = Path(path)
        self.group = group
        self.handle = handle
        self.on_close = on_close
        self.log = log
        self.max_clients = max_clients
        self.idle_s = idle_s
        self.partial_line_s = partial_line_s
        self.peers_refused = 0
        self.selector = selectors.DefaultSelector()
        self.clients: dict[int, _Client] = {}
        self.listener = self._listen(mode, group)
        self.selector.register(self.listener, selectors.EVENT_READ, None)
        self.requests_served = 0
        self.clients_dropped = 0  # cut off: unread replies, a half line, idle
        self.clients_turned_away = 0  # over max_clients
        self.accept_pauses = 0  # out of file descriptors
        self.input_high_water = 0  # the most bytes one client's input buffer has held
        self._accept_paused_until: float | None = None
        self._backoff_s = ACCEPT_BACKOFF_S[0]
        self._ids = itertools.count(1)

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
            try:
                os.chown(self.path, -1, grp.getgrnam(group).gr_gid)
            except PermissionError:
                sock.close()
                self.path.unlink()
                raise PermissionError(
                    f"cannot give the socket to group {group!r} (chown refused: not a member, "
                    "or under systemd the unit's SystemCallFilter=~@privileged); make it the "
                    "daemon's own group (the unit's Group=), or leave daemon.socket_group empty"
                ) from None
        sock.listen(16)
        sock.setblocking(False)
        return sock

    def poll(self, timeout_s: float) -> None:
        """Serve whatever is ready within ``timeout_s``."""
        now = time.monotonic()
        self._reap(now)
        paused_until = self._accept_paused_until
        if paused_until is not None:
            if now >= paused_until:
                self._accept_paused_until = None
                self.selector.register(self.listener, selectors.EVENT_READ, None)
            else:
                timeout_s = min(timeout_s, paused_until - now)
        # lines left over from the last poll whose replies may go out now; a client whose
        # replies are backed up waits for its socket to drain (a write event), not in a spin
        backlog = [c for c in self.clients.values() if self._may_serve(c)]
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
                if client.sock.fileno() in self.clients and self._may_serve(client):
                    self._serve_lines(client)  # the lines that waited for the replies to go

    def _reap(self, now: float) -> None:
        """Cut off the clients that left half a line too long, or have gone idle."""
        for client in list(self.clients.values()):
            if client.outbuf:  # what the client took since the last poll counts as read
                self._flush(client)
                if client.sock.fileno() not in self.clients:
                    continue
            begun = client.partial_since_s
            stalled = client.output_stalled_since_s
            if stalled is not None and now - stalled > OUTPUT_STALL_S:
                self._goodbye(client, "not_reading", f"replies not read for {OUTPUT_STALL_S:g} s")
            elif begun is not None and now - begun > self.partial_line_s:
                self._goodbye(client, "timeout", f"a line unfinished for {self.partial_line_s:g} s")
            elif now - client.last_request_s > self.idle_s:
                self._goodbye(client, "idle", f"no request for {self.idle_s:g} s")

    def _goodbye(self, client: _Client, kind: str, why: str) -> None:
        with contextlib.suppress(OSError):
            client.sock.send(reply_error(kind, f"{why}: closing the connection"))
        self.clients_dropped += 1
        self._drop(client)

    def _pause_accepting(self, exc: OSError) -> None:
        """Out of descriptors: the pending connection stays in the backlog; the listener is
        taken out of the selector for a back-off (else it is ready at once, forever)."""
        self.selector.unregister(self.listener)
        self._accept_paused_until = time.monotonic() + self._backoff_s
        if self.log is not None and self._backoff_s == ACCEPT_BACKOFF_S[0]:
            self.log(  # once per episode: its first pause
                "control socket: out of file descriptors, accepting paused",
                {"error": os.strerror(exc.errno or 0), "clients": len(self.clients)},
            )
        self.accept_pauses += 1
        self._backoff_s = min(2 * self._backoff_s, ACCEPT_BACKOFF_S[1])

    def _accept(self) -> None:
        try:
            sock, _ = self.listener.accept()
        except OSError as exc:
            if exc.errno in OUT_OF_DESCRIPTORS:
                self._pause_accepting(exc)
            return
        self._backoff_s = ACCEPT_BACKOFF_S[0]  # an accept that worked ends the episode
        if len(self.clients) >= self.max_clients:
            self.clients_turned_away += 1
            with contextlib.suppress(OSError):
                sock.send(reply_error("busy", f"{self.max_clients} clients already connected"))
            sock.close()
            return
        pid, uid, gid = peer_credentials(sock)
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
        client = _Client(sock, Peer(next(self._ids), pid, uid), time.monotonic())
        self.clients[sock.fileno()] = client
        self.selector.register(sock, selectors.EVENT_READ, client)

    def _drop(self, client: _Client) -> None:
        fd = client.sock.fileno()
        known = fd in self.clients
        if known:
            del self.clients[fd]
            self.selector.unregister(client.sock)
        client.sock.close()
        if known and self.on_close is not None:
            self.on_close(client.peer)

    def _read(self, client: _Client) -> None:
        room = MAX_INPUT_BYTES - len(client.inbuf)
        if room <= 0:  # complete lines wait: read more once they are answered
            return
        try:
            data = client.sock.recv(room)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._drop(client)
            return
        if not data:  # hung up (a half line in the buffer is forgotten)
            self._drop(client)
            return
        client.inbuf += data
        self.input_high_water = max(self.input_high_water, len(client.inbuf))
        self._serve_lines(client)

    def _serve_lines(self, client: _Client) -> None:
        """Answer the complete lines in the client's buffer, at most MAX_REQUESTS_PER_TICK
        now (the rest on the next poll: one client cannot keep the others waiting)."""
        served = 0
        while served < MAX_REQUESTS_PER_TICK and len(client.outbuf) < OUTPUT_HIGH_WATER:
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
            client.last_request_s = time.monotonic()
            if client.discarding:  # the tail of a line already refused
                client.discarding = False
                continue
            if len(line) > MAX_LINE_BYTES:
                self._reply(
                    client, reply_error("too_long", f"request longer than {MAX_LINE_BYTES} bytes")
                )
            else:
                self._reply(client, self.handle(line, client.peer))
            self.requests_served += 1
            served += 1
            if client.sock.fileno() not in self.clients:
                return  # cut off for not reading its replies
        if client.discarding or (client.inbuf and b"\n" not in client.inbuf):
            if client.partial_since_s is None:
                client.partial_since_s = time.monotonic()
        else:
            client.partial_since_s = None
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
                if sent:
                    client.output_stalled_since_s = None
            except (BlockingIOError, InterruptedError):
                pass
            except OSError:
                self._drop(client)
                return
        if not client.outbuf:
            client.output_stalled_since_s = None
        elif client.output_stalled_since_s is None:
            client.output_stalled_since_s = time.monotonic()
        self.selector.modify(client.sock, self._interest(client), client)

    @staticmethod
    def _may_serve(client: _Client) -> bool:
        return len(client.outbuf) < OUTPUT_HIGH_WATER and b"\n" in client.inbuf

    def _interest(self, client: _Client) -> int:
        """Read while there is room for input and the replies are not backed up; write while
        replies wait, or lines wait for their turn (a writable socket wakes the loop for them)."""
        events = 0
        if len(client.inbuf) < MAX_INPUT_BYTES and len(client.outbuf) < OUTPUT_HIGH_WATER:
            events |= selectors.EVENT_READ
        if client.outbuf or self._may_serve(client):
            events |= selectors.EVENT_WRITE
        return events or selectors.EVENT_READ

    def close(self) -> None:
        self.on_close = None  # the daemon is stopping: its own shutdown ends any motion
        for client in list(self.clients.values()):
            self._drop(client)
        self.selector.close()
        self.listener.close()
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()
