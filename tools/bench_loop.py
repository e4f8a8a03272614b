#!/usr/bin/env python3
"""Benchmark of the 1 kHz cycle against firmware_sim, with a bare reference loop.

    .venv/bin/python tools/bench_loop.py [--seconds 60] [--bare-seconds 20] [--busy]
                                         [--bus socketcan:vcan0] [--subject A]
                                         [--cycles numba,ahead-of-time [--rounds 2]]

In one run:

1. the **bare reference loop**: the cycle's own timing method (absolute clock_nanosleep on
   CLOCK_MONOTONIC, timer slack 1 ns, SCHED_FIFO where permitted) sending one SYNC a period
   on a bus nobody answers, and no work;
2. the **daemon** (kneectl.daemon.service.Daemon, in this process) against a firmware_sim
   process: start-up, enable, continuous gait at 1 km/h with subject A for ``--seconds``;
3. with ``--busy``, the same again while a Python thread of this process spins and another
   floods the control socket with status requests: what the GIL and the server cost the
   cycle (nothing, if the cycle never waits for Python).

``--cycles`` runs the daemon once per cycle named (``kneectl run --cycle``: numba's jitted
cycle, or its ahead-of-time build, kneectl/daemon/aot.py, built first into this tree's cache
where there is none), ``--rounds`` times, the order flipping every round.

Reported per run: SYNC period error |t_k+1 − t_k − T| (median, p99, p99.9, max), work time
(SYNC sent → RPDO sent), missed cycles, telemetry drops and RSS. Markdown on stdout.

    .venv/bin/python tools/bench_loop.py --before ../wt-base [--rounds 3] [--seconds 30]

compares another checkout (its own code, in its own .venv) with this one in one run: each
round runs each tree's ``run_daemon`` in a process of its own, the two alternating (the
order flips every round), then times ``kneectl run`` of each from spawn to READY with a
cold numba cache (an empty ``NUMBA_CACHE_DIR``) and warm (the same cache again), and the
cycle's compile time the daemon logs. The machine's load average is printed with each run.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import platform
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numba import njit

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from kneectl.bus import native  # noqa: E402
from kneectl.bus.frames import encode_frame  # noqa: E402
from kneectl.bus.spec import BusSpec, parse_bus  # noqa: E402
from kneectl.config import (  # noqa: E402
    BENCH_PROFILE,
    edited_yaml,
    load_config,
    profile_changes,
    replace,
)
from kneectl.daemon import aot  # noqa: E402
from kneectl.daemon.service import Daemon  # noqa: E402
from kneectl.logs import configure_logging  # noqa: E402
from kneectl.trials import read_run_of  # noqa: E402


@njit(cache=True, nogil=True)
def bare_loop(
    period_ns: int,
    n: int,
    fd: int,
    wire: int,
    addr: np.ndarray,
    addr_len: int,
    txbuf: np.ndarray,
    txdata: np.ndarray,
    ts: np.ndarray,
    sync_ns: np.ndarray,
) -> None:  # pragma: no cover - jitted
    """SYNC every period on an absolute schedule, nothing else."""
    origin = native.now_ns(ts) + period_ns
    size = encode_frame(wire, 0x080, 0, txdata, txbuf)
    for k in range(n):
        deadline = origin + k * period_ns
        native.sleep_until_ns(ts, deadline)
        sync_ns[k] = native.now_ns(ts)
        native.send_bytes(fd, txbuf, size, addr, addr_len)


def realtime_thread(target: Any, *args: Any) -> None:
    """Run target(*args) on a thread set up as the cycle's is (engine.ControlLoop)."""

    def main() -> None:
        native.set_timer_slack_ns(1)
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(80))
        target(*args)

    thread = threading.Thread(target=main)
    thread.start()
    thread.join()


def stats_us(values_us: np.ndarray) -> dict[str, float]:
    return {
        "median": float(np.median(values_us)),
        "p99": float(np.percentile(values_us, 99)),
        "p99.9": float(np.percentile(values_us, 99.9)),
        "max": float(np.max(values_us)),
    }


def rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def run_bare(spec: BusSpec, period_s: float, seconds: float) -> dict[str, Any]:
    sock = native.open_bus_socket(spec)
    n = round(seconds / period_s)
    sync_ns = np.zeros(n, np.int64)
    args = (
        round(period_s * 1e9),
        n,
        sock.fd,
        sock.wire,
        sock.addr,
        sock.addr_len,
        np.zeros(256, np.uint8),
        np.zeros(8, np.uint8),
        np.zeros(2, np.int64),
        sync_ns,
    )
    bare_loop(round(period_s * 1e9), 2, *args[2:-1], np.zeros(2, np.int64))  # compile
    realtime_thread(bare_loop, *args)
    sock.close()
    intervals = np.diff(sync_ns)
    error_us = np.abs(intervals - period_s * 1e9) / 1e3
    # a SYNC more than a period late is what the daemon counts as an overrun
    late = int(np.sum(intervals > 2 * period_s * 1e9))
    return {"cycles": n, "sync_error_us": stats_us(error_us), "late_cycles": late}


@contextlib.contextmanager
def firmware_sim(spec: BusSpec, subject: str, log: Path) -> Iterator[subprocess.Popen[bytes]]:
    with log.open("wb") as out:
        proc = subprocess.Popen(
            [sys.executable, "-m", "firmware_sim", "--bus", str(spec), "--subject", subject],
            stdout=out,
            stderr=subprocess.STDOUT,
            cwd=ROOT,
        )
        try:
            time.sleep(3.0)  # boot (its numba cache is warm after the first run)
            yield proc
        finally:
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()


def busy_python(stop: threading.Event) -> None:
    x = 0
    while not stop.is_set():
        x += 1  # holds the GIL as long as the interpreter lets it


def flood_socket(path: str, stop: threading.Event, count: list[int]) -> None:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.connect(path)
    f = sock.makefile("rwb")
    while not stop.is_set():
        f.write(b'{"cmd": "status"}\n')
        f.flush()
        f.readline()
        count[0] += 1
    sock.close()


def cycle_choice(cycle: str) -> aot.CycleChoice:
    """The daemon's cycle for ``cycle`` (numba or ahead-of-time), in this process that has
    numba: the ahead-of-time build is loaded from its extension all the same."""
    if cycle == aot.NUMBA:
        return aot.CycleChoice(aot.NUMBA, "asked for")
    directory = aot.build_dir()
    if aot.usable_build(directory)[0] is None:
        print(f"building the cycle ahead of time into {directory}: "
              f"{aot.build(directory=directory)}", file=sys.stderr)
    ext, layout, why_not = aot.usable_build(directory)
    if ext is None:
        raise SystemExit(why_not)
    return aot.CycleChoice(aot.AHEAD_OF_TIME, "asked for", ext, layout)


