"""The Python side of the cycle: builds its arrays, runs it on a real-time thread, and talks
to it through the mailbox, the status seqlock and the two rings (kneectl/daemon/layout.py).

Nothing here is ever on the cycle's path: the cycle runs in numba with the GIL released,
so a busy Python thread cannot delay it, and it never waits for Python.
"""

from __future__ import annotations

import math
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from kneectl.bus import native
from kneectl.bus.frames import FRAME_SIZE
from kneectl.config import Config, DaemonConfig
from kneectl.control import trajectory
from kneectl.control.kernel import ControllerArrays
from kneectl.daemon.layout import (
    CHECK_ROW,
    CYCLE,
    MAILBOX,
    MEASUREMENT,
    MOTION,
    OUTPUT,
    PARAMS,
    RESULT_ACCEPTED,
    RESULT_REFUSED_TARGET,
    RX,
    STATUS,
    STATUS_PARTS,
    TIMING,
    Command,
    Controller,
    CycleRecords,
    Io,
    Ring,
    Shared,
    events_ring,
    telemetry_ring,
)
from kneectl.daemon.loop import run_loop
from kneectl.daemon.safety import Check
from kneectl.jit import typeof

__all__ = [
    "CommandResult",
    "ControlLoop",
    "RealtimeSetup",
    "controller_arrays",
    "cycle_records",
    "loop_parameters",
    "realtime_setup",
    "telemetry_rows",
]

RPM_TO_RAD_S = 2.0 * math.pi / 60.0
EVENT_RING_ROWS = 4096
MIN_TELEMETRY_ROWS = 1024


def loop_parameters(cfg: Config, wire: int, fd: int, addr_len: int) -> np.ndarray:
    """The cycle's parameters (one layout.PARAMS record) from the config and its socket."""
    lim = cfg.limits
    drive = cfg.drive
    dm = cfg.daemon
    period_s = cfg.loop.period_s
    entry_phase, entry_rad = trajectory.gait_rest_phase(trajectory.gait_shape(cfg.trajectory.gait))
    params = np.zeros(1, PARAMS)
    p = params[0]
    p["period_ns"] = round(period_s * 1e9)
    p["rx_window_ns"] = round(dm.rx_window_s * 1e9)
    p["wire"] = wire
    p["fd"] = fd
    p["addr_len"] = addr_len
    p["drive_id"] = cfg.bus.drive_node_id
    p["sensor_id"] = cfg.bus.sensor_node_id
    p["master_id"] = cfg.bus.master_node_id
    p["master_heartbeat_ns"] = cfg.bus.heartbeat_period_ms * 1_000_000
    p["drive_heartbeat_ns"] = dm.drive_heartbeat_ms * 1_000_000
    p["sensor_heartbeat_ns"] = dm.sensor_heartbeat_ms * 1_000_000
    p["heartbeat_lost_periods"] = lim.heartbeat_lost_periods
    p["pdo_missing_cycles"] = lim.pdo_missing_cycles
    p["angle_min_rad"] = math.radians(lim.angle_min_deg)
    p["angle_max_rad"] = math.radians(lim.angle_max_deg)
    p["velocity_max_rad_s"] = math.radians(lim.velocity_max_dps)
    p["nm_per_permille"] = drive.joint_torque_per_permille_nm
    p["max_permille"] = min(
        drive.max_torque_permille,
        math.floor(lim.torque_max_nm / drive.joint_torque_per_permille_nm),
    )
    p["encoder_rad_per_count"] = 2.0 * math.pi / (drive.encoder_counts_per_turn * drive.gear_ratio)
    p["velocity_rad_s_per_unit"] = RPM_TO_RAD_S / drive.gear_ratio
    p["sensor_counts_per_turn"] = cfg.sensor.resolution_counts_per_turn
    p["sensor_offset_rad"] = math.radians(cfg.sensor.mounting_offset_deg)
    p["disagreement_rad"] = math.radians(lim.encoder_disagreement_deg)
    p["disagreement_cycles"] = lim.encoder_disagreement_cycles
    p["window_cycles"] = lim.window_cycles
    p["pdo_missing_in_window_max"] = lim.pdo_missing_in_window_max
    p["disagreement_in_window_max"] = lim.encoder_disagreement_in_window_max
    p["held_cycles_max"] = lim.held_cycles_max
    p["held_in_window_max"] = lim.held_in_window_max
    p["following_band_nm"] = lim.torque_following_band_nm
    p["following_cycles"] = lim.torque_following_cycles
    p["reversal_nm"] = lim.torque_reversal_fraction * lim.torque_max_nm
    p["reversals_in_window_max"] = lim.torque_reversals_in_window_max
    p["tracking_error_rad"] = math.radians(lim.tracking_error_deg)
    p["overruns_in_row"] = lim.overruns_in_row
    p["state_timeout_cycles"] = max(1, round(dm.state_timeout_s / period_s))
    p["stop_duration_s"] = dm.stop_duration_s
    p["standstill_rad_s"] = math.radians(dm.standstill_dps)
    p["torque_free_cycles"] = max(1, round(dm.fault_torque_free_s / period_s))
    p["soft_min_rad"] = math.radians(lim.soft_angle_min_deg)
    p["soft_max_rad"] = math.radians(lim.soft_angle_max_deg)
    p["approach_speed_rad_s"] = math.radians(dm.gait_approach_speed_dps)
    p["gait_entry_phase_rad"] = entry_phase
    p["gait_entry_rad"] = entry_rad
    return params


