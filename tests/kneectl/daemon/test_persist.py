"""The state directory (kneectl/daemon/persist.py) and what the daemon makes of it at start-up:
a fault or a torque marker of the last run means FAULT; anything unreadable refuses the start."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from kneectl.bus import cia402
from kneectl.bus.spec import BusSpec
from kneectl.config import load_config
from kneectl.daemon import persist, service
from kneectl.daemon.engine import CommandResult
from kneectl.daemon.layout import RESULT_ACCEPTED, STATUS, Command, Event, State, events_ring
from kneectl.daemon.persist import StateDir, StateDirError, write_atomic
from kneectl.daemon.safety import Fault

CFG = load_config(Path(__file__).resolve().parents[3] / "etc" / "kneectl.yaml")


def daemon(state: Path) -> service.Daemon:
    return service.Daemon(CFG, BusSpec("virtual", "x"), "/nonexistent.sock", state, state)


def test_write_atomic_leaves_no_temporary_and_replaces_whole(tmp_path: Path) -> None:
    target = tmp_path / "f.json"
    write_atomic(target, b"old")
    write_atomic(target, b"new contents")
    assert target.read_bytes() == b"new contents"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.json"]


def test_a_fault_round_trips_and_reset_clears_it(tmp_path: Path) -> None:
    state = StateDir(tmp_path)
    assert state.read_fault() is None
    state.write_fault({"fault_code": 11, "reason": "tracking_error", "value": float("nan")})
    back = state.read_fault()
    assert back is not None and back["fault_code"] == 11 and back["format"] == persist.FORMAT
    state.clear_fault()
    assert state.read_fault() is None
    state.clear_fault()  # twice: nothing there is no error


def test_the_marker_carries_when_torque_went_on_and_the_last_sign_of_life(
    tmp_path: Path,
) -> None:
    state = StateDir(tmp_path)
    state.mark_torque_on(1234)
    os.utime(state.marker_path, (2e9, 2e9))
    marker = state.read_marker()
    assert marker is not None and marker["pid"] == 1234
    assert marker["last_alive_unix_s"] == 2e9
    state.clear_marker()
    assert state.read_marker() is None


@pytest.mark.parametrize(
    "text", [b"{\"fault_code\": 1", b"[]", b"{\"format\": 99, \"fault_code\": 1}", b"\xff\xfe"]
)
def test_a_corrupt_or_foreign_file_refuses_the_start(tmp_path: Path, text: bytes) -> None:
    (tmp_path / persist.FAULT_FILE).write_bytes(text)
    state = StateDir(tmp_path)
    with pytest.raises(StateDirError, match=r"fault\.json"):
        state.read_fault()
    state.close()
    with pytest.raises(service.StartupError, match=r"fault\.json"):
        daemon(tmp_path)._open_state_dir()


def test_an_unwritable_state_directory_refuses_the_start(tmp_path: Path) -> None:
    blocked = tmp_path / "file"
    blocked.write_text("not a directory")
    with pytest.raises(StateDirError, match="not writable"):
        StateDir(blocked / "state")
    if os.geteuid() != 0:  # root writes anywhere
        ro = tmp_path / "ro"
        ro.mkdir(mode=0o500)
        with pytest.raises(service.StartupError, match="not writable"):
            daemon(ro)._open_state_dir()


def test_one_daemon_per_state_directory(tmp_path: Path) -> None:
    first = StateDir(tmp_path)
    with pytest.raises(StateDirError, match="another kneectl daemon"):
        StateDir(tmp_path)
    first.close()
    StateDir(tmp_path).close()


def test_a_marker_without_a_fault_becomes_an_unclean_shutdown_fault(tmp_path: Path) -> None:
    state = StateDir(tmp_path)
    state.mark_torque_on(4321)
    os.utime(state.marker_path, (1.9e9, 1.9e9))
    state.close()
    d = daemon(tmp_path)
    fault = d._open_state_dir()
    assert fault is not None and fault["fault_code"] == Fault.UNCLEAN_SHUTDOWN
    assert fault["reason"] == "unclean_shutdown"
    assert "pid 4321" in fault["text"] and "2030-03-17T" in fault["text"]
    # on disk before the marker went: a second crash now still starts in FAULT
    assert not (tmp_path / persist.TORQUE_MARKER).exists()
    assert json.loads((tmp_path / persist.FAULT_FILE).read_text())["reason"] == "unclean_shutdown"
    assert d.state is not None
    d.state.close()
    again = daemon(tmp_path)._open_state_dir()
    assert again is not None and again["reason"] == "unclean_shutdown"


def test_a_fault_and_a_marker_keep_the_fault_and_add_the_unclean_end(tmp_path: Path) -> None:
    """kill -9 while a fault still braked with torque on: the fault stays first, the unclean
    end is in its ``also``."""
    state = StateDir(tmp_path)
    state.write_fault({"fault_code": int(Fault.ANGLE_LIMIT), "reason": "angle_limit"})
    state.mark_torque_on(1)
    state.close()
    fault = daemon(tmp_path)._open_state_dir()
    assert fault is not None and fault["reason"] == "angle_limit"
    assert [f["reason"] for f in fault["also"]] == ["unclean_shutdown"]
    assert not (tmp_path / persist.TORQUE_MARKER).exists()
    on_disk = json.loads((tmp_path / persist.FAULT_FILE).read_text())
    assert on_disk["reason"] == "angle_limit" and on_disk["also"][0]["reason"] == "unclean_shutdown"


def test_a_later_fault_never_hides_the_first_and_also_is_bounded() -> None:
    first: dict[str, Any] = {"format": persist.FORMAT, "fault_code": 1, "reason": "angle_limit"}
    assert service.with_later_fault(None, first) is first
    body = first
    for code in range(2, 2 + service.ALSO_MAX + 3):
        body = service.with_later_fault(body, {"fault_code": code, "format": persist.FORMAT})
    assert body["fault_code"] == 1 and len(body["also"]) == service.ALSO_MAX
    assert [f["fault_code"] for f in body["also"]][-1] == 1 + service.ALSO_MAX + 3
    assert all("format" not in f for f in body["also"])


class FakeLoop:
    """What the daemon's event pump, enable and shutdown use of the ControlLoop: a status
    record the test sets and event rows it pushes."""

    running = False

    def __init__(self) -> None:
        self.status = np.zeros(1, STATUS)
        self.status[0]["cycle"]["state"] = State.READY
        self.rows: list[tuple[float, int, int, float, int, float]] = []
        self.sock = self

    def close(self) -> None:  # the bus socket's
        pass

    def push(self, kind: Event, a: int, b: float = 0.0, c: int = 0, d: float = 0.0) -> None:
        self.rows.append((1.0, int(kind), a, b, c, d))

    def drain_events(self) -> np.ndarray:
        out = np.zeros(len(self.rows), events_ring(1).rows.dtype)
        for row, (t_s, kind, a, b, c, d) in zip(out, self.rows, strict=True):
            row["t_s"], row["kind"], row["a"], row["b"], row["c"], row["d"] = t_s, kind, a, b, c, d
        self.rows.clear()
        return out

    def snapshot(self) -> np.void:
        copy: np.void = self.status.copy()[0]
        return copy

    def state(self) -> int:
        return int(self.status[0]["cycle"]["state"])

    def telemetry_drops(self) -> int:
        return 0

    def command(self, cmd: Command, arg0: float = 0.0, arg1: float = 0.0) -> CommandResult:
        cycle = self.status[0]["cycle"]
        if cmd == Command.ENABLE and cycle["state"] == State.READY:
            cycle["enables"] += 1
            cycle["state"] = State.ENABLING
            return CommandResult(True, RESULT_ACCEPTED, "")
        return CommandResult(False, 2, "not allowed in this state")


def served(state: Path) -> tuple[service.Daemon, FakeLoop]:
    d = daemon(state)
    d._open_state_dir()
    loop = FakeLoop()
    d.loop = loop  # type: ignore[assignment]
    return d, loop


def enable(d: service.Daemon, loop: FakeLoop) -> None:
    reply = json.loads(d._handle_line(b'{"cmd": "enable"}'))
    assert reply["ok"], reply
    loop.status[0]["cycle"]["state"] = State.ENABLED
    loop.status[0]["measurement"]["drive_state"] = cia402.OPERATION_ENABLED


def latch(loop: FakeLoop, fault: Fault) -> None:
    loop.status[0]["cycle"]["state"] = State.FAULT
    loop.status[0]["cycle"]["fault_code"] = fault
    loop.push(Event.FAULT, int(fault), 0.2, 0, 0.17)


def test_the_marker_stays_while_a_fault_brakes_and_goes_once_the_drive_is_torque_free(
    tmp_path: Path,
) -> None:
    """A FAULT brakes the leg with torque on (QUICK STOP ACTIVE): a kill -9 then is an
    unclean end at the next start. The marker goes with the cycle's TORQUE_OFF only."""
    d, loop = served(tmp_path)
    enable(d, loop)
    assert (tmp_path / persist.TORQUE_MARKER).exists()
    latch(loop, Fault.TRACKING_ERROR)
    loop.push(Event.STATE, State.RUNNING, float(State.FAULT))
    d._pump_events()
    fault = json.loads((tmp_path / persist.FAULT_FILE).read_text())
    assert fault["reason"] == "tracking_error" and fault["loop_time_s"] == 1.0
    assert (tmp_path / persist.TORQUE_MARKER).exists()  # braking: torque on
    assert d.state is not None
    d.state.close()  # kill -9 now: the next start records the unclean end beside the fault
    again = daemon(tmp_path)._open_state_dir()
    assert again is not None and again["reason"] == "tracking_error"
    assert [f["reason"] for f in again["also"]] == ["unclean_shutdown"]

    d, loop = served(tmp_path / "2")
    enable(d, loop)
    latch(loop, Fault.TRACKING_ERROR)
    d._pump_events()
    loop.push(Event.TORQUE_OFF, 1, float(cia402.SWITCH_ON_DISABLED))
    d._pump_events()
    assert not (tmp_path / "2" / persist.TORQUE_MARKER).exists()
    assert d.shutdown() == service.EXIT_OK


