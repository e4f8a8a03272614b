"""``kneectl demo``: the main job on its embedded default.

firmware_sim and the daemon as two processes on a fresh udp_multicast group (or the bus
given), enable, a few gait cycles, the tracking summary, figures from the telemetry, and
both processes stopped again however it ends.
"""

from __future__ import annotations

import argparse
import contextlib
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

from kneectl.config import Config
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


def wearer_edits(cfg: Config, subject: str) -> dict[str, Any]:
    """The config's ``wearer`` set to the leg firmware_sim simulates, so that the daemon
    checks each gait against the leg it will move (kneectl/control/feasibility.py)."""
    if subject == "none":
        return {"wearer.worn": False}
    leg = cfg.plant.subjects[subject]
    return {"wearer.worn": True, "wearer.height_m": leg.height_m, "wearer.mass_kg": leg.mass_kg}


def _torque_figures(telemetry: Path, period_s: float, cycle_s: float) -> str:
    """The torque's high-frequency RMS (kneectl/control/metrics.py) over the gait after its
    first cycle, the whole torque-on record filtered."""
    import numpy as np

    from kneectl.control.metrics import HF_CUTOFF_HZ, torque_hf_rms_nm
    from kneectl.daemon.layout import State
    from kneectl.trials import read_run_of

    data = read_run_of(telemetry)
    on = data[data["state"] >= State.ENABLED]
    running_t = on["t_s"][on["state"] == State.RUNNING]
    if len(on) < 2 or len(running_t) == 0:
        return "torque: no gait recorded"
    keep = (on["state"] == State.RUNNING) & (on["t_s"] >= running_t[0] + cycle_s)
    if not keep.any():
        return "torque: the gait ended within its first cycle"
    hf = torque_hf_rms_nm(on["u_nm"], period_s, keep=keep)
    peak = float(np.max(np.abs(on["u_nm"][keep])))
    return (
        f"torque after the first cycle: peak {peak:.1f} N·m, above {HF_CUTOFF_HZ:g} Hz "
        f"{hf:.3f} N·m RMS"
    )


# the daemon's start-up steps as its log names them, and what the demo shows for each
STARTUP_STEPS = {
    "boot-up received": "nodes booted",
    "identity verified": "identity",
    "PDO mappings written and read back": "mappings",
    "drive mode CST, limits and timing set": "drive set up",
    "control cycle compiled": "cycle compiled",
    "ready": "READY",
}
COMPILING_AFTER = "drive mode CST, limits and timing set"  # the compile follows this step


def follow_startup(
    log: Path, daemon: subprocess.Popen[bytes], timeout_s: float, tty: bool
) -> list[str]:
    """The daemon's start-up, step by step from its log: one line per step, and while the
    control cycle compiles (seconds on a warm cache, a minute on a cold one) its time so far,
    redrawn in place on a terminal. Returns the steps seen."""
    seen: list[str] = []
    start = time.monotonic()
    offset = 0
    compiling_since: float | None = None
    last_shown = -1
    while time.monotonic() - start < timeout_s and daemon.poll() is None:
        with contextlib.suppress(OSError):
            with log.open("rb") as fh:
                fh.seek(offset)
                chunk = fh.read()
            complete = chunk[: chunk.rfind(b"\n") + 1]
            offset += len(complete)
            for line in complete.splitlines():
                try:
                    event = json.loads(line).get("event")
                except (ValueError, AttributeError):
                    continue
                if event not in STARTUP_STEPS:
                    continue
                if compiling_since is not None and tty:
                    sys.stdout.write("\r\x1b[K")
                elapsed = time.monotonic() - start
                print(f"  [{elapsed:5.1f} s] {STARTUP_STEPS[event]}", flush=True)
                seen.append(event)
                compiling_since = time.monotonic() if event == COMPILING_AFTER else None
                if event == "ready":
                    return seen
        if compiling_since is not None:
            shown = int(time.monotonic() - compiling_since)
            if shown != last_shown:
                last_shown = shown
                text = f"  compiling the control cycle (numba) … {shown} s"
                if tty:
                    sys.stdout.write("\r\x1b[K" + text)
                    sys.stdout.flush()
                elif shown % 10 == 0 and shown:
                    print(text, flush=True)
        time.sleep(0.1)
    return seen


def _cmd_demo(args: argparse.Namespace) -> int:
    from kneectl.config import BENCH_PROFILE, edited_yaml, load_config, profile_changes
    from kneectl.control.trajectory import gait_cycle_s

    # A machine without a real-time kernel (this one, CI's): the bench profile's tolerances
    # of its stalls (etc/kneectl-bench.yaml says why), unless a config is given.
    profile = args.config or BENCH_PROFILE
    edits = wearer_edits(load_config(profile), args.subject)
    bus = args.bus or f"udp_multicast:239.203.{(os.getpid() >> 8) & 0xFF}.{os.getpid() & 0xFF}"
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    with ExitStack() as stack, tempfile.TemporaryDirectory() as tmp:
        socket_path = str(Path(tmp) / "control.sock")
        source = Path(tmp) / "kneectl.yaml"
        source.write_text(edited_yaml(profile, edits))
        cfg = load_config(source)
        cycle_s = gait_cycle_s(cfg.trajectory.gait, args.speed_kph)
        print(f"starting firmware_sim (subject {args.subject}) and the daemon on {bus}")
        if profile == BENCH_PROFILE:
            changes = ", ".join(f"{k} = {v}" for k, v in profile_changes(profile).items())
            print(
                f"(config {profile}: a machine without a real-time kernel; its stalls are "
                f"tolerated with {changes}; the exoskeleton's config is etc/kneectl.yaml)"
            )
        print("(wearer: " + ", ".join(f"{k} = {v}" for k, v in edits.items()) + ")")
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
        argv = daemon_argv(source, bus, socket_path, out, Path(tmp) / "state")
        daemon = _spawn(stack, argv, daemon_log)
        follow_startup(daemon_log, daemon, START_TIMEOUT_S, sys.stdout.isatty())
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
        # detached: the demo is a script; `kneectl gait` is the attached way (docs/daemon.md)
        gait = {"cmd": "gait", "speed_kph": args.speed_kph, "cycles": args.cycles}
        reply = client.request({**gait, "detach": True})
        if not reply["ok"]:
            print(f"gait refused: {reply['message']}", file=sys.stderr)
            client.request({"cmd": "disable"})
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
    print("  " + _torque_figures(telemetry, cfg.loop.period_s, cycle_s))
    if status["fault"]:
        print(f"FAULT: {status['fault']['text']}")
    from kneectl import trials

    found = trials.list_trials(telemetry.parent)
    trial = trials.trial_data_path(found[-1].base) if found else None
    print(f"daemon exit status {code}; telemetry {telemetry}; trial {trial}")
    try:
        from kneectl.plotting import plot_tracking

        if trial is None:
            raise RuntimeError("the run has no trial")
        data = trials.read_trial(trial)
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