def cycle_records() -> CycleRecords:
    """The cycle's records as a daemon starts: STARTING, nothing heard, no motion."""
    records = CycleRecords(
        rx=np.zeros(1, RX),
        measurement=np.zeros(1, MEASUREMENT),
        cycle=np.zeros(1, CYCLE),
        motion=np.zeros(1, MOTION),
        output=np.zeros(1, OUTPUT),
        timing=np.zeros(1, TIMING),
        checks=np.zeros(len(Check), CHECK_ROW),
    )
    records.motion[0]["gait_cycle_s"] = 1.0
    records.motion[0]["tracking_last_rad"] = -1.0  # no gait cycle done yet
    for name in ("drive_nmt", "sensor_nmt", "drive_emcy", "sensor_emcy"):
        records.rx[0][name] = -1
    return records


def controller_arrays(cfg: Config) -> Controller:
    """The controller's arrays (kernel.ControllerArrays), a trajectory and the gait's shape."""
    ctl = ControllerArrays(cfg)
    gait_template = trajectory.new_trajectory()
    trajectory.set_gait(gait_template, trajectory.gait_shape(cfg.trajectory.gait), 0.0, 1.0)
    return Controller(
        p=ctl.p,
        traj=trajectory.new_trajectory(),
        inputs=ctl.inputs,
        filter_state=ctl.state,
        w=ctl.w,
        basis=ctl.basis,
        out=ctl.out,
        gait_template=gait_template,
    )


def telemetry_rows(cfg: Config) -> int:
    """The telemetry ring's length: daemon.telemetry_ring_s of cycles (at least 1024)."""
    return max(MIN_TELEMETRY_ROWS, round(cfg.daemon.telemetry_ring_s / cfg.loop.period_s))


@dataclass
class RealtimeSetup:
    """What the cycle thread got of what it asked for; warnings say what it did not."""

    timer_slack_ns: int | None = None
    scheduler: str = "SCHED_OTHER"
    cpu: int | None = None
    warnings: list[str] = field(default_factory=list)


def realtime_setup(dm: DaemonConfig) -> RealtimeSetup:
    """Make the calling thread the cycle's: timer slack 1 ns, SCHED_FIFO at
    daemon.realtime_priority (0: not asked), pinned to daemon.cpu (-1: any)."""
    rt = RealtimeSetup()
    if native.set_timer_slack_ns(1):
        rt.timer_slack_ns = 1
    else:
        rt.warnings.append("could not set the cycle thread's timer slack to 1 ns")
    priority = dm.realtime_priority
    if priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            rt.scheduler = f"SCHED_FIFO {priority}"
        except OSError as exc:
            rt.warnings.append(
                f"no real-time scheduling (SCHED_FIFO {priority}: {exc.strerror}); the "
                "cycle runs under SCHED_OTHER and its timing depends on the machine's load"
            )
    if dm.cpu >= 0:
        try:
            os.sched_setaffinity(0, {dm.cpu})
            rt.cpu = dm.cpu
        except OSError as exc:
            rt.warnings.append(f"could not pin the cycle thread to CPU {dm.cpu}: {exc.strerror}")
    return rt


@dataclass(frozen=True)
class CommandResult:
    accepted: bool
    result: int
    reason: str


