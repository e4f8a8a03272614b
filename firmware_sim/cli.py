"""The ``firmware-sim`` command line.

Everything that can be wrong with the arguments or the config is found before the bus is
opened: one line on stderr, exit status 2. A bus that cannot be opened: one line, exit 1.
SIGTERM or SIGINT: the loop ends, the bus is closed, exit 0.

The cycle runs under SCHED_FIFO (priority 50) by default, as a drive's firmware is never
delayed by the host's load; where that is not permitted it runs under normal scheduling,
with a warning. ``--rt-priority 0`` asks for normal scheduling.
"""

from __future__ import annotations

import argparse
import gc
import signal
import sys
from collections.abc import Sequence
from pathlib import Path
from types import FrameType
from typing import NoReturn

from firmware_sim import __version__
from firmware_sim.bus import BusSpecError, parse_bus_spec
from firmware_sim.cpus import ANY_CPU, cpu_refusal
from firmware_sim.faults import FAULTS, Injection, InjectionError, parse_injection
from firmware_sim.monitor import Monitor
from firmware_sim.objects import SdoAbort
from firmware_sim.stalls import format_counters
from kneectl.config import ConfigError, load_config

__all__ = ["EXIT_OK", "EXIT_RUNTIME", "EXIT_USAGE", "main"]

EXIT_OK = 0
EXIT_RUNTIME = 1
EXIT_USAGE = 2
PROG = "firmware-sim"
DEFAULT_RT_PRIORITY = 50  # below the daemon's cycle (daemon.realtime_priority 80) on one host
CYCLE_INTERFACES = ("socketcan", "udp_multicast")  # what kneectl.bus.native opens


class _OneLineParser(argparse.ArgumentParser):
    """argparse, but a usage error is one line on stderr (and exit 2)."""

    def error(self, message: str) -> NoReturn:
        sys.stderr.write(f"{PROG}: error: {message} (see --help)\n")
        raise SystemExit(EXIT_USAGE)


