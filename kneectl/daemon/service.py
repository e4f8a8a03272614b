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
import os
import signal
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import can
import canopen

from kneectl import __version__
from kneectl.bus import cia402, native
from kneectl.bus.bringup import Bringup, BringupError
from kneectl.bus.emcy import describe_error_code
from kneectl.bus.layout import cycle_receive_cob_ids
from kneectl.bus.nmt import state_name as nmt_state_name
from kneectl.bus.spec import BusSpec, open_bus
from kneectl.config import Config, DaemonConfig
from kneectl.control.feasibility import admit_gait
from kneectl.control.trajectory import gait_cycle_s
from kneectl.daemon import aot
from kneectl.daemon.buslog import BusLog
from kneectl.daemon.engine import ControlLoop
from kneectl.daemon.layout import (
    ALLOWED_IN,
    COMMAND_NAMES,
    MOTION_NAMES,
    RESULT_ACCEPTED,
    RESULT_REFUSED_STATE,
    RESULT_REFUSED_TARGET,
    SOCKET_COMMANDS,
    STATE_NAMES,
    Command,
    Event,
    State,
    status_reply,
)
from kneectl.daemon.notify import Notifier
from kneectl.daemon.persist import StateDir, StateDirError, utc_text
from kneectl.daemon.protocol import (
    LEASE_S,
    ProtocolError,
    Request,
    parse_request,
    reply_error,
    reply_ok,
)
from kneectl.daemon.safety import Fault, describe_fault
from kneectl.daemon.server import ControlServer, Peer, SocketInUseError
from kneectl.daemon.telemetry import TelemetryWriter
from kneectl.logs import get_logger

__all__ = ["Daemon", "StartupError"]

EXIT_OK = 0
EXIT_FAILURE = 1
# stopped without the drive seen torque-free (a shutdown that gave up on a drive still
# enabled or braking): the torque marker stays, the next start is in FAULT unclean_shutdown
EXIT_TORQUE_NOT_OFF = 3
MARKER_TOUCH_S = 1.0  # while torque is on, the torque marker's mtime is renewed this often
ALSO_MAX = 16  # the later faults fault.json keeps in "also" (the latest)


class _TolerantListener(can.Listener):
    """Keeps canopen's python-can Notifier alive through a datagram that is no CAN frame
    (python-can ends the Notifier's thread on an error no listener handles)."""

    def on_message_received(self, msg: can.Message) -> None:
        pass

    def on_error(self, exc: Exception) -> None:
        pass


class StartupError(RuntimeError):
    """The daemon could not start; nothing was enabled. The message says why."""


# who may do what on the control socket (docs/daemon.md, "Who may command"): any permitted
# peer may stop and disable, always; while a motion's lease is held, every other command of
# another peer is refused
ALWAYS_ALLOWED = ("status", "keepalive", "stop", "disable")


@dataclass
class Lease:
    """The motion under way belongs to ``peer`` while it renews this (protocol.LEASE_S)."""

    peer: Peer
    motion: str
    renewed_s: float


