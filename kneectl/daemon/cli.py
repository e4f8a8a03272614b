"""``kneectl run`` and the commands that talk to it over the control socket."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

from kneectl.daemon.client import Client, DaemonUnavailableError, request

__all__ = ["daemon_argv", "register"]

DEFAULT_SOCKET = "/run/kneectl/control.sock"
EXIT_NO_DAEMON = 1
EXIT_REFUSED = 1


def daemon_argv(
    config: str | os.PathLike[str],
    bus: object,
    socket_path: str | os.PathLike[str],
    telemetry_dir: str | os.PathLike[str],
    state_dir: str | os.PathLike[str] | None = None,
) -> list[str]:
    """The command line of ``kneectl run`` as the tools, the demo and the tests start it: this
    interpreter, a config file, the bus (``INTERFACE:CHANNEL`` or a BusSpec), JSON log lines;
    ``state_dir`` where the run's fault latch goes (default: the config's daemon.state_dir)."""
    return [
        sys.executable,
        "-m",
        "kneectl",
        "run",
        "--config",
        str(config),
        "--bus",
        str(bus),
        "--socket",
        str(socket_path),
        "--telemetry-dir",
        str(telemetry_dir),
        "--log-format",
        "json",
        *(["--state-dir", str(state_dir)] if state_dir is not None else []),
    ]


def default_socket() -> str:
    return os.environ.get("KNEECTL_SOCKET", DEFAULT_SOCKET)


def _no_daemon(path: str) -> int:
    print(
        f"kneectl: no daemon at {path}: start it with `kneectl run` (or `systemctl start kneectl`)",
        file=sys.stderr,
    )
    return EXIT_NO_DAEMON


def _add_socket(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--socket",
        default=None,
        help=f"control socket (default: $KNEECTL_SOCKET or {DEFAULT_SOCKET})",
    )


def _socket(args: argparse.Namespace) -> str:
    return str(args.socket or default_socket())


def _call(args: argparse.Namespace, body: dict[str, Any]) -> tuple[int, dict[str, Any] | None]:
    path = _socket(args)
    try:
        client = Client(path)
    except DaemonUnavailableError:
        return _no_daemon(path), None
    with client:  # a daemon that goes away before it answers: kneectl.cli.main says so
        reply = client.request(body)
    if not reply.get("ok"):
        print(
            f"kneectl {body['cmd']}: {reply.get('message')} [{reply.get('error')}]", file=sys.stderr
        )
        return EXIT_REFUSED, reply
    return 0, reply


# --- run ------------------------------------------------------------------------------------


def _cmd_run(args: argparse.Namespace) -> int:
    import gc

    # start-up makes a few hundred thousand objects that live as long as the process (numba's
    # registries, above all): collecting them on the way costs ~0.2 s of the start-up
    # (docs/deployment.md). Daemon.start freezes them and turns it back on before the cycle
    # starts.
    gc.disable()
    from kneectl.daemon import aot

    try:  # first: the ahead-of-time cycle keeps numba out of this process (kneectl/jit.py)
        cycle = aot.choose(args.cycle)
    except aot.CycleChoiceError as exc:
        print(f"kneectl run: {exc}", file=sys.stderr)
        return 2
    from kneectl.bus.spec import BusSpecError
    from kneectl.config import load_config
    from kneectl.daemon.service import Daemon, StartupError, configured
    from kneectl.logs import configure_logging, get_logger

    cfg = load_config(args.config)  # a bad file stops here, before the bus is touched
    try:
        cfg, spec, socket_path, telemetry_dir, state_dir = configured(
            cfg, args.bus, args.socket, args.telemetry_dir, args.state_dir
        )
    except BusSpecError as exc:
        print(f"kneectl run: {exc}", file=sys.stderr)
        return 2
    configure_logging(None if args.log_format == "auto" else args.log_format == "json")
    if args.bus_log is not None:
        from kneectl.daemon.buslog import BusLogError, check_path

        try:
            check_path(args.bus_log)
        except BusLogError as exc:
            print(f"kneectl run: {exc}", file=sys.stderr)
            return 2
    daemon = Daemon(cfg, spec, socket_path, telemetry_dir, state_dir, args.bus_log, cycle)
    try:
        daemon.start()
    except StartupError as exc:
        get_logger(component="daemon").error("start-up failed", error=str(exc))
        daemon.shutdown()
        print(f"kneectl run: start-up failed: {exc}", file=sys.stderr)
        return 1
    return daemon.serve()


# --- status ----------------------------------------------------------------------------------


def _status_text(s: dict[str, Any]) -> str:
    fault = s.get("fault")
    lines = [
        f"state      {s['state']}" + (f" ({s['motion']})" if s.get("motion") else ""),
        f"fault      {fault['text'] if fault else 'none'}",
        f"angle      {s['angle_deg']:8.2f}°   desired {s['desired_deg']:8.2f}°   "
        f"velocity {s['velocity_dps']:8.1f} °/s",
        f"torque     {s['torque_nm']:8.2f} N·m (actual {s['torque_actual_nm']:.2f})",
        f"drive      {s['drive_state']} ({s['statusword']}), NMT {s['drive_nmt']}; "
        f"sensor NMT {s['sensor_nmt']}",
        f"loop       {s['loop_cycles']} cycles, {s['loop_overruns']} overruns, "
        f"{s['loop_missed_cycles']} missed, telemetry drops {s['telemetry_drops']}",
    ]
    if s.get("tracking_max_abs_error_deg") is not None:
        lines.append(
            f"gait       {s['gait_cycles_done']}/{s['gait_cycles_total']} cycles, "
            f"max |e| last cycle {s['tracking_max_abs_error_deg']:.3f}°"
        )
    return "\n".join(lines)


def _connect(args: argparse.Namespace) -> Client | int:
    """A client of the daemon's socket, or the exit status of there being none."""
    path = _socket(args)
    try:
        return Client(path)
    except DaemonUnavailableError:
        return _no_daemon(path)