class ControlLoop:
    """The cycle's arrays and thread. One instance per run of the daemon.

    The cycle is ``kneectl.daemon.loop.run_loop``: jitted by numba (:meth:`compile`), or its
    ahead-of-time build (kneectl/daemon/aot.py) handed to :meth:`use_cycle`."""

    def __init__(self, cfg: Config, sock: native.BusSocket) -> None:
        self.cfg = cfg
        self.sock = sock
        self._run_loop: Callable[..., int] = run_loop
        self.params = loop_parameters(cfg, sock.wire, sock.fd, sock.addr_len)
        self.controller = controller_arrays(cfg)
        self.records = cycle_records()
        self.mailbox = np.zeros(1, MAILBOX)
        self.status = np.zeros(1, STATUS)
        for part, _fields, _dtype in STATUS_PARTS:  # the records as they start, until a cycle
            self.status[part] = getattr(self.records, part)
        self.telemetry = telemetry_ring(telemetry_rows(cfg))
        self.events = events_ring(EVENT_RING_ROWS)
        self.shared = Shared(self.mailbox, self.status, self.telemetry, self.events)
        self.io = Io(
            addr=sock.addr,
            pollfd=sock.pollfd,
            rxbuf=native.receive_buffer(),
            txbuf=np.zeros(native.receive_buffer().size, np.uint8),
            txdata=np.zeros(8, np.uint8),
            frame=np.zeros(FRAME_SIZE, np.int64),
            ts=np.zeros(native.TS_SIZE, np.int64),
        )
        self._command_lock = threading.Lock()  # between Python threads only
        self._thread: threading.Thread | None = None
        self.realtime = RealtimeSetup()
        self.cycles_run = 0
        self.exit_error: BaseException | None = None

    def _args(self) -> tuple[Any, ...]:
        return (self.params, self.io, self.records, self.controller, self.shared)

    def use_cycle(self, cycle: Callable[..., int]) -> None:
        """Run ``cycle`` (the ahead-of-time build of run_loop, for these arrays) instead of
        the jitted run_loop."""
        self._run_loop = cycle

    def compile(self) -> float:
        """Compile the cycle for these arrays without running it (numba: from its cache when
        it is there); seconds it took."""
        t0 = time.perf_counter()
        run_loop.compile(tuple(typeof(a) for a in self._args()))  # type: ignore[attr-defined]
        return time.perf_counter() - t0

    # --- the thread ---------------------------------------------------------------------------

    def start(self) -> None:
        ready = threading.Event()
        self._thread = threading.Thread(
            target=self._thread_main, args=(ready,), name="kneectl-cycle", daemon=True
        )
        self._thread.start()
        ready.wait()

    def _thread_main(self, ready: threading.Event) -> None:
        self.realtime = realtime_setup(self.cfg.daemon)
        # the pages the cycle uses are in RAM before it starts (kneectl/bus/native.py)
        error = native.lock_arrays(native.arrays_in(self._args())) or native.lock_thread_stack()
        if error:
            self.realtime.warnings.append(
                f"the cycle's arrays and stack are not locked in memory ({os.strerror(error)})"
            )
        ready.set()
        try:
            self.cycles_run = int(self._run_loop(*self._args()))
        except BaseException as exc:  # pragma: no cover - the jitted loop does not raise
            self.exit_error = exc

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def join(self, timeout_s: float) -> bool:
        if self._thread is None:
            return True
        self._thread.join(timeout_s)
        return not self._thread.is_alive()

    # --- commands, status, rings ------------------------------------------------------------

    def command(
        self, cmd: Command, arg0: float = 0.0, arg1: float = 0.0, timeout_s: float = 1.0
    ) -> CommandResult:
        """Hand one command to the cycle and wait until it has taken it."""
        with self._command_lock:
            mb = self.mailbox[0]
            mb["cmd"] = cmd
            mb["arg0"] = arg0
            mb["arg1"] = arg1
            seq = int(mb["seq"]) + 1
            mb["seq"] = seq  # last: the cycle takes the command when it sees this change
            deadline = time.monotonic() + timeout_s
            while mb["ack_seq"] != seq:
                if not self.running:
                    return CommandResult(False, 0, "the control loop is not running")
                if time.monotonic() > deadline:
                    return CommandResult(False, 0, "the control loop did not take the command")
                time.sleep(0.0005)
            result = int(mb["result"])
        if result == RESULT_ACCEPTED:
            return CommandResult(True, result, "")
        if result == RESULT_REFUSED_TARGET:
            return CommandResult(False, result, "the cycle refused its arguments (its limits)")
        return CommandResult(False, result, "not allowed in this state")

    def stop_now(self) -> None:
        """Leave the loop at the end of this cycle (a quick stop goes out first)."""
        self.mailbox[0]["stop_loop"] = 1

    def snapshot(self) -> np.void:
        """A consistent copy of the status record (seqlock read)."""
        st = self.status
        for _ in range(1000):
            seq0 = int(st["seq"][0])
            if seq0 % 2 == 1:
                time.sleep(0.00002)
                continue
            copy: np.void = st.copy()[0]
            if int(st["seq"][0]) == seq0:
                return copy
        last: np.void = st.copy()[0]  # pragma: no cover - no cycle stalls mid-write this long
        return last

    def state(self) -> int:
        """The daemon state (layout.State) of the last cycle."""
        return int(self.snapshot()["cycle"]["state"])

    @staticmethod
    def drain(ring: Ring) -> np.ndarray:
        """New rows of a ring (telemetry or events), copied; marks them consumed."""
        head = ring.head[0]
        written = int(head["written"])
        consumed = int(head["consumed"])
        if written == consumed:
            return ring.rows[:0].copy()
        idx = np.arange(consumed, written) % ring.rows.shape[0]
        rows: np.ndarray = ring.rows[idx].copy()
        head["consumed"] = written
        return rows

    def drain_telemetry(self) -> np.ndarray:
        return self.drain(self.telemetry)

    def drain_events(self) -> np.ndarray:
        return self.drain(self.events)

    def telemetry_drops(self) -> int:
        return int(self.telemetry.head[0]["dropped"])
