"""The control socket server on its own: lines, garbage, floods, hang-ups and who may talk."""

from __future__ import annotations

import contextlib
import json
import os
import socket
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from kneectl.daemon.server import ControlServer, SocketInUseError, peer_allowed
from tests.kneectl.daemon.served import Served

NOBODY_UID = 65534
NOGROUP_GID = 65534


@pytest.fixture
def public_dir() -> Iterator[Path]:
    """A directory another uid can reach (pytest's tmp_path is root-only)."""
    path = Path(tempfile.mkdtemp(prefix="kneectl-sock-"))
    path.chmod(0o755)
    yield path
    for child in path.iterdir():
        child.unlink()
    path.rmdir()


@pytest.fixture
def served(public_dir: Path) -> Iterator[Served]:
    s = Served(public_dir / "control.sock")
    yield s
    s.close()


def connect(path: Path) -> socket.socket:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.settimeout(5)
    sock.connect(str(path))
    return sock


def test_one_reply_per_line_in_order(served: Served) -> None:
    sock = connect(served.server.path)
    sock.sendall(b"a\nbb\r\nccc\n")
    f = sock.makefile("rb")
    assert [json.loads(f.readline())["echo"] for _ in range(3)] == ["a", "bb", "ccc"]
    sock.close()


def test_line_split_across_sends_is_one_request(served: Served) -> None:
    sock = connect(served.server.path)
    f = sock.makefile("rb")
    sock.sendall(b'{"cmd": "st')
    sock.sendall(b'atus"}\n')
    assert json.loads(f.readline())["echo"] == '{"cmd": "status"}'
    sock.close()


def test_too_long_line_is_refused_and_the_rest_is_served(served: Served) -> None:
    sock = connect(served.server.path)
    f = sock.makefile("rb")
    sock.sendall(b"x" * 50_000 + b"\nafter\n")
    first = json.loads(f.readline())
    assert first["ok"] is False and first["error"] == "too_long"
    assert json.loads(f.readline())["echo"] == "after"
    assert all(len(line) < 10_000 for line in served.seen)
    sock.close()


def test_hang_up_mid_line_is_forgotten(served: Served) -> None:
    sock = connect(served.server.path)
    sock.sendall(b'{"cmd": "ena')
    sock.close()
    other = connect(served.server.path)
    other.sendall(b"ok\n")
    assert json.loads(other.makefile("rb").readline())["echo"] == "ok"
    assert served.seen == [b"ok"]
    other.close()


def test_a_client_that_never_reads_is_cut_off(served: Served) -> None:
    flood = connect(served.server.path)
    flood.setblocking(False)
    try:
        for _ in range(100_000):
            flood.send(b"x\n" * 1000)
    except (BlockingIOError, BrokenPipeError, ConnectionResetError):
        pass
    polite = connect(served.server.path)
    polite.sendall(b"still here\n")
    assert json.loads(polite.makefile("rb").readline())["echo"] == "still here"
    for _ in range(500):  # the flood's queued lines are answered until its replies pile up
        if served.server.clients_dropped:
            break
        threading.Event().wait(0.01)
    assert served.server.clients_dropped == 1
    flood.close()
    polite.close()


def test_a_live_server_keeps_its_socket(served: Served) -> None:
    with pytest.raises(SocketInUseError, match="another kneectl daemon"):
        ControlServer(str(served.server.path), 0o660, "", lambda line, peer: b"")


def test_a_stale_socket_file_is_replaced(public_dir: Path) -> None:
    path = public_dir / "stale.sock"
    dead = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    dead.bind(str(path))
    dead.close()  # the file stays, nobody listens
    s = Served(path)
    try:
        sock = connect(path)
        sock.sendall(b"x\n")
        assert json.loads(sock.makefile("rb").readline())["echo"] == "x"
        sock.close()
    finally:
        s.close()
    assert not path.exists()  # and the server removes its socket when it closes


def test_socket_mode_is_applied(public_dir: Path) -> None:
    s = Served(public_dir / "m.sock", mode=0o660)
    try:
        assert (public_dir / "m.sock").stat().st_mode & 0o777 == 0o660
    finally:
        s.close()


