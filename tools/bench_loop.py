#!/usr/bin/env python3
"""Benchmark of the 1 kHz cycle against firmware_sim, with a bare reference loop.

    .venv/bin/python tools/bench_loop.py [--seconds 60] [--bare-seconds 20] [--busy]
                                         [--bus socketcan:vcan0] [--subject A]

In one run:

1. the **bare reference loop**: the cycle's own timing method (absolute clock_nanosleep on
   CLOCK_MONOTONIC, timer slack 1 ns, SCHED_FIFO where permitted) sending one SYNC a period
   on a bus nobody answers, and no work;
2. the **daemon** (kneectl.daemon.service.Daemon, in this process) against a firmware_sim
   process: start-up, enable, continuous gait at 1 km/h with subject A for ``--seconds``;
3. with ``--busy``, the same again while a Python thread of this process spins and another
   floods the control socket with status requests: what the GIL and the server cost the
   cycle (nothing, if the cycle never waits for Python).

Reported per run: SYNC period error |t_k+1 − t_k − T| (median, p99, p99.9, max), work time
(SYNC sent → RPDO sent), missed cycles, telemetry drops and RSS. Markdown on stdout.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import platform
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
from numba import njit

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from kneectl.bus import native  # noqa: E402
from kneectl.bus.frames import encode_frame  # noqa: E402
from kneectl.bus.spec import BusSpec, parse_bus  # noqa: E402
from kneectl.config import (  # noqa: E402
    default_config_path,
    edited_yaml,
    load_config,
    parse_config,
    replace,
)
from kneectl.daemon.service import Daemon  # noqa: E402
from kneectl.demo import NON_REALTIME_EDITS  # noqa: E402
from kneectl.logs import configure_logging  # noqa: E402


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


def run_daemon(
    spec: BusSpec, seconds: float, subject: str, busy: bool, workdir: Path
) -> dict[str, Any]:
    # the machine's stalls would end the run in a fault (kneectl.demo.NON_REALTIME_EDITS)
    cfg = parse_config(edited_yaml(default_config_path(), NON_REALTIME_EDITS))
    cfg = replace(cfg, bus=replace(cfg.bus, interface=spec.interface, channel=spec.channel))
    log_path = workdir / f"daemon-{'busy' if busy else 'quiet'}.log"
    with log_path.open("w") as log_stream:
        configure_logging(json_lines=True, stream=log_stream)
        daemon = Daemon(cfg, spec, str(workdir / "control.sock"), workdir / "telemetry")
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
            reply = call({"cmd": "gait", "speed_kph": 1.0, "cycles": cycles})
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
    data = np.genfromtxt(daemon.telemetry.path, delimiter=",", names=True)  # type: ignore[union-attr]
    t0, t1 = mark["timing"]["time_s"], end["timing"]["time_s"]
    window = data[(data["t_s"] >= t0) & (data["t_s"] <= t1)]
    sync_s = window["t_s"] + window["sync_late_us"] * 1e-6
    steps = np.diff(window["cycle"])
    period = cfg.loop.period_s
    consecutive = steps == 1
    error_us = np.abs(np.diff(sync_s)[consecutive] - period) * 1e6
    return {
        "busy": busy,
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
    args = parser.parse_args()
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
    with tempfile.TemporaryDirectory() as tmp:
        bare = run_bare(bare_spec, cfg.loop.period_s, args.bare_seconds)
        runs = [run_daemon(spec, args.seconds, args.subject, False, Path(tmp))]
        if args.busy:
            runs.append(run_daemon(spec, args.seconds, args.subject, True, Path(tmp)))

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
    for run in runs:
        label = "daemon" + (", busy Python thread + socket flood" if run["busy"] else "")
        rows.append((f"{label} ({run['cycles']} cycles)", run["sync_error_us"]))
    print(table(rows))
    print(
        "\nWork time per cycle (SYNC sent → RPDO sent; includes waiting for the drive's and "
        "sensor's TPDOs), µs:\n"
    )
    rows = []
    for r in runs:
        label = "daemon" + (", busy" if r["busy"] else "")
        rows += [
            (f"{label}: SYNC → RPDO (work time)", r["work_us"]),
            (f"{label}: SYNC → last TPDO in (the drive's and sensor's answer)", r["rx_us"]),
            (f"{label}: last TPDO in → RPDO sent (the daemon's own work)", r["own_us"]),
        ]
    print(table(rows))
    print()
    for run in runs:
        ratio = run["sync_error_us"]["p99"] / bare["sync_error_us"]["p99"]
        print(
            f"- daemon{' (busy)' if run['busy'] else ''}: SYNC p99 error {ratio:.2f}× the "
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
