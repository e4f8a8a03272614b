"""The client's wait for a starting daemon: connected once it has booted, a clear error
when it dies first or never comes up, or goes away before it answers."""

from __future__ import annotations

import subprocess
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from kneectl.cli import main as cli_main
from kneectl.daemon.cli import EXIT_NO_DAEMON
from kneectl.daemon.client import Client, DaemonUnavailableError, connect_when_up
from kneectl.daemon.protocol import reply_ok
from tests.kneectl.daemon.served import Served


class FakeDaemon(Served):
    """A control socket whose status state the test sets."""

    def __init__(self, path: Path) -> None:
        self.state = "BOOTING"
        super().__init__(path, mode=0o600)

    def handle(self, line: bytes, peer: object) -> bytes:
        return reply_ok({"status": {"state": self.state}})


@pytest.fixture
def alive() -> Iterator[subprocess.Popen[bytes]]:
    """A process that stands for a daemon still running."""
    proc = subprocess.Popen(["sleep", "30"])
    yield proc
    proc.kill()
    proc.wait()


def test_connects_once_the_state_is_one_asked_for(
    tmp_path: Path, alive: subprocess.Popen[bytes]
) -> None:
    fake = FakeDaemon(tmp_path / "control.sock")
    try:
        timer = threading.Timer(0.3, lambda: setattr(fake, "state", "READY"))
        timer.start()
        with connect_when_up(str(tmp_path / "control.sock"), alive, 5.0) as client:
            assert client.request({"cmd": "status"})["status"]["state"] == "READY"
        timer.join()
    finally:
        fake.close()


def test_a_state_not_asked_for_is_waited_past(
    tmp_path: Path, alive: subprocess.Popen[bytes]
) -> None:
    fake = FakeDaemon(tmp_path / "control.sock")
    fake.state = "FAULT"
    try:
        with pytest.raises(RuntimeError, match=r"did not come up in 0\.5 s"):
            connect_when_up(str(tmp_path / "control.sock"), alive, 0.5, states=("READY",))
    finally:
        fake.close()


def test_no_socket_times_out_with_the_log(tmp_path: Path, alive: subprocess.Popen[bytes]) -> None:
    log = tmp_path / "daemon.log"
    log.write_text("compiling kernels\n")
    with pytest.raises(RuntimeError, match=r"did not come up in 0\.3 s(?s:.*)compiling kernels"):
        connect_when_up(str(tmp_path / "none.sock"), alive, 0.3, log_path=log)


def test_a_daemon_that_exits_first_is_reported_with_its_exit_code_and_log(
    tmp_path: Path,
) -> None:
    log = tmp_path / "daemon.log"
    with log.open("wb") as out:
        proc = subprocess.Popen(
            ["sh", "-c", "echo 'config: limits.overruns_in_row must be > 0'; exit 2"],
            stdout=out,
        )
        proc.wait()
    with pytest.raises(RuntimeError, match=r"exited with 2(?s:.*)overruns_in_row must be > 0"):
        connect_when_up(str(tmp_path / "control.sock"), proc, 5.0, log_path=log)


def resetting_socket(path: Path) -> threading.Thread:
    """A daemon going away: it accepts one connection and closes it with the request unread,
    which resets it (the client's recv: ECONNRESET), as a daemon's exit did to a `kneectl
    status` on 2026-12-24."""
    import select
    import socket

    server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    server.bind(str(path))
    server.listen(1)

    def serve() -> None:
        conn, _ = server.accept()
        select.select([conn], [], [], 5.0)  # the request is there, not read
        conn.close()
        server.close()

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    return thread


def test_a_connection_reset_before_the_answer_is_the_daemon_gone(tmp_path: Path) -> None:
    path = tmp_path / "control.sock"
    thread = resetting_socket(path)
    with Client(str(path)) as client, pytest.raises(
        DaemonUnavailableError, match=r"the daemon closed the connection \(Connection reset"
    ):
        client.request({"cmd": "status"})
    thread.join(5.0)


def command_on_a_resetting_socket(
    command: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> tuple[int, str]:
    """`kneectl COMMAND` against a daemon that goes away before it answers: exit, stderr."""
    path = tmp_path / "control.sock"
    thread = resetting_socket(path)
    code = cli_main([command, "--socket", str(path)])
    thread.join(5.0)
    return code, capsys.readouterr().err


def test_status_says_the_daemon_went_away_without_a_traceback(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, err = command_on_a_resetting_socket("status", tmp_path, capsys)
    assert code == EXIT_NO_DAEMON
    assert "the daemon went away before it answered" in err and "Traceback" not in err


def test_any_command_says_the_daemon_went_away_without_a_traceback(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, err = command_on_a_resetting_socket("enable", tmp_path, capsys)
    assert code == EXIT_NO_DAEMON
    assert "kneectl: the daemon went away" in err and "Traceback" not in err
    assert "start it" not in err  # it was there: not "no daemon"
