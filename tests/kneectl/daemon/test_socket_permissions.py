"""Who may use the control socket: a user outside the daemon's group is told so, and the
socket gets the configured group without a chown where the unit forbids one."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from tests.busutil import REPO_ROOT

OWNER = 64999  # the daemon's user and group, as far as the directory knows


@pytest.mark.skipif(
    os.geteuid() != 0 or not shutil.which("setpriv"),
    reason="needs root and setpriv: the client runs as root without the right to ignore "
    "file permissions, i.e. as any user outside the daemon's group",
)
def test_status_as_a_user_the_socket_refuses(tmp_path: Path) -> None:
    private = tmp_path / "run"
    private.mkdir(mode=0o750)  # as RuntimeDirectoryMode=0750: the group may enter, others not
    os.chown(private, OWNER, OWNER)
    path = private / "control.sock"
    server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    server.bind(str(path))
    server.listen()

    no_override = ["setpriv", "--bounding-set=-dac_override,-dac_read_search", "--"]
    try:
        proc = subprocess.run(
            [*no_override, sys.executable, "-m", "kneectl", "status", "--socket", str(path)],
            capture_output=True,
            text=True,
            timeout=60,
            cwd=REPO_ROOT,
        )
    finally:
        server.close()
    assert proc.returncode == 1, proc.stderr
    assert "not allowed to use the control socket" in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr


def test_the_daemons_own_group_needs_no_chown(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Under systemd the unit's SystemCallFilter (~@privileged) refuses chown with EPERM;
    the socket already has the daemon's group, which is the configured one there."""
    import grp

    from kneectl.daemon.server import ControlServer

    def refused(*_: object) -> None:
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "chown", refused)
    own = grp.getgrgid(os.getegid()).gr_name
    server = ControlServer(str(tmp_path / "control.sock"), 0o660, own, lambda line, peer: line)
    try:
        assert (tmp_path / "control.sock").stat().st_gid == os.getegid()
    finally:
        server.close()