def _cmd_status(args: argparse.Namespace) -> int:
    client = _connect(args)
    if isinstance(client, int):
        return client
    with client:
        if not args.watch:
            reply = client.request({"cmd": "status"})  # gone meanwhile: kneectl.cli.main
            if args.json:
                print(json.dumps(reply["status"]))
            else:
                print(_status_text(reply["status"]))
            return 0
        try:
            while True:
                reply = client.request({"cmd": "status"})
                text = json.dumps(reply["status"]) if args.json else _status_text(reply["status"])
                sys.stdout.write("\x1b[H\x1b[2J" + text + "\n(Ctrl-C to leave)\n")
                sys.stdout.flush()
                time.sleep(0.2)
        except KeyboardInterrupt:
            return 0
        except DaemonUnavailableError:
            print("\nkneectl: the daemon went away", file=sys.stderr)
            return EXIT_NO_DAEMON


# --- motion commands -----------------------------------------------------------------------------


def _simple(name: str) -> Any:
    def run(args: argparse.Namespace) -> int:
        code, reply = _call(args, {"cmd": name})
        if reply is not None and code == 0:
            print(f"{name}: ok, now {reply['status']['state']}")
        return code

    return run


KEEPALIVE_S = 0.05  # the lease (protocol.LEASE_S, 200 ms) survives three lost in a row
EXIT_INTERRUPTED = 130


def _gait_line(s: dict[str, Any]) -> str:
    error = s.get("tracking_max_abs_error_deg")
    last = "" if error is None else f", max |e| last cycle {error:.3f}°"
    return (
        f"gait: {s['gait_cycles_done']}/{s['gait_cycles_total']} cycles "
        f"({s['motion'] or s['state']}){last}, angle {s['angle_deg']:.1f}°"
    )


def _jog_line(target_deg: float) -> Any:
    def line(s: dict[str, Any]) -> str:
        return (
            f"jog to {target_deg:.2f}°: angle {s['angle_deg']:7.2f}°, "
            f"desired {s['desired_deg']:7.2f}° ({s['state']})"
        )

    return line


def _follow(client: Client, line_of: Any, what: str) -> dict[str, Any] | int:
    """Stay attached to a motion: a keepalive every KEEPALIVE_S (which renews the lease and
    brings the status), a progress line (rewritten in place on a terminal; on a pipe, a line
    each time the gait's cycle count, the motion or the state changes), until the motion is
    over. Ctrl-C: `stop` (the run-out), exit status 130. Returns the last status."""
    tty = sys.stdout.isatty()
    shown: tuple[object, ...] | None = None
    try:
        while True:
            s: dict[str, Any] = client.request({"cmd": "keepalive"})["status"]
            text = line_of(s)
            if tty:
                sys.stdout.write("\r" + text + "   ")
                sys.stdout.flush()
            elif (key := (s["state"], s["motion"], s["gait_cycles_done"])) != shown:
                shown = key
                print(text, flush=True)
            if s["state"] not in ("RUNNING", "STOPPING"):
                if tty:
                    sys.stdout.write("\n")
                return s
            time.sleep(KEEPALIVE_S)
    except KeyboardInterrupt:
        client.close()  # the daemon stops a motion whose connection closed, in any case
        try:
            reply = request(client.path, {"cmd": "stop"})
            word = "stopping" if reply.get("ok") else f"stop: {reply.get('message')}"
        except (DaemonUnavailableError, OSError) as exc:
            word = f"stop not confirmed ({exc})"
        print(f"\n{what} interrupted: {word}", file=sys.stderr)
        return EXIT_INTERRUPTED


def _start_motion(args: argparse.Namespace, body: dict[str, Any]) -> Client | int:
    """Connect and ask for the motion: the connection, or the exit status of a refusal."""
    client = _connect(args)
    if isinstance(client, int):
        return client
    if args.detach:
        body["detach"] = True
    reply = client.request(body)
    if not reply.get("ok"):
        client.close()
        print(
            f"kneectl {body['cmd']}: {reply.get('message')} [{reply.get('error')}]",
            file=sys.stderr,
        )
        return EXIT_REFUSED
    return client