def run_daemon(
    spec: BusSpec, seconds: float, subject: str, busy: bool, workdir: Path,
    cycle: str = "numba",
) -> dict[str, Any]:
    # the machine's stalls would end the run in a fault (etc/kneectl-bench.yaml)
    cfg = load_config(BENCH_PROFILE)
    cfg = replace(cfg, bus=replace(cfg.bus, interface=spec.interface, channel=spec.channel))
    log_path = workdir / f"daemon-{'busy' if busy else 'quiet'}.log"
    with log_path.open("w") as log_stream:
        configure_logging(json_lines=True, stream=log_stream)
        daemon = Daemon(
            cfg, spec, str(workdir / "control.sock"), workdir / "telemetry", workdir / "state",
            cycle=cycle_choice(cycle),
        )
        with firmware_sim(spec, subject, workdir / "firmware_sim.log"):
            daemon.start()
            assert daemon.loop is not None
            rss_start = rss_mb()
            _handle = daemon._handle_line  # the socket's own request path, in-process here

            def call(body: dict[str, Any]) -> dict[str, Any]:
                reply: dict[str, Any] = json.loads(_handle(json.dumps(body).encode()))
                return reply

            serve_stop = threading.Event()

            def serve() -> None:  # the control socket, as Daemon.serve would
                assert daemon.server is not None
                while not serve_stop.is_set():
                    daemon.server.poll(0.02)

            server = threading.Thread(target=serve)
            server.start()
            reply = call({"cmd": "enable"})
            assert reply["ok"], reply
            time.sleep(0.5)
            cycles = math.ceil(seconds / 2.8) + 1
            reply = call({"cmd": "gait", "speed_kph": 1.0, "cycles": cycles, "detach": True})
            assert reply["ok"], reply
            stop = threading.Event()
            helpers: list[threading.Thread] = []
            requests = [0]
            if busy:
                helpers = [
                    threading.Thread(target=busy_python, args=(stop,)),
                    threading.Thread(
                        target=flood_socket, args=(str(workdir / "control.sock"), stop, requests)
                    ),
                ]
                for t in helpers:
                    t.start()
            t_run = time.monotonic()
            mark = daemon.loop.snapshot()
            time.sleep(seconds)
            end = daemon.loop.snapshot()
            stop.set()
            for t in helpers:
                t.join()
            status = call({"cmd": "status"})["status"]
            rss_end = rss_mb()
            serve_stop.set()
            server.join()
            daemon.shutdown()
            elapsed = time.monotonic() - t_run
    data = read_run_of(daemon.telemetry.path)  # type: ignore[union-attr]
    t0, t1 = mark["timing"]["time_s"], end["timing"]["time_s"]
    window = data[(data["t_s"] >= t0) & (data["t_s"] <= t1)]
    sync_s = window["t_s"] + window["sync_late_us"] * 1e-6
    steps = np.diff(window["cycle"])
    period = cfg.loop.period_s
    consecutive = steps == 1
    error_us = np.abs(np.diff(sync_s)[consecutive] - period) * 1e6
    return {
        "busy": busy,
        "cycle": cycle,
        "cycles": len(window),
        "elapsed_s": elapsed,
        "sync_error_us": stats_us(error_us),
        "work_us": stats_us(window["work_us"]),
        "rx_us": stats_us(window["rx_us"]),
        "own_us": stats_us(window["work_us"] - window["rx_us"]),
        "missed_cycles": int(np.sum(steps - 1)),
        "pdo_missing_cycles": int(np.sum(window["missing"] > 0)),
        "telemetry_drops": status["telemetry_drops"],
        "state_at_end": status["state"],
        "fault": status["fault"],
        "rss_mb": (rss_start, rss_end),
        "socket_requests": requests[0],
        "scheduler": daemon.loop.realtime.scheduler,
    }


# --- before/after: two checkouts in one run ------------------------------------------------

# a run that fails leaves run_daemon's server thread running: report it and leave at once
_DRIVER = """
import json, os, pathlib, sys, tempfile, traceback
tree = pathlib.Path(sys.argv[1])
sys.path[:0] = [str(tree), str(tree / "tools")]
try:
    from bench_loop import run_daemon
    from kneectl.bus.spec import parse_bus
    with tempfile.TemporaryDirectory() as tmp:
        result = run_daemon(parse_bus(sys.argv[2]), float(sys.argv[3]), sys.argv[4], False,
                            pathlib.Path(tmp))
    print("RESULT " + json.dumps(result, default=float), flush=True)
except BaseException:
    print("ERROR " + json.dumps(traceback.format_exc()), flush=True)
os._exit(0)
"""


def load_average() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def tree_python(tree: Path) -> str:
    return str(tree / ".venv" / "bin" / "python")


