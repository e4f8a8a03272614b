"""The command line's split: the daemon's commands parse with kneectl.daemon.cli alone."""

from __future__ import annotations

import argparse
import subprocess
import sys

from kneectl.cli import DAEMON_COMMANDS, build_parser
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