def _ended(s: dict[str, Any], what: str) -> int:
    if s["state"] == "FAULT":
        print(f"{what}: FAULT: {s['fault']['text'] if s['fault'] else '?'}", file=sys.stderr)
        return EXIT_REFUSED
    return 0


def _cmd_gait(args: argparse.Namespace) -> int:
    body = {"cmd": "gait", "speed_kph": args.speed_kph, "cycles": args.cycles}
    client = _start_motion(args, body)
    if isinstance(client, int):
        return client
    with client:
        if args.detach:
            print(f"gait: {args.cycles} cycles at {args.speed_kph:g} km/h started (detached)")
            return 0
        last = _follow(client, _gait_line, "gait")
    if isinstance(last, int):
        return last
    done = last["gait_cycles_done"] == args.cycles and last["state"] == "ENABLED"
    print(f"gait: {last['gait_cycles_done']}/{args.cycles} cycles, now {last['state']}")
    return _ended(last, "gait") or (0 if done else EXIT_REFUSED)


def _cmd_jog(args: argparse.Namespace) -> int:
    body: dict[str, Any] = {"cmd": "jog", "target_deg": args.to}
    if args.speed is not None:
        body["speed_dps"] = args.speed
    client = _start_motion(args, body)
    if isinstance(client, int):
        return client
    with client:
        if args.detach:
            print(f"jog to {args.to:.2f}° started (detached)")
            return 0
        last = _follow(client, _jog_line(args.to), "jog")
        if isinstance(last, int):
            return last
        time.sleep(0.2)  # let it settle on the hold
        s = client.request({"cmd": "status"})["status"]
    print(
        f"jog to {args.to:.2f}°: {s['state']} at {s['angle_deg']:.2f}° "
        f"(error {s['angle_deg'] - args.to:+.2f}°)"
    )
    return _ended(s, "jog") or (0 if s["state"] == "ENABLED" else EXIT_REFUSED)


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "run",
        help="the control daemon (systemd runs it so)",
        description="Start up the bus and the 1 kHz control cycle, then serve "
        "the control socket until SIGTERM or SIGINT.",
    )
    p.add_argument(
        "--config",
        type=Path,
        help="config file (default: $KNEECTL_CONFIG, "
        "/etc/kneectl/kneectl.yaml, then the source tree's etc/kneectl.yaml)",
    )
    p.add_argument("--bus", help="INTERFACE:CHANNEL, e.g. socketcan:can0 (default: config)")
    p.add_argument("--socket", help="control socket path (default: config daemon.socket_path)")
    p.add_argument(
        "--telemetry-dir",
        help="where the run's trials go (default: config daemon.telemetry_dir)",
    )
    p.add_argument(
        "--bus-log",
        type=Path,
        metavar="FILE",
        help="every frame on the bus into FILE: .log (candump) or .asc (Vector)",
    )
    p.add_argument(
        "--state-dir",
        help="where a latched fault is kept across restarts (default: config daemon.state_dir)",
    )
    p.add_argument(
        "--log-format",
        choices=("auto", "json", "text"),
        default="auto",
        help="auto: JSON lines unless stdout is a terminal",
    )
    p.add_argument(
        "--cycle",
        choices=("auto", "numba", "ahead-of-time"),
        default="auto",
        help="the cycle's code: its ahead-of-time build where there is one for this tree "
        "(python -m kneectl.daemon.aot build), else numba's (auto); or either alone",
    )
    p.set_defaults(func=_cmd_run)

    p = sub.add_parser("status", help="the daemon's state, fault and measurements")
    _add_socket(p)
    p.add_argument("--json", action="store_true", help="one JSON object")
    p.add_argument("--watch", action="store_true", help="a live one-screen view")
    p.set_defaults(func=_cmd_status)

    for name, text in (
        ("enable", "operation enabled, holding the present angle"),
        ("disable", "torque off, back to READY"),
        ("stop", "bring a gait or jog smoothly to a hold"),
        ("reset", "clear a latched fault (back to READY)"),
    ):
        p = sub.add_parser(name, help=text)
        _add_socket(p)
        p.set_defaults(func=_simple(name))

    detach_help = (
        "start it and leave (scripted use; logged): without this the command stays attached, "
        "shows progress and holds the motion's lease, and the motion stops when it goes"
    )
    p = sub.add_parser("gait", help="walk the normal-gait trajectory (attached: Ctrl-C stops)")
    _add_socket(p)
    p.add_argument("--speed-kph", type=float, required=True)
    p.add_argument("--cycles", type=int, required=True)
    p.add_argument("--detach", action="store_true", help=detach_help)
    p.set_defaults(func=_cmd_gait)

    p = sub.add_parser("jog", help="move to an angle (minimum jerk) and hold it")
    _add_socket(p)
    p.add_argument("--to", type=float, required=True, metavar="DEG")
    p.add_argument("--speed", type=float, metavar="DPS", help="peak speed, °/s")
    p.add_argument("--detach", action="store_true", help=detach_help)
    p.set_defaults(func=_cmd_jog)
