"""``kneectl doctor``: every check short of torque, one pass/fail line each, with what to do.

The machine (real-time limits, locked memory, the cycle's build, clock source), the config
(loaded and held against the envelope, as the daemon does), the CAN interface (on socketcan:
up, bit rate, error state and counters, send queue; on udp_multicast, the development bus,
these do not apply and say so), then the nodes with the daemon's own start-up reads and
writes (kneectl/bus/bringup.py, the mappings from kneectl/bus/layout.py): boot-up after an
NMT reset, identity, the PDO mappings and settings written and read back, the drive's
consumer of the master's heartbeat, and each node's heartbeat on the bus. No SYNC is sent
and the nodes stay pre-operational, so no PDO flows and the drive never leaves SWITCH ON
DISABLED. It refuses to touch the bus while a daemon answers on the control socket.

Exit status: 0 when every line passes, 1 otherwise; 2 for a config that cannot be loaded.
Also ``kneectl calibrate zero`` (the sensor's mounting offset; docs/commissioning.md).
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import math
import os
import shutil
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from kneectl.config import Config, ConfigError

__all__ = ["Check", "can_link_checks", "register", "run_checks"]

EXIT_FAIL = 1
EXIT_CONFIG = 2
HEARTBEAT_LISTEN_PERIODS = 10  # listen this many of the longer producer period
HEARTBEAT_TOLERANCE = 0.5  # a measured period within ±50 % of the configured one
TX_QUEUE_MIN, TX_QUEUE_MAX = 3, 10  # systemd/80-can0.link: 10 (why: there)
GOOD_CLOCKSOURCES = ("tsc", "arch_sys_counter", "kvm-clock")
CALIBRATION_SAMPLES = 200


@dataclass(frozen=True)
class Check:
    name: str
    ok: bool
    detail: str
    advice: str = ""

    def line(self) -> str:
        text = f"{'PASS' if self.ok else 'FAIL'}  {self.name}: {self.detail}"
        if not self.ok and self.advice:
            text += f"\n      → {self.advice}"
        return text


# --- the machine ------------------------------------------------------------------------


def machine_checks(cfg: Config) -> list[Check]:
    from kneectl.bus import native
    from kneectl.daemon.engine import realtime_setup

    out = []
    got: list[Any] = []
    thread = threading.Thread(target=lambda: got.append(realtime_setup(cfg.daemon)))
    thread.start()
    thread.join()
    rt = got[0]
    prio = cfg.daemon.realtime_priority
    if prio == 0:
        out.append(Check("real-time scheduling", True, "not asked (daemon.realtime_priority 0)"))
    else:
        out.append(
            Check(
                "real-time scheduling",
                rt.scheduler.startswith("SCHED_FIFO"),
                f"a thread of this process got {rt.scheduler} (asked: SCHED_FIFO {prio}; "
                f"RLIMIT_RTPRIO {_limit(_rlimit('RLIMIT_RTPRIO'))}, uid {os.geteuid()})",
                "run as the service does (systemd/kneectl.service: LimitRTPRIO=90), or raise "
                "rtprio for this user in /etc/security/limits.d/",
            )
        )
    errno_ = native.lock_memory()
    out.append(
        Check(
            "locked memory",
            errno_ == 0,
            f"mlockall {'succeeded' if errno_ == 0 else f'failed (errno {errno_})'}; "
            f"RLIMIT_MEMLOCK {_limit(_rlimit('RLIMIT_MEMLOCK'))}",
            "the unit sets LimitMEMLOCK=infinity; by hand: `ulimit -l unlimited` as root, or "
            "memlock in /etc/security/limits.d/",
        )
    )
    out.append(cycle_build_check())
    source = _read("/sys/devices/system/clocksource/clocksource0/current_clocksource")
    available = _read("/sys/devices/system/clocksource/clocksource0/available_clocksource")
    out.append(
        Check(
            "clock source",
            source in GOOD_CLOCKSOURCES,
            f"{source or 'unknown'} (available: {available or '?'})",
            f"a slow clock source makes every clock read of the cycle cost µs: boot with "
            "clocksource=tsc if it is listed, else check the board's timer "
            f"({', '.join(GOOD_CLOCKSOURCES)} are fine)",
        )
    )
    return out


def cycle_build_check() -> Check:
    """Which cycle `kneectl run` (--cycle auto) would run here. Either is the same cycle: not
    a failure, but numba's starts ~0.35 s slower and maps llvmlite (docs/deployment.md)."""
    from kneectl.daemon import aot

    directory = aot.build_dir()
    ext, _layout, why_not = aot.usable_build(directory)
    cache = os.environ.get("NUMBA_CACHE_DIR", "not set: the service sets /var/cache/kneectl/numba")
    if ext is not None:
        return Check("cycle", True, f"the ahead-of-time build {ext}")
    return Check(
        "cycle",
        True,
        f"numba's ({why_not}; NUMBA_CACHE_DIR {cache}); `python -m kneectl.daemon.aot build` "
        "as the service's user (tools/install does) makes the ahead-of-time build",
    )


