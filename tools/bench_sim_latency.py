#!/usr/bin/env python3
"""SYNC → last TPDO latency of firmware_sim against the floor of a compiled echo, in one run.

    .venv/bin/python tools/bench_sim_latency.py [--cycles 5000] [--rounds 2] [--json out.json]
                                                [--python-path-commit 7a61914] [--no-rt]

A master in this process (numba, the daemon's native socket and frame codecs) sends SYNC
every 1 ms on a fresh udp_multicast group and times, on CLOCK_MONOTONIC in the same
compiled loop, from just before the SYNC's ``sendto`` to just after the ``recv`` of the last
of the three TPDOs of that SYNC (drive 0x181 and 0x281, sensor 0x182); then it sends RPDO1
(shutdown, switch on, enable operation, then a 1 Hz ±10 N·m torque sine) and, every 10 ms,
its heartbeat: what the daemon's cycle does, so the simulator's physics and drive run as in
use. A cycle whose three TPDOs are not in within ``--window-s`` counts as missing and as an
infinite latency in the percentiles. Responders, each in its own process, in turn, and the
whole set ``--rounds`` times, alternating, so all see the same load:

* **compiled echo** (the floor): a numba loop on the same native socket that answers each
  SYNC with the three frames and does nothing else;
* **today's Python path**: firmware_sim as of ``--python-path-commit`` (the last before the
  compiled cycle), taken from git into out/ and run from there, at the same SCHED_FIFO
  priority as the compiled one;
* **compiled firmware_sim** with ``--no-wire-time``, and with the wire model (the default),
  whose latency includes the wire time of the three TPDOs at ``bus.bitrate`` (the SYNC had
  the bus before it came, firmware_sim/wire.py): the table also gives it minus that.

Also the SDO expedited upload round trip (0x1000) of each simulator, and the compiled SYNC
path's own work in this process (``cycle._on_sync`` on an offline simulator, no I/O).
Prints JSON (``--json`` writes it too); ``--table`` prints the docs/benchmarks.md table of
such files.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from numba import njit

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from firmware_sim import cycle  # noqa: E402
from firmware_sim.cli import DEFAULT_RT_PRIORITY  # noqa: E402
from firmware_sim.frames import STATE_OPERATIONAL  # noqa: E402
from firmware_sim.layout import ROUTE_SYNC, SimArrays, cyclic  # noqa: E402
from firmware_sim.runtime import Simulator  # noqa: E402
from firmware_sim.wire import cycle_wire_ns  # noqa: E402
from kneectl.bus import frames as fr  # noqa: E402
from kneectl.bus import native  # noqa: E402
from kneectl.bus.spec import BusSpec, parse_bus  # noqa: E402
from kneectl.config import load_config  # noqa: E402

SYNC = 0x080
TPDOS = (0x181, 0x281, 0x182)
TPDO_BYTES = (8, 4, 4)
RPDO1 = 0x201
MASTER_HEARTBEAT = 0x77F
SENSOR_BOOTUP = 0x702
SDO_REQUEST, SDO_RESPONSE = 0x601, 0x581
PYTHON_PATH_COMMIT = "7a61914"  # firmware_sim's Python cycle, the last before the compiled one
SIM_RT_PRIORITY = DEFAULT_RT_PRIORITY  # today's Python path gets the compiled one's
MASTER_RT_PRIORITY = 80  # the daemon's cycle priority
RX_BYTES = native.receive_buffer().size


# --- the compiled master and echo ----------------------------------------------------------


@njit(cache=True, nogil=True)
def _send(
    fd: int, wire: int, addr: np.ndarray, addr_len: int, out: np.ndarray, data: np.ndarray,
    cob: int, dlc: int,
) -> None:  # pragma: no cover - jitted
    n = fr.encode_frame(wire, cob, dlc, data, out)
    native.send_bytes(fd, out, n, addr, addr_len)


@njit(cache=True, nogil=True)
def master(
    fd: int, wire: int, addr: np.ndarray, addr_len: int, pollfd: np.ndarray,
    cycles: int, period_ns: int, window_ns: int, torque_permille: int, latency_ns: np.ndarray,
) -> int:  # pragma: no cover - jitted
    """SYNC every period; ``latency_ns[k]``: SYNC → last TPDO of cycle k (-1: missing)."""
    rx = np.zeros(RX_BYTES, np.uint8)
    out = np.zeros(rx.size, np.uint8)
    data = np.zeros(8, np.uint8)
    frame = np.zeros(fr.FRAME_SIZE, np.int64)
    ts = np.zeros(2, np.int64)
    deadline = native.now_ns(ts)
    for k in range(cycles):
        deadline += period_ns
        native.sleep_until_ns(ts, deadline)
        while native.recv_bytes(fd, rx) >= 0:  # late answers of the last cycle
            pass
        t0 = native.now_ns(ts)
        _send(fd, wire, addr, addr_len, out, data, SYNC, 0)
        got = 0
        latency_ns[k] = -1
        while got != 7:
            left = t0 + window_ns - native.now_ns(ts)
            if left <= 0 or not native.wait_readable_ns(pollfd, ts, left):
                break
            while got != 7:
                n = native.recv_bytes(fd, rx)
                if n < 0:
                    break
                if fr.decode_frame(wire, rx, n, frame) != fr.DECODED:
                    continue
                cob = frame[fr.F_ID]
                for i in range(3):
                    if cob == TPDOS[i]:
                        got |= 1 << i
            if got == 7:
                latency_ns[k] = native.now_ns(ts) - t0
        cw = 0x06 if k < 20 else 0x07 if k < 40 else 0x0F
        torque = round(torque_permille * math.sin(2.0 * math.pi * k * period_ns * 1e-9))
        data[0] = cw
        data[1] = 0
        data[2] = torque & 0xFF
        data[3] = (torque >> 8) & 0xFF
        _send(fd, wire, addr, addr_len, out, data, RPDO1, 4)
        if k % 10 == 0:
            data[0] = 0x05
            _send(fd, wire, addr, addr_len, out, data, MASTER_HEARTBEAT, 1)
    return cycles


@njit(cache=True, nogil=True)
def request(
    fd: int, wire: int, addr: np.ndarray, addr_len: int, pollfd: np.ndarray, count: int,
    period_ns: int, cob: int, payload: np.ndarray, reply_cob: int, latency_ns: np.ndarray,
) -> None:  # pragma: no cover - jitted
    """``count`` requests (8 bytes on ``cob``), each timed to its answer on ``reply_cob``."""
    rx = np.zeros(RX_BYTES, np.uint8)
    out = np.zeros(rx.size, np.uint8)
    frame = np.zeros(fr.FRAME_SIZE, np.int64)
    ts = np.zeros(2, np.int64)
    deadline = native.now_ns(ts)
    for k in range(count):
        deadline += period_ns
        native.sleep_until_ns(ts, deadline)
        t0 = native.now_ns(ts)
        _send(fd, wire, addr, addr_len, out, payload, cob, 8)
        latency_ns[k] = -1
        while latency_ns[k] < 0:
            left = t0 + period_ns - native.now_ns(ts)
            if left <= 0 or not native.wait_readable_ns(pollfd, ts, left):
                break
            while True:
                n = native.recv_bytes(fd, rx)
                if n < 0:
                    break
                decoded = fr.decode_frame(wire, rx, n, frame) == fr.DECODED
                if decoded and frame[fr.F_ID] == reply_cob:
                    latency_ns[k] = native.now_ns(ts) - t0


@njit(cache=True, nogil=True)
def wait_for_bootup(
    fd: int, wire: int, pollfd: np.ndarray, cob: int, timeout_ns: int
) -> bool:  # pragma: no cover - jitted
    """A boot-up message (``cob``, one byte 0), not a heartbeat."""
    rx = np.zeros(RX_BYTES, np.uint8)
    frame = np.zeros(fr.FRAME_SIZE, np.int64)
    ts = np.zeros(2, np.int64)
    end = native.now_ns(ts) + timeout_ns
    while native.now_ns(ts) < end:
        if not native.wait_readable_ns(pollfd, ts, end - native.now_ns(ts)):
            continue
        while True:
            n = native.recv_bytes(fd, rx)
            if n < 0:
                break
            if fr.decode_frame(wire, rx, n, frame) != fr.DECODED:
                continue
            if frame[fr.F_ID] == cob and frame[fr.F_DLC] == 1 and frame[fr.F_DATA] == 0:
                return True
    return False


@njit(cache=True, nogil=True)
def echo(
    fd: int, wire: int, addr: np.ndarray, addr_len: int, pollfd: np.ndarray, seconds: float
) -> None:  # pragma: no cover - jitted
    """The floor: each SYNC answered at once with three frames of the TPDOs' lengths."""
    rx = np.zeros(RX_BYTES, np.uint8)
    out = np.zeros(rx.size, np.uint8)
    data = np.zeros(8, np.uint8)
    frame = np.zeros(fr.FRAME_SIZE, np.int64)
    ts = np.zeros(2, np.int64)
    _send(fd, wire, addr, addr_len, out, data, SENSOR_BOOTUP, 1)  # "ready"
    end = native.now_ns(ts) + int(seconds * 1e9)
    while native.now_ns(ts) < end:
        if not native.wait_readable_ns(pollfd, ts, 50_000_000):
            continue
        while True:
            n = native.recv_bytes(fd, rx)
            if n < 0:
                break
            if fr.decode_frame(wire, rx, n, frame) == fr.DECODED and frame[fr.F_ID] == SYNC:
                for i in range(3):
                    _send(fd, wire, addr, addr_len, out, data, TPDOS[i], TPDO_BYTES[i])