def run_daemon_of(tree: Path, spec: BusSpec, seconds: float, subject: str) -> dict[str, Any]:
    """``tree``'s own run_daemon, in its own interpreter and venv."""
    proc = subprocess.run(
        [tree_python(tree), "-c", _DRIVER, str(tree), str(spec), str(seconds), subject],
        capture_output=True,
        text=True,
        cwd=tree,
        timeout=seconds + 300,
    )
    for line in proc.stdout.splitlines():
        if line.startswith("RESULT "):
            result: dict[str, Any] = json.loads(line[len("RESULT ") :])
            return result
        if line.startswith("ERROR "):
            return {"error": json.loads(line[len("ERROR ") :]).strip().splitlines()[-1]}
    return {"error": f"no result (exit {proc.returncode}): {proc.stderr[-500:]}"}


def _has_key(config: Path, dotted: str) -> bool:
    node: Any = yaml.safe_load(config.read_text())
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            return False
        node = node[part]
    return True


def startup_of(tree: Path, spec: BusSpec, cache_dir: Path, workdir: Path) -> dict[str, float]:
    """``kneectl run`` of ``tree`` with NUMBA_CACHE_DIR=cache_dir, against a firmware_sim
    already up: seconds from spawn to READY, and the compile time the daemon logs."""
    from kneectl.daemon.cli import daemon_argv
    from kneectl.daemon.client import connect_when_up

    config = workdir / "kneectl.yaml"
    # the bench profile's tolerances on the tree's own file (its loader may not read profiles)
    # (only the keys it has: an older tree knows no daemon.require_realtime, no state_dir)
    base = tree / "etc" / "kneectl.yaml"
    edits = {**profile_changes(BENCH_PROFILE), "daemon.state_dir": str(workdir / "state")}
    config.write_text(edited_yaml(base, {k: v for k, v in edits.items() if _has_key(base, k)}))
    socket_path = workdir / "startup.sock"
    log_path = workdir / "startup.log"
    argv = [tree_python(tree), *daemon_argv(config, spec, socket_path, workdir)[1:]]
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache_dir)}
    with log_path.open("wb") as log:
        t0 = time.monotonic()
        daemon = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, cwd=tree, env=env)
        try:
            client = connect_when_up(str(socket_path), daemon, 300.0, log_path=log_path)
            ready_s = time.monotonic() - t0
            state = client.request({"cmd": "status"})["status"]["state"]
            client.close()
        finally:
            daemon.terminate()
            daemon.wait(30)
    compiled = [
        json.loads(line)["seconds"]
        for line in log_path.read_text().splitlines()
        if '"control cycle compiled"' in line
    ]
    if state != "READY" or not compiled:
        raise RuntimeError(f"{tree}: came up in {state}:\n{log_path.read_text()[-3000:]}")
    return {"ready_s": ready_s, "compile_s": float(compiled[0])}


