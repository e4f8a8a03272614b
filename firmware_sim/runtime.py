"""The simulator process: two nodes, one leg, one bus; a compiled cycle and a Python side.

The cyclic path (SYNC in, the leg to the SYNC's time, TPDOs out, RPDOs at the SYNC,
heartbeats produced and watched, the SYNC-lost watch, the wire model) is one numba loop on
a thread of its own with the GIL released (firmware_sim/cycle.py), SCHED_FIFO where
permitted; it owns the bus socket (kneectl.bus.native, the daemon's) and every array of
firmware_sim/layout.py. The acyclic part stays in Python, on the main thread: NMT, the SDO
server, the object dictionaries from the EDS files, the CiA 301 rules on parameters, fault
injection, the monitor.

Why one socket, the cycle's, and rings to Python rather than a socket of Python's own: on
udp_multicast every socket hears every frame, so a Python socket would wake the interpreter
for the five frames of every millisecond (and its own) to find the few it handles; the wire
model needs one place that every frame sent passes through, in order; and the same code
runs on SocketCAN. So the cycle hands the frames it does not handle (NMT, SDO requests) to
Python through a ring and an eventfd, and Python's frames (SDO answers, boot-up) come back
through another ring to go on the wire like any other.

Python changes what the cycle uses only through the mailbox (:class:`CycleLink`): it writes
a request, wakes the cycle, and waits for the answer, which comes within a pass of the loop
(microseconds: it wakes on the eventfd). Before the thread runs (start-up) and in the
in-process tests (:meth:`Simulator.step`) the same requests run directly in this thread.
"""

from __future__ import annotations

import contextlib
import math
import os
import select
import struct
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from importlib.resources import files
from pathlib import Path
from typing import Any

import numba
import numpy as np
from canopen.objectdictionary import ObjectDictionary, import_od

from firmware_sim import cia402
from firmware_sim.cycle import COMMAND_TABLES, execute, run_cycle
from firmware_sim.drive import Drive, drive_boot_values
from firmware_sim.faults import FAULT_INDEX, Injection
from firmware_sim.layout import (
    DRIVE,
    EV_A,
    EV_B,
    EV_ERROR_HISTORY,
    EV_KIND,
    EV_NODE,
    EV_STALL,
    RING_ROWS,
    ROUTE_HEARTBEAT,
    ROUTE_OWN,
    ROUTE_PYTHON,
    ROUTE_RPDO,
    ROUTE_SYNC,
    RX_COB,
    RX_DATA,
    RX_DLC,
    SENSOR,
    SLOT_KEYS,
    TX_COB,
    TX_DATA,
    TX_DLC,
    TX_NODE,
    SimArrays,
    new_arrays,
)
from firmware_sim.monitor import Monitor, Snapshot
from firmware_sim.node import Node, nmt_state_name
from firmware_sim.objects import ObjectStore
from firmware_sim.physics import init_leg
from firmware_sim.sensor import AngleSensor, seed_noise, sensor_boot_values
from firmware_sim.stalls import COUNTERS, STALL_REPORT_NS, describe_stall
from kneectl.bus import native
from kneectl.config import Config

__all__ = ["DRIVE_EDS", "SENSOR_EDS", "CycleLink", "RealtimeSetup", "Simulator", "load_od"]

MAX_WAIT_S = 0.05  # longest wait of the Python side: how soon a stop request is seen
COMMAND_TIMEOUT_S = 2.0  # the cycle answers within a pass; this long means it is gone
STOP_TIMEOUT_S = 5.0
DRIVE_EDS = "epos4.eds"
SENSOR_EDS = "angle_sensor.eds"
POLLIN = 0x0001
SOCKADDR_BYTES = 32  # room for a sockaddr_in6


def eds_path(name: str) -> Path:
    return Path(str(files("firmware_sim").joinpath("eds", name)))


def load_od(name: str, node_id: int) -> ObjectDictionary:
    return import_od(str(eds_path(name)), node_id)


class CycleGoneError(RuntimeError):
    """The cycle's thread did not answer the mailbox (it ended)."""


