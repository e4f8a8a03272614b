"""Run one command in User-mode Linux (UML) on a real SocketCAN ``vcan0``, at native speed.

The development and CI kernels here are built without CAN (BRIEF §5). UML is a Linux kernel
that runs as an ordinary process: Debian's ``user-mode-linux`` has the CAN modules, and with
the host's root file system over hostfs the command runs in the project's environment
(cwd = repository root, ``.venv/bin`` first on PATH) on the same CPU, so Python and numba
run at native speed; a system call costs 7-9 µs, pinned as this tool pins it (docs/vcan.md).

    tools/vcan-uml [--timeout S] [--env K=V | --env K ...] -- <command...>

The command's stdout and stderr go to the caller's stdout and stderr; its exit status becomes
the tool's own. When the tool itself cannot do its job it prints one line
``vcan-uml: error: <reason>`` on stderr and exits with one of the codes of tools/vcan-vm
(120-125) or 119 (the guest's register state is wrong); it never reports success for a
command that did not run.

Before the command, inside UML, two checks (docs/vcan.md): tools/uml/regprobe.c (zmm0-31
and k1-k7 of two threads across 2000 system calls) and a numpy computation whose digest
must equal the host's. They guard the register-state library tools/uml/xstate_preload.c,
without which stock UML 6.1 dies on this CPU (AVX-512, AMX).
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, NoReturn

# the VM tool's exit codes, set-up and process handling, shared
sys.path.insert(0, str(Path(__file__).resolve().parent))
from vcan_vm import (
    EXIT_BOOT,
    EXIT_LOST,
    EXIT_SETUP,
    EXIT_TIMEOUT,
    EXIT_USAGE,
    EXIT_VCAN,
    ToolError,
    _become_subreaper,
    _dpkg_installed,
    _kill_group,
    _locked,
    _parse_env,
    _tail,
)

EXIT_XSTATE = 119  # the guest's register-state check failed
TOOL_CODES = (EXIT_XSTATE, EXIT_USAGE, EXIT_SETUP, EXIT_BOOT, EXIT_VCAN, EXIT_TIMEOUT, EXIT_LOST)

ROOT = Path(__file__).resolve().parent.parent
SRC = ROOT / "tools" / "uml"
STATE = ROOT / ".vcan-uml"  # ignored by git
BUILD = STATE / "build"
UML = Path("/usr/bin/linux.uml")
MODULES = Path("/usr/lib/uml/modules")
# insmod order: the protocols and can-dev need can's symbols, vcan needs can-dev's. can-bcm
# (CAN_BCM) is what python-can's socketcan send_periodic uses (canopen's SYNC producer)
CAN_MODULES = (
    "kernel/net/can/can.ko",
    "kernel/net/can/can-raw.ko",
    "kernel/net/can/can-bcm.ko",
    "kernel/drivers/net/can/dev/can-dev.ko",
    "kernel/drivers/net/can/vcan.ko",
)
# package -> a file it installs that the tool uses
APT_PACKAGES = {
    "user-mode-linux": str(UML),
    "kmod": "/usr/sbin/insmod",
    "iproute2": "/usr/sbin/ip",
    "gcc": "/usr/bin/gcc",
    "libc6-dev": "/usr/include/stdio.h",
}
XSTATE_MODES = ("full", "truncate", "none")
# UML's guest has one CPU: its kernel process and the host processes of its tasks run one at
# a time, waking each other through ptrace at every system call. Pinned to one host CPU and
# at a real-time priority, a guest system call costs 7-10 µs on the loaded host, else 15-60
# µs (docs/vcan.md, "Placement"): below the native tests' SCHED_FIFO 50 and 80
DEFAULT_RT_PRIORITY = 10
CHECK_TIMEOUT_S = 60  # the numpy check takes ~2 s in UML; a corrupted guest hangs in it


def log(msg: str) -> None:
    print(f"vcan-uml: {msg}", file=sys.stderr, flush=True)


# --- host set-up ------------------------------------------------------------------------


def _ensure_apt(verbose: bool) -> None:
    missing = [p for p, f in APT_PACKAGES.items() if not (Path(f).exists() and _dpkg_installed(p))]
    if not missing:
        return
    if os.geteuid() != 0:
        raise ToolError(EXIT_SETUP, f"need root to apt-get install {' '.join(missing)}")
    if shutil.which("apt-get") is None:
        raise ToolError(EXIT_SETUP, f"no apt-get to install {' '.join(missing)}")
    aptlog = STATE / "apt.log"
    log(f"installing {' '.join(missing)} with apt-get (first run; log in {aptlog})")
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    install = ["apt-get", "install", "-y", "-q", "--no-install-recommends", *missing]
    with aptlog.open("w") as out:
        ok = subprocess.run(install, stdout=out, stderr=subprocess.STDOUT, env=env).returncode
        if ok != 0:  # a fresh machine's package lists are empty or stale: refresh once, retry
            subprocess.run(["apt-get", "update", "-q"], stdout=out, stderr=subprocess.STDOUT)
            ok = subprocess.run(
                install, stdout=out, stderr=subprocess.STDOUT, env=env
            ).returncode
    if ok != 0:
        raise ToolError(EXIT_SETUP, f"apt-get install {' '.join(missing)} failed: {_tail(aptlog)}")
    still = [p for p, f in APT_PACKAGES.items() if not Path(f).exists()]
    if still:
        raise ToolError(EXIT_SETUP, f"apt-get ran but {' '.join(still)} is not installed")
    if verbose:
        log("apt-get install done")


def _build(source: Path, target: Path, flags: Sequence[str]) -> Path:
    """cc ``source`` into ``target`` unless ``target`` is newer than the source."""
    if target.is_file() and target.stat().st_mtime >= source.stat().st_mtime:
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_suffix(f".tmp{os.getpid()}")
    cmd = ["gcc", "-O2", "-Wall", "-Wextra", "-Werror", *flags, "-o", str(tmp), str(source)]
    res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if res.returncode != 0:
        tmp.unlink(missing_ok=True)
        why = " | ".join(res.stderr.strip().splitlines()[-3:])
        raise ToolError(EXIT_SETUP, f"building {source.name} failed: {why}")
    tmp.replace(target)
    return target


def uml_version() -> str:
    """The one kernel version under /usr/lib/uml/modules that has the CAN modules."""
    versions = sorted(d.name for d in MODULES.glob("*") if d.is_dir())
    if not versions:
        raise ToolError(EXIT_SETUP, f"no UML modules under {MODULES}")
    ver = versions[-1]
    missing = [m for m in CAN_MODULES if not (MODULES / ver / m).is_file()]
    if missing:
        raise ToolError(EXIT_VCAN, f"vcan unavailable: {', '.join(missing)} missing in {ver}")
    return ver


@dataclass(frozen=True)
class Setup:
    version: str
    preload: Path
    regprobe: Path
    python: Path


def setup(verbose: bool) -> Setup:
    with _locked(STATE / "setup.lock"):
        _ensure_apt(verbose)
        preload = _build(
            SRC / "xstate_preload.c", BUILD / "xstate_preload.so", ["-shared", "-fPIC", "-ldl"]
        )
        regprobe = _build(SRC / "regprobe.c", BUILD / "regprobe", ["-mavx512f", "-pthread"])
    python = ROOT / ".venv" / "bin" / "python"
    if not python.is_file():
        raise ToolError(EXIT_SETUP, f"no {python}: run `source tools/_venv.sh` first")
    return Setup(uml_version(), preload, regprobe, python)


# --- the register-state check -----------------------------------------------------------


def vector_digest() -> str:
    """A numpy computation on AVX-512 code paths, as a digest: the same on host and guest
    unless the guest's vector registers are corrupted. Two threads (one host process in
    UML, registers switched by ptrace) write into fresh memory mappings, so that the loops
    take page faults (traps into UML) while their values are in zmm registers."""
    import mmap

    import numpy as np

    n = 1 << 18  # 2 MiB of float64: 512 pages, each a fault inside a vector loop

    def fresh() -> np.ndarray:
        return np.frombuffer(mmap.mmap(-1, n * 8), dtype=np.float64)

    def work(i: int, out: list[str]) -> None:
        a = np.linspace(-20.0, 20.0, n) * (i + 1)
        h = hashlib.sha256()
        for _ in range(4):
            b = np.exp(a / 8, out=fresh())
            c = np.multiply(np.sqrt(np.abs(a)), b, out=fresh())
            a = np.add(np.sort(c)[::-1] * 1e-3, a, out=fresh())
            h.update(b.tobytes())
            h.update(a.tobytes())
        out[i] = h.hexdigest()

    out = ["", ""]
    threads = [threading.Thread(target=work, args=(i, out)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return hashlib.sha256("".join(out).encode()).hexdigest()[:32]


def host_digest(python: Path) -> str:
    """The reference: vector_digest() run here by the interpreter the guest runs it with."""
    res = subprocess.run(
        [str(python), __file__, "--vector-digest"],
        capture_output=True,
        text=True,
        check=False,
        env=dict(os.environ, OPENBLAS_NUM_THREADS="1"),
    )
    digest = res.stdout.strip()
    if res.returncode != 0 or not re.fullmatch(r"[0-9a-f]{32}", digest):
        raise ToolError(EXIT_SETUP, f"the host's numpy check failed: {res.stderr.strip()[-300:]}")
    return digest


# --- the guest side ---------------------------------------------------------------------


def _guest_tmp(rundir: Path) -> list[str]:
    """The guest's own /tmp and /run, in its memory (AF_UNIX sockets do not work on hostfs).
    A checkout under /tmp (a CI's clone) would be hidden by a tmpfs on /tmp: then the
    guest's temporary files go to /run/tmp (``TMPDIR``) and /tmp stays the host's."""
    lines = ["run mount -t tmpfs tmpfs /run"]
    if any(p.is_relative_to("/tmp") for p in (ROOT, rundir.resolve())):
        return [*lines, "mkdir -p /run/tmp", "export TMPDIR=/run/tmp"]
    return ["run mount -t tmpfs tmpfs /tmp", *lines]


def init_script(
    rundir: Path,
    s: Setup,
    digest: str,
    env: dict[str, str],
    command: Sequence[str],
    check_timeout_s: float = CHECK_TIMEOUT_S,
) -> str:
    """The guest's init (PID 1, /bin/sh): file systems, the register-state checks, the CAN
    modules and vcan0, the command, its status, power off. Markers, messages and the
    command's output go to ``rundir`` over hostfs."""
    q = shlex.quote
    mods = " ".join(q(str(MODULES / s.version / m)) for m in CAN_MODULES)
    lines = [
        "#!/bin/sh",
        f"R={q(str(rundir))}",
        "export PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin",
        'echo up > "$R/booted"',
        # power off; the sysrq works asynchronously, and init must not exit before it did
        "off() { sync; echo o > /proc/sysrq-trigger; while :; do sleep 1; done; }",
        "fail() { printf '%s\\n' \"$1\" > \"$R/error\"; off; }",
        'run() { "$@" 2> "$R/step.err" || fail "$*: $(cat "$R/step.err")"; }',
        "run mount -t proc proc /proc",
        "run mount -t sysfs sysfs /sys",
        # /dev is the kernel's devtmpfs (CONFIG_DEVTMPFS_MOUNT); the rest of / is the host's
        # own, read-write: /tmp, /run and /dev/shm are the guest's, in its memory
        "mkdir -p /dev/pts /dev/shm",
        "run mount -t devpts devpts /dev/pts",
        "run mount -t tmpfs tmpfs /dev/shm",
        *_guest_tmp(rundir),
        'echo ok > "$R/mounted"',
        f'{q(str(s.regprobe))} > "$R/regprobe" 2>&1 || fail "$(cat "$R/regprobe")"',
        f"d=$(OPENBLAS_NUM_THREADS=1 timeout {check_timeout_s:g} {q(str(s.python))} "
        f'{q(str(Path(__file__).resolve()))} --vector-digest 2> "$R/step.err") '
        f'|| d="no digest (exit $?; 124: not done in {check_timeout_s:g} s)"',
        f'[ "$d" = {q(digest)} ] || fail "the numpy check gave $d, the host {digest} '
        '$(tail -c 300 "$R/step.err")"',
        'echo ok > "$R/checked"',
        "run ip link set lo up",
        # udp_multicast (python-can) needs a route for its groups; the guest has only lo
        "run ip route add 224.0.0.0/4 dev lo",
        f'vcan() {{ for m in {mods}; do insmod "$m" || return; done; '
        "ip link add dev vcan0 type vcan && ip link set vcan0 txqueuelen 1000 up; }",
        'vcan 2> "$R/step.err" || fail "$(cat "$R/step.err")"',
        'echo ok > "$R/vcan_ok"',
        f"cd {q(str(ROOT))} || fail 'cd {ROOT} failed'",
        f"export VIRTUAL_ENV={q(str(ROOT / '.venv'))}",
        'export PATH="$VIRTUAL_ENV/bin:$PATH"',
        f"export HOME={q(os.environ.get('HOME', '/root'))} LANG=C.UTF-8",
    ]
    lines += [f"export {k}={q(v)}" for k, v in env.items()]
    lines += [
        f'{shlex.join(command)} < /dev/null > "$R/stdout" 2> "$R/stderr"',
        'echo "$?" > "$R/rc"',
        "off",
    ]
    return "\n".join(lines) + "\n"


# --- running UML ------------------------------------------------------------------------


def _follow(path: Path, dst: BinaryIO, done: threading.Event) -> None:
    """Copy ``path`` to ``dst`` as it grows (the command's output is live); after ``done``
    is set, copy what is left and return."""
    src: BinaryIO | None = None
    try:
        while True:
            last = done.is_set()  # read before the file: nothing written after it is lost
            if src is None and path.exists():
                src = path.open("rb")
            while src is not None and (chunk := src.read(65536)):
                dst.write(chunk)
                dst.flush()
            if last:
                return
            time.sleep(0.05)
    finally:
        if src is not None:
            src.close()


def uml_command(rundir: Path, memory: str) -> list[str]:
    return [
        str(UML),
        f"mem={memory}",
        "root=/dev/root",
        "rootfstype=hostfs",
        "rootflags=/",
        "rw",
        f"init={rundir / 'init.sh'}",
        f"uml_dir={rundir}",  # the mconsole socket; not ~/.uml
        f"umid=vcan-uml-{os.getpid()}",  # names this run's processes (pgrep -f)
        "con=null",
        "con0=null,fd:1",  # the kernel's console: UML's stdout, kept in console.log
        "ssl=null",
    ]


def _why_not_booted(console: Path) -> str:
    text = console.read_text(errors="replace") if console.exists() else ""
    for pattern in (
        r"[^\n]*ptrace set fp regs failed[^\n]*",
        r"xstate_preload: [^\n]*",
        r"Kernel panic[^\n]*",
    ):
        m = re.search(pattern, text)
        if m:
            return m.group(0).strip()
    return _tail(console) or "no console output"


def run_uml(
    s: Setup,
    rundir: Path,
    script: str,
    *,
    memory: str,
    xstate: str,
    cpu: int | None,
    rt_priority: int,
    timeout: float,
    boot_timeout: float,
    verbose: bool,
) -> int:
    (rundir / "init.sh").write_text(script)
    (rundir / "init.sh").chmod(0o755)
    cmd = uml_command(rundir, memory)
    host_env = dict(os.environ)
    host_env.pop("LD_PRELOAD", None)
    if xstate != "none":
        host_env["LD_PRELOAD"] = str(s.preload)
        host_env["UML_XSTATE_MODE"] = xstate
    if Path("/dev/shm").is_dir() and os.access("/dev/shm", os.W_OK):
        host_env["TMPDIR"] = "/dev/shm"  # UML's memory is a file there: tmpfs, not disk
    if verbose:
        log(f"launching: LD_PRELOAD={host_env.get('LD_PRELOAD', '')} " + shlex.join(cmd))
    _become_subreaper()
    console = rundir / "console.log"
    start = time.monotonic()
    booted_at: float | None = None
    done = threading.Event()
    followers = [
        threading.Thread(target=_follow, args=(rundir / "stdout", sys.stdout.buffer, done)),
        threading.Thread(target=_follow, args=(rundir / "stderr", sys.stderr.buffer, done)),
    ]
    interrupted: int | None = None

    def _on_signal(signum: int, _frame: object) -> None:
        nonlocal interrupted
        interrupted = signum

    old = {sig: signal.signal(sig, _on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}

    def _placement() -> None:  # in the child, before exec: UML and all it forks inherit it
        if cpu is not None:
            os.sched_setaffinity(0, {cpu})
        if rt_priority > 0:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt_priority))

    with console.open("wb") as out:
        # own session: UML's kernel process and the host processes of its tasks are one
        # process group, so one kill ends them all
        try:
            proc = subprocess.Popen(
                cmd,
                stdin=subprocess.DEVNULL,
                stdout=out,
                stderr=subprocess.STDOUT,
                env=host_env,
                start_new_session=True,
                preexec_fn=_placement,  # no other thread runs yet: the followers start below
            )
        except (OSError, subprocess.SubprocessError) as exc:  # e.g. SCHED_FIFO not allowed
            for sig, h in old.items():
                signal.signal(sig, h)
            raise ToolError(
                EXIT_SETUP, f"cannot start UML on CPU {cpu} at SCHED_FIFO {rt_priority}: {exc}"
            ) from exc
    for t in followers:
        t.start()
    uml_rc: int | None = None
    try:
        while True:
            try:
                uml_rc = proc.wait(timeout=0.1)
                break
            except subprocess.TimeoutExpired:
                pass
            if interrupted is not None:
                raise ToolError(128 + interrupted, f"interrupted by signal {interrupted}")
            elapsed = time.monotonic() - start
            if booted_at is None and (rundir / "booted").exists():
                booted_at = elapsed
            if booted_at is None and elapsed > boot_timeout:
                raise ToolError(
                    EXIT_BOOT, f"boot failed: no sign of life after {boot_timeout:g} s"
                )
            if timeout > 0 and elapsed > timeout:
                raise ToolError(EXIT_TIMEOUT, f"timeout: killed UML after {timeout:g} s")
    finally:
        _kill_group(proc)
        done.set()
        for t in followers:
            t.join(timeout=5)
        for sig, h in old.items():
            signal.signal(sig, h)
    total = time.monotonic() - start
    # the marker files, not UML's status, say what happened
    if not (rundir / "booted").exists():
        raise ToolError(
            EXIT_BOOT,
            f"boot failed: UML exited with {uml_rc} before init ran: {_why_not_booted(console)}",
        )
    err_file = rundir / "error"
    err = " ".join(err_file.read_text(errors="replace").split()) if err_file.exists() else ""
    if not (rundir / "mounted").exists():
        raise ToolError(EXIT_BOOT, f"boot failed: init stopped: {err or _tail(console)}")
    if not (rundir / "checked").exists():
        why = err or f"the guest stopped in the check (UML status {uml_rc})"
        raise ToolError(EXIT_XSTATE, f"register state wrong in the guest: {why}")
    if not (rundir / "vcan_ok").exists():
        why = err or f"the guest stopped before vcan0 was up (UML status {uml_rc})"
        raise ToolError(EXIT_VCAN, f"vcan unavailable: {why}")
    text = (rundir / "rc").read_text().strip() if (rundir / "rc").exists() else ""
    if not text.isdigit():
        why = err or f"the guest ended without reporting it (UML status {uml_rc})"
        raise ToolError(EXIT_LOST, f"command status lost: {why}: {_tail(console)}")
    rc = int(text)
    if verbose:
        log(f"timing: init running {booted_at or 0:.1f} s, total {total:.1f} s")
        log((rundir / "regprobe").read_text().strip())
    if rc in TOOL_CODES:
        log(f"note: the command itself exited with {rc}, a code this tool also uses")
    return rc