def compare(before: Path, args: argparse.Namespace, spec: BusSpec) -> int:
    trees = {"before": before.resolve(), "after": ROOT}
    runs: dict[str, list[dict[str, Any]]] = {"before": [], "after": []}
    starts: dict[str, list[tuple[str, dict[str, float]]]] = {"before": [], "after": []}
    print(f"## Before ({trees['before']}) and after ({ROOT}), in one run\n")
    print(
        f"Machine: {platform.node()}, {os.cpu_count()} CPUs; command: `.venv/bin/python "
        f"{' '.join(['tools/bench_loop.py', *sys.argv[1:]])}`\n"
    )
    print(
        "| round | tree | load (1, 5, 15 min) | own work p99 µs | own work median µs "
        "| SYNC error p99 µs | missed |"
    )
    print("|---|---|---|---|---|---|---|")
    for r in range(args.rounds):
        order = ("before", "after") if r % 2 == 0 else ("after", "before")
        for name in order:
            for _attempt in range(3):  # a start-up into FAULT (a machine stall) is tried again
                load = load_average()
                run = run_daemon_of(trees[name], spec, args.seconds, args.subject)
                if "error" not in run:
                    break
                print(f"| {r + 1} | {name} | {load} | failed: {run['error']} | | | |", flush=True)
            else:
                continue
            runs[name].append(run)
            print(
                f"| {r + 1} | {name} | {load} | {run['own_us']['p99']:.1f} | "
                f"{run['own_us']['median']:.1f} | {run['sync_error_us']['p99']:.1f} | "
                f"{run['missed_cycles']} |",
                flush=True,
            )
    with tempfile.TemporaryDirectory() as tmp, firmware_sim(
        spec, args.subject, Path(tmp) / "firmware_sim.log"
    ):
        for name in ("before", "after", "after", "before"):
            cache = Path(tmp) / f"numba-{name}"
            kind = "warm" if cache.exists() else "cold"
            cache.mkdir(exist_ok=True)
            for _ in range(1 if kind == "cold" else args.rounds):
                for _attempt in range(3):  # a start-up into FAULT (a machine stall): again
                    load = load_average()
                    try:
                        started = startup_of(trees[name], spec, cache, Path(tmp))
                    except RuntimeError as exc:
                        print(f"start-up of {name} ({kind}, load {load}) failed: {exc}"[:300])
                        if kind == "cold":  # cold again: the failed start filled the cache
                            shutil.rmtree(cache)
                            cache.mkdir()
                        continue
                    starts[name].append((kind, started))
                    print(f"start-up of {name} ({kind} cache, load {load}): {started}")
                    break

    def med(name: str, key: str, stat: str) -> float:
        return float(np.median([run[key][stat] for run in runs[name]] or [math.nan]))

    def spread(name: str, key: str, stat: str) -> str:
        values = [run[key][stat] for run in runs[name]] or [math.nan]
        return f"{np.median(values):.1f} ({min(values):.1f}–{max(values):.1f})"

    print("\n| | before | after | after / before |")
    print("|---|---|---|---|")
    for key, stat, label in (
        ("own_us", "p99", "own work p99, µs"),
        ("own_us", "median", "own work median, µs"),
        ("sync_error_us", "p99", "SYNC error p99, µs"),
    ):
        ratio = med("after", key, stat) / med("before", key, stat)
        print(
            f"| {label}: median (range) of the runs | {spread('before', key, stat)} | "
            f"{spread('after', key, stat)} | {ratio:.2f} |"
        )
    for kind, key, label in (
        ("cold", "compile_s", "compile, cold numba cache, s"),
        ("cold", "ready_s", "spawn → READY, cold cache, s"),
        ("warm", "compile_s", "compile, warm cache, s"),
        ("warm", "ready_s", "spawn → READY, warm cache, s"),
    ):
        cells = []
        for name in ("before", "after"):
            values = [s[key] for k, s in starts[name] if k == kind]
            cells.append(f"{np.median(values):.2f}" if values else "–")
        print(f"| {label} | {cells[0]} | {cells[1]} | |")
    print(f"\nload average at the end: {load_average()}")
    return 0