def test_a_torque_off_of_an_earlier_enable_leaves_a_later_enables_marker(tmp_path: Path) -> None:
    d, loop = served(tmp_path)
    enable(d, loop)
    loop.status[0]["cycle"]["state"] = State.READY
    loop.status[0]["cycle"]["enables"] = 1
    d._pump_events()
    loop.push(Event.TORQUE_OFF, 1, float(cia402.SWITCHED_ON))  # sent before the second enable
    enable(d, loop)  # pumps the earlier TORQUE_OFF itself, before writing the marker
    loop.push(Event.TORQUE_OFF, 1, float(cia402.SWITCHED_ON))  # a late copy of it
    d._pump_events()
    assert (tmp_path / persist.TORQUE_MARKER).exists()
    loop.push(Event.TORQUE_OFF, 2, float(cia402.SWITCHED_ON))
    d._pump_events()
    assert not (tmp_path / persist.TORQUE_MARKER).exists()


def test_a_start_up_that_faults_on_its_own_keeps_the_last_runs_fault_first(
    tmp_path: Path,
) -> None:
    """fault.json of the last run (not reset), then the cycle's own FAULT at start-up: the old
    fault stays first, the new one is in ``also``; the status shows both."""
    state = StateDir(tmp_path)
    old = {"fault_code": int(Fault.ANGLE_LIMIT), "reason": "angle_limit", "text": "old"}
    state.write_fault(old)
    state.close()
    d, loop = served(tmp_path)
    latch(loop, Fault.DRIVE_HEARTBEAT_LOST)
    d._pump_events()
    on_disk = json.loads((tmp_path / persist.FAULT_FILE).read_text())
    assert (on_disk["reason"], on_disk["text"]) == ("angle_limit", "old")
    assert [f["reason"] for f in on_disk["also"]] == ["drive_heartbeat_lost"]
    d._restore_fault(on_disk)  # the cycle is in FAULT already: nothing to restore
    fault = d.status()["fault"]
    assert fault["reason"] == "drive_heartbeat_lost"
    assert fault["first"] == {"reason": "angle_limit", "text": "old", "time_utc": None}
    # a reset done clears them all
    loop.push(Event.STATE, State.RESETTING, float(State.READY))
    d._pump_events()
    assert not (tmp_path / persist.FAULT_FILE).exists()