# --- the responders ------------------------------------------------------------------------


def python_path_tree(commit: str) -> Path:
    """The source tree at ``commit`` (firmware_sim's Python cycle), unpacked once into out/."""
    tree = ROOT / "out" / f"bench-python-path-{commit}"
    if not (tree / "firmware_sim" / "runtime.py").exists():
        shutil.rmtree(tree, ignore_errors=True)
        tree.mkdir(parents=True)
        archive = subprocess.run(
            ["git", "-C", str(ROOT), "archive", commit, "firmware_sim", "kneectl", "etc"],
            check=True, capture_output=True,
        ).stdout
        subprocess.run(["tar", "-x", "-C", str(tree)], input=archive, check=True)
    # its buses opened as this tree opens them (on loopback: kneectl.bus.spec, a superset of
    # the old module), or it would not hear the master's frames at all: the comparison is of
    # the simulators' cycles on one transport
    shutil.copyfile(ROOT / "kneectl" / "bus" / "spec.py", tree / "kneectl" / "bus" / "spec.py")
    return tree


def responder(name: str, spec: BusSpec, args: argparse.Namespace) -> subprocess.Popen[bytes]:
    rt = [] if args.no_rt else ["--rt-priority", str(SIM_RT_PRIORITY)]
    cwd, env = ROOT, dict(os.environ)
    if name == "echo":
        command = [sys.executable, __file__, "--echo-server", "--bus", str(spec)]
    elif name == "python path":
        cwd = python_path_tree(args.python_path_commit)
        env["PYTHONPATH"] = str(cwd)  # its firmware_sim and kneectl, not this tree's
        command = [sys.executable, "-m", "firmware_sim", "--bus", str(spec), *rt]
    else:
        wire = ["--no-wire-time"] if name == "compiled" else []
        command = [sys.executable, "-m", "firmware_sim", "--bus", str(spec), *rt, *wire]
    return subprocess.Popen(command, cwd=cwd, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)