class Daemon:
    def __init__(
        self,
        cfg: Config,
        bus: BusSpec,
        socket_path: str,
        telemetry_dir: Path,
        state_dir: Path | None = None,
        bus_log: Path | None = None,
        cycle: aot.CycleChoice | None = None,
    ) -> None:
        self.cfg = cfg
        # numba's, or the ahead-of-time build `kneectl run` chose before any import
        self.cycle = cycle or aot.CycleChoice(aot.NUMBA, "the default in this process")
        self.bus_spec = bus
        self.socket_path = socket_path
        self.telemetry_dir = telemetry_dir
        self.state_dir_path = state_dir or Path(cfg.daemon.state_dir)
        self.state: StateDir | None = None
        self._restored: dict[str, Any] | None = None  # the fault found at start-up
        self._restoring = 0  # that fault's code until the cycle's echo of it (not written again)
        self._fault_file: dict[str, Any] | None = None  # what fault.json holds
        # the cycle's enable count whose torque is not yet seen off (0: none; Event.TORQUE_OFF)
        self._torque_enable = 0
        self._last_touch = 0.0
        self._lease: Lease | None = None
        self.log = get_logger(component="daemon")
        self.notifier = Notifier()
        self.loop: ControlLoop | None = None
        self.server: ControlServer | None = None
        self.telemetry: TelemetryWriter | None = None
        self.bus_log_path = bus_log
        self.bus_log: BusLog | None = None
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
            cycle=self.cycle.kind,
            cycle_why=self.cycle.reason,
        )
        self.server = self._open_control_socket()
        self.log.info(
            "control socket listening", path=self.socket_path, mode=cfg.daemon.socket_mode
        )
        pending = self._open_state_dir()
        if self.bus_log_path is not None:  # from the start: bring-up's SDO traffic too
            try:
                self.bus_log = BusLog(self.bus_spec, self.bus_log_path)
            except Exception as exc:  # python-can raises many kinds
                raise StartupError(f"bus log {self.bus_log_path}: {exc}") from None
            self.log.info("bus log", path=str(self.bus_log_path))
        errno_ = native.lock_memory()
        refusal = realtime_refusal(cfg.daemon, "mlockall", f"errno {errno_}") if errno_ else None
        if refusal:
            raise StartupError(refusal)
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
            self._load_cycle(self.loop)
            # the start-up's objects (numba's registries above all; `kneectl run` turned the
            # collector off for the start-up) frozen unscanned and the collector back on:
            # a collection here took 61 ms and found 1345 unreachable objects of 171 000
            # (docs/deployment.md), which stay; nothing runs on the CPU of the cycle's first
            # cycles but the cycle
            gc.freeze()
            gc.enable()
            self.telemetry = TelemetryWriter(self.loop, self.telemetry_dir, cfg)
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
            if not rt.scheduler.startswith("SCHED_FIFO"):
                refusal = realtime_refusal(cfg.daemon, "SCHED_FIFO", rt.scheduler)
            if refusal:
                raise StartupError(refusal)
            bringup.start_nodes()
            self._wait_ready()
            self._restore_fault(pending)
        except BringupError as exc:
            raise StartupError(str(exc)) from None
        finally:
            with contextlib.suppress(Exception):  # an error here must not hide the first
                network.disconnect()  # the cycle owns the bus from here on
        gc.collect()
        gc.freeze()  # start-up's objects never need scanning again
        self.notifier.ready()
        # LLVM has linked the cycle and has nothing more to do: its ~150 MB of code need not
        # stay locked in this process (docs/deployment.md, "Footprint"). After READY: reading
        # smaps and unlocking take ~12 ms, which the start-up need not wait for; the cycle is
        # running, torque-free (READY), its own pages locked and on the other side of the
        # GIL, and munlock/madvise of pages it never touches do not touch its pages. (The
        # ahead-of-time cycle's process has no LLVM.)
        if self.cycle.kind == aot.NUMBA:
            native.release_library("libllvmlite.so")

    def _load_cycle(self, loop: ControlLoop) -> None:
        t0 = time.perf_counter()
        if self.cycle.kind == aot.AHEAD_OF_TIME:
            try:
                loop.use_cycle(aot.load_run_loop(self.cycle, loop._args()))
            except aot.CycleChoiceError as exc:
                raise StartupError(str(exc)) from None
            self.log.info(
                "control cycle loaded (ahead-of-time build)",
                path=str(self.cycle.path),
                seconds=round(time.perf_counter() - t0, 3),
            )
            return
        loop.compile()
        self.log.info("control cycle compiled", seconds=round(time.perf_counter() - t0, 3))

    def _open_state_dir(self) -> dict[str, Any] | None:
        """The state directory opened; the fault the last run left, if any (a torque marker
        without a fault file becomes an ``unclean_shutdown`` fault file here)."""
        try:
            self.state = StateDir(self.state_dir_path)
            fault = self.state.read_fault()
            marker = self.state.read_marker()
            if marker is not None:  # first: a crash now must not lose it
                fault = with_later_fault(fault, unclean_shutdown_fault(marker))
                self.state.write_fault(fault)
            self._fault_file = fault
            if marker is not None:
                self.log.warning("torque marker of the last run found", **marker)
                self.state.clear_marker()
        except StateDirError as exc:
            raise StartupError(str(exc)) from None
        except OSError as exc:
            raise StartupError(f"state directory {self.state_dir_path}: {exc}") from None
        if fault is not None:
            self.log.error("fault of the last run", path=str(self.state.fault_path), **fault)
        return fault

    def _restore_fault(self, fault: dict[str, Any] | None) -> None:
        """The cycle into FAULT with the fault the last run left (cleared only by reset)."""
        assert self.loop is not None
        if fault is None:
            return
        self._restored = fault
        if self.loop.state() != State.READY:
            return  # the cycle's own fault stands; fault.json keeps this one first (also: it)
        self._restoring = int(fault["fault_code"])
        result = self.loop.command(
            Command.RESTORE_FAULT, float(fault["fault_code"]), float(fault["value"])
        )
        if not result.accepted:
            self._restoring = 0
            self.log.error("could not restore the last run's fault", reason=result.reason)
        self._pump_events()

    def _open_control_socket(self) -> ControlServer:
        dm = self.cfg.daemon
        try:
            return ControlServer(
                self.socket_path,
                int(dm.socket_mode, 8),
                dm.socket_group,
                self._handle_line,
                on_close=self._peer_gone,
                log=lambda msg, fields: self.log.error(msg, **fields),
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
            time.sleep(0.001)  # start-up only: each ms here is one of the start-up's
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
            self._tend_lease()
            self._tend_systemd()
            if not self.loop.running:
                self.log.error("control cycle ended unexpectedly", error=repr(self.loop.exit_error))
                self.shutdown()
                return EXIT_FAILURE
        return self.shutdown()

    def _tend_systemd(self) -> None:
        assert self.loop is not None
        st = self.loop.snapshot()
        state = int(st["cycle"]["state"])
        if state != self._last_state:
            self._last_state = state
            self.notifier.status(self._status_line(st))
        now = time.monotonic()
        if self.state and self._torque_enable and now - self._last_touch >= MARKER_TOUCH_S:
            self.state.touch_marker()
            self._last_touch = now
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
        rows = self.loop.drain_events()
        if self.telemetry is not None:
            self.telemetry.note_events(rows)  # faults, gait cycles: the trials' sidecars
        for row in rows:
            kind = int(row["kind"])
            t_s = round(float(row["t_s"]), 6)
            a, b, c, d = int(row["a"]), float(row["b"]), int(row["c"]), float(row["d"])
            if kind == Event.STATE:
                self.log.info("state", loop_time_s=t_s, old=STATE_NAMES[a], new=STATE_NAMES[int(b)])
                self._persist_state(a, int(b))
            elif kind == Event.FAULT:
                fault = describe_fault(a, b, c, d)
                self.log.error("fault", loop_time_s=t_s, **fault)
                self._persist_fault(a, b, c, d, t_s)
            elif kind == Event.TORQUE_OFF:
                self._torque_off(a, int(b))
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

    # --- the state directory (kneectl/daemon/persist.py) ----------------------------------------

    def _persist_fault(self, code: int, value: float, error: int, limit: float, t_s: float) -> None:
        """The fault latched, into the state directory: fault.json's first fault until a
        reset, a later one in its ``also`` (:func:`with_later_fault`). The torque marker
        stays until the drive is torque-free (Event.TORQUE_OFF): a FAULT brakes with torque."""
        if self.state is None:
            return
        if self._restoring and code == self._restoring:  # the restored one's echo: on disk
            self._restoring = 0
            return
        now = time.time()
        record = {
            "fault_code": code,
            **describe_fault(code, value, error, limit),
            "error_code": error,
            "loop_time_s": t_s,
            "time_unix_s": now,
            "time_utc": utc_text(now),
            "pid": os.getpid(),
        }
        body = with_later_fault(self._fault_file, record)
        try:
            self.state.write_fault(body)
            self._fault_file = body
        except OSError as exc:  # the fault stands in the cycle; only its record is lost
            self.log.error(
                "could not write the fault to the state directory",
                path=str(self.state.fault_path),
                error=str(exc),
            )

    def _persist_state(self, old: int, new: int) -> None:
        """A reset done (RESETTING → READY): no fault file."""
        if self.state is None or (old, new) != (State.RESETTING, State.READY):
            return
        try:
            self.state.clear_fault()
            self._fault_file = self._restored = None
        except OSError as exc:
            self.log.error("could not update the state directory", error=str(exc))

    def _torque_off(self, enables: int, drive_state: int) -> None:
        """The cycle saw the torque of its ``enables``-th enable off: the marker goes (unless
        it belongs to a later enable, handed over since the cycle sent this)."""
        self.log.info("torque off", enables=enables, drive_state=cia402.STATE_NAMES[drive_state])
        if not self._torque_enable or enables < self._torque_enable:
            return
        self._torque_enable = 0
        if self.state is None:
            return
        try:
            self.state.clear_marker()
        except OSError as exc:
            self.log.error("could not remove the torque marker", error=str(exc))

    # --- requests ------------------------------------------------------------------------------

    def _handle_line(self, line: bytes, peer: Peer | None = None) -> bytes:
        """One request line of ``peer`` (None: an in-process caller, which has no
        connection to hold a lease with)."""
        try:
            request = parse_request(line, self.cfg)
        except ProtocolError as exc:
            return reply_error(exc.kind, exc.message)
        lease = self._lease
        if lease is not None and peer is not None and lease.peer.id == peer.id:
            lease.renewed_s = time.monotonic()  # any request of the holder renews it
        try:
            return self._execute(request, peer)
        except Exception as exc:  # never let a request take the daemon down
            self.log.exception("request failed", cmd=request.cmd)
            return reply_error("internal", f"{type(exc).__name__}: {exc}", request.id)

    def _execute(self, request: Request, peer: Peer | None) -> bytes:
        assert self.loop is not None
        self._pump_events()  # what a reply says has happened has been written down
        lease = self._lease
        held = lease is not None and peer is not None and lease.peer.id == peer.id
        if request.cmd == "status":
            return reply_ok({"status": self.status()}, request.id)
        if request.cmd == "keepalive":
            return reply_ok({"lease": held, "status": self.status()}, request.id)
        if lease is not None and not held and request.cmd not in ALWAYS_ALLOWED:
            return reply_error(
                "busy",
                f"{request.cmd}: the {lease.motion} under way belongs to another client "
                f"(pid {lease.peer.pid}); stop or disable may end it",
                request.id,
            )
        args = dict(request.args)
        detach = bool(args.pop("detach", False))
        if request.cmd in ("gait", "jog") and peer is None and not detach:
            return reply_error(
                "bad_request", f"{request.cmd}: without a connection, only detached", request.id
            )
        command = SOCKET_COMMANDS[request.cmd]
        allowed = [s.name for s in ALLOWED_IN[command]]
        state = self.status()["state"]
        if state not in allowed:
            return reply_error(
                "state",
                f"{request.cmd} is not allowed in {state} (allowed in: {', '.join(allowed)})",
                request.id,
            )
        a0 = a1 = 0.0
        cycle_s = None
        if request.cmd == "gait":
            # nothing moves for a gait the axis cannot follow (BRIEF §2): its predicted peak
            # torque and knee speed within limit_fraction of the limits
            admission = admit_gait(self.cfg, float(args["speed_kph"]))
            if not admission.admissible:
                self.log.warning("gait refused", reason=admission.reason)
                return reply_error(
                    "infeasible",
                    admission.reason,
                    request.id,
                    {
                        "limited_by": admission.limited_by,
                        "highest_admissible_speed_kph": round(
                            admission.highest_admissible_speed_kph, 2
                        ),
                    },
                )
            a0 = cycle_s = gait_cycle_s(self.cfg.trajectory.gait, float(args["speed_kph"]))
            a1 = float(args["cycles"])
        elif request.cmd == "jog":
            a0 = math.radians(float(args["target_deg"]))
            a1 = math.radians(float(args["speed_dps"]))
        if command == Command.ENABLE:
            enables = int(self.loop.snapshot()["cycle"]["enables"]) + 1  # this one's count
            if self.state is not None:
                try:  # before the torque can come on: a crash from now is found at the next start
                    self.state.mark_torque_on(os.getpid())
                except OSError as exc:
                    return reply_error(
                        "state_dir", f"enable: cannot write the torque marker: {exc}", request.id
                    )
        result = self.loop.command(command, a0, a1)
        if command == Command.ENABLE:
            if result.accepted or not result.result:  # taken, or perhaps later: marker stays
                self._torque_enable = enables
            elif self.state is not None and not self._torque_enable:  # refused: no torque
                self.state.clear_marker()
        if not result.accepted:
            now = self.status()["state"]
            kind = {RESULT_REFUSED_STATE: "state", RESULT_REFUSED_TARGET: "out_of_range"}.get(
                result.result, "busy"
            )
            return reply_error(kind, f"{request.cmd}: {result.reason} ({now})", request.id)
        who = {"pid": peer.pid, "uid": peer.uid} if peer is not None else {"pid": None}
        self.log.info("request", cmd=request.cmd, **args, **who)
        if request.cmd in ("gait", "jog"):
            if self.telemetry is not None:
                self.telemetry.note_request(request.cmd, dict(args), cycle_s)
            if detach:
                self.log.warning("motion detached: no lease, it runs to its end", **who)
            else:
                assert peer is not None
                self._lease = Lease(peer, request.cmd, time.monotonic())
        return reply_ok({"cmd": request.cmd, "status": self.status()}, request.id)

    # --- the motion's lease (BRIEF §4: a motion belongs to the client that asked for it) ----

    def _tend_lease(self) -> None:
        """A lapsed lease stops its motion; one whose motion is over is dropped."""
        lease = self._lease
        if lease is None:
            return
        assert self.loop is not None
        if self.loop.state() != State.RUNNING:  # done, stopping, disabled or in FAULT
            self._lease = None
            return
        silent_s = time.monotonic() - lease.renewed_s
        if silent_s > LEASE_S:
            self._end_lease(lease, f"no request for {silent_s * 1000:.0f} ms")

    def _peer_gone(self, peer: Peer) -> None:
        lease = self._lease
        if lease is not None and lease.peer.id == peer.id:
            self._end_lease(lease, "its connection closed")

    def _end_lease(self, lease: Lease, why: str) -> None:
        """The motion to the ``stop`` run-out (the socket's own stop)."""
        assert self.loop is not None
        self._lease = None
        result = self.loop.command(Command.STOP)
        self.log.warning(
            "motion lease lapsed: stopping",
            motion=lease.motion,
            why=why,
            pid=lease.peer.pid,
            stop_taken=result.accepted,
            state=STATE_NAMES[self.loop.state()],
        )

    def status(self) -> dict[str, Any]:
        assert self.loop is not None
        st = self.loop.snapshot()
        fields = status_reply(st)  # the status record's fields that have a reply key
        cycle = st["cycle"]
        fault = None
        if cycle["state"] == State.FAULT or cycle["fault_code"]:
            fault = _fault(cycle)
            restored = self._restored
            if restored is not None and restored["fault_code"] == fault["reason_code"]:
                for key in ("text", "value", "code", "limit_value", "time_utc"):
                    fault[key] = restored.get(key)
                fault["restored"] = True
            first = self._fault_file
            if first is not None and first["fault_code"] != fault["reason_code"]:
                # fault.json's first fault, not reset (a start-up that faulted on its own, a
                # reset that faulted again): the operator sees it beside the cycle's
                fault["first"] = {k: first.get(k) for k in ("reason", "text", "time_utc")}
            fault.pop("reason_code")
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
            "cycle_build": self.cycle.kind,
        }

    # --- stopping ------------------------------------------------------------------------------

    def shutdown(self) -> int:
        """Torque off, nodes to pre-operational, telemetry flushed, socket removed. The exit
        status: EXIT_TORQUE_NOT_OFF if the drive was not seen torque-free after an enable
        (the torque marker stays: the next start is in FAULT unclean_shutdown)."""
        self.notifier.stopping()
        if self.loop is not None and self.loop.running:
            self.loop.command(Command.SHUTDOWN, timeout_s=0.5)
            # a motion's run-out (stop_duration_s), then the quick stop (state_timeout_s)
            dm = self.cfg.daemon
            if not self.loop.join(1.0 + dm.stop_duration_s + 2 * dm.state_timeout_s):
                self.loop.stop_now()
                self.loop.join(1.0)
        status = EXIT_OK
        if self.loop is not None:
            self._pump_events()
            if self._torque_enable:
                drive = cia402.STATE_NAMES[int(self.loop.snapshot()["measurement"]["drive_state"])]
                self.log.error(
                    "stopped without the drive torque-free: the torque marker stays, the next "
                    "start is in FAULT unclean_shutdown",
                    drive_state=drive,
                    exit_status=EXIT_TORQUE_NOT_OFF,
                )
                status = EXIT_TORQUE_NOT_OFF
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
        if self.bus_log is not None:  # before the telemetry's packer wait: its tail is kept
            self.bus_log.close()
        if self.telemetry is not None:
            self.telemetry.close()
            self.log.info(
                "telemetry written", path=str(self.telemetry.path), rows=self.telemetry.rows_written
            )
        if self.server is not None:
            self.server.close()
        if self.state is not None:
            self.state.close()
        self.log.info("stopped", exit_status=status)
        return status