# --- command line -----------------------------------------------------------------------


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        self.print_usage(sys.stderr)
        raise ToolError(EXIT_USAGE, message)


def parse(argv: Sequence[str]) -> tuple[argparse.Namespace, list[str]]:
    argv = list(argv)
    if "--" in argv:
        i = argv.index("--")
        own, command = argv[:i], argv[i + 1 :]
    else:
        own, command = argv, []
    p = _Parser(
        prog="tools/vcan-uml",
        description="Run a command in User-mode Linux with a real SocketCAN vcan0.",
        epilog=(
            "exit status: the command's own; or 119 register state wrong, 120 usage, 121 "
            "setup failed, 122 boot failed, 123 vcan unavailable, 124 timeout, 125 command "
            "status lost (docs/vcan.md)"
        ),
    )
    p.add_argument("--timeout", type=float, default=900.0, help="whole run, s (0: none)")
    p.add_argument("--boot-timeout", type=float, default=60.0, help="until init runs, s")
    p.add_argument(
        "--env",
        action="append",
        default=[],
        metavar="K=V|K",
        help="set K=V in the guest, or pass the caller's K (repeatable)",
    )
    p.add_argument("--memory", default="3G", help="the guest's memory (UML's mem=)")
    p.add_argument(
        "--cpu",
        type=int,
        default=max(os.sched_getaffinity(0)),
        help="the one host CPU UML runs on (-1: any; default: the last this may use)",
    )
    p.add_argument(
        "--rt-priority",
        type=int,
        default=DEFAULT_RT_PRIORITY,
        help="SCHED_FIFO priority of UML on the host (0: normal scheduling)",
    )
    p.add_argument(
        "--xstate",
        choices=XSTATE_MODES,
        default="full",
        help="register-state library: full (the fix); for the tool's own tests: truncate "
        "(a broken one), none (left out)",
    )
    p.add_argument("--setup-only", action="store_true", help="install and build, then exit")
    p.add_argument("-v", "--verbose", action="store_true", help="report set-up and timing")
    p.add_argument("--vector-digest", action="store_true", help=argparse.SUPPRESS)
    ns = p.parse_args(own)
    if not command and not (ns.setup_only or ns.vector_digest):
        p.error("no command: tools/vcan-uml [options] -- <command...>")
    if ns.cpu >= 0 and ns.cpu not in os.sched_getaffinity(0):
        p.error(f"--cpu {ns.cpu}: not one of this process's CPUs {sorted(os.sched_getaffinity(0))}")
    if not 0 <= ns.rt_priority <= 99:
        p.error(f"--rt-priority {ns.rt_priority}: expected 0..99")
    if not re.fullmatch(r"[0-9]+[KMG]?", ns.memory):
        p.error(f"--memory {ns.memory!r}: expected a size such as 3G")
    return ns, command