def _rlimit(name: str) -> int:
    import resource

    return int(resource.getrlimit(getattr(resource, name))[0])


def _limit(v: int) -> str:
    import resource

    return "unlimited" if v == resource.RLIM_INFINITY else str(v)


def _read(path: str) -> str:
    try:
        return Path(path).read_text().strip()
    except OSError:
        return ""


# --- the interface ----------------------------------------------------------------------


def can_link_checks(link: dict[str, Any] | None, channel: str, bitrate: int) -> list[Check]:
    """The lines of a SocketCAN interface from `ip -details -statistics -json link show`."""
    network = "systemd/80-can0.network (docs/commissioning.md)"
    if link is None:
        return [
            Check(
                "interface",
                False,
                f"{channel} does not exist",
                f"load the CAN driver, check the adapter; name it {channel} ({network})",
            )
        ]
    out = []
    flags = link.get("flags", [])
    up = "UP" in flags
    out.append(
        Check(
            "interface",
            up and "LOWER_UP" in flags,
            f"{channel} flags {','.join(flags)}, operstate {link.get('operstate')}",
            f"`ip link set {channel} up` (systemd-networkd does it with {network})",
        )
    )
    info = link.get("linkinfo", {})
    kind = info.get("info_kind", "?")
    data = info.get("info_data", {})
    if kind == "vcan":
        out.append(Check("bit rate", True, "vcan: a virtual bus has none"))
        out.append(Check("error state", True, "vcan: none"))
    else:
        rate = data.get("bittiming", {}).get("bitrate")
        out.append(
            Check(
                "bit rate",
                rate == bitrate,
                f"{rate} bit/s (config bus.bitrate {bitrate})",
                f"BitRate= in {network}, and the drive's (EPOS4 object 0x2001, "
                "docs/commissioning.md) must be the same",
            )
        )
        state = data.get("state", "?")
        berr = data.get("berr_counter", {})
        out.append(
            Check(
                "error state",
                state in ("ERROR-ACTIVE", "ERROR-WARNING"),
                f"{state}, tx errors {berr.get('tx', '?')}, rx errors {berr.get('rx', '?')}",
                "ERROR-PASSIVE or BUS-OFF: check the termination (120 Ω at each end, 60 Ω "
                "between CAN_H and CAN_L with the power off), the wiring, and that every node "
                "has the same bit rate",
            )
        )
        stats = link.get("stats64", {}) or link.get("stats", {})
        tx_err = stats.get("tx", {}).get("errors", 0)
        rx_err = stats.get("rx", {}).get("errors", 0)
        restarts = data.get("restart_ms")
        out.append(
            Check(
                "error counters",
                tx_err == 0 and rx_err == 0,
                f"tx errors {tx_err}, rx errors {rx_err}, restart-ms {restarts}",
                "errors since the interface came up: see the error state's advice; "
                "`ip -s -d link show` for the kinds",
            )
        )
    qlen = link.get("txqlen")
    out.append(
        Check(
            "send queue",
            isinstance(qlen, int) and TX_QUEUE_MIN <= qlen <= TX_QUEUE_MAX,
            f"txqueuelen {qlen} (wanted {TX_QUEUE_MIN}-{TX_QUEUE_MAX})",
            "systemd/80-can0.link sets TransmitQueueLength=10: a long queue sends stale torque "
            "commands after a bus-off; a short one drops the cycle's frames",
        )
    )
    return out


def interface_checks(cfg: Config) -> list[Check]:
    bus = cfg.bus
    if bus.interface != "socketcan":
        return [
            Check(
                "interface",
                True,
                f"{bus.interface}:{bus.channel}: no kernel interface; bit rate, error "
                "state, error counters and send queue apply on socketcan only",
            )
        ]
    ip = shutil.which("ip")
    if ip is None:
        return [Check("interface", False, "no `ip` command", "install iproute2")]
    proc = subprocess.run(
        [ip, "-details", "-statistics", "-json", "link", "show", bus.channel],
        capture_output=True,
        text=True,
        timeout=10,
        check=False,
    )
    link = None
    if proc.returncode == 0:
        with contextlib.suppress(ValueError, IndexError):
            link = json.loads(proc.stdout)[0]
    return can_link_checks(link, bus.channel, bus.bitrate)


