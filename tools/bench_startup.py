#!/usr/bin/env python3
"""Start-up to READY and memory of the daemon as its own process, against firmware_sim.

    .venv/bin/python tools/bench_startup.py [--runs 5] [--python PY] [--baseline PY]
                                            [--cycles numba,ahead-of-time]
                                            [--bus socketcan:vcan0]

``kneectl run`` is started the way systemd starts it: a process of its own, JSON logs, and a
``NOTIFY_SOCKET`` that this tool listens on. Start-up is the time from the spawn to the
daemon's ``READY=1``. The first run uses an empty numba cache (``NUMBA_CACHE_DIR``: the
first boot of a fresh install, which compiles the cycle); the others find it warm. About a
second after READY the tool reads the daemon's /proc/PID/status and smaps: RSS, what of it is
locked (VmLck), anonymous and file-backed memory and the largest mappings. Then SIGTERM and
the time to exit 0.

``--python`` runs another checkout's daemon (its venv's python, with that checkout as the
working directory); ``--baseline`` a second one whose runs alternate with the first's, for a
comparison in one run on a machine whose load comes and goes. ``--cycles`` runs each
interpreter's daemon with each ``kneectl run --cycle`` named (default: ``auto``, no option
given, as a checkout from before the option runs), alternating too; before the first run
of ``ahead-of-time``, ``python -m kneectl.daemon.aot build`` builds the cycle into that
interpreter's cache (its time is reported), as tools/install does. The config is
etc/kneectl.yaml with the bench profile's tolerances (etc/kneectl-bench.yaml: this machine's
stalls), on a fresh udp_multicast group unless ``--bus`` says otherwise; each run has a state
directory of its own (no fault latched by another run, or by another daemon on the machine, in
the config's /var/lib/kneectl). Markdown on stdout.

The daemon's Python modules are read from their byte code where it exists (a release as
tools/install makes it is byte-compiled); the tool writes none (``PYTHONDONTWRITEBYTECODE``),
so a source checkout is timed as it is: ``python -m compileall kneectl firmware_sim`` first
for a release's figures.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from kneectl.bus.nmt import wait_for_bootups  # noqa: E402
from kneectl.bus.spec import open_bus, parse_bus  # noqa: E402
from kneectl.config import BENCH_PROFILE, default_config_path, edited_yaml, profile_changes  # noqa: E402

READY_TIMEOUT_S = 120.0
LOADED = "control cycle loaded (ahead-of-time build)"
SIM_BOOT_TIMEOUT_S = 120.0


@dataclass(frozen=True)
class Variant:
    python: str
    cycle: str  # kneectl run --cycle (auto: the option not given)
    cache: Path

    @property
    def command(self) -> str:
        option = "" if self.cycle == "auto" else f" --cycle {self.cycle}"
        return f"{self.python} -m kneectl run{option}"


@dataclass
class Run:
    cache: str  # "cold" or "warm"
    ready_s: float
    logged_s: dict[str, float]  # event name → seconds after the spawn
    status_kb: dict[str, int]
    mappings_kb: list[tuple[str, int, int]]  # (name, Rss kB, Locked kB), largest first
    stop_s: float
    exit_code: int | None
    errors: list[str] = field(default_factory=list)


def proc_status_kb(pid: int) -> dict[str, int]:
    out = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if value.strip().endswith("kB"):
            out[key] = int(value.split()[0])
    return out


def mappings_kb(pid: int) -> list[tuple[str, int, int]]:
    """Rss and Locked per mapped file (anonymous memory as one row), largest first."""
    rss: dict[str, int] = defaultdict(int)
    locked: dict[str, int] = defaultdict(int)
    name = "[anonymous]"
    for line in Path(f"/proc/{pid}/smaps").read_text().splitlines():
        head = line.split(maxsplit=5)
        if len(head) >= 5 and "-" in head[0] and ":" not in head[0]:
            path = head[5].strip() if len(head) == 6 else ""
            name = Path(path).name if path.startswith("/") else (path or "[anonymous]")
            if name.startswith("[stack"):
                name = "[stack]"
        elif line.startswith("Rss:"):
            rss[name] += int(line.split()[1])
        elif line.startswith("Locked:"):
            locked[name] += int(line.split()[1])
    return sorted(((n, rss[n], locked[n]) for n in rss), key=lambda r: -r[1])


def dir_kb(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) // 1024


@contextlib.contextmanager
def notify_socket(path: Path) -> Iterator[socket.socket]:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    try:
        yield sock
    finally:
        sock.close()


def wait_ready(sock: socket.socket, proc: subprocess.Popen[bytes], t0: float) -> float:
    deadline = t0 + READY_TIMEOUT_S
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"the daemon exited with {proc.returncode} before READY")
        sock.settimeout(0.05)
        try:
            data = sock.recv(4096)
        except TimeoutError:
            continue
        if b"READY=1" in data.split(b"\n"):
            return time.monotonic() - t0
    raise RuntimeError(f"no READY=1 within {READY_TIMEOUT_S} s")


def logged_times(log: Path, t0_wall: float) -> dict[str, float]:
    """The first time each event was logged, in seconds after the spawn."""
    out: dict[str, float] = {}
    for line in log.read_text(errors="replace").splitlines():
        try:
            entry = json.loads(line)
        except ValueError:
            continue
        if not isinstance(entry, dict) or "timestamp" not in entry:
            continue
        t = datetime.fromisoformat(entry["timestamp"].replace("Z", "+00:00")).timestamp()
        out.setdefault(str(entry.get("event")), t - t0_wall)
    return out


def daemon_env(cache: Path) -> dict[str, str]:
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache), "PYTHONDONTWRITEBYTECODE": "1"}
    for name in ("WATCHDOG_USEC", "KNEECTL_CYCLE_DIR"):
        env.pop(name, None)
    return env


def build_cycle(variant: Variant, config: Path, work: Path) -> float:
    """`python -m kneectl.daemon.aot build` into the variant's cache; seconds it took. A
    release's venv has no setuptools (tools/install removes it): as tools/install does, it
    comes from requirements/build.lock into a directory of its own, for the build only."""
    env = daemon_env(variant.cache)
    has = subprocess.run([variant.python, "-c", "import setuptools"], capture_output=True)
    if has.returncode != 0:
        tools = work / "pycc-tools"
        if not tools.is_dir():
            subprocess.run(
                [variant.python, "-m", "pip", "install", "--quiet", "--require-hashes",
                 "--target", str(tools), "-r", str(ROOT / "requirements" / "build.lock")],
                check=True,
            )  # fmt: skip
        env["PYTHONPATH"] = str(tools)
    t0 = time.monotonic()
    subprocess.run(
        [variant.python, "-m", "kneectl.daemon.aot", "build", "--config", str(config)],
        check=True, cwd=checkout_of(variant.python), env=env, stdout=subprocess.DEVNULL,
    )  # fmt: skip
    return time.monotonic() - t0


def one_run(variant: Variant, config: Path, bus: str, work: Path, label: str) -> Run:
    notify_path = work / f"notify-{label}"
    log = work / f"daemon-{label}.log"
    python, cwd, cache = variant.python, checkout_of(variant.python), variant.cache
    env = {**daemon_env(cache), "NOTIFY_SOCKET": str(notify_path)}
    cmd = [
        python, "-m", "kneectl", "run", "--config", str(config), "--bus", bus,
        "--socket", str(work / f"control-{label}.sock"),
        "--telemetry-dir", str(work / "telemetry"), "--log-format", "json",
        "--state-dir", str(work / f"state-{label}"),
    ]  # fmt: skip
    if variant.cycle != "auto":
        cmd += ["--cycle", variant.cycle]
    cold = not any(cache.rglob("*.nbi")) if cache.exists() else True
    with notify_socket(notify_path) as sock, log.open("wb") as out:
        t0_wall = time.time()
        t0 = time.monotonic()
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, cwd=cwd, env=env)
        try:
            try:
                ready_s = wait_ready(sock, proc, t0)
            except RuntimeError as e:
                tail = log.read_text(errors="replace").splitlines()[-15:]
                raise RuntimeError(f"{e}; the end of {log}:\n" + "\n".join(tail)) from None
            time.sleep(1.0)
            status = proc_status_kb(proc.pid)
            maps = mappings_kb(proc.pid)
            t_stop = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            code = proc.wait(30)
            stop_s = time.monotonic() - t_stop
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(10)
    errors = [
        line for line in log.read_text(errors="replace").splitlines()
        if '"level": "error"' in line
    ]  # fmt: skip
    return Run(
        "cold" if cold else "warm",
        ready_s,
        logged_times(log, t0_wall),
        status,
        maps,
        stop_s,
        code,
        errors,
    )


@contextlib.contextmanager
def firmware_sim(python: str, cwd: Path, config: Path, bus: str, log: Path) -> Iterator[None]:
    """firmware_sim on ``bus``, yielded once both nodes' boot-up messages were heard (its
    cycle loads from its numba cache first: seconds on a cold page cache, and a daemon's NMT
    reset sent before it listens would go unanswered)."""
    watcher = open_bus(parse_bus(bus))
    with log.open("wb") as out:
        proc = subprocess.Popen(
            [python, "-m", "firmware_sim", "--bus", bus, "--config", str(config)],
            stdout=out,
            stderr=subprocess.STDOUT,
            cwd=cwd,
        )
        try:
            silent = wait_for_bootups(
                watcher, (1, 2), SIM_BOOT_TIMEOUT_S, lambda: proc.poll() is None
            )
            watcher.shutdown()  # not one more receiver of the runs' traffic
            if silent:
                raise RuntimeError(
                    f"firmware_sim did not boot (exit status {proc.poll()}): see {log}"
                )
            yield
        finally:
            watcher.shutdown()  # again where the wait ended early: python-can allows it
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()


def mb(kb: int) -> str:
    return f"{kb / 1024:.1f}"


def report(runs: list[Run], cache_kb: int, variant: Variant, build_s: float | None) -> str:
    load = " ".join(Path("/proc/loadavg").read_text().split()[:3])
    built = "" if build_s is None else f" The ahead-of-time build, before run 1: {build_s:.1f} s."
    out = [
        f"Daemon `{variant.command}`; machine {platform.node()}, {os.cpu_count()} CPUs, "
        f"load average {load} at the end; numba cache after the first run "
        f"{cache_kb / 1024:.1f} MB.{built}",
        "",
        "| run | cache | READY s | imports done s | cycle compiled/loaded s | RSS MB | locked MB "
        "| anonymous MB | file MB | SIGTERM → exit s | exit |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    nan = float("nan")
    for i, r in enumerate(runs):
        st = r.status_kb
        locked = sum(lck for _, _, lck in r.mappings_kb)
        cells = [
            str(i + 1),
            r.cache,
            f"{r.ready_s:.3f}",
            f"{r.logged_s.get('starting', nan):.3f}",
            f"{r.logged_s.get('control cycle compiled', r.logged_s.get(LOADED, nan)):.3f}",
            mb(st.get("VmRSS", 0)),
            mb(locked),
            mb(st.get("RssAnon", 0)),
            mb(st.get("RssFile", 0) + st.get("RssShmem", 0)),
            f"{r.stop_s:.2f}",
            str(r.exit_code),
        ]
        out.append("| " + " | ".join(cells) + " |")
    warm = [r.ready_s for r in runs if r.cache == "warm"]
    if warm:
        out.append(
            f"\nWarm start-up to READY: median {statistics.median(warm):.3f} s "
            f"(min {min(warm):.3f}, max {max(warm):.3f}, {len(warm)} runs)"
        )
    out += [
        "",
        "Largest mappings of the last run, resident / locked MB (locked: smaps' Locked,",
        "shared pages split between the processes that map them):",
        "",
    ]
    out += [f"- {name}: {mb(rss)} / {mb(lck)}" for name, rss, lck in runs[-1].mappings_kb[:8]]
    for i, r in enumerate(runs):
        for line in r.errors:
            out.append(f"\nrun {i + 1} logged an error: {line}")
    return "\n".join(out)


def checkout_of(python: str) -> Path:
    """The working directory for a venv's python: its checkout (<checkout>/.venv/bin/python),
    or / for an installed release (tools/install's venv), so that `-m kneectl` imports the
    venv's own copy."""
    cwd = Path(python).parent.parent.parent
    return cwd if (cwd / "kneectl").is_dir() else Path("/")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--runs", type=int, default=5, help="the first one on an empty cache")
    parser.add_argument("--python", default=sys.executable, help="the daemon's interpreter")
    parser.add_argument(
        "--baseline", help="another daemon's interpreter: its runs alternate with these"
    )
    parser.add_argument("--bus", help="INTERFACE:CHANNEL (default: a fresh udp_multicast group)")
    parser.add_argument("--keep", type=Path, help="keep the logs and the caches here")
    parser.add_argument(
        "--cycles", default="auto",
        help="comma-separated `kneectl run --cycle` values per interpreter (default: auto)",
    )  # fmt: skip
    args = parser.parse_args()
    # the ahead-of-time build last: it fills the interpreter's numba cache, and the run
    # before it of the others is the cold one
    cycles = sorted(args.cycles.split(","), key=lambda c: c == "ahead-of-time")
    if any(c not in ("auto", "numba", "ahead-of-time") for c in cycles):
        parser.error(f"--cycles {args.cycles}: each one of auto, numba, ahead-of-time")
    # a venv's python: made absolute, not resolved (that would leave the venv)
    pythons = [str(Path(p).absolute()) for p in (args.python, args.baseline) if p]
    pid = os.getpid() & 0xFFFF
    bus = args.bus or f"udp_multicast:239.204.{pid >> 8}.{pid & 0xFF}"
    with tempfile.TemporaryDirectory(prefix="bench-startup-") as tmp:
        work = args.keep or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        # one numba cache per interpreter, shared by its cycles (the build goes into it)
        variants = [
            Variant(python, cycle, work / f"numba-cache-{j}")
            for j, python in enumerate(pythons)
            for cycle in cycles
        ]
        runs: dict[Variant, list[Run]] = {v: [] for v in variants}
        cache_kb: dict[Variant, int] = {}
        build_s: dict[Variant, float] = {}
        config = work / "kneectl.yaml"
        config.write_text(edited_yaml(default_config_path(), profile_changes(BENCH_PROFILE)))
        for cache in {v.cache for v in variants}:
            shutil.rmtree(cache, ignore_errors=True)
        sim_python = pythons[-1]
        with firmware_sim(sim_python, checkout_of(sim_python), config, bus, work / "sim.log"):
            for i in range(args.runs):
                for j, variant in enumerate(variants):
                    if variant.cycle == "ahead-of-time" and variant not in build_s:
                        build_s[variant] = build_cycle(variant, config, work)
                    label = f"{j}-{i + 1}"
                    runs[variant].append(one_run(variant, config, bus, work, label))
                    if i == 0:
                        cache_kb[variant] = dir_kb(variant.cache)
    command = " ".join(["tools/bench_startup.py", *sys.argv[1:]])
    print(f"Command: `{Path(sys.executable).name} {command}`\n")
    for variant in variants:
        print(report(runs[variant], cache_kb[variant], variant, build_s.get(variant)) + "\n")
    return 0 if all(r.exit_code == 0 for rs in runs.values() for r in rs) else 1


if __name__ == "__main__":
    sys.exit(main())