def main(argv: Sequence[str] | None = None) -> int:
    try:
        ns, command = parse(sys.argv[1:] if argv is None else argv)
        if ns.vector_digest:
            print(vector_digest())
            return 0
        env = _parse_env(ns.env)
        if not any(e.partition("=")[0] == "NUMBA_CACHE_DIR" for e in ns.env):
            del env["NUMBA_CACHE_DIR"]  # the VM's; UML runs on this CPU: the host's cache fits
        s = setup(ns.verbose)
        if ns.setup_only:
            log(f"ready: {UML}, modules {MODULES / s.version}, {s.preload}")
            return 0
        digest = host_digest(s.python)
        (STATE / "run").mkdir(parents=True, exist_ok=True)
        rundir = STATE / "run" / f"{os.getpid()}-{time.time_ns()}"
        rundir.mkdir()
        try:
            return run_uml(
                s,
                rundir,
                init_script(rundir, s, digest, env, command),
                memory=ns.memory,
                xstate=ns.xstate,
                cpu=None if ns.cpu < 0 else ns.cpu,
                rt_priority=ns.rt_priority,
                timeout=ns.timeout,
                boot_timeout=ns.boot_timeout,
                verbose=ns.verbose,
            )
        except ToolError:
            # what the guest's console said, for the one line of the error to be followed up
            with contextlib.suppress(OSError):
                shutil.copy(rundir / "console.log", STATE / "last-failure-console.log")
            raise
        finally:
            shutil.rmtree(rundir, ignore_errors=True)
    except ToolError as exc:
        log(f"error: {exc.reason}")
        return exc.code


if __name__ == "__main__":
    sys.exit(main())