# --- the nodes ---------------------------------------------------------------------------


def node_checks(cfg: Config) -> list[Check]:
    import canopen

    from kneectl.bus import layout
    from kneectl.bus.bringup import Bringup, BringupError
    from kneectl.bus.nmt import NmtCommand, NmtState
    from kneectl.bus.spec import BusSpec, open_bus

    out: list[Check] = []
    spec = BusSpec.from_config(cfg.bus)
    try:
        bus = open_bus(spec)
    except Exception as exc:  # python-can raises many kinds
        return [
            Check(
                "bus",
                False,
                f"cannot open {spec}: {exc}",
                "check the interface lines above and bus.interface/bus.channel",
            )
        ]
    network = canopen.Network(bus)
    network.connect()
    beats: dict[int, list[tuple[float, int]]] = {
        cfg.bus.drive_node_id: [],
        cfg.bus.sensor_node_id: [],
    }

    def on_heartbeat(can_id: int, data: bytearray, _ts: float) -> None:
        node_id = can_id - layout.HEARTBEAT_BASE
        if node_id in beats and len(data) == 1:
            beats[node_id].append((time.monotonic(), data[0]))

    for node_id in beats:
        network.subscribe(layout.HEARTBEAT_BASE + node_id, on_heartbeat)
    up = Bringup(network, cfg, lambda _m, _kv: None)
    names = {cfg.bus.drive_node_id: "drive", cfg.bus.sensor_node_id: "angle sensor"}
    silent_advice = (
        "power, node id (bus.{key}: the EPOS4's DIP switches or object 0x2000), "
        "bit rate and termination; the interface lines above"
    )
    try:
        for node in (up.drive, up.sensor):
            node.nmt.send_command(NmtCommand.RESET_NODE)
        deadline = time.monotonic() + cfg.daemon.boot_timeout_s
        booted = {}
        for node_id, name in names.items():
            while time.monotonic() < deadline and not any(
                s == NmtState.BOOTUP for _, s in beats[node_id]
            ):
                time.sleep(0.01)
            booted[node_id] = any(s == NmtState.BOOTUP for _, s in beats[node_id])
            key = "drive_node_id" if name == "drive" else "sensor_node_id"
            out.append(
                Check(
                    f"{name} boot-up",
                    booted[node_id],
                    f"node {node_id} {'sent' if booted[node_id] else 'sent no'} "
                    f"boot-up within {cfg.daemon.boot_timeout_s:g} s of NMT reset",
                    silent_advice.format(key=key),
                )
            )
        try:
            up.verify_identity()
            d, s = up.report.drive_identity, up.report.sensor_identity
            out.append(
                Check(
                    "identity",
                    True,
                    f"drive 0x1000 0x{d['device_type']:08X} vendor 0x{d['vendor_id']:08X} "
                    f"product 0x{d['product_code']:08X}; sensor 0x1000 "
                    f"0x{s['device_type']:08X} vendor 0x{s['vendor_id']:08X}",
                )
            )
        except BringupError as exc:
            out.append(
                Check(
                    "identity",
                    False,
                    str(exc),
                    "bus.drive_node_id / bus.sensor_node_id name the wrong nodes, or "
                    "the device is not the one this software is for (BRIEF §3)",
                )
            )
            return out
        try:
            up.configure()
            n = len(layout.node_pdos("drive")) + len(layout.node_pdos("sensor"))
            out.append(
                Check(
                    "PDO mappings",
                    True,
                    f"{n} PDOs of kneectl/bus/layout.py written and read back; mode "
                    "CST, torque limit, interpolation period, quick stop, rated "
                    "torque and sensor resolution as configured",
                )
            )
        except BringupError as exc:
            out.append(
                Check(
                    "PDO mappings",
                    False,
                    str(exc),
                    "the drive or sensor refuses the layout: check its firmware "
                    "version and that the config's drive/sensor sections match it",
                )
            )
            return out
        consumer = up.read(up.drive, 0x1016, 1, "<I")
        want = (cfg.bus.master_node_id << 16) | cfg.daemon.drive_heartbeat_consumer_ms
        out.append(
            Check(
                "heartbeat consumer",
                consumer == want,
                f"drive 0x1016:1 = 0x{consumer:08X}: node {consumer >> 16 & 0x7F}, "
                f"{consumer & 0xFFFF} ms (wanted 0x{want:08X})",
                "the drive does not take the consumer time: without it, it would not "
                "stop by itself when the master dies",
            )
        )
        periods = {
            cfg.bus.drive_node_id: cfg.daemon.drive_heartbeat_ms,
            cfg.bus.sensor_node_id: cfg.daemon.sensor_heartbeat_ms,
        }
        for v in beats.values():
            v.clear()
        time.sleep(HEARTBEAT_LISTEN_PERIODS * max(periods.values()) / 1000 + 0.05)
        for node_id, name in names.items():
            times = [t for t, s in beats[node_id] if s != NmtState.BOOTUP]
            want_ms = periods[node_id]
            if len(times) >= 3:
                gaps = sorted(b - a for a, b in itertools.pairwise(times))
                got_ms = gaps[len(gaps) // 2] * 1000
                ok = abs(got_ms - want_ms) <= HEARTBEAT_TOLERANCE * want_ms
                detail = (
                    f"{len(times)} heartbeats, median period {got_ms:.1f} ms (set {want_ms} ms)"
                )
            else:
                ok, detail = (
                    False,
                    f"{len(times)} heartbeats in {HEARTBEAT_LISTEN_PERIODS} periods "
                    f"of {want_ms} ms",
                )
            out.append(
                Check(
                    f"{name} heartbeat",
                    ok,
                    detail,
                    "the node answers SDO but does not produce its heartbeat (0x1017): "
                    "the daemon would fault 'heartbeat lost' at once; check the "
                    "node's firmware and its 0x1017",
                )
            )
        up.stop_nodes()
    finally:
        for node_id in beats:
            network.unsubscribe(layout.HEARTBEAT_BASE + node_id, on_heartbeat)
        with contextlib.suppress(Exception):
            network.disconnect()
    return out


def daemon_running(socket_path: str) -> bool:
    from kneectl.daemon.client import Client, DaemonUnavailableError

    try:
        with Client(socket_path) as client:
            client.request({"cmd": "status"})
    except (DaemonUnavailableError, OSError):
        return False
    return True


def run_checks(cfg: Config, socket_path: str) -> list[Check]:
    checks = [Check("config", True, "loaded and within the envelope (kneectl/config.py)")]
    checks += machine_checks(cfg)
    checks += interface_checks(cfg)
    if daemon_running(socket_path):
        checks.append(
            Check(
                "nodes",
                False,
                f"a daemon answers on {socket_path}",
                "stop it first (`systemctl stop kneectl`): the doctor resets the nodes",
            )
        )
    else:
        checks += node_checks(cfg)
    return checks


def _configured(args: argparse.Namespace) -> Config | int:
    from kneectl.bus.spec import BusSpecError, parse_bus
    from kneectl.config import load_config

    try:
        cfg = load_config(args.config)
    except ConfigError as exc:
        print(f"FAIL  config: {exc}\n      → fix the named key (docs/daemon.md)")
        return EXIT_CONFIG
    if args.bus:
        try:
            spec = parse_bus(args.bus)
        except BusSpecError as exc:
            print(f"kneectl: {exc}", file=sys.stderr)
            return EXIT_CONFIG
        cfg = replace(cfg, bus=replace(cfg.bus, interface=spec.interface, channel=spec.channel))
    return cfg


def _cmd_doctor(args: argparse.Namespace) -> int:
    cfg = _configured(args)
    if isinstance(cfg, int):
        return cfg
    socket_path = args.socket or cfg.daemon.socket_path
    checks = run_checks(cfg, socket_path)
    for c in checks:
        print(c.line(), flush=True)
    failed = [c for c in checks if not c.ok]
    print(f"{len(checks) - len(failed)} of {len(checks)} checks pass")
    return EXIT_FAIL if failed else 0


# --- calibrate zero ------------------------------------------------------------------------


def measure_zero_offset_deg(cfg: Config, samples: int = CALIBRATION_SAMPLES) -> tuple[float, float]:
    """With the leg held straight (knee at 0°): the sensor's reading by SDO (0x6004, no PDO,
    no SYNC), the mean of ``samples``; the mounting offset that makes it read 0°, and the
    readings' standard deviation (°)."""
    import canopen

    from kneectl.bus.bringup import Bringup
    from kneectl.bus.spec import BusSpec, open_bus

    network = canopen.Network(open_bus(BusSpec.from_config(cfg.bus)))
    network.connect()
    try:
        up = Bringup(network, cfg, lambda _m, _kv: None)
        resolution = up.read(up.sensor, 0x6001, 0, "<I")
        counts = [up.read(up.sensor, 0x6004, 0, "<I") for _ in range(samples)]
    finally:
        network.disconnect()
    # the raw angle of each reading, unwrapped around the first (a zero near the wrap)
    raw = [c * 360.0 / resolution for c in counts]
    first = raw[0]
    unwrapped = [first + ((r - first + 180.0) % 360.0 - 180.0) for r in raw]
    mean = sum(unwrapped) / len(unwrapped)
    sd = math.sqrt(sum((r - mean) ** 2 for r in unwrapped) / len(unwrapped))
    offset = (mean + 180.0) % 360.0 - 180.0  # the angle the sensor reads at 0°, in ±180°
    return offset, sd


def write_offset(path: Path, offset_deg: float) -> Path:
    """Set ``sensor.mounting_offset_deg`` in the YAML at ``path``, its comments and order
    kept (the one line is rewritten; added under ``sensor:`` where it is missing); the
    original beside it as ``<name>.bak``. The result is loaded as a config before it is
    written. Returns the backup's path."""
    import re

    text = path.read_text()
    value = f"{offset_deg:.4f}"
    pattern = re.compile(
        r"^(sensor:[^\n]*\n(?:(?:[ \t][^\n]*|)\n)*?[ \t]+mounting_offset_deg:[ \t]*)"
        r"([^#\n]*?)([ \t]*(#[^\n]*)?)$",
        re.MULTILINE,
    )
    m = pattern.search(text)
    if m:
        new = text[: m.start(2)] + value + text[m.end(2) :]
    else:
        sec = re.search(r"^sensor:[^\n]*\n", text, re.MULTILINE)
        line = f"  mounting_offset_deg: {value}  # kneectl calibrate zero\n"
        new = (
            (text[: sec.end()] + line + text[sec.end() :])
            if sec
            else (text.rstrip("\n") + f"\n\nsensor:\n{line}")
        )
    from kneectl.config import load_config

    # checked as a config first, beside the original (a profile's `extends` is relative)
    tmp = path.with_name(f".{path.name}.calibrate")
    tmp.write_text(new)
    try:
        cfg = load_config(tmp)
    finally:
        tmp.unlink()
    if abs(cfg.sensor.mounting_offset_deg - round(offset_deg, 4)) > 1e-9:
        raise ConfigError("sensor.mounting_offset_deg", f"did not take the value {value} in {path}")
    backup = path.with_name(path.name + ".bak")
    shutil.copy2(path, backup)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(new)
    os.replace(tmp, path)
    return backup


def _cmd_calibrate(args: argparse.Namespace) -> int:
    cfg = _configured(args)
    if isinstance(cfg, int):
        return cfg
    socket_path = args.socket or cfg.daemon.socket_path
    if daemon_running(socket_path):
        print(
            f"kneectl calibrate: a daemon answers on {socket_path}: stop it first", file=sys.stderr
        )
        return EXIT_FAIL
    offset, sd = measure_zero_offset_deg(cfg, args.samples)
    print(
        f"sensor reads {offset:+.4f}° with the leg straight (SD {sd:.4f}° of {args.samples} "
        "readings)"
    )
    if args.dry_run:
        return 0
    backup = write_offset(args.write, offset)
    print(f"sensor.mounting_offset_deg: {offset:.4f} written to {args.write} (backup: {backup})")
    return 0


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("doctor", help="check the machine, the bus and the nodes (no torque)")
    p.add_argument("--config", type=Path)
    p.add_argument("--bus", help="INTERFACE:CHANNEL (default: config)")
    p.add_argument("--socket", help="the daemon's control socket (default: config)")
    p.set_defaults(func=_cmd_doctor)

    p = sub.add_parser("calibrate", help="commissioning measurements (docs/commissioning.md)")
    csub = p.add_subparsers(dest="what", required=True)
    z = csub.add_parser("zero", help="the leg held straight: the sensor's mounting offset")
    z.add_argument("--config", type=Path)
    z.add_argument("--bus", help="INTERFACE:CHANNEL (default: config)")
    z.add_argument("--socket", help="the daemon's control socket (default: config)")
    z.add_argument(
        "--write",
        type=Path,
        required=True,
        metavar="CONFIG",
        help="the config file to write sensor.mounting_offset_deg into",
    )
    z.add_argument("--samples", type=int, default=CALIBRATION_SAMPLES)
    z.add_argument("--dry-run", action="store_true", help="measure, write nothing")
    z.set_defaults(func=_cmd_calibrate)
