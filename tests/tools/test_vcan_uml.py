"""tools/vcan-uml as its users see it: exit codes, output, vcan0, and the register-state check
failing on purpose (docs/vcan.md). Each test that boots UML takes 2-5 s; the timeout test 8 s
and the numpy-only check 15 s more."""

from __future__ import annotations

import os
import subprocess
import time
from collections.abc import Sequence
from pathlib import Path

import pytest

from tests.busutil import REPO_ROOT
from tests.tools import tool_module

TOOL = REPO_ROOT / "tools" / "vcan-uml"
EXIT_XSTATE, EXIT_USAGE, EXIT_SETUP, EXIT_BOOT, EXIT_TIMEOUT = 119, 120, 121, 122, 124


def run(args: Sequence[str], timeout_s: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(TOOL), *args], capture_output=True, text=True, timeout=timeout_s, check=False
    )


def last_line(text: str) -> str:
    lines = text.strip().splitlines()
    return lines[-1] if lines else ""


@pytest.fixture(scope="module", autouse=True)
def uml_installed() -> None:
    """The tool installs Debian's user-mode-linux and builds its C helpers on first use."""
    res = run(["--setup-only"], timeout_s=600.0)
    if res.returncode == EXIT_SETUP and os.geteuid() != 0:
        pytest.skip(f"not root, and UML is not installed: {last_line(res.stderr)}")
    assert res.returncode == 0, res.stderr


def test_no_command_is_a_usage_error() -> None:
    res = run([])
    assert res.returncode == EXIT_USAGE
    assert last_line(res.stderr).startswith("vcan-uml: error: no command")


def test_an_unset_env_name_is_a_usage_error() -> None:
    res = run(["--env", "KNEECTL_SURELY_UNSET_XYZ", "--", "true"])
    assert res.returncode == EXIT_USAGE
    assert "not set in the caller's environment" in last_line(res.stderr)


def test_the_command_runs_on_vcan0_and_its_status_and_output_come_back() -> None:
    script = (
        'test "$(cat /sys/class/net/vcan0/type)" = 280 && '  # ARPHRD_CAN
        'test "$(cat /sys/class/net/vcan0/operstate)" != down && '
        'echo "out $GREETING $(pwd)" && echo "err" >&2; exit 7'
    )
    res = run(["--env", "GREETING=hello", "--", "sh", "-c", script])
    assert res.returncode == 7, res.stderr
    assert res.stdout == f"out hello {REPO_ROOT}\n"
    assert res.stderr == "err\n"


def test_python_can_opens_socketcan_vcan0_in_the_project_environment() -> None:
    code = (
        "import can, sys; b = can.Bus(interface='socketcan', channel='vcan0'); "
        "b.send(can.Message(arbitration_id=0x123, data=b'hi', is_extended_id=False)); "
        "b.shutdown(); print(sys.prefix)"
    )
    res = run(["--", "python", "-c", code])
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == str(REPO_ROOT / ".venv")