def _fault(cycle: Any) -> dict[str, object]:
    """The latched fault of a status snapshot's cycle record, described."""
    code = int(cycle["fault_code"])
    return {
        **describe_fault(
            code,
            float(cycle["fault_value"]),
            int(cycle["fault_error_code"]),
            float(cycle["fault_limit"]),
        ),
        "reason_code": code,
    }


def realtime_refusal(dm: DaemonConfig, what: str, got: str) -> str | None:
    """Why the daemon refuses to start without ``what`` (None: the config lets it run)."""
    if not dm.require_realtime:
        return None
    return (
        f"no {what} ({got}) and daemon.require_realtime is true: the cycle's timing is not "
        "guaranteed without it (docs/deployment.md; the bench profile etc/kneectl-bench.yaml "
        "runs without)"
    )


def unclean_shutdown_fault(marker: dict[str, Any]) -> dict[str, Any]:
    """The fault file for a torque marker the last run left behind."""
    on_s = float(marker.get("torque_on_unix_s", 0.0))
    alive_s = float(marker.get("last_alive_unix_s", on_s))
    fault = describe_fault(Fault.UNCLEAN_SHUTDOWN, max(0.0, alive_s - on_s), 0)
    return {
        "fault_code": int(Fault.UNCLEAN_SHUTDOWN),
        **fault,
        "text": f"{fault['text']}: torque on since {utc_text(on_s)}, last sign of life "
        f"{utc_text(alive_s)} (pid {marker.get('pid')})",
        "error_code": 0,
        "loop_time_s": None,
        "time_unix_s": alive_s,
        "time_utc": utc_text(alive_s),
        "pid": marker.get("pid"),
    }


def with_later_fault(kept: dict[str, Any] | None, fault: dict[str, Any]) -> dict[str, Any]:
    """What fault.json holds once ``fault`` has latched: ``fault`` if no fault is kept; else
    the kept one (the first since the last reset, the operator's to read) with ``fault``
    added to its ``also`` list (the latest ALSO_MAX): a later fault never hides it."""
    if kept is None:
        return fault
    later = {k: v for k, v in fault.items() if k not in ("format", "also")}
    return {**kept, "also": [*kept.get("also", []), later][-ALSO_MAX:]}


def configured(
    cfg: Config,
    bus: str | None,
    socket_path: str | None,
    telemetry_dir: str | None,
    state_dir: str | None = None,
) -> tuple[Config, BusSpec, str, Path, Path]:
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
        Path(state_dir or cfg.daemon.state_dir),
    )
