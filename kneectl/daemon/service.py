"""``kneectl run``: start-up, the control socket, systemd, and a safe stop.

Order (issue 4): the config is validated before the bus is touched; then the bus, NMT reset
and boot-ups, identity, PDO mappings, heartbeats, mode and limits by SDO (each read back);
the cycle is compiled, then started (SYNC and the master heartbeat); NMT start; the cycle
walks the drive to SWITCHED ON; READY. SIGTERM or SIGINT: the cycle takes the torque off,
the nodes go to pre-operational, the daemon exits 0.
"""

from __future__ import annotations

import contextlib
import gc
import math
import signal
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import can
import canopen

from kneectl import __version__
from kneectl.bus import native
from kneectl.bus.bringup import Bringup, BringupError
from kneectl.bus.emcy import describe_error_code
from kneectl.bus.layout import cycle_receive_cob_ids
from kneectl.bus.nmt import state_name as nmt_state_name
from kneectl.bus.spec import BusSpec, open_bus
from kneectl.config import Config
from kneectl.control.trajectory import gait_cycle_s
from kneectl.daemon.engine import ControlLoop
from kneectl.daemon.layout import (
    ALLOWED_IN,
    COMMAND_NAMES,
    MOTION_NAMES,
    RESULT_ACCEPTED,
    RESULT_REFUSED_STATE,
    SOCKET_COMMANDS,
    STATE_NAMES,
    Command,
    Event,
    State,
    status_reply,
)
from kneectl.daemon.notify import Notifier
from kneectl.daemon.protocol import ProtocolError, Request, parse_request, reply_error, reply_ok
from kneectl.daemon.safety import describe_fault
from kneectl.daemon.server import ControlServer, SocketInUseError
from kneectl.daemon.telemetry import TelemetryWriter, telemetry_path
from kneectl.logs import get_logger

__all__ = ["Daemon", "StartupError"]

EXIT_OK = 0
EXIT_FAILURE = 1



class _TolerantListener(can.Listener):
    """Keeps canopen's python-can Notifier alive through a datagram that is no CAN frame
    (python-can ends the Notifier's thread on an error no listener handles)."""

    def on_message_received(self, msg: can.Message) -> None:
        pass

    def on_error(self, exc: Exception) -> None:
        pass


class StartupError(RuntimeError):
    """The daemon could not start; nothing was enabled. The message says why."""