class CycleLink:
    """The mailbox and the transmit ring, from the Python side."""

    def __init__(self, arrays: SimArrays) -> None:
        self.arrays = arrays
        self.threaded = False  # False: requests run in this thread (start-up, tests)
        self.wake_fd = os.eventfd(0, os.EFD_NONBLOCK | os.EFD_CLOEXEC)
        self.notify_fd = os.eventfd(0, os.EFD_NONBLOCK | os.EFD_CLOEXEC)
        self.alive: Callable[[], bool] = lambda: True
        c = arrays.cycle[0]
        c["wake_fd"] = self.wake_fd
        c["notify_fd"] = self.notify_fd

    def close(self) -> None:
        os.close(self.wake_fd)
        os.close(self.notify_fd)

    def wake(self) -> None:
        if self.threaded:
            os.eventfd_write(self.wake_fd, 1)

    def wait_notified(self, timeout_s: float) -> None:
        """Until the cycle wrote the notify eventfd (a frame for Python, an answer)."""
        if timeout_s > 0:
            select.select([self.notify_fd], [], [], timeout_s)
        with contextlib.suppress(BlockingIOError):
            os.eventfd_read(self.notify_fd)

    def command(
        self, command: int, node: int, slot: int = 0, arg: int = 0, value: float = 0.0
    ) -> int:
        mb = self.arrays.mailbox[0]
        mb["command"] = command
        mb["node"] = node
        mb["slot"] = slot
        mb["arg"] = arg
        mb["value"] = value
        seq = int(mb["seq"]) + 1
        mb["seq"] = seq  # last: the cycle takes the request when it sees this change
        if not self.threaded:
            mb["result"] = execute(self.arrays, native.monotonic_ns())
            mb["ack"] = seq
            return int(mb["result"])
        self.wake()
        deadline = time.monotonic() + COMMAND_TIMEOUT_S
        while int(mb["ack"]) != seq:
            if not self.alive() or time.monotonic() > deadline:
                raise CycleGoneError("the simulator's cycle did not answer")
            self.wait_notified(0.01)
        return int(mb["result"])

    def send(self, node: int, cob_id: int, data: bytes) -> None:
        head = self.arrays.tx_head
        if head[0] - head[1] >= RING_ROWS:
            raise CycleGoneError("the simulator's cycle does not take frames")
        row = self.arrays.tx_ring[head[0] % RING_ROWS]
        row[TX_COB] = cob_id
        row[TX_DLC] = len(data)
        row[TX_DATA] = int.from_bytes(data.ljust(8, b"\0"), "little", signed=True)
        row[TX_NODE] = node
        head[0] += 1
        self.wake()


@dataclass
class RealtimeSetup:
    """What the cycle's thread got of what it asked for; warnings say what it did not."""

    scheduler: str = "SCHED_OTHER"
    timer_slack_ns: int | None = None
    memory_locked: bool = False
    warnings: list[str] = field(default_factory=list)


