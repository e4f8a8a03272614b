"""Who may use the control socket: a user outside the daemon's group is told so, and the
socket gets the configured group without a chown where the unit forbids one."""

from __future__ import annotations

import ctypes.util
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


# A real seccomp filter, as the unit's SystemCallFilter=~@privileged installs one: the @chown
# set (systemd-analyze syscall-filter @chown, systemd 252) refused with EPERM
# (SystemCallErrorNumber=EPERM), loaded with libseccomp in a child before it opens the socket.
_UNDER_THE_UNITS_FILTER = r"""
import ctypes, errno, grp, os, sys
from pathlib import Path
lib = ctypes.CDLL("libseccomp.so.2", use_errno=True)
lib.seccomp_init.restype = ctypes.c_void_p
lib.seccomp_init.argtypes = [ctypes.c_uint32]
lib.seccomp_rule_add.argtypes = [ctypes.c_void_p, ctypes.c_uint32, ctypes.c_int, ctypes.c_uint]
lib.seccomp_load.argtypes = [ctypes.c_void_p]
ctx = lib.seccomp_init(0x7FFF0000)  # SCMP_ACT_ALLOW
for name in sys.argv[3].split():
    nr = lib.seccomp_syscall_resolve_name(name.encode())
    if nr >= 0:
        assert lib.seccomp_rule_add(ctx, 0x00050000 | errno.EPERM, nr, 0) == 0  # SCMP_ACT_ERRNO
assert lib.seccomp_load(ctx) == 0
try:
    os.chown(sys.argv[1] + ".probe", -1, -1)
except PermissionError:
    print("chown refused")
except FileNotFoundError:
    print("chown allowed")
from kneectl.bus.spec import BusSpec
from kneectl.config import load_config, replace
from kneectl.daemon.service import Daemon, StartupError
cfg = load_config()
cfg = replace(cfg, daemon=replace(cfg.daemon, socket_group=sys.argv[2]))
daemon = Daemon(cfg, BusSpec("virtual", "x"), sys.argv[1], Path("."))
try:
    server = daemon._open_control_socket()
except StartupError as exc:
    print("refused:", exc)
else:
    print("gid", os.stat(sys.argv[1]).st_gid, "own", os.getegid())
    server.close()
"""
CHOWN_SET = "chown chown32 fchown fchown32 fchownat lchown lchown32"


def _chown_set() -> str:
    """The @chown set as this machine's systemd names it (else systemd 252's)."""
    if shutil.which("systemd-analyze"):
        out = subprocess.run(
            ["systemd-analyze", "syscall-filter", "@chown"], capture_output=True, text=True
        ).stdout
        names = [line.strip() for line in out.splitlines()[1:] if line.strip()[:1].isalpha()]
        if names:
            return " ".join(names)
    return CHOWN_SET


@pytest.mark.skipif(
    ctypes.util.find_library("seccomp") is None,
    reason="needs libseccomp to load a system-call filter like the unit's",
)
def test_the_socket_group_under_the_units_system_call_filter(tmp_path: Path) -> None:
    import grp

    own = grp.getgrgid(os.getegid()).gr_name
    other = next(g.gr_name for g in grp.getgrall() if g.gr_gid != os.getegid())

    def run(group: str) -> str:
        path = tmp_path / f"{group}.sock"
        proc = subprocess.run(
            [sys.executable, "-c", _UNDER_THE_UNITS_FILTER, str(path), group, _chown_set()],
            capture_output=True,
            text=True,
            timeout=60,
            cwd=REPO_ROOT,
        )
        assert proc.returncode == 0, proc.stderr
        return proc.stdout

    mine = run(own)  # the unit's case: socket_group is its Group=, no chown needed
    assert "chown refused" in mine
    assert f"gid {os.getegid()} own {os.getegid()}" in mine
    assert "gid" in run("")  # empty: the daemon's group, no chown
    refused = run(other)  # another group: a clear start-up error, not a traceback
    assert "refused: control socket" in refused and "SystemCallFilter" in refused, refused
    assert not (tmp_path / f"{other}.sock").exists()