def _connect_as(path: Path, uid: int, gid: int) -> bytes:
    """Connect from a child process running as uid/gid; what it read back."""
    read, write = os.pipe()
    pid = os.fork()
    if pid == 0:  # pragma: no cover - the child
        os.close(read)
        try:
            os.setgroups([])
            os.setgid(gid)
            os.setuid(uid)
            sock = connect(path)
            with contextlib.suppress(BrokenPipeError):  # refused and closed already:
                sock.sendall(b"hello\n")  # its one reply is still there to read
            data = sock.makefile("rb").readline()
            os.write(write, data or b"<closed>")
        except BaseException as exc:  # report anything to the parent
            os.write(write, f"<{type(exc).__name__}>".encode())
        os._exit(0)
    os.close(write)
    os.waitpid(pid, 0)
    data = os.read(read, 65536)
    os.close(read)
    return data


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to act as a second uid")
def test_only_peers_in_the_configured_group_may_command(public_dir: Path) -> None:
    path = public_dir / "peer.sock"
    # the file mode lets everyone connect, so that SO_PEERCRED is what decides
    s = Served(path, group="nogroup", mode=0o666)
    try:
        in_group = json.loads(_connect_as(path, NOBODY_UID, NOGROUP_GID))
        assert in_group["ok"] is True
        outsider = _connect_as(path, NOBODY_UID, 1)  # nobody, group daemon
        refused = json.loads(outsider)
        assert refused["ok"] is False and refused["error"] == "forbidden"
        assert f"uid {NOBODY_UID}" in refused["message"]
        assert s.server.peers_refused == 1
        assert s.seen == [b"hello"]  # the outsider's line never reached the handler
    finally:
        s.close()


def test_peer_rules() -> None:
    assert peer_allowed(0, 0, "")
    assert peer_allowed(os.geteuid(), 0, "")
    assert not peer_allowed(NOBODY_UID, 1, "") or os.geteuid() == NOBODY_UID
    assert peer_allowed(NOBODY_UID, NOGROUP_GID, "nogroup")
    assert not peer_allowed(NOBODY_UID, 1, "no-such-group-here")


# --- bounds (issue 13): clients, idle connections, half lines, input, descriptors -----------


def _closed_by_server(sock: socket.socket, timeout_s: float = 3.0) -> list[dict[str, object]]:
    """The replies the server sent before it closed ``sock`` (fails if it does not)."""
    sock.settimeout(timeout_s)
    data = b""
    while True:
        chunk = sock.recv(65536)
        if not chunk:
            break
        data += chunk
    return [json.loads(line) for line in data.splitlines()]


def test_clients_beyond_the_limit_are_turned_away(public_dir: Path) -> None:
    s = Served(public_dir / "c.sock", max_clients=3)
    try:
        kept = [connect(s.server.path) for _ in range(3)]
        for sock in kept:  # each one accepted and served
            sock.sendall(b"hi\n")
            assert json.loads(sock.makefile("rb").readline())["echo"] == "hi"
        extra = connect(s.server.path)
        (reply,) = _closed_by_server(extra)
        assert reply["error"] == "busy" and "3 clients" in str(reply["message"])
        assert s.server.clients_turned_away == 1
        kept.pop().close()
        for _ in range(100):  # its slot is free once the server has seen the hang-up
            if len(s.server.clients) < 3:
                break
            threading.Event().wait(0.01)
        again = connect(s.server.path)
        again.sendall(b"in\n")
        assert json.loads(again.makefile("rb").readline())["echo"] == "in"
        for sock in [*kept, extra, again]:
            sock.close()
    finally:
        s.close()


def test_a_half_line_is_not_kept_forever(public_dir: Path) -> None:
    s = Served(public_dir / "c.sock", partial_line_s=0.2)
    try:
        slow = connect(s.server.path)
        slow.sendall(b'{"cmd": "ena')
        other = connect(s.server.path)
        (reply,) = _closed_by_server(slow)
        assert reply["error"] == "timeout"
        other.sendall(b"fine\n")  # the others are served as before
        assert json.loads(other.makefile("rb").readline())["echo"] == "fine"
        assert s.seen == [b"fine"] and len(s.closed) == 1
        other.close()
    finally:
        s.close()