def test_a_command_past_the_timeout_is_killed_and_nothing_is_left() -> None:
    started = time.monotonic()
    tool = subprocess.Popen(
        [str(TOOL), "--timeout", "8", "--", "sleep", "100"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    _, err = tool.communicate(timeout=60)
    assert tool.returncode == EXIT_TIMEOUT, err
    assert time.monotonic() - started < 30
    assert last_line(err) == "vcan-uml: error: timeout: killed UML after 8 s"
    # UML's kernel process and the host processes of its tasks all carry its command line
    left = subprocess.run(
        ["pgrep", "-f", f"umid=vcan-uml-{tool.pid} "], capture_output=True, text=True
    )
    assert left.stdout == "", "UML processes survived the tool"


def _host_has_avx512() -> bool:
    return " avx512f" in Path("/proc/cpuinfo").read_text()


# The library's test mode keeps x87/SSE/AVX and drops what lies beyond: on a CPU without
# AVX-512 (this session's AMD EPYC of 2026-12-23: family 25, AVX2 only) nothing lies beyond,
# the broken library is as good as the fixed one, and regprobe says it has nothing to check.
needs_avx512 = pytest.mark.skipif(
    not _host_has_avx512(),
    reason="no AVX-512 on this CPU: the truncating test library loses no register state here",
)


@needs_avx512
def test_the_register_check_fails_when_the_library_loses_the_avx512_state() -> None:
    """The check can fail: the library's test mode keeps only x87/SSE/AVX (832 bytes)."""
    res = run(["--xstate", "truncate", "--", "true"])
    assert res.returncode == EXIT_XSTATE, res.stderr
    line = last_line(res.stderr)
    assert line.startswith("vcan-uml: error: register state wrong in the guest: regprobe:")
    assert "zmm0-31 changed in 32 and 32" in line


@needs_avx512
def test_the_numpy_check_alone_fails_too(tmp_path: Path) -> None:
    """Without the register probe in front of it, the numpy computation catches the broken
    library by itself: Python in the guest hangs (seen here) or computes another digest."""
    v = tool_module("vcan_uml")
    s = v.setup(False)
    rundir = v.STATE / "run" / f"test-{os.getpid()}"
    rundir.mkdir(parents=True)
    try:
        script = v.init_script(rundir, s, v.host_digest(s.python), {}, ["true"], 15)
        probe_line = next(ln for ln in script.splitlines() if "regprobe" in ln)
        with pytest.raises(v.ToolError) as failed:
            v.run_uml(
                s,
                rundir,
                script.replace(probe_line + "\n", ""),
                memory="3G",
                xstate="truncate",
                cpu=None,
                rt_priority=0,
                timeout=120,
                boot_timeout=60,
                verbose=False,
            )
    finally:
        subprocess.run(["rm", "-rf", str(rundir)], check=False)
    assert failed.value.code == EXIT_XSTATE
    assert "the numpy check gave" in failed.value.reason


def _host_xstate_exceeds_uml() -> bool:
    """UML 6.1's buffer ends after PKRU (2696 bytes): a CPU with AMX has a larger area."""
    flags = Path("/proc/cpuinfo").read_text()
    return " amx_tile" in flags


@pytest.mark.skipif(not _host_xstate_exceeds_uml(), reason="stock UML runs on this CPU (no AMX)")
def test_without_the_library_stock_uml_dies_at_boot_and_says_why() -> None:
    res = run(["--xstate", "none", "--", "true"])
    assert res.returncode == EXIT_BOOT, res.stderr
    assert last_line(res.stderr) == (
        "vcan-uml: error: boot failed: UML exited with -6 before init ran: "
        "userspace - ptrace set fp regs failed, errno = 14"
    )


def test_a_checkout_under_tmp_is_not_hidden_by_the_guest_tmpfs() -> None:
    """A CI's clone under /tmp: the guest keeps the host's /tmp (the tree, the run
    directory) and puts its own temporary files in /run/tmp; elsewhere /tmp is the guest's."""
    v = tool_module("vcan_uml")
    under_tmp = v._guest_tmp(Path("/tmp/ci/k/.vcan-uml/run/1-2"))
    assert "run mount -t tmpfs tmpfs /tmp" not in under_tmp
    assert "export TMPDIR=/run/tmp" in under_tmp
    if not v.ROOT.is_relative_to("/tmp"):
        assert "run mount -t tmpfs tmpfs /tmp" in v._guest_tmp(v.STATE / "run" / "1-2")


def test_whole_second_mtimes_give_the_guest_the_hosts_cache_digest() -> None:
    """hostfs shows the guest whole seconds: the digest of a tree whose stamps have a
    fraction differs in there, and is the host's once tools/warm_numba_cache.py
    --whole-second-mtimes rounded them (on a copy: the checkout's own cache stays)."""
    from kneectl.numba_cache import source_digest

    tree = REPO_ROOT / ".vcan-uml" / f"digest-test-{os.getpid()}"  # the guest's /tmp is not /tmp
    try:
        for package in ("kneectl", "firmware_sim"):
            (tree / package).mkdir(parents=True)
            path = tree / package / "a.py"
            path.write_text("x = 1\n")
            os.utime(path, ns=(0, 1_700_000_000_123_456_789))
        guest = [
            "--", str(REPO_ROOT / ".venv" / "bin" / "python"), "-c",
            "import sys; from pathlib import Path; from kneectl.numba_cache import "
            f"source_digest; print(source_digest(Path({str(tree)!r})))",
        ]
        before = run(guest)
        assert before.returncode == 0, before.stderr
        assert before.stdout.strip() != source_digest(tree)
        assert tool_module("warm_numba_cache").whole_second_mtimes(tree) == 2
        after = run(guest)
        assert after.returncode == 0, after.stderr
        assert after.stdout.strip() == source_digest(tree)
    finally:
        subprocess.run(["rm", "-rf", str(tree)], check=False)
