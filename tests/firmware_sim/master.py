"""An independent CANopen master for the simulator's tests: the ``canopen`` package (its
Network, RemoteNode, BaseNode402, SDO client) plus raw SYNC/RPDO frames and a recorder of
everything on the bus. Nothing here shares code with firmware_sim except opening the bus
(and the EDS files, as an integrator uses the vendor's)."""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import canopen

from firmware_sim.bus import BusSpec
from tests.busutil import REPO_ROOT, Frame, FrameRecorder, open_test_bus

# canopen ships py.typed but leaves most of its API untyped: the master uses it as Any
co: Any = canopen

DRIVE_EDS = REPO_ROOT / "firmware_sim" / "eds" / "epos4.eds"
SENSOR_EDS = REPO_ROOT / "firmware_sim" / "eds" / "angle_sensor.eds"

SYNC = 0x080
NMT = 0x000
DRIVE_TPDO1, DRIVE_TPDO2, SENSOR_TPDO1 = 0x181, 0x281, 0x182
DRIVE_RPDO1 = 0x201
DRIVE_EMCY, SENSOR_EMCY = 0x081, 0x082
TPDO_BASES = (0x180, 0x280, 0x380, 0x480)  # TPDO1-4, + node-id
DRIVE_HEARTBEAT, SENSOR_HEARTBEAT = 0x701, 0x702
MASTER_HEARTBEAT = 0x77F
DEFAULT_TPDOS = (DRIVE_TPDO1, DRIVE_TPDO2, SENSOR_TPDO1)

NMT_START, NMT_STOP, NMT_PRE_OPERATIONAL = 0x01, 0x02, 0x80
NMT_RESET_NODE, NMT_RESET_COMMUNICATION = 0x81, 0x82


@dataclass
class Cycle:
    """One SYNC and the frames that answered it (within the wait)."""

    sync_time_s: float
    frames: dict[int, Frame]

    def u16(self, cob_id: int, offset: int = 0) -> int:
        return int.from_bytes(self.frames[cob_id].data[offset : offset + 2], "little")

    def i16(self, cob_id: int, offset: int) -> int:
        return int.from_bytes(self.frames[cob_id].data[offset : offset + 2], "little", signed=True)

    def i32(self, cob_id: int, offset: int) -> int:
        return int.from_bytes(self.frames[cob_id].data[offset : offset + 4], "little", signed=True)

    def u32(self, cob_id: int, offset: int = 0) -> int:
        return int.from_bytes(self.frames[cob_id].data[offset : offset + 4], "little")


def rpdo1(controlword: int, torque_permille: int = 0) -> bytes:
    return controlword.to_bytes(2, "little") + torque_permille.to_bytes(2, "little", signed=True)