def percentiles(latency_ns: np.ndarray) -> dict[str, Any]:
    """µs; a missing answer counts as infinitely late."""
    values = np.where(latency_ns < 0, np.inf, latency_ns * 1e-3)
    run = longest = 0
    for missing in latency_ns < 0:
        run = run + 1 if missing else 0
        longest = max(longest, run)
    out: dict[str, Any] = {"samples": int(values.size), "missing": int(np.sum(latency_ns < 0)),
                           "longest_missing_run": longest}
    for label, q in (("median", 50), ("p90", 90), ("p99", 99), ("p99.9", 99.9)):
        value = float(np.percentile(values, q))
        out[f"{label}_us"] = round(value, 1) if math.isfinite(value) else None
    finite = values[np.isfinite(values)]
    out["max_us"] = round(float(finite.max()), 1) if finite.size else None
    return out


@cyclic
def _timed_syncs(a: SimArrays, out: np.ndarray) -> None:  # pragma: no cover - jitted
    for i in range(out.size):
        t0 = cycle._clock(a)
        cycle._on_sync(a, ROUTE_SYNC | (ROUTE_SYNC << 1), t0)
        out[i] = cycle._clock(a) - t0
        for k in range(a.queue.shape[0]):
            a.queue[k].used = 0


def in_process_sync_us(iterations: int = 20000) -> dict[str, float]:
    """The compiled SYNC path's work without I/O: ``cycle._on_sync`` on an offline simulator
    (physics to the SYNC's time, live objects, both nodes' TPDOs packed and queued, RPDOs
    applied, the drive's tick), each call timed; the queue emptied between calls."""
    sim = Simulator(load_config(), "A")
    sim.boot()
    for node in sim.nodes:  # OPERATIONAL: the TPDOs are packed
        sim.link.command(cycle.COMMAND_NMT, node.index, 0, STATE_OPERATIONAL)
    out = np.zeros(iterations, np.int64)
    _timed_syncs(sim.arrays, out[:100])
    _timed_syncs(sim.arrays, out)
    sim.link.close()
    return {"median_us": round(float(np.median(out)) * 1e-3, 3),
            "p99_us": round(float(np.percentile(out, 99)) * 1e-3, 3)}