class Daemon:
    def __init__(self, cfg: Config, bus: BusSpec, socket_path: str, telemetry_dir: Path) -> None:
        self.cfg = cfg
        self.bus_spec = bus
        self.socket_path = socket_path
        self.telemetry_dir = telemetry_dir
        self.log = get_logger(component="daemon")
        self.notifier = Notifier()
        self.loop: ControlLoop | None = None
        self.server: ControlServer | None = None
        self.telemetry: TelemetryWriter | None = None
        self.started_monotonic = time.monotonic()
        self._stop_requested = threading.Event()
        self._last_state = -1
        self._last_watchdog = 0.0

    # --- start-up -------------------------------------------------------------------------------

    def start(self) -> None:
        cfg = self.cfg
        self.log.info(
            "starting",
            version=__version__,
            bus=str(self.bus_spec),
            socket=self.socket_path,
            period_s=cfg.loop.period_s,
        )
        self.server = self._open_control_socket()
        self.log.info(
            "control socket listening", path=self.socket_path, mode=cfg.daemon.socket_mode
        )
        errno_ = native.lock_memory()
        if errno_:
            self.log.warning(
                f"memory not locked (mlockall failed: errno {errno_}); pages of the cycle "
                "may be swapped out",
                errno=errno_,
            )
        try:
            can_bus = open_bus(self.bus_spec)
        except Exception as exc:  # python-can raises many kinds
            raise StartupError(f"cannot open the bus {self.bus_spec}: {exc}") from None
        network = canopen.Network(can_bus)
        network.listeners.append(_TolerantListener())  # type: ignore[arg-type]
        network.connect()
        try:
            bringup = Bringup(network, cfg, self._log_step)
            bringup.reset_and_wait_for_boot()
            bringup.verify_identity()
            bringup.configure()
            receive = cycle_receive_cob_ids(cfg.bus.drive_node_id, cfg.bus.sensor_node_id)
            sock = native.open_bus_socket(self.bus_spec, receive)
            self.loop = ControlLoop(cfg, sock)
            compile_s = self.loop.compile()
            self.log.info("control cycle compiled", seconds=round(compile_s, 3))
            # LLVM has linked the cycle and has nothing more to do: its ~70 MB of code need
            # not stay locked in this process; dropped before the cycle runs, so that the
            # work takes no CPU from it (docs/deployment.md, "Footprint")
            native.release_library("libllvmlite.so")
            # the start-up's objects (numba's registries above all; `kneectl run` turned the
            # collector off for the start-up) frozen unscanned and the collector back on:
            # a collection here took 61 ms and found 1345 unreachable objects of 171 000
            # (docs/deployment.md), which stay; nothing runs on the CPU of the cycle's first
            # cycles but the cycle
            gc.freeze()
            gc.enable()
            self.telemetry = TelemetryWriter(self.loop, telemetry_path(self.telemetry_dir))
            self.telemetry.start()
            self.loop.start()
            rt = self.loop.realtime
            self.log.info(
                "control cycle running",
                scheduler=rt.scheduler,
                cpu=rt.cpu,
                timer_slack_ns=rt.timer_slack_ns,
                telemetry=str(self.telemetry.path),
            )
            for warning in rt.warnings:
                self.log.warning(warning)
            bringup.start_nodes()
            self._wait_ready()
        except BringupError as exc:
            raise StartupError(str(exc)) from None
        finally:
            with contextlib.suppress(Exception):  # an error here must not hide the first
                network.disconnect()  # the cycle owns the bus from here on
        gc.collect()
        gc.freeze()  # start-up's objects never need scanning again
        self.notifier.ready()

    def _open_control_socket(self) -> ControlServer:
        dm = self.cfg.daemon
        try:
            return ControlServer(
                self.socket_path, int(dm.socket_mode, 8), dm.socket_group, self._handle_line
            )
        except (SocketInUseError, OSError, KeyError) as exc:
            raise StartupError(f"control socket {self.socket_path}: {exc}") from None

    def _log_step(self, msg: str, fields: dict[str, object]) -> None:
        self.log.info(msg, **fields)

    def _wait_ready(self) -> None:
        assert self.loop is not None
        deadline = (
            time.monotonic() + self.cfg.daemon.boot_timeout_s + 3 * self.cfg.daemon.state_timeout_s
        )
        while time.monotonic() < deadline:
            self._pump_events()
            if self.loop.state() in (State.READY, State.FAULT):
                break
            time.sleep(0.01)
        self._pump_events()
        state_name = STATE_NAMES[self.loop.state()]
        if state_name == "READY":
            self.log.info("ready", state=state_name)
        else:
            self.log.error(
                "not ready after start-up", state=state_name, fault=self.status()["fault"]
            )

    # --- serving -------------------------------------------------------------------------------

    def serve(self) -> int:
        """Serve the control socket until SIGTERM/SIGINT; returns the exit status."""
        assert self.loop is not None and self.server is not None
        for signum in (signal.SIGTERM, signal.SIGINT):
            signal.signal(signum, lambda *_: self._stop_requested.set())
        while not self._stop_requested.is_set():
            self.server.poll(0.02)
            self._pump_events()
            self._tend_systemd()
            if not self.loop.running:
                self.log.error("control cycle ended unexpectedly", error=repr(self.loop.exit_error))
                self.shutdown()
                return EXIT_FAILURE
        self.shutdown()
        return EXIT_OK

    def _tend_systemd(self) -> None:
        assert self.loop is not None
        st = self.loop.snapshot()
        state = int(st["cycle"]["state"])
        if state != self._last_state:
            self._last_state = state
            self.notifier.status(self._status_line(st))
        now = time.monotonic()
        if now - self._last_watchdog >= self.notifier.watchdog_interval_s:
            fresh_s = (native.monotonic_ns() - int(st["timing"]["last_cycle_ok_ns"])) * 1e-9
            if fresh_s < self.cfg.daemon.watchdog_stale_s:  # only while deadlines are met
                self.notifier.watchdog()
                self._last_watchdog = now

    def _status_line(self, st: Any) -> str:
        state = STATE_NAMES[int(st["cycle"]["state"])]
        if state == "FAULT":
            return f"FAULT: {_fault(st['cycle'])['text']}"
        return f"{state}, {math.degrees(st['measurement']['angle_rad']):.1f}°"

    # --- events from the cycle into the log ----------------------------------------------------

    def _pump_events(self) -> None:
        assert self.loop is not None
        for row in self.loop.drain_events():
            kind = int(row["kind"])
            t_s = round(float(row["t_s"]), 6)
            a, b, c, d = int(row["a"]), float(row["b"]), int(row["c"]), float(row["d"])
            if kind == Event.STATE:
                self.log.info(
                    "state", loop_time_s=t_s, old=STATE_NAMES[a], new=STATE_NAMES[int(b)]
                )
            elif kind == Event.FAULT:
                fault = describe_fault(a, b, c, d)
                self.log.error("fault", loop_time_s=t_s, **fault)
            elif kind == Event.COMMAND:
                self.log.info(
                    "command taken",
                    loop_time_s=t_s,
                    command=COMMAND_NAMES.get(a, str(a)),
                    accepted=int(b) == RESULT_ACCEPTED,
                    state=STATE_NAMES[c],
                )
            elif kind == Event.EMCY:
                raw = c.to_bytes(4, "little") + int(d).to_bytes(4, "little")
                node = "drive" if a == self.cfg.bus.drive_node_id else "sensor"
                self.log.warning(
                    "emergency message",
                    loop_time_s=t_s,
                    node=node,
                    node_id=a,
                    code=f"0x{int(b):04X}",
                    meaning=describe_error_code(int(b)),
                    raw=raw.hex(" "),
                )
            elif kind == Event.NMT:
                node = "drive" if a == self.cfg.bus.drive_node_id else "sensor"
                self.log.info(
                    "nmt state",
                    loop_time_s=t_s,
                    node=node,
                    state=nmt_state_name(int(b)) or f"0x{int(b):02X}",
                )
            elif kind == Event.GAIT_CYCLE:
                self.log.info(
                    "gait cycle done",
                    loop_time_s=t_s,
                    cycle=a,
                    max_abs_error_deg=round(math.degrees(b), 4),
                )
            elif kind == Event.MOTION_DONE:
                self.log.info(
                    "motion done",
                    loop_time_s=t_s,
                    motion=MOTION_NAMES.get(a),
                    final_abs_error_deg=round(math.degrees(b), 4),
                )

    # --- requests ------------------------------------------------------------------------------

    def _handle_line(self, line: bytes) -> bytes:
        try:
            request = parse_request(line, self.cfg)
        except ProtocolError as exc:
            return reply_error(exc.kind, exc.message)
        try:
            return self._execute(request)
        except Exception as exc:  # never let a request take the daemon down
            self.log.exception("request failed", cmd=request.cmd)
            return reply_error("internal", f"{type(exc).__name__}: {exc}", request.id)

    def _execute(self, request: Request) -> bytes:
        assert self.loop is not None
        if request.cmd == "status":
            return reply_ok({"status": self.status()}, request.id)
        command = SOCKET_COMMANDS[request.cmd]
        allowed = [s.name for s in ALLOWED_IN[command]]
        state = self.status()["state"]
        if state not in allowed:
            return reply_error(
                "state",
                f"{request.cmd} is not allowed in {state} (allowed in: {', '.join(allowed)})",
                request.id,
            )
        args = request.args
        a0 = a1 = 0.0
        if request.cmd == "gait":
            a0 = gait_cycle_s(self.cfg.trajectory.gait, float(args["speed_kph"]))
            a1 = float(args["cycles"])
        elif request.cmd == "jog":
            a0 = math.radians(float(args["target_deg"]))
            a1 = math.radians(float(args["speed_dps"]))
        result = self.loop.command(command, a0, a1)
        if not result.accepted:
            now = self.status()["state"]
            kind = "state" if result.result == RESULT_REFUSED_STATE else "busy"
            return reply_error(kind, f"{request.cmd}: {result.reason} ({now})", request.id)
        self.log.info("request", cmd=request.cmd, **{k: v for k, v in args.items()})
        return reply_ok({"cmd": request.cmd, "status": self.status()}, request.id)

    def status(self) -> dict[str, Any]:
        assert self.loop is not None
        st = self.loop.snapshot()
        fields = status_reply(st)  # the status record's fields that have a reply key
        cycle = st["cycle"]
        fault = None
        if cycle["state"] == State.FAULT or cycle["fault_code"]:
            fault = _fault(cycle)
        return {
            "state": fields.pop("state"),
            "motion": fields.pop("motion"),
            "fault": fault,
            **fields,
            "telemetry_drops": self.loop.telemetry_drops(),
            "telemetry_file": str(self.telemetry.path) if self.telemetry else None,
            "uptime_s": round(time.monotonic() - self.started_monotonic, 3),
            "bus": str(self.bus_spec),
            "version": __version__,
        }

    # --- stopping ------------------------------------------------------------------------------

    def shutdown(self) -> None:
        """Torque off, nodes to pre-operational, telemetry flushed, socket removed."""
        self.notifier.stopping()
        if self.loop is not None and self.loop.running:
            self.loop.command(Command.SHUTDOWN, timeout_s=0.5)
            # a motion's run-out (stop_duration_s), then the quick stop (state_timeout_s)
            dm = self.cfg.daemon
            if not self.loop.join(1.0 + dm.stop_duration_s + 2 * dm.state_timeout_s):
                self.loop.stop_now()
                self.loop.join(1.0)
        if self.loop is not None:
            self._pump_events()
            try:
                network = canopen.Network(open_bus(self.bus_spec))
                network.connect()
                try:
                    Bringup(network, self.cfg, self._log_step).stop_nodes()
                finally:
                    network.disconnect()
            except Exception as exc:
                self.log.warning("could not put the nodes in pre-operational", error=str(exc))
            self.loop.sock.close()
        if self.telemetry is not None:
            self.telemetry.close()
            self.log.info(
                "telemetry written", path=str(self.telemetry.path), rows=self.telemetry.rows_written
            )
        if self.server is not None:
            self.server.close()
        self.log.info("stopped")


def _fault(cycle: Any) -> dict[str, object]:
    """The latched fault of a status snapshot's cycle record, described."""
    return describe_fault(
        int(cycle["fault_code"]),
        float(cycle["fault_value"]),
        int(cycle["fault_error_code"]),
        float(cycle["fault_limit"]),
    )


def configured(
    cfg: Config, bus: str | None, socket_path: str | None, telemetry_dir: str | None
) -> tuple[Config, BusSpec, str, Path]:
    """The config with the command line's overrides applied (all checked before the bus)."""
    from kneectl.bus.spec import parse_bus

    spec = parse_bus(bus) if bus else BusSpec.from_config(cfg.bus)
    if bus:
        cfg = replace(cfg, bus=replace(cfg.bus, interface=spec.interface, channel=spec.channel))
    return (
        cfg,
        spec,
        socket_path or cfg.daemon.socket_path,
        Path(telemetry_dir or cfg.daemon.telemetry_dir),
    )
