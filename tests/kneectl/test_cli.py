"""The command line's split: the daemon's commands parse with kneectl.daemon.cli alone."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

from kneectl import __version__
from kneectl.cli import DAEMON_COMMANDS, EXIT_SIGPIPE, build_parser
from tests.busutil import REPO_ROOT


def commands(parser: argparse.ArgumentParser) -> set[str]:
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return set(sub.choices)


def test_daemon_commands_are_what_kneectl_daemon_cli_registers() -> None:
    alone = commands(build_parser(("kneectl.daemon.cli",))) - {"simulate"}
    assert alone == DAEMON_COMMANDS
    assert alone < commands(build_parser())


def test_status_imports_no_numba() -> None:
    """An operator's `kneectl status` (no numba cache directory of its own, no compile)."""
    code = (
        "import sys; from kneectl import cli\n"
        "try:\n    cli.main(['status', '--socket', '/nonexistent/control.sock'])\n"
        "finally:\n    print('numba' in sys.modules)"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=REPO_ROOT
    )
    assert proc.stdout.strip().splitlines()[-1] == "False", proc.stdout + proc.stderr


def test_version() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "kneectl", "--version"],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO_ROOT,
    )
    assert proc.returncode == 0 and proc.stdout.strip() == f"kneectl {__version__}"


def test_a_closed_pipe_ends_quietly(tmp_path: Path) -> None:
    """`kneectl trials | head -0`: the reader is gone before the first line; no traceback."""
    r, w = os.pipe()
    os.close(r)
    proc = subprocess.run(
        [sys.executable, "-m", "kneectl", "trials", "--dir", str(tmp_path)],
        stdout=w,
        stderr=subprocess.PIPE,
        text=True,
        timeout=60,
        cwd=REPO_ROOT,
    )
    os.close(w)
    assert proc.returncode == EXIT_SIGPIPE, proc.stderr
    assert proc.stderr == ""