def test_a_shutdown_that_leaves_the_drive_enabled_keeps_the_marker_and_exits_3(
    tmp_path: Path,
) -> None:
    """SHUTTING_DOWN gave up on a drive still in OPERATION ENABLED (the cycle sends no
    TORQUE_OFF, test_stages): STOPPED, but the marker stays and the exit status says so."""
    d, loop = served(tmp_path)
    enable(d, loop)
    loop.status[0]["cycle"]["state"] = State.STOPPED
    loop.push(Event.STATE, State.SHUTTING_DOWN, float(State.STOPPED))
    assert d.shutdown() == service.EXIT_TORQUE_NOT_OFF == 3
    assert (tmp_path / persist.TORQUE_MARKER).exists()
    fault = daemon(tmp_path)._open_state_dir()
    assert fault is not None and fault["reason"] == "unclean_shutdown"


def test_the_fault_latched_is_written_and_a_reset_done_removes_it(tmp_path: Path) -> None:
    d = daemon(tmp_path)
    assert d._open_state_dir() is None
    assert d.state is not None
    d.state.mark_torque_on(os.getpid())
    d._persist_fault(int(Fault.TRACKING_ERROR), 0.2, 0, 0.17, 12.5)
    fault = d.state.read_fault()
    assert fault is not None and fault["reason"] == "tracking_error"
    assert fault["loop_time_s"] == 12.5 and fault["time_utc"].endswith("Z")
    assert d.state.read_marker() is not None  # the torque is not off yet (TORQUE_OFF)
    d._persist_state(State.FAULT, State.RESETTING)
    assert d.state.read_fault() is not None  # a reset under way is not a reset done
    d._persist_state(State.RESETTING, State.READY)
    assert d.state.read_fault() is None