def test_an_idle_connection_is_closed(public_dir: Path) -> None:
    s = Served(public_dir / "c.sock", idle_s=0.3)
    try:
        idle = connect(s.server.path)
        idle.sendall(b"one\n")
        idle.settimeout(3.0)
        assert json.loads(idle.recv(4096).splitlines()[0])["echo"] == "one"
        assert [r["error"] for r in _closed_by_server(idle)] == ["idle"]
        assert s.server.clients_dropped == 1
    finally:
        s.close()


def test_input_is_read_no_further_ahead_than_the_bound(public_dir: Path) -> None:
    from kneectl.daemon.server import MAX_INPUT_BYTES

    s = Served(public_dir / "c.sock")
    try:
        sock = connect(s.server.path)
        f = sock.makefile("rb")
        reader = threading.Thread(target=lambda: [f.readline() for _ in range(100_000)])
        reader.start()
        sock.sendall(b"x\n" * 100_000)  # 200 kB of requests in one go, answers read meanwhile
        reader.join(30)
        assert len(s.seen) == 100_000
        assert s.server.input_high_water <= MAX_INPUT_BYTES
        sock.close()
    finally:
        s.close()


def test_out_of_file_descriptors_backs_off_logs_once_and_recovers(public_dir: Path) -> None:
    import resource

    s = Served(public_dir / "c.sock")
    waiting = [socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) for _ in range(3)]
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    highest = max(int(fd) for fd in os.listdir("/proc/self/fd"))
    fillers: list[int] = []
    try:
        # no descriptor left for the server's accept (the clients' sockets exist already)
        resource.setrlimit(resource.RLIMIT_NOFILE, (highest + 1, hard))
        with contextlib.suppress(OSError):  # and the free numbers below it taken
            while True:
                fillers.append(os.open(os.devnull, os.O_RDONLY))
        for sock in waiting:
            sock.settimeout(5)
            sock.connect(str(s.server.path))  # into the listen backlog: no fd needed
        threading.Event().wait(0.8)
        pauses = s.server.accept_pauses
        assert 1 <= pauses <= 8, pauses  # 0.05, 0.1, 0.2, 0.4 s ...: no spin
        assert s.logged == ["control socket: out of file descriptors, accepting paused"]
    finally:
        for fd in fillers:
            os.close(fd)
        resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))
    try:
        for sock in waiting:  # accepted once descriptors are back, within the back-off
            sock.sendall(b"back\n")
            assert json.loads(sock.makefile("rb").readline())["echo"] == "back"
    finally:
        for sock in waiting:
            sock.close()
        s.close()


def test_a_client_whose_replies_are_backed_up_is_waited_for_not_spun_on(
    public_dir: Path,
) -> None:
    """Lines wait while a slow reader's replies are backed up: the server's poll then sleeps
    until the socket drains (a write event) instead of returning at once to serve lines it
    may not serve (a spin that took a core until the client was cut off)."""
    import time

    from kneectl.daemon.server import OUTPUT_HIGH_WATER, ControlServer

    server = ControlServer(
        str(public_dir / "c.sock"), 0o660, "", lambda line, peer: b"r" * 1000 + b"\n"
    )
    sock = connect(server.path)
    try:
        sock.setblocking(False)
        with contextlib.suppress(BlockingIOError):
            for _ in range(400):
                sock.send(b"x\n" * 100)  # never read: the replies back up
        for _ in range(200):  # until the server holds its high water of replies
            server.poll(0.001)
            (client,) = server.clients.values()
            if len(client.outbuf) >= OUTPUT_HIGH_WATER and b"\n" in client.inbuf:
                break
        assert len(client.outbuf) >= OUTPUT_HIGH_WATER and b"\n" in client.inbuf
        polls, start = 0, time.monotonic()
        while time.monotonic() - start < 0.3:
            server.poll(0.05)
            polls += 1
        assert polls <= 8, polls  # 0.05 s each: slept, not spun (a spin does thousands)
    finally:
        sock.close()
        server.close()