class Simulator:
    def __init__(
        self,
        cfg: Config,
        subject: str,
        *,
        seed: int = 1,
        monitor: Monitor | None = None,
        wire_time: bool = True,
        on_stall: Callable[[str], None] | None = None,
    ) -> None:
        """``on_stall`` gets a line for each stall the cycle reports (firmware_sim/stalls.py),
        from the Python side's thread."""
        self.cfg = cfg
        sim = cfg.simulator
        arrays = new_arrays(native.receive_buffer().size)
        plant = init_leg(arrays.leg, arrays.leg_state, cfg, subject, native.monotonic_ns())
        arrays = arrays._replace(plant=plant, send_addr=np.zeros(SOCKADDR_BYTES, np.uint8))
        self.arrays = arrays
        c = arrays.cycle[0]
        c["fd"] = -1
        seed_noise(arrays, seed)
        c["idle_tick_ns"] = round(sim.idle_tick_s * 1e9)
        c["sync_lost_periods"] = sim.sync_lost_periods
        c["wire_model"] = 1 if wire_time else 0
        c["stall_report_ns"] = STALL_REPORT_NS
        c["answer_late_ns"] = round(cfg.daemon.rx_window_s * 1e9)  # the daemon's own window
        self.on_stall = on_stall
        c["bitrate"] = cfg.bus.bitrate
        self.link = CycleLink(arrays)
        drive_store = ObjectStore(load_od(DRIVE_EDS, cfg.bus.drive_node_id), drive_boot_values(cfg))
        sensor_store = ObjectStore(
            load_od(SENSOR_EDS, cfg.bus.sensor_node_id), sensor_boot_values(cfg)
        )
        self.drive_node = Node("drive", DRIVE, cfg.bus.drive_node_id, drive_store, self.link)
        self.sensor_node = Node("sensor", SENSOR, cfg.bus.sensor_node_id, sensor_store, self.link)
        self.nodes = (self.drive_node, self.sensor_node)
        self.drive = Drive(cfg, drive_store, arrays)
        self.sensor = AngleSensor(cfg, sensor_store, arrays)
        for node in self.nodes:
            _limits(node, arrays)
            node.on_routes_changed = self._rebuild_tables
        self._rebuild_tables()
        self._injections: list[Injection] = []
        self._boot_injections: list[Injection] = []  # again after boot: one-shot triggers
        self._started_s = time.monotonic()
        self.monitor = monitor
        self._next_monitor_s = self._started_s
        self._monitor_base = (self._started_s, 0, 0)  # time, SYNCs, bus ns at the last line
        self._thread: threading.Thread | None = None
        self.realtime = RealtimeSetup()
        self.passes = 0
        self.socket: native.BusSocket | None = None

    # --- set-up ----------------------------------------------------------------------------

    def node_of(self, name: str) -> Node:
        return self.drive_node if name == "drive" else self.sensor_node

    def inject(self, injection: Injection) -> None:
        """Write a fault now (as an SDO write would: range checks and hooks)."""
        store = self.node_of(injection.fault.node).store
        key = (FAULT_INDEX, injection.fault.subindex)
        store.check_writable(*key)
        store.write(key, injection.value)

    def schedule(self, injections: Iterable[Injection]) -> None:
        """Faults with a delay are written that long after start-up; the others now."""
        for injection in injections:
            if injection.delay_s <= 0:
                self.inject(injection)  # before boot: a silent node sends no boot-up
                self._boot_injections.append(injection)
            else:
                self._injections.append(injection)
        self._injections.sort(key=lambda i: i.delay_s)

    def attach(self, sock: native.BusSocket) -> None:
        """The cycle's socket (kneectl.bus.native.open_bus_socket, or a socket pair in the
        in-process tests)."""
        self.socket = sock
        a = self.arrays
        c = a.cycle[0]
        c["fd"] = sock.fd
        c["wire"] = sock.wire
        c["addr_len"] = sock.addr_len
        c["receive_times"] = int(native.enable_receive_times(sock.sock))
        a.send_addr[: sock.addr_len] = sock.addr
        a.pollfds[:] = np.frombuffer(
            struct.pack("=ihhihh", sock.fd, POLLIN, 0, self.link.wake_fd, POLLIN, 0), np.uint8
        )

    def compile(self) -> float:
        """Compile (or load from numba's cache) the cycle for these arrays; seconds."""
        t0 = time.perf_counter()
        dispatcher: Any = run_cycle
        dispatcher.compile((numba.typeof(self.arrays),))  # type: ignore[no-untyped-call]
        return time.perf_counter() - t0

    def _rebuild_tables(self) -> None:
        """The nodes' PDO tables, 0x1016 entries and the receive routes, into the cycle."""
        a = self.arrays
        routes = a.routes_staged
        routes[:] = 0
        routes[0x000] |= ROUTE_PYTHON
        for node in self.nodes:
            node.stage(a)
            bit = node.index
            routes[node.sdo_rx_cob_id] |= ROUTE_PYTHON
            routes[node.sync_cob_id] |= ROUTE_SYNC << bit
            for cob in node.pdos.rx_cob_ids():
                routes[cob] |= ROUTE_RPDO << bit
            for node_id in node.consumer_entries():
                routes[0x700 + node_id] |= ROUTE_HEARTBEAT << bit
            for cob in node.tx_cob_ids():
                routes[cob] |= ROUTE_OWN
        for node in self.nodes:
            self.link.command(COMMAND_TABLES, node.index)

    # --- running ---------------------------------------------------------------------------

    def boot(self) -> None:
        """Power-on of both nodes (their boot-up frames wait for the cycle)."""
        self._drain_events()  # what the start-up injections did, before 0x1003 is reset
        now_ns = native.monotonic_ns()
        a = self.arrays
        a.leg[0]["time_ns"] = now_ns
        c = a.cycle[0]
        c["started_ns"] = c["last_tick_ns"] = now_ns
        self._started_s = time.monotonic()
        for node in self.nodes:
            node.boot(self._started_s)
        for injection in self._boot_injections:
            self.inject(injection)

    def start(self, rt_priority: int, cpu: int = -1) -> None:
        """The cycle on its own thread (SCHED_FIFO ``rt_priority`` where permitted, 0: no),
        pinned to ``cpu`` (-1: any)."""
        ready = threading.Event()
        self._thread = threading.Thread(
            target=self._thread_main, args=(rt_priority, cpu, ready), name="firmware-sim-cycle",
            daemon=True,
        )
        self.link.alive = self._thread.is_alive
        self.link.threaded = True
        self._thread.start()
        ready.wait()

    def _thread_main(self, rt_priority: int, cpu: int, ready: threading.Event) -> None:
        rt = self.realtime
        if native.set_timer_slack_ns(1):
            rt.timer_slack_ns = 1
        if rt_priority > 0:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt_priority))
                rt.scheduler = f"SCHED_FIFO {rt_priority}"
            except OSError as exc:
                rt.warnings.append(
                    f"no SCHED_FIFO {rt_priority} ({exc.strerror}): the cycle runs under "
                    "SCHED_OTHER and the machine's load delays its answers"
                )
        if cpu >= 0:
            try:
                os.sched_setaffinity(0, {cpu})
            except OSError as exc:
                rt.warnings.append(f"could not pin the cycle's thread to CPU {cpu}: {exc.strerror}")
        ready.set()
        self.passes = int(run_cycle(self.arrays))

    def stop(self) -> None:
        self.arrays.cycle[0]["stop"] = 1
        self.link.wake()
        if self._thread is not None:
            self._thread.join(STOP_TIMEOUT_S)
        self.link.threaded = False
        self._drain_events()  # what the cycle reported last (a stall: on_stall)

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def serve(self, should_stop: Callable[[], bool]) -> None:
        """The Python side until ``should_stop``: frames from the cycle, timers, monitor."""
        link = self.link
        while not should_stop():
            if not self.running:
                raise CycleGoneError("the simulator's cycle ended")
            busy = self.serve_once()
            if busy:
                continue
            timeout = min(self._deadline() - time.monotonic(), MAX_WAIT_S)
            link.wait_notified(timeout)

    def serve_once(self) -> bool:
        """Handle what the cycle passed on and what is due; True if frames were handled."""
        self._drain_events()
        handled = self._drain_rx()
        self._service(time.monotonic())
        return handled

    def step(self, rounds: int = 100) -> None:
        """In-process tests: run the cycle in this thread until nothing waits, with the
        Python side's work in between."""
        c = self.arrays.cycle[0]
        c["until_idle"] = 1
        try:
            for _ in range(rounds):
                self.passes += int(run_cycle(self.arrays))
                if not self.serve_once() and self.arrays.tx_head[0] == self.arrays.tx_head[1]:
                    break
        finally:
            c["until_idle"] = 0

    def _drain_events(self) -> None:
        head = self.arrays.events_head
        while head[1] < head[0]:
            row = self.arrays.events[head[1] % RING_ROWS]
            if row[EV_KIND] == EV_ERROR_HISTORY:
                self.nodes[int(row[EV_NODE])].push_error(int(row[EV_A]))
            elif row[EV_KIND] == EV_STALL and self.on_stall is not None:
                started_ns = int(self.arrays.cycle[0]["started_ns"])
                self.on_stall(
                    describe_stall(int(row[EV_NODE]), int(row[EV_A]), int(row[EV_B]), started_ns)
                )
            head[1] += 1

    def _drain_rx(self) -> bool:
        a = self.arrays
        head = a.rx_head
        handled = False
        while head[1] < head[0]:
            row = a.rx_ring[head[1] % RING_ROWS]
            cob, dlc = int(row[RX_COB]), int(row[RX_DLC])
            data = int(row[RX_DATA]).to_bytes(8, "little", signed=True)[:dlc]
            head[1] += 1
            handled = True
            self._drain_events()  # 0x1003 as of now, for an SDO read of it
            now = time.monotonic()
            if cob == 0x000:
                for node in self.nodes:
                    node.on_nmt(data, now)
                continue
            for node in self.nodes:
                if cob == node.sdo_rx_cob_id:
                    node.on_sdo(data, now)
        return handled

    def _deadline(self) -> float:
        deadline = float("inf")
        for node in self.nodes:
            deadline = min(deadline, node.next_deadline())
        if self._injections:
            deadline = min(deadline, self._started_s + self._injections[0].delay_s)
        if self.monitor is not None:
            deadline = min(deadline, self._next_monitor_s)
        return deadline

    def _service(self, now: float) -> None:
        while self._injections and now >= self._started_s + self._injections[0].delay_s:
            self.inject(self._injections.pop(0))
        for node in self.nodes:
            if now >= node.next_deadline():
                node.service(now)
        if self.monitor is not None and now >= self._next_monitor_s:
            self.monitor.write(self.snapshot(now))
            self._next_monitor_s = now + self.monitor.period_s

    # --- for the monitor and tests ---------------------------------------------------------

    @property
    def stale_syncs(self) -> int:
        return int(self.arrays.cycle[0]["stale_syncs"])

    @property
    def sync_count(self) -> int:
        return int(self.arrays.cycle[0]["syncs"])

    def counters(self) -> dict[str, int]:
        """The cycle's counters and the stall watch's worst figures (stalls.COUNTERS)."""
        c = self.arrays.cycle[0]
        return {name: int(c[name]) for name in COUNTERS}

    def snapshot(self, now: float) -> Snapshot:
        a = self.arrays
        c = a.cycle[0]
        since_s, since_syncs, since_bus_ns = self._monitor_base
        elapsed = now - since_s
        syncs, bus_ns = int(c["syncs"]), int(c["bus_busy_ns"])
        self._monitor_base = (now, syncs, bus_ns)
        faults = []
        for node in self.nodes:
            for slot, key in enumerate(SLOT_KEYS):
                value = float(a.obj[node.index, slot])
                if key[0] == FAULT_INDEX and key in node.store.variables and value:
                    faults.append(f"{node.name}.{key[1]}={value:g}")
        machine = cia402.Cia402(a.machine)
        state = machine.state
        return Snapshot(
            time_s=now - self._started_s,
            drive_nmt=nmt_state_name(self.drive_node.nmt_state),
            sensor_nmt=nmt_state_name(self.sensor_node.nmt_state),
            state_402=state.value,
            error_code=machine.error_code if state is cia402.State.FAULT else 0,
            angle_deg=math.degrees(float(a.leg_state[0])),
            torque_nm=float(a.leg[0]["motor_torque_nm"]),
            torque_permille=int(a.drive[0]["torque_permille"]),
            sync_hz=(syncs - since_syncs) / elapsed if elapsed > 0 else 0.0,
            sync_lost=bool(a.drive[0]["sync_lost"]),
            bus_load=(bus_ns - since_bus_ns) * 1e-9 / elapsed if elapsed > 0 else 0.0,
            wire_model=bool(c["wire_model"]),
            faults=tuple(faults),
        )


def _limits(node: Node, arrays: SimArrays) -> None:
    """The EDS limits of the shared objects, for the cycle's checks of RPDO writes."""
    for slot, key in enumerate(SLOT_KEYS):
        var = node.store.variables.get(key)
        if var is None:
            continue
        if var.min is not None and math.isinf(arrays.obj_min[node.index, slot]):
            arrays.obj_min[node.index, slot] = var.min
        if var.max is not None and math.isinf(arrays.obj_max[node.index, slot]):
            arrays.obj_max[node.index, slot] = var.max