def _cpu(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    refusal = cpu_refusal(value)
    if refusal is not None:
        raise argparse.ArgumentTypeError(refusal)
    return value


def _fault_help() -> str:
    return "\n".join(f"  {f.name:24s} 0x5F00:{f.subindex:02d}  {f.meaning}" for f in FAULTS)


def _rt_priority(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if not 0 <= value <= 99:
        raise argparse.ArgumentTypeError(f"expected 0 to 99, got {value}")
    return value


def build_parser() -> argparse.ArgumentParser:
    p = _OneLineParser(
        prog=PROG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="A simulated EPOS4 drive (node 1, CiA 402 CST), CiA 406 angle sensor "
        "(node 2) and the leg they move, on a CAN bus. Runs until SIGTERM/SIGINT.",
        epilog="faults for --inject NAME[=VALUE][@SECONDS] (VALUE defaults to 1; also "
        "writable by SDO to object 0x5F00 of the node):\n" + _fault_help(),
    )
    p.add_argument("--config", type=Path, help="config file (default: $KNEECTL_CONFIG, "
                   "/etc/kneectl/kneectl.yaml, then the source tree's etc/kneectl.yaml)")
    p.add_argument("--bus", help="INTERFACE:CHANNEL as python-can spells them, e.g. "
                   "udp_multicast:239.74.163.9 or socketcan:vcan0 (default: the config's bus)")
    p.add_argument("--subject", choices=("none", "A", "B", "C"),
                   help="wearer of paper Table 1 (default: config plant.subject)")
    p.add_argument("--inject", action="append", default=[], metavar="NAME[=VALUE][@SECONDS]",
                   help="inject a fault at start-up or SECONDS after it (repeatable)")
    p.add_argument("--seed", type=int, default=1, help="seed of the sensor noise (default 1)")
    p.add_argument("--rt-priority", type=_rt_priority, default=DEFAULT_RT_PRIORITY, metavar="N",
                   help="the cycle under SCHED_FIFO at priority N (1-99), as a drive's "
                   "firmware is never delayed by the host's load; where not permitted, normal "
                   "scheduling with a warning; 0: normal scheduling "
                   f"(default {DEFAULT_RT_PRIORITY})")
    p.add_argument("--cpu", type=_cpu, default=ANY_CPU, metavar="N",
                   help="pin the cycle's thread to CPU N (default: any). On a VM, the CPU of "
                   "the daemon's cycle (daemon.cpu) makes a stall of that CPU stop both, as a "
                   "host stall does with a real drive (docs/firmware_sim.md)")
    p.add_argument("--no-wire-time", action="store_true",
                   help="frames leave at once instead of after their bit time at bus.bitrate "
                   "(the CAN wire model, on by default: docs/firmware_sim.md)")
    p.add_argument("--monitor", action="store_true",
                   help="a live status line on stderr (NMT and 402 state, angle, torque, SYNC, "
                   "bus load)")
    p.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        cfg = load_config(args.config)
    except ConfigError as exc:
        return _usage(str(exc))
    try:
        spec = parse_bus_spec(args.bus or f"{cfg.bus.interface}:{cfg.bus.channel}")
    except BusSpecError as exc:
        return _usage(f"--bus: {exc}")
    if spec.interface not in CYCLE_INTERFACES:
        return _usage(f"--bus: the simulator runs on {' or '.join(CYCLE_INTERFACES)}, not "
                      f"{spec.interface!r}")
    subject = args.subject or cfg.plant.subject
    if subject != "none" and subject not in cfg.plant.subjects:
        return _usage(f"--subject: {subject!r} is not in plant.subjects of the config")
    injections: list[Injection] = []
    try:
        injections = [parse_injection(text) for text in args.inject]
    except InjectionError as exc:
        return _usage(f"--inject: {exc}")

    from firmware_sim.runtime import Simulator  # numba and the EDS: after the cheap checks
    from kneectl.bus.native import lock_memory, open_bus_socket

    monitor = Monitor(sys.stderr, cfg.simulator.monitor_period_s) if args.monitor else None

    def on_stall(line: str) -> None:
        if monitor is not None:
            monitor.close()  # the status line ends before the report (it is redrawn after)
        sys.stderr.write(f"{PROG}: {line}\n")
        sys.stderr.flush()

    sim = Simulator(cfg, subject, seed=args.seed, monitor=monitor,
                    wire_time=not args.no_wire_time, on_stall=on_stall)
    try:
        sim.schedule(injections)
    except SdoAbort as exc:
        return _usage(f"--inject: {exc}")
    sim.compile()  # before the bus: a cold numba cache takes a while

    stop: list[int] = []

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.append(signum)

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        sock = open_bus_socket(spec)
    except (OSError, ValueError) as exc:
        sys.stderr.write(f"{PROG}: cannot open bus {spec}: {exc}\n")
        return EXIT_RUNTIME
    sim.attach(sock)
    if args.rt_priority and lock_memory() != 0:
        sys.stderr.write(f"{PROG}: warning: memory not locked (mlockall): page faults may "
                         "delay the cycle\n")
    gc.collect()
    gc.freeze()  # start-up objects out of the collector's way
    try:
        sim.boot()
        sim.start(args.rt_priority, args.cpu)
        for warning in sim.realtime.warnings:
            sys.stderr.write(f"{PROG}: warning: {warning}\n")
        sim.serve(lambda: bool(stop))
    finally:
        sim.stop()
        sock.close()
        sim.link.close()
        if monitor is not None:
            monitor.close()
        report_ns = int(sim.arrays.cycle[0]["stall_report_ns"])
        sys.stderr.write(f"{PROG}: {format_counters(sim.counters(), report_ns)}\n")
    return EXIT_OK


def _usage(message: str) -> int:
    sys.stderr.write(f"{PROG}: error: {message}\n")
    return EXIT_USAGE
