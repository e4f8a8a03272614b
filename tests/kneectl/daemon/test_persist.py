"""The state directory (kneectl/daemon/persist.py) and what the daemon makes of it at start-up:
a fault or a torque marker of the last run means FAULT; anything unreadable refuses the start."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from kneectl.bus.spec import BusSpec
from kneectl.config import load_config
from kneectl.daemon import persist, service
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


def test_a_fault_and_a_marker_keep_the_fault(tmp_path: Path) -> None:
    state = StateDir(tmp_path)
    state.write_fault({"fault_code": int(Fault.ANGLE_LIMIT), "reason": "angle_limit"})
    state.mark_torque_on(1)
    state.close()
    fault = daemon(tmp_path)._open_state_dir()
    assert fault is not None and fault["reason"] == "angle_limit"
    assert not (tmp_path / persist.TORQUE_MARKER).exists()


def test_the_fault_latched_is_written_and_a_clean_torque_off_removes_the_marker(
    tmp_path: Path,
) -> None:
    from kneectl.daemon.layout import State

    d = daemon(tmp_path)
    assert d._open_state_dir() is None
    assert d.state is not None
    d.state.mark_torque_on(os.getpid())
    d._persist_fault(int(Fault.TRACKING_ERROR), 0.2, 0, 0.17, 12.5)
    fault = d.state.read_fault()
    assert fault is not None and fault["reason"] == "tracking_error"
    assert fault["loop_time_s"] == 12.5 and fault["time_utc"].endswith("Z")
    assert d.state.read_marker() is None  # the fault file says more than the marker
    d._persist_state(State.FAULT, State.RESETTING)
    assert d.state.read_fault() is not None  # a reset under way is not a reset done
    d._persist_state(State.RESETTING, State.READY)
    assert d.state.read_fault() is None
    d.state.mark_torque_on(os.getpid())
    d._persist_state(State.DISABLING, State.READY)
    assert d.state.read_marker() is None