def machine(spec: BusSpec) -> dict[str, Any]:
    model = ""
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            model = line.split(":", 1)[1].strip()
            break
    return {"cpu": model or platform.processor(), "cpus": os.cpu_count(),
            "kernel": platform.release(), "python": platform.python_version(), "bus": str(spec)}


def measure(name: str, sock: native.BusSocket, spec: BusSpec, args: argparse.Namespace,
            torque_permille: int) -> dict[str, Any]:
    rx = np.zeros(RX_BYTES, np.uint8)
    while native.recv_bytes(sock.fd, rx) >= 0:  # what the last responder sent
        pass
    proc = responder(name, spec, args)
    try:
        if not wait_for_bootup(sock.fd, sock.wire, sock.pollfd, SENSOR_BOOTUP, 120_000_000_000):
            raise SystemExit(f"{name}: no boot-up in 120 s")
        time.sleep(0.3)  # both nodes' boot-up
        nmt = np.zeros(8, np.uint8)
        nmt[0] = 0x01  # NMT start, all nodes
        out = np.zeros(RX_BYTES, np.uint8)
        _send(sock.fd, sock.wire, sock.addr, sock.addr_len, out, nmt, 0x000, 2)
        time.sleep(0.05)
        period_ns = round(args.period_s * 1e9)
        latency = np.zeros(args.cycles + args.warmup, np.int64)
        master(sock.fd, sock.wire, sock.addr, sock.addr_len, sock.pollfd, latency.size,
               period_ns, round(args.window_s * 1e9), torque_permille, latency)
        result = {"name": name, **percentiles(latency[args.warmup:])}
        if name != "echo":
            upload = np.array([0x40, 0x00, 0x10, 0, 0, 0, 0, 0], np.uint8)  # 0x1000:00
            sdo = np.zeros(args.sdo_requests, np.int64)
            request(sock.fd, sock.wire, sock.addr, sock.addr_len, sock.pollfd, sdo.size,
                    5_000_000, SDO_REQUEST, upload, SDO_RESPONSE, sdo)
            result["sdo"] = percentiles(sdo)
        return result
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def pooled(runs: list[dict[str, Any]], name: str) -> dict[str, Any]:
    mine = [r for r in runs if r["name"] == name]
    return {"name": name, "rounds": len(mine),
            "p99_us": [r["p99_us"] for r in mine], "median_us": [r["median_us"] for r in mine],
            "missing": sum(r["missing"] for r in mine)}


def verdict(runs: list[dict[str, Any]], wire_us: float) -> dict[str, Any]:
    """The issue's goals, round by round (each round's responders saw the same load)."""
    rounds = []
    for k in range(max(r["round"] for r in runs) + 1):
        by = {r["name"]: r for r in runs if r["round"] == k}
        floor, old = by["echo"]["p99_us"], by["python path"]["p99_us"]
        # the best any responder on this transport can do against the Python-path goal
        floor_vs_old = round(floor / old, 2) if None not in (floor, old) else None
        row: dict[str, Any] = {"round": k + 1, "echo_vs_python_path": floor_vs_old}
        for name, minus in (("compiled", 0.0), ("compiled + wire", wire_us)):
            p99 = by[name]["p99_us"]
            if None in (floor, old, p99):
                row[name] = None
                continue
            own = p99 - minus
            row[name] = {"p99_us": p99, "p99_minus_wire_us": round(own, 1),
                         "vs_echo": round(own / floor, 2), "vs_python_path": round(own / old, 2),
                         "goal_met": own <= 1.2 * floor and own <= old / 3.0}
        rounds.append(row)
    return {"wire_time_us": wire_us, "rounds": rounds}


