"""``kneectl demo``: the main job on its embedded default.

firmware_sim and the daemon as two processes on a fresh udp_multicast group (or the bus
given), enable, a few gait cycles, the tracking summary, figures from the telemetry, and
both processes stopped again however it ends.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from contextlib import ExitStack
from pathlib import Path
from typing import Any

from kneectl.daemon.cli import daemon_argv
from kneectl.daemon.client import Client, connect_when_up

__all__ = ["register"]

START_TIMEOUT_S = 120.0


def _spawn(stack: ExitStack, argv: list[str], log: Path) -> subprocess.Popen[bytes]:
    out = stack.enter_context(log.open("wb"))
    proc = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT)

    def stop() -> None:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)

    stack.callback(stop)
    return proc


def _wait(client: Client, done: Any, timeout_s: float) -> dict[str, Any]:
    end = time.monotonic() + timeout_s
    while True:
        status: dict[str, Any] = client.request({"cmd": "status"})["status"]
        if done(status) or time.monotonic() > end:
            return status
        time.sleep(0.05)


def _cmd_demo(args: argparse.Namespace) -> int:
    from kneectl.config import BENCH_PROFILE, load_config, profile_changes
    from kneectl.control.trajectory import gait_cycle_s

    # A machine without a real-time kernel (this one, CI's): the bench profile's tolerances
    # of its stalls (etc/kneectl-bench.yaml says why), unless a config is given.
    source = args.config or BENCH_PROFILE
    cfg = load_config(source)
    bus = args.bus or f"udp_multicast:239.203.{(os.getpid() >> 8) & 0xFF}.{os.getpid() & 0xFF}"
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    cycle_s = gait_cycle_s(cfg.trajectory.gait, args.speed_kph)
    with ExitStack() as stack, tempfile.TemporaryDirectory() as tmp:
        socket_path = str(Path(tmp) / "control.sock")
        print(f"starting firmware_sim (subject {args.subject}) and the daemon on {bus}")
        if source == BENCH_PROFILE:
            changes = ", ".join(f"{k} = {v}" for k, v in profile_changes(source).items())
            print(
                f"(config {source}: a machine without a real-time kernel; its stalls are "
                f"tolerated with {changes}; the exoskeleton's config is etc/kneectl.yaml)"
            )
        _spawn(
            stack,
            [
                sys.executable,
                "-m",
                "firmware_sim",
                "--bus",
                bus,
                "--subject",
                args.subject,
                "--config",
                str(source),
            ],
            out / "firmware_sim.log",
        )
        time.sleep(1.0)
        daemon_log = out / "daemon.log"
        daemon = _spawn(stack, daemon_argv(source, bus, socket_path, out), daemon_log)
        client = stack.enter_context(
            connect_when_up(socket_path, daemon, START_TIMEOUT_S, log_path=daemon_log)
        )
        status = client.request({"cmd": "status"})["status"]
        print(f"daemon {status['state']}, knee at {status['angle_deg']:.2f}°")
        if status["state"] != "READY":
            print(f"not READY: {status['fault']}", file=sys.stderr)
            return 1
        reply = client.request({"cmd": "enable"})
        status = _wait(client, lambda s: s["state"] != "ENABLING", 5.0)
        if not reply["ok"] or status["state"] != "ENABLED":
            print(f"enable failed: {reply.get('message') or status['fault']}", file=sys.stderr)
            return 1
        print(
            f"enabled, holding {status['angle_deg']:.2f}°; {args.cycles} gait cycles at "
            f"{args.speed_kph:g} km/h ({cycle_s:.2f} s each)"
        )
        reply = client.request({"cmd": "gait", "speed_kph": args.speed_kph, "cycles": args.cycles})
        if not reply["ok"]:
            print(f"gait refused: {reply['message']}", file=sys.stderr)
            return 1
        status = _wait(client, lambda s: s["state"] == "RUNNING", 5.0)
        status = _wait(client, lambda s: s["state"] != "RUNNING", args.cycles * cycle_s + 15.0)
        telemetry = Path(status["telemetry_file"])
        client.request({"cmd": "disable"})
        _wait(client, lambda s: s["state"] != "DISABLING", 5.0)
        client.close()
        daemon.send_signal(signal.SIGTERM)
        code = daemon.wait(15)
    errors = [
        json.loads(line)
        for line in daemon_log.read_text().splitlines()
        if '"gait cycle done"' in line
    ]
    print("\ntracking (max |e| per gait cycle, from the daemon's log):")
    for entry in errors:
        print(f"  cycle {entry['cycle']}: {entry['max_abs_error_deg']:.3f}°")
    after_first = [e["max_abs_error_deg"] for e in errors[1:]]
    if after_first:
        print(f"  after the first cycle: max |e| = {max(after_first):.3f}°")
    if status["fault"]:
        print(f"FAULT: {status['fault']['text']}")
    print(f"daemon exit status {code}; telemetry {telemetry}")
    try:
        import numpy as np

        from kneectl.plotting import plot_tracking

        data = np.atleast_1d(np.genfromtxt(telemetry, delimiter=",", names=True))
        running = data[data["state"] >= 3]  # ENABLED and after: torque on
        for path in plot_tracking(
            out,
            running["t_s"],
            running["desired_deg"],
            running["actual_deg"],
            running["u_nm"],
            "daemon + firmware_sim",
        ):
            print(f"figure {path}")
    except RuntimeError as exc:
        print(f"(no figures: {exc})")
    ok = code == 0 and status["state"] == "ENABLED" and len(errors) == args.cycles
    return 0 if ok else 1


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "demo", help="firmware_sim + the daemon on a virtual bus: enable, gait, tracking summary"
    )
    p.add_argument("--config", type=Path)
    p.add_argument("--bus", help="INTERFACE:CHANNEL (default: a fresh udp_multicast group)")
    p.add_argument("--subject", choices=("none", "A", "B", "C"), default="A")
    p.add_argument("--speed-kph", type=float, default=1.0)
    p.add_argument("--cycles", type=int, default=3)
    p.add_argument("--out", type=Path, default=Path("out/demo"))
    p.set_defaults(func=_cmd_demo)