class Master:
    def __init__(self, spec: BusSpec, period_s: float) -> None:
        self.period_s = period_s
        self.bus = open_test_bus(spec)
        self.recorder = FrameRecorder()
        self.network: Any = co.Network(self.bus)
        self.network.connect()
        self.network.notifier.add_listener(self.recorder)
        self.drive: Any = co.BaseNode402(1, str(DRIVE_EDS))
        self.sensor: Any = co.RemoteNode(2, str(SENSOR_EDS))
        self.network.add_node(self.drive)
        self.network.add_node(self.sensor)
        # a loaded 2-core machine, or a VM at a longer period, is slow, not wrong
        self.slowness = max(1.0, period_s / 0.001)
        for node in (self.drive, self.sensor):
            node.sdo.RESPONSE_TIMEOUT = 1.0 * self.slowness
            # ask again, up to 3 times, as the daemon's tests do (daemon_util): in CI's UML
            # stage at 1 ms two SDO transfers in a row went unanswered for 1 s + 1 retry each
            # while this process took 1 kHz SYNC, RPDO and four TPDOs on one guest CPU
            node.sdo.MAX_RETRIES = 3
        for name in ("TIMEOUT_RESET_FAULT", "TIMEOUT_SWITCH_OP_MODE", "TIMEOUT_SWITCH_STATE_FINAL",
                     "TIMEOUT_SWITCH_STATE_SINGLE", "TIMEOUT_CHECK_TPDO"):
            setattr(self.drive, name, getattr(co.BaseNode402, name) * self.slowness)
        self._heartbeat: can.CyclicSendTaskABC | None = None
        self._next_sync_s = time.monotonic()

    def close(self) -> None:
        self.stop_heartbeat()
        self.network.disconnect()

    def __enter__(self) -> Master:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- raw frames ------------------------------------------------------------------------

    def send(self, cob_id: int, data: bytes = b"") -> None:
        self.network.send_message(cob_id, data)

    def nmt(self, command: int, node_id: int = 0) -> None:
        self.send(NMT, bytes([command, node_id]))

    def start_heartbeat(self, period_s: float = 0.01) -> None:
        msg = can.Message(arbitration_id=MASTER_HEARTBEAT, data=b"\x05", is_extended_id=False)
        self._heartbeat = self.bus.send_periodic(msg, period_s)

    def stop_heartbeat(self) -> None:
        if self._heartbeat is not None:
            self._heartbeat.stop()
            self._heartbeat = None

    def wait_frame(self, cob_id: int, timeout_s: float = 2.0, since: int = 0,
                   data: bytes | None = None) -> Frame | None:
        return self.recorder.wait_for(
            lambda f: f.cob_id == cob_id and (data is None or f.data == data), timeout_s, since
        )

    # --- SYNC cycles -----------------------------------------------------------------------

    def cycle(
        self,
        rpdo: bytes | None = None,
        expect: tuple[int, ...] = DEFAULT_TPDOS,
        wait_s: float | None = None,
    ) -> Cycle:
        """At the next period: SYNC, wait for the ``expect`` TPDOs of this SYNC (up to
        ``wait_s``, default 0.5 s, times the slowness of a long test period), then send
        RPDO1 ``rpdo`` (applied at the next SYNC)."""
        self._next_sync_s = max(self._next_sync_s + self.period_s, time.monotonic())
        delay = self._next_sync_s - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        mark = self.recorder.mark()
        t_sync = time.monotonic()
        self.send(SYNC)
        frames: dict[int, Frame] = {}
        end = t_sync + (0.5 if wait_s is None else wait_s) * self.slowness
        wanted = set(expect)
        while wanted and time.monotonic() < end:
            frame = self.recorder.wait_for(
                lambda f: f.cob_id in wanted, end - time.monotonic(), mark
            )
            if frame is None:
                break
            frames[frame.cob_id] = frame
            wanted.discard(frame.cob_id)
        if rpdo is not None:
            self.send(DRIVE_RPDO1, rpdo)
        return Cycle(t_sync, frames)

    @contextmanager
    def hearing_only_answers(self) -> Iterator[None]:
        """Within: this master's socket takes only the nodes' frames (EMCY, TPDOs, SDO
        answers, heartbeats), not the SYNC and RPDOs it sends with a kernel timer (canopen's
        ``network.sync``, ``rpdo.start``): in UML at 1 ms those came back to its socket at
        2 kHz on top of 3 kHz of TPDOs, and while canopen's notifier lagged the socket
        dropped SDO answers (a second socket with a filter saw all 80 of 80 answers, canopen
        missed 1-3 of them, in 3 of 6 probe runs). On SocketCAN the kernel filters; elsewhere
        python-can does, after the datagram was read."""
        exact = [(cob, 0x7FF) for cob in (DRIVE_EMCY, SENSOR_EMCY)]
        any_node = [(base, 0x780) for base in (*TPDO_BASES, 0x580, 0x700)]  # SDO, heartbeats
        filters: list[can.typechecking.CanFilter] = [
            {"can_id": cob, "can_mask": mask} for cob, mask in (*exact, *any_node)
        ]
        self.bus.set_filters(filters)
        try:
            yield
        finally:
            self.bus.set_filters(None)

    def settle(self, quiet_s: float = 0.05, timeout_s: float = 2.0) -> None:
        """Until no TPDO came for ``quiet_s``: after SYNCs this master did not wait on (a
        kernel-timed ``network.sync``), so that answers still on their way are not taken for
        the next ``cycle``'s (one late TPDO2 shifts every later cycle's by one SYNC)."""
        tpdos = {base + node for base in TPDO_BASES for node in (1, 2)}
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            mark = self.recorder.mark()
            if self.recorder.wait_for(lambda f: f.cob_id in tpdos, quiet_s, mark) is None:
                return
        raise AssertionError(f"TPDOs still coming {timeout_s} s after the SYNCs stopped")

    def cycles_for(self, seconds: float) -> int:
        """SYNC cycles that take ``seconds`` of the leg's time at this period (at least 3)."""
        return max(3, round(seconds / self.period_s))

    def run(self, cycles: int, rpdo: bytes | None = None, **kwargs: object) -> list[Cycle]:
        return [self.cycle(rpdo, **kwargs) for _ in range(cycles)]  # type: ignore[arg-type]

    # --- the drive -------------------------------------------------------------------------

    def enable(self, torque_permille: int = 0, max_cycles: int = 20) -> Cycle:
        """NMT start, then shutdown → switch on → enable operation by RPDO1, in CST."""
        self.nmt(NMT_START)
        last = None
        for controlword in (0x06, 0x07, 0x0F):
            for _ in range(max_cycles):
                last = self.cycle(rpdo1(controlword, torque_permille if controlword == 0x0F else 0))
                if DRIVE_TPDO1 in last.frames and last.u16(DRIVE_TPDO1) & 0x6F == {
                    0x06: 0x21, 0x07: 0x23, 0x0F: 0x27
                }[controlword]:
                    break
            else:
                raise AssertionError(f"drive did not follow controlword 0x{controlword:02X}")
        assert last is not None
        return last


def eds_path(name: str) -> Path:
    return REPO_ROOT / "firmware_sim" / "eds" / name