def markdown(paths: list[Path]) -> str:
    out = []
    for path in paths:
        r = json.loads(path.read_text())
        out.append(f"`{r['command']}`, load average {r['loadavg_start'][0]:.2f} / "
                   f"{r['loadavg_end'][0]:.2f} (start / end, 1 min); SYNC path in-process "
                   f"{r['in_process']['median_us']} / {r['in_process']['p99_us']} µs "
                   "(median / p99)\n")
        out.append("| round | responder | median µs | p99 µs | p99.9 µs | max µs | missing "
                   "(longest run) | SDO upload median / p99 µs |")
        out.append("|---|---|---|---|---|---|---|---|")
        for x in r["runs"]:
            sdo = x.get("sdo")
            sdo_text = f"{sdo['median_us']} / {sdo['p99_us']}" if sdo else ""
            out.append(f"| {x['round'] + 1} | {x['name']} | {x['median_us']} | {x['p99_us']} | "
                       f"{x['p99.9_us']} | {x['max_us']} | {x['missing']} "
                       f"({x['longest_missing_run']}) | {sdo_text} |")
        out.append("")
        out.append(f"wire time of the 3 TPDOs: {r['verdict']['wire_time_us']} µs\n")
        out.append("| round | compiled p99 / echo | / Python path | compiled + wire, p99 minus "
                   "the wire time / echo | / Python path | goals met | the floor: echo / "
                   "Python path |")
        out.append("|---|---|---|---|---|---|---|")
        for v in r["verdict"]["rounds"]:
            a, b = v["compiled"], v["compiled + wire"]
            met = bool(a and b and a["goal_met"] and b["goal_met"])
            out.append(f"| {v['round']} | {a and a['vs_echo']} | {a and a['vs_python_path']} | "
                       f"{b and b['vs_echo']} | {b and b['vs_python_path']} | "
                       f"{'yes' if met else 'no'} | {v.get('echo_vs_python_path')} |")
        out.append("")
    return "\n".join(out)


def main() -> int:
    p = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    p.add_argument("--cycles", type=int, default=5000)
    p.add_argument("--warmup", type=int, default=500)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--period-s", type=float, default=0.001)
    p.add_argument("--window-s", type=float, default=0.0009,
                   help="an answer later than this after its SYNC is missing")
    p.add_argument("--torque-nm", type=float, default=10.0, help="amplitude of the torque sine")
    p.add_argument("--sdo-requests", type=int, default=300)
    p.add_argument("--python-path-commit", default=PYTHON_PATH_COMMIT)
    p.add_argument("--no-rt", action="store_true",
                   help="the master and the simulators under normal scheduling")
    p.add_argument("--json", type=Path, help="write the figures here")
    p.add_argument("--table", type=Path, nargs="+", metavar="JSON",
                   help="print the docs/benchmarks.md tables of these --json files and exit")
    p.add_argument("--bus", help=argparse.SUPPRESS)
    p.add_argument("--echo-server", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.table:
        print(markdown(args.table))
        return 0
    pid = os.getpid() & 0xFFFF
    spec = parse_bus(args.bus or f"udp_multicast:239.205.{pid >> 8}.{pid & 0xFF}")
    sock = native.open_bus_socket(spec)
    if args.echo_server:
        if not args.no_rt:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(SIM_RT_PRIORITY))
        echo(sock.fd, sock.wire, sock.addr, sock.addr_len, sock.pollfd, 3600.0)
        return 0
    cfg = load_config()
    python_path_tree(args.python_path_commit)
    loadavg_start = os.getloadavg()
    in_process = in_process_sync_us()
    if not args.no_rt:
        native.set_timer_slack_ns(1)
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(MASTER_RT_PRIORITY))
        except PermissionError:
            print("warning: no SCHED_FIFO for the master", file=sys.stderr)
    torque = round(args.torque_nm / cfg.drive.joint_torque_per_permille_nm)
    names = ("echo", "python path", "compiled", "compiled + wire")
    runs = []
    for k in range(args.rounds):
        for name in names:
            result = measure(name, sock, spec, args, torque)
            result["round"] = k
            runs.append(result)
            print(json.dumps(result), file=sys.stderr)
    # the three TPDOs' bits: the SYNC's were on the wire before the simulator got it
    # (firmware_sim/wire.py), and its transport is in the echo's figure as well
    wire_us = cycle_wire_ns(cfg.bus.bitrate, TPDO_BYTES) * 1e-3
    result = {
        "command": " ".join(["python", "tools/bench_sim_latency.py", *sys.argv[1:]]),
        "machine": machine(spec),
        "loadavg_start": loadavg_start,
        "loadavg_end": os.getloadavg(),
        "period_s": args.period_s,
        "cycles": args.cycles,
        "warmup": args.warmup,
        "python_path_commit": args.python_path_commit,
        "in_process": in_process,
        "runs": runs,
        "pooled": [pooled(runs, name) for name in names],
        "verdict": verdict(runs, wire_us),
    }
    print(json.dumps(result, indent=2, ensure_ascii=False))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2, ensure_ascii=False) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
