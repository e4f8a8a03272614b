#!/usr/bin/env python3
"""Soak: continuous gait at 1 kHz against firmware_sim, for a given time.

    .venv/bin/python tools/soak.py --minutes 2 [--warmup-s 30] [--subject A] [--json out.json]
                                   [--keep-dir DIR]

firmware_sim and ``kneectl run`` as two processes on a fresh bus; the daemon enabled and
walking gait after gait (each ``gait`` command 20 cycles, the next sent when it ends) for
the whole time. Sampled every second: the daemon's RSS (/proc/PID/status), its status. At
the end, the same-length bare reference loop's overruns (tools/bench_loop.py's) are measured
in this process for comparison.

Pass (exit 0) when: RSS grew by less than 1 MB after the warm-up, no telemetry sample was
dropped, no fault, and the daemon exited 0 on SIGTERM. Prints a markdown summary, with the
tracking error: max |e| of each completed gait cycle (the daemon's own per-cycle figure,
read from its status) and |z1| over the whole run's RUNNING samples (from the telemetry).

The run's directory (telemetry CSV, both processes' logs, the config) is removed after a
pass and kept after a failure (its path printed), so that a fault can be read afterwards;
``--keep-dir`` runs in that directory and always keeps it.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tools"))

from bench_loop import run_bare  # noqa: E402

from firmware_sim.cpus import cpu_refusal, shared_cpu  # noqa: E402
from kneectl.bus.nmt import wait_for_bootups  # noqa: E402
from kneectl.bus.spec import BusSpec, open_bus  # noqa: E402
from kneectl.config import (  # noqa: E402
    BENCH_PROFILE,
    edited_yaml,
    load_config,
    most_lost_cycles,
)
from kneectl.daemon.cli import daemon_argv  # noqa: E402
from kneectl.daemon.client import connect_when_up  # noqa: E402
from kneectl.daemon.layout import GOT_DRIVE, GOT_SENSOR, State  # noqa: E402
from kneectl.trials import list_trials, read_trial  # noqa: E402

RSS_LIMIT_MB = 1.0
# The bench profile (the machine's stalls, etc/kneectl-bench.yaml): what a soak measures is
# memory, drops and faults of the software over time, not this VM's scheduling; overruns are
# counted and compared with the bare reference loop instead of ending the run.
SOAK_EDITS = {"limits.overruns_in_row": most_lost_cycles(0.001)}  # the envelope's most: 200 ms


def steal_s() -> float:
    """CPU time the hypervisor gave to others while this VM wanted it, all CPUs, seconds
    (/proc/stat's steal; 0.0 where the kernel does not count it)."""
    fields = Path("/proc/stat").read_text().split("\n", 1)[0].split()
    return int(fields[8]) / os.sysconf("SC_CLK_TCK") if len(fields) > 8 else 0.0


def steal_near(samples: list[dict[str, Any]], soak_t_s: float) -> float | None:
    """The steal counted between the samples before and after ``soak_t_s`` (~2 s)."""
    before = [s for s in samples if s["t_s"] <= soak_t_s]
    after = [s for s in samples if s["t_s"] > soak_t_s]
    if not before or not after:
        return None
    return round(float(after[0]["steal_s"] - before[-1]["steal_s"]), 3)


def rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError(f"no VmRSS for {pid}")


def fmt_mb(value: object) -> str:
    return f"{value:.2f} MB" if isinstance(value, float) else "n/a (the run ended in warm-up)"


def tracking_per_cycle(samples: list[dict[str, Any]]) -> list[float]:
    """max |e| of each gait cycle that completed, from the 1 s status samples: the daemon
    reports the last completed cycle's figure and the count done of the current gait (a
    cycle at 1 km/h lasts ~2.8 s, so every cycle is seen)."""
    seen: dict[tuple[int, int], float] = {}
    for s in samples:
        if s["tracking_deg"] is not None and s["gait_cycles_done"] > 0:
            seen[(s["gait"], s["gait_cycles_done"])] = s["tracking_deg"]
    return list(seen.values())


def excursions(
    t_s: np.ndarray,
    running: np.ndarray,
    abs_z1_deg: np.ndarray,
    missing: np.ndarray,
    sync_late_us: np.ndarray,
    threshold_deg: float = 1.0,
    window_s: float = 0.3,
) -> list[dict[str, float]]:
    """Each stretch of RUNNING samples with |z1| over ``threshold_deg`` (stretches less than
    ``window_s`` apart are one), with what the loop saw in the ``window_s`` before it began:
    the longest run of cycles with a PDO missing, the longest gap between telemetry rows
    (the loop itself not running: cycles missed) and the latest SYNC. Tells a stall of the
    machine from a controller that loses the trajectory."""
    over = np.flatnonzero(running & (abs_z1_deg > threshold_deg))
    if not len(over):
        return []
    breaks = np.flatnonzero(np.diff(t_s[over]) > window_s)
    starts = over[np.r_[0, breaks + 1]]
    ends = over[np.r_[breaks, len(over) - 1]]
    found = []
    for first, last in zip(starts, ends, strict=True):
        lo = int(np.searchsorted(t_s, t_s[first] - window_s))
        gap_run = longest = 0
        for m in missing[lo : first + 1]:
            gap_run = gap_run + 1 if m else 0
            longest = max(longest, gap_run)
        found.append(
            {
                "t_s": float(t_s[first]),
                "peak_deg": float(abs_z1_deg[first : last + 1].max()),
                "longest_pdo_gap_cycles": float(longest),
                "longest_loop_gap_ms": float(np.diff(t_s[lo : first + 1]).max(initial=0) * 1e3),
                "latest_sync_ms": float(sync_late_us[lo : first + 1].max() * 1e-3),
            }
        )
    return found


def _runs(flags: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The first row and the length of each run of consecutive True."""
    edges = np.flatnonzero(np.diff(np.concatenate(([0], flags.astype(np.int8), [0]))))
    return edges[0::2], edges[1::2] - edges[0::2]


def longest_run(flags: np.ndarray) -> int:
    """The longest run of consecutive True."""
    _, lengths = _runs(flags)
    return int(lengths.max()) if len(lengths) else 0


def longest_run_start(flags: np.ndarray) -> int:
    """The first row of the longest run of consecutive True (the earliest of equals); -1 if
    none."""
    starts, lengths = _runs(flags)
    return int(starts[np.argmax(lengths)]) if len(lengths) else -1


def missing_margins(missing: np.ndarray, window: int) -> dict[str, dict[str, Any]]:
    """Per node, the longest run of rows with a PDO missing (and its first row, -1: none) and
    the most rows with one in any ``window`` rows in a row: what the daemon's two rules for a
    missing PDO (N in a row, N of M) saw at their worst, to hold against the profile's
    limits. Over the trial rows (every cycle with the torque on, in order)."""
    out = {}
    for node, bits in (("drive", GOT_DRIVE), ("sensor", GOT_SENSOR)):  # ``missing``'s bits
        flags = (missing.astype(np.int64) & bits) != 0
        if len(flags) >= window:
            most = int(np.convolve(flags, np.ones(window, np.int64), "valid").max())
        else:
            most = int(np.count_nonzero(flags))
        out[node] = {
            "longest_run": longest_run(flags),
            "longest_run_row": longest_run_start(flags),
            "most_in_window": most,
        }
    return out


STALL_LINE = re.compile(
    r"stall: (?P<what>.*?) at t [\d.]+ s \(CLOCK_MONOTONIC (?P<mono>[\d.]+) s\)"
)
COUNTERS_PREFIX = "firmware-sim: counters: "


def simulator_report(log_text: str) -> tuple[list[dict[str, Any]], str | None]:
    """firmware_sim's stall lines (firmware_sim/stalls.py: what, how long, CLOCK_MONOTONIC)
    and its counters line at exit (None if it wrote none: it was killed)."""
    stalls = []
    for m in STALL_LINE.finditer(log_text):
        amount = re.search(r"([\d.]+) ms", m["what"])
        ms = float(amount[1]) if amount else None
        stalls.append({"what": m["what"], "ms": ms, "mono_s": float(m["mono"])})
    counters = None
    for line in log_text.splitlines():
        if line.startswith(COUNTERS_PREFIX):
            counters = line[len(COUNTERS_PREFIX) :]
    return stalls, counters


def udp_counters() -> dict[str, int]:
    """The host's UDP counters (/proc/net/snmp): datagrams dropped for a full receive or send
    buffer are counted there, whichever socket they were for."""
    try:
        rows = [line.split() for line in Path("/proc/net/snmp").read_text().splitlines()]
    except OSError:
        return {}
    udp = [row[1:] for row in rows if row and row[0] == "Udp:"]
    return dict(zip(udp[0], map(int, udp[1]), strict=True)) if len(udp) >= 2 else {}


def stalls_near(
    stalls: list[dict[str, Any]], soak_t_s: float, within_s: float
) -> list[dict[str, Any]]:
    return [s for s in stalls if abs(s["t_s"] - soak_t_s) <= within_s]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--minutes", type=float, default=2.0)
    parser.add_argument("--warmup-s", type=float, default=30.0)
    parser.add_argument("--subject", default="A")
    parser.add_argument("--json", type=Path)
    parser.add_argument(
        "--keep-dir", type=Path, help="run in this directory and keep it (default: a temporary one)"
    )
    parser.add_argument(
        "--bare-s",
        type=float,
        help="bare reference loop length (default: the soak's length, at most 120 s)",
    )
    parser.add_argument(
        "--cpu",
        type=int,
        default=shared_cpu(),
        help="pin both cycles, the daemon's (daemon.cpu) and the simulator's, to this CPU, "
        "so that a stall of that CPU stops both, as a host's stall stops the master and "
        "never the drive alone (default: the last CPU of this process; -1: each where the "
        "kernel puts it, docs/reliability.md)",
    )
    args = parser.parse_args()
    refusal = cpu_refusal(args.cpu)
    if refusal is not None:
        parser.error(f"--cpu {args.cpu}: {refusal}")
    pid = os.getpid() & 0xFFFF
    spec = BusSpec("udp_multicast", f"239.205.{pid >> 8}.{pid & 0xFF}")
    seconds = args.minutes * 60.0
    samples: list[dict[str, Any]] = []
    if args.keep_dir:
        args.keep_dir.mkdir(parents=True, exist_ok=True)
        tmpdir = args.keep_dir
    else:
        tmpdir = Path(tempfile.mkdtemp(prefix="kneectl-soak-"))
    ok = False
    try:
        # both cycles compiled into numba's cache first: a cold cache (any change to the
        # packages' sources) takes longer than the daemon waits for the drive's boot-up
        warm = [sys.executable, str(ROOT / "tools" / "warm_numba_cache.py")]
        subprocess.run(warm, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
        udp_before = udp_counters()
        sim_log = (tmpdir / "firmware_sim.log").open("wb")
        watcher = open_bus(spec)  # for the simulator's boot-up: it listens from then on
        sim = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "firmware_sim",
                "--bus",
                str(spec),
                "--subject",
                args.subject,
                "--rt-priority",
                "50",
                "--cpu",
                str(args.cpu),
            ],
            stdout=sim_log,
            stderr=subprocess.STDOUT,
            cwd=ROOT,
        )
        silent = wait_for_bootups(watcher, (1, 2), 120.0, lambda: sim.poll() is None)
        watcher.shutdown()
        if silent:
            sim.kill()
            sim.wait()
            raise RuntimeError(f"firmware_sim did not boot: see {tmpdir / 'firmware_sim.log'}")
        daemon_log = (tmpdir / "daemon.log").open("wb")
        sock = str(tmpdir / "control.sock")
        config = tmpdir / "kneectl.yaml"  # this machine's stalls are not what a soak tests
        config.write_text(edited_yaml(BENCH_PROFILE, {**SOAK_EDITS, "daemon.cpu": args.cpu}))
        daemon = subprocess.Popen(
            daemon_argv(config, spec, sock, tmpdir, tmpdir / "state"),
            stdout=daemon_log,
            stderr=subprocess.STDOUT,
            cwd=ROOT,
        )
        try:
            client = connect_when_up(sock, daemon, 120.0, log_path=tmpdir / "daemon.log")
            assert client.request({"cmd": "enable"})["ok"]
            time.sleep(0.5)
            start = time.monotonic()
            gaits = 0
            while time.monotonic() - start < seconds:
                status = client.request({"cmd": "status"})["status"]
                now = time.monotonic()
                gait_of_status = gaits  # the gait this status belongs to (before a new one)
                if status["state"] == "ENABLED":
                    gait = {"cmd": "gait", "speed_kph": 1.0, "cycles": 20, "detach": True}
                    reply = client.request(gait)
                    gaits += int(reply["ok"])
                samples.append(
                    {
                        "t_s": now - start,
                        "mono_s": now,
                        "loop_time_s": status["loop_time_s"],
                        "rss_kb": rss_kb(daemon.pid),
                        "steal_s": steal_s(),
                        "state": status["state"],
                        "cycles": status["loop_cycles"],
                        "overruns": status["loop_overruns"],
                        "missed": status["loop_missed_cycles"],
                        "drops": status["telemetry_drops"],
                        "fault": status["fault"],
                        "gait": gait_of_status,
                        "gait_cycles_done": status["gait_cycles_done"],
                        "tracking_deg": status["tracking_max_abs_error_deg"],
                    }
                )
                if status["state"] == "FAULT":
                    break
                time.sleep(1.0)
            final = client.request({"cmd": "status"})["status"]
            client.close()
            daemon.send_signal(signal.SIGTERM)
            exit_code = daemon.wait(20)
        finally:
            if daemon.poll() is None:
                daemon.kill()
                daemon.wait()
            sim.send_signal(signal.SIGTERM)  # it writes its counters as it ends
            try:
                sim.wait(10)
            except subprocess.TimeoutExpired:
                sim.kill()
                sim.wait()
            sim_log.close()
            daemon_log.close()
        udp_after = udp_counters()
        sim_stalls, sim_counters = simulator_report(
            (tmpdir / "firmware_sim.log").read_text(errors="replace")
        )
        for stall in sim_stalls:
            stall["t_s"] = stall["mono_s"] - start  # the soak's time, as the samples'
        # the trials (every cycle with the torque on; kneectl/trials.py), not the idle heartbeat
        data = np.concatenate([read_trial(t.base) for t in list_trials(tmpdir)])
        wanted = ("t_s", "state", "z1_deg", "sync_late_us", "missing")
        t_s, state, z1_deg, sync_late_us, missing = (data[n] for n in wanted)
        rows = len(t_s)
        sync_s = t_s + sync_late_us * 1e-6
        running = state == State.RUNNING
        z1_running = np.abs(z1_deg[running])
        per_cycle = tracking_per_cycle(samples)
        over_1_deg = excursions(t_s, running, np.abs(z1_deg), missing, sync_late_us)
        limits = load_config(config).limits
        margins = missing_margins(missing, limits.window_cycles)
        # the daemon's loop time (telemetry t_s) on the soak's clock, from the status samples
        offset_s = float(np.median([s["mono_s"] - s["loop_time_s"] for s in samples])) - start
        for m in margins.values():
            at = float(t_s[m["longest_run_row"]]) + offset_s if m["longest_run_row"] >= 0 else None
            m["longest_run_t_s"] = at
            m["simulator_stalls_within_1_s"] = stalls_near(sim_stalls, at, 1.0) if at else []
            m["steal_s_around"] = steal_near(samples, at) if at else None
        udp = {k: udp_after[k] - udp_before[k] for k in udp_after if k in udp_before}
        steal = [b["steal_s"] - a["steal_s"] for a, b in itertools.pairwise(samples)]
        # the same measure as the bare loop's: SYNCs more than a period late
        daemon_late = int(np.sum(np.diff(sync_s) > 2 * 0.001))
        bare = run_bare(
            BusSpec("udp_multicast", f"239.206.{pid >> 8}.{pid & 0xFF}"),
            0.001,
            args.bare_s or min(seconds, 120.0),
        )
        after = [s for s in samples if s["t_s"] >= args.warmup_s]
        rss = np.array([s["rss_kb"] for s in after], dtype=float) / 1024.0
        growth = float(rss.max() - rss[0]) if len(rss) else float("nan")
        ok = (
            bool(len(rss))
            and growth < RSS_LIMIT_MB
            and final["telemetry_drops"] == 0
            and final["fault"] is None
            and exit_code == 0
        )
        result = {
            "minutes": args.minutes,
            "gait_commands": gaits,
            "loop_cycles": final["loop_cycles"],
            "rss_mb_after_warmup_first": float(rss[0]) if len(rss) else None,
            "rss_mb_after_warmup_max": float(rss.max()) if len(rss) else None,
            "rss_growth_mb": growth,
            "telemetry_drops": final["telemetry_drops"],
            "overruns": final["loop_overruns"],
            "missed_cycles": final["loop_missed_cycles"],
            "held_cycles": final["held_cycles"],
            "fault": final["fault"],
            "exit_code": exit_code,
            "daemon_late_syncs": daemon_late,
            "gait_cycles_completed": len(per_cycle),
            "tracking_per_cycle_max_deg": max(per_cycle) if per_cycle else None,
            "tracking_per_cycle_median_deg": float(np.median(per_cycle)) if per_cycle else None,
            "tracking_cycles_over_1_deg": sum(1 for e in per_cycle if e > 1.0),
            "running_abs_z1_p99_deg": (
                float(np.percentile(z1_running, 99)) if len(z1_running) else None
            ),
            "running_abs_z1_max_deg": float(z1_running.max()) if len(z1_running) else None,
            "excursions_over_1_deg": over_1_deg,
            "pdo_missing": margins,
            "pdo_missing_limits": {
                "in_a_row": limits.pdo_missing_cycles,
                "in_window_max": limits.pdo_missing_in_window_max,
                "window_cycles": limits.window_cycles,
            },
            "simulator_counters": sim_counters,
            "simulator_stalls": sim_stalls,
            "udp_counters_delta": udp,
            "steal_s_total": round(samples[-1]["steal_s"] - samples[0]["steal_s"], 3),
            "steal_s_most_between_samples": round(max(steal), 3) if steal else None,
            "bare_loop": bare,
            "cpu": args.cpu,
            "pass": ok,
            "run_dir": str(tmpdir),
        }
    finally:
        if ok and not args.keep_dir:
            shutil.rmtree(tmpdir, ignore_errors=True)
        else:
            print(f"the run's telemetry and logs are kept in {tmpdir}", file=sys.stderr)
    print(f"## Soak: {args.minutes:g} min of continuous gait at 1 kHz against firmware_sim\n")
    pinned = f" --cpu {args.cpu}" if args.cpu != -1 else " --cpu -1"
    print(f"Command: `.venv/bin/python tools/soak.py --minutes {args.minutes:g}{pinned}`\n")
    print(f"- both cycles on CPU {args.cpu}" if args.cpu != -1 else "- the cycles on any CPU")
    print(f"- {result['loop_cycles']} cycles, {gaits} gait commands of 20 cycles")
    print(
        f"- RSS after {args.warmup_s:g} s of warm-up: {fmt_mb(result['rss_mb_after_warmup_first'])}"
        f" → max {fmt_mb(result['rss_mb_after_warmup_max'])} (growth {growth:.3f} MB, "
        f"limit {RSS_LIMIT_MB} MB)"
    )
    print(
        f"- telemetry drops {result['telemetry_drops']}; overruns {result['overruns']}, "
        f"SYNCs over a period late {daemon_late} of {rows}, "
        f"missed cycles {result['missed_cycles']}, torque held for want of a reading "
        f"{result['held_cycles']} (bare reference loop over "
        f"{bare['cycles']} cycles: {bare['late_cycles']} SYNCs over a period late, SYNC error "
        f"p99 {bare['sync_error_us']['p99']:.1f} µs)"
    )
    if per_cycle:
        print(
            f"- tracking: {len(per_cycle)} gait cycles completed, max |e| per cycle median "
            f"{result['tracking_per_cycle_median_deg']:.3f}°, worst "
            f"{result['tracking_per_cycle_max_deg']:.3f}°, "
            f"{result['tracking_cycles_over_1_deg']} over 1°; |z1| over the RUNNING samples "
            f"p99 {result['running_abs_z1_p99_deg']:.3f}°, "
            f"max {result['running_abs_z1_max_deg']:.3f}°"
        )
    print(
        "- PDOs missing at their worst: "
        + "; ".join(
            f"{node} {m['longest_run']} in a row, {m['most_in_window']} in "
            f"{limits.window_cycles} cycles"
            for node, m in margins.items()
        )
        + f" (the profile faults at {limits.pdo_missing_cycles} in a row, more than "
        f"{limits.pdo_missing_in_window_max} in {limits.window_cycles})"
    )
    print(f"- simulator: {sim_counters or 'no counters (it did not end on SIGTERM)'}")
    longest = sorted((x for x in sim_stalls if x["ms"] is not None), key=lambda x: -x["ms"])
    print(
        f"- simulator stalls reported (firmware_sim/stalls.py): {len(sim_stalls)}"
        + (
            "; the longest: "
            + "; ".join(f"{x['what']} at {x['t_s']:.1f} s" for x in longest[:5])
            if longest
            else ""
        )
    )
    for node, m in margins.items():
        if m["longest_run"] >= 3 and m["longest_run_t_s"] is not None:
            near = m["simulator_stalls_within_1_s"]
            print(
                f"- {node}'s longest run of missing PDOs began at {m['longest_run_t_s']:.2f} s "
                f"(steal between the status samples around it: {m['steal_s_around']} s); "
                "simulator stalls within 1 s of it: "
                + ("; ".join(f"{x['what']} at {x['t_s']:.2f} s" for x in near) or "none")
            )
    print(
        f"- steal (/proc/stat, the hypervisor's): {result['steal_s_total']} s over the run, "
        f"at most {result['steal_s_most_between_samples']} s between two status samples (~1 s)"
    )
    dropped = {k: v for k, v in udp.items() if k.endswith("Errors") and v}
    print(
        "- the host's UDP errors over the run (/proc/net/snmp): "
        + (", ".join(f"{k} +{v}" for k, v in dropped.items()) or "none")
    )
    if over_1_deg:
        stalled = [
            e
            for e in over_1_deg
            if e["longest_pdo_gap_cycles"] >= 3
            or e["longest_loop_gap_ms"] >= 3.0
            or e["latest_sync_ms"] >= 3.0
        ]
        print(
            f"- |z1| over 1° in {len(over_1_deg)} stretches; {len(stalled)} of them within "
            "0.3 s after a stall (a PDO gap of ≥ 3 cycles, a loop gap or a SYNC late ≥ 3 ms):"
        )
        print(
            "\n  | t s | peak ° | longest PDO gap, cycles | longest loop gap ms "
            "| latest SYNC ms |\n  |---|---|---|---|---|"
        )
        for e in over_1_deg:
            print(
                f"  | {e['t_s']:.1f} | {e['peak_deg']:.2f} | {e['longest_pdo_gap_cycles']:.0f} "
                f"| {e['longest_loop_gap_ms']:.1f} | {e['latest_sync_ms']:.1f} |"
            )
        print()
    print(
        f"- fault: {result['fault']['text'] if result['fault'] else 'none'}; exit status "
        f"{exit_code}"
    )
    print(f"- {'PASS' if ok else 'FAIL'}")
    if args.json:
        args.json.write_text(json.dumps({**result, "samples": samples}, indent=1))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
