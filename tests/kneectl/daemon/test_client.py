"""The client's wait for a starting daemon: connected once it has booted, a clear error
when it dies first or never comes up."""

from __future__ import annotations

import subprocess
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from kneectl.daemon.client import connect_when_up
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
