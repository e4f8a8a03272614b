#!/usr/bin/env python3
"""Control-socket fuzzing during a run, and what it does to the cycle's timing.

    .venv/bin/python tools/socket_fuzz.py [--requests 10000] [--clients 4] [--quiet-s 20]

firmware_sim and ``kneectl run`` on a fresh bus (the bench profile, etc/kneectl-bench.yaml); the
daemon enabled and holding. First ``--quiet-s`` seconds with nothing on the socket, then
``--requests`` generated requests and raw bytes (kneectl/daemon/fuzz.py: valid and invalid
JSON, wrong types, unknown commands, random bytes, over-long lines, half lines and hang-ups)
from ``--clients`` connections at once, spread over the same time as the quiet phase. From the run's
telemetry: SYNC period error and work time in each phase, p50/p99/p99.9. Markdown on stdout.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from kneectl.config import BENCH_PROFILE  # noqa: E402
from kneectl.daemon.cli import daemon_argv  # noqa: E402
from kneectl.daemon.client import connect_when_up  # noqa: E402
from kneectl.daemon.fuzz import requests  # noqa: E402
from kneectl.trials import read_run_of  # noqa: E402


def client_worker(
    path: str, items: list[bytes], counts: dict[str, int], lock: threading.Lock, spread_s: float
) -> None:
    """Send the items, one after the other, evenly over ``spread_s`` seconds."""
    sock: socket.socket | None = None
    start = time.monotonic()
    for n, item in enumerate(items):
        pause = start + n * spread_s / max(1, len(items)) - time.monotonic()
        if pause > 0:
            time.sleep(pause)
        if sock is None:
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            sock.settimeout(2.0)
            sock.connect(path)
        try:
            sock.sendall(item)
            if not item.endswith(b"\n"):  # a hang-up mid-line
                sock.close()
                sock = None
                with lock:
                    counts["hang_ups"] += 1
                continue
            expected = item.count(b"\n")  # one reply per line
            received = b""
            while received.count(b"\n") < expected:
                chunk = sock.recv(65536)
                if not chunk:
                    raise ConnectionError("closed")
                received += chunk
            for reply_line in received.splitlines():
                reply = json.loads(reply_line)
                with lock:
                    counts["ok" if reply["ok"] else "error_replies"] += 1
        except (OSError, ConnectionError, json.JSONDecodeError):
            with lock:
                counts["dropped"] += 1
            if sock is not None:
                sock.close()
            sock = None
    if sock is not None:
        sock.close()


def phase_stats(data: np.ndarray, start_s: float, end_s: float) -> dict[str, Any]:
    rows = data[(data["t_s"] >= start_s) & (data["t_s"] < end_s)]
    sync = rows["t_s"] + rows["sync_late_us"] * 1e-6
    consecutive = np.diff(rows["cycle"]) == 1
    error_us = np.abs(np.diff(sync)[consecutive] - 0.001) * 1e6

    def pct(v: np.ndarray) -> str:
        return " / ".join(f"{np.percentile(v, q):.1f}" for q in (50, 99, 99.9))

    return {
        "cycles": len(rows),
        "sync_error": pct(error_us),
        "work": pct(rows["work_us"]),
        "own": pct(rows["work_us"] - rows["rx_us"]),
        "skipped": int(np.sum(np.diff(rows["cycle"]) - 1)),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--requests", type=int, default=10_000)
    parser.add_argument("--clients", type=int, default=4)
    parser.add_argument("--quiet-s", type=float, default=20.0)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    pid = os.getpid() & 0xFFFF
    bus = f"udp_multicast:239.207.{pid >> 8}.{pid & 0xFF}"
    with tempfile.TemporaryDirectory() as tmp:
        tmpdir = Path(tmp)
        config = BENCH_PROFILE
        sim = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "firmware_sim",
                "--bus",
                bus,
                "--rt-priority",
                "50",
                "--config",
                str(config),
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.STDOUT,
            cwd=ROOT,
        )
        time.sleep(2.0)
        path = str(tmpdir / "control.sock")
        daemon = subprocess.Popen(
            daemon_argv(config, bus, path, tmpdir, tmpdir / "state"),
            stdout=(tmpdir / "daemon.log").open("wb"),
            stderr=subprocess.STDOUT,
            cwd=ROOT,
        )
        try:
            control = connect_when_up(
                path, daemon, 120.0, states=("READY",), log_path=tmpdir / "daemon.log"
            )
            assert control.request({"cmd": "enable"})["ok"]
            time.sleep(0.5)
            t0 = control.request({"cmd": "status"})["status"]["loop_time_s"]
            time.sleep(args.quiet_s)
            t1 = control.request({"cmd": "status"})["status"]["loop_time_s"]
            items = requests(args.seed, args.requests)
            counts = {"ok": 0, "error_replies": 0, "hang_ups": 0, "dropped": 0}
            lock = threading.Lock()
            workers = [
                threading.Thread(
                    target=client_worker,
                    args=(path, items[i :: args.clients], counts, lock, args.quiet_s),
                )
                for i in range(args.clients)
            ]
            started = time.monotonic()
            for w in workers:
                w.start()
            for w in workers:
                w.join()
            fuzz_s = time.monotonic() - started
            final = control.request({"cmd": "status"})["status"]
            t2 = final["loop_time_s"]
            control.close()
            daemon.send_signal(signal.SIGTERM)
            exit_code = daemon.wait(20)
        finally:
            for proc in (daemon, sim):
                if proc.poll() is None:
                    proc.terminate()
                    proc.wait(10)
        data = read_run_of(sorted(tmpdir.glob("kneectl-*.csv"))[-1])
    quiet = phase_stats(data, t0, t1)
    fuzzed = phase_stats(data, t1, t2)
    print(f"## Control-socket fuzzing: {args.requests} requests from {args.clients} clients\n")
    print(
        f"Command: `.venv/bin/python tools/socket_fuzz.py --requests {args.requests} "
        f"--clients {args.clients} --quiet-s {args.quiet_s:g}`\n"
    )
    print(
        f"- served in {fuzz_s:.1f} s: {counts['ok']} ok replies, {counts['error_replies']} "
        f"error replies, {counts['hang_ups']} hang-ups mid-line, {counts['dropped']} "
        f"connections cut; the daemon ended in {final['state']}"
        + (f" ({final['fault']['text']})" if final["fault"] else "")
        + f", exit status {exit_code} on SIGTERM\n"
    )
    print(
        "| phase | cycles | SYNC period error µs p50 / p99 / p99.9 | work time µs p50 / p99 / "
        "p99.9 | own work µs p50 / p99 / p99.9 | skipped SYNCs |"
    )
    print("|---|---|---|---|---|---|")
    for name, st in (("quiet", quiet), ("fuzzing", fuzzed)):
        print(
            f"| {name} | {st['cycles']} | {st['sync_error']} | {st['work']} | {st['own']} | "
            f"{st['skipped']} |"
        )
    return 0 if exit_code == 0 and counts["ok"] + counts["error_replies"] > 0 else 1


if __name__ == "__main__":
    sys.exit(main())