def table(rows: list[tuple[str, dict[str, float]]]) -> str:
    out = ["| | median | p99 | p99.9 | max |", "|---|---|---|---|---|"]
    for name, s in rows:
        out.append(
            f"| {name} | {s['median']:.1f} | {s['p99']:.1f} | {s['p99.9']:.1f} | {s['max']:.1f} |"
        )
    return "\n".join(out)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--bare-seconds", type=float, default=20.0)
    parser.add_argument("--busy", action="store_true")
    parser.add_argument("--bus", help="INTERFACE:CHANNEL (default: a fresh udp_multicast group)")
    parser.add_argument("--subject", default="A")
    parser.add_argument("--before", type=Path, help="another checkout to compare with, in one run")
    parser.add_argument(
        "--rounds", type=int, default=3, help="runs of each (with --before, or several --cycles)"
    )
    parser.add_argument(
        "--cycles", default="numba",
        help="comma-separated: numba, ahead-of-time (default: numba)",
    )  # fmt: skip
    args = parser.parse_args()
    cycles = args.cycles.split(",")
    if any(c not in (aot.NUMBA, aot.AHEAD_OF_TIME) for c in cycles):
        parser.error(f"--cycles {args.cycles}: each one of numba, ahead-of-time")
    cfg = load_config()
    pid = os.getpid() & 0xFFFF
    spec = (
        parse_bus(args.bus)
        if args.bus
        else BusSpec("udp_multicast", f"239.201.{pid >> 8}.{pid & 0xFF}")
    )
    bare_spec = (
        parse_bus(args.bus)
        if args.bus
        else BusSpec("udp_multicast", f"239.202.{pid >> 8}.{pid & 0xFF}")
    )
    if args.before:
        return compare(args.before, args, spec)
    with tempfile.TemporaryDirectory() as tmp:
        bare = run_bare(bare_spec, cfg.loop.period_s, args.bare_seconds)
        runs = []
        for round_ in range(args.rounds if len(cycles) > 1 else 1):
            for cycle in cycles if round_ % 2 == 0 else cycles[::-1]:
                runs.append(run_daemon(spec, args.seconds, args.subject, False, Path(tmp), cycle))
                if args.busy:
                    runs.append(
                        run_daemon(spec, args.seconds, args.subject, True, Path(tmp), cycle)
                    )

    print(
        f"## Control loop at {1 / cfg.loop.period_s:g} Hz against firmware_sim "
        f"(subject {args.subject}, gait 1 km/h), {spec.interface}\n"
    )
    print(
        f"Machine: {platform.node()}, {os.cpu_count()} CPUs, Python {platform.python_version()}"
        f"; cycle thread {runs[0]['scheduler']}."
    )
    command = " ".join(["tools/bench_loop.py", *sys.argv[1:]])
    print(f"Command: `.venv/bin/python {command}`\n")
    print("SYNC period error |t_k+1 − t_k − T|, µs:\n")
    rows = [(f"bare reference loop ({bare['cycles']} cycles)", bare["sync_error_us"])]
    def named(run: dict[str, Any], label: str) -> str:
        return label if len(cycles) == 1 else f"{label} [{run['cycle']}]"

    for run in runs:
        busy = ", busy Python thread + socket flood" if run["busy"] else ""
        label = named(run, "daemon" + busy)
        rows.append((f"{label} ({run['cycles']} cycles)", run["sync_error_us"]))
    print(table(rows))
    print(
        "\nWork time per cycle (SYNC sent → RPDO sent; includes waiting for the drive's and "
        "sensor's TPDOs), µs:\n"
    )
    rows = []
    for r in runs:
        label = named(r, "daemon" + (", busy" if r["busy"] else ""))
        rows += [
            (f"{label}: SYNC → RPDO (work time)", r["work_us"]),
            (f"{label}: SYNC → last TPDO in (the drive's and sensor's answer)", r["rx_us"]),
            (f"{label}: last TPDO in → RPDO sent (the daemon's own work)", r["own_us"]),
        ]
    print(table(rows))
    print()
    for run in runs:
        ratio = run["sync_error_us"]["p99"] / bare["sync_error_us"]["p99"]
        label = named(run, "daemon" + (" (busy)" if run["busy"] else ""))
        print(
            f"- {label}: SYNC p99 error {ratio:.2f}× the "
            f"bare loop's; missed cycles {run['missed_cycles']}; cycles with a PDO missing "
            f"{run['pdo_missing_cycles']}; telemetry drops {run['telemetry_drops']}; RSS "
            f"{run['rss_mb'][0]:.1f} → {run['rss_mb'][1]:.1f} MB; state at the end "
            f"{run['state_at_end']}"
            + (f" ({run['fault']['text']})" if run["fault"] else "")
            + (
                f"; {run['socket_requests']} socket requests served meanwhile"
                if run["busy"]
                else ""
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
