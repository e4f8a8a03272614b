"""The daemon as a real process for integration tests, next to firmware_sim on a bus.

:func:`running_daemon` starts ``kneectl run`` on the test's bus with a config derived from
etc/kneectl.yaml (the loop period from ``$KNEECTL_TEST_PERIOD_S``, timeouts scaled with it),
waits for the control socket to answer, and always stops it (SIGTERM, then SIGKILL).
:class:`BusWatch` records the bus and writes firmware_sim's fault-injection object 0x5F00
by SDO, like a person with any CANopen tool would.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import canopen
import pytest
from canopen.objectdictionary import import_od

from kneectl.bus.spec import BusSpec
from kneectl.config import (
    BENCH_PROFILE,
    LOST_DETECTION_MAX_S,
    edited_yaml,
    load_config,
    most_lost_cycles,
    profile_changes,
)
from kneectl.daemon.cli import daemon_argv
from kneectl.daemon.client import Client, DaemonUnavailableError
from tests.busutil import (
    ENV_BOOT_TIMEOUT,
    REPO_ROOT,
    Frame,
    FrameRecorder,
    bench_cpu,
    open_test_bus,
    sync_period_s,
)

# a cold numba cache compiles the cycle first; an emulated VM imports slowly (docs/vcan.md)
START_TIMEOUT_S = float(os.environ.get(ENV_BOOT_TIMEOUT, "90"))
STOP_TIMEOUT_S = 15.0

DRIVE_TPDO1, DRIVE_RPDO1, DRIVE_EMCY, SYNC, MASTER_HEARTBEAT = 0x181, 0x201, 0x081, 0x080, 0x77F
FAULT_OBJECT = 0x5F00
EDS = {
    1: REPO_ROOT / "firmware_sim" / "eds" / "epos4.eds",
    2: REPO_ROOT / "firmware_sim" / "eds" / "angle_sensor.eds",
}
FAULT_ENTRIES: dict[int, Any] = {
    node: import_od(str(path), node)[FAULT_OBJECT] for node, path in EDS.items()
}


FAST_PERIOD_MAX_S = 0.002


def slow_period_gains(period_s: float) -> dict[str, float]:
    """Controller gains for a loop far slower than the exoskeleton's (the VM's 50 ms,
    docs/vcan.md): the shipped c1 = 40/s and Γ = 4000 make the sampled loop unstable at
    50 ms (c1·T = 2). These hold the leg still (checked: the daemon tests that hold, at
    50 ms on udp here); they cannot track motion: see ``needs_fast_loop``."""
    return {
        "controller.c1_per_s": 3.0,
        "controller.c2_nms_per_rad": 15.0,
        "controller.adaptation_gain": 200.0,
        "controller.tau2_s": 2.0 * period_s,
    }


# With a cycle of bus delay at 50 ms, a loop stable enough to hold is too slow to follow a
# jog or a gait within the 10° tracking limit (measured here at 50 ms on udp: jogs at
# 40-60 °/s tripped tracking_error at 11-17° for c1 = 3-10/s, c2 = 15-20 N·m·s/rad, while
# faster gains oscillated). Tests whose subject is motion skip at such periods.
needs_fast_loop = pytest.mark.skipif(
    sync_period_s() > FAST_PERIOD_MAX_S,
    reason=f"tracks motion: needs a loop period of at most {FAST_PERIOD_MAX_S} s "
    "(daemon_util.needs_fast_loop says what was measured)",
)


def tolerant(timing: dict[str, Any]) -> dict[str, Any]:
    """``timing`` where the bench profile does not tolerate more: where both set a key, the
    larger value (at a slow test period the scaled timeout is the larger one)."""
    bench = profile_changes(BENCH_PROFILE)
    return {key: max(value, bench[key]) if key in bench else value for key, value in timing.items()}


# heartbeat periods at a slow test period: no longer than this, so that the bench profile's
# heartbeat_lost_periods still fit the envelope's 200 ms (as many as fit)
SLOW_HEARTBEAT_MS = 50


def within_envelope(edits: dict[str, Any], period_s: float) -> dict[str, Any]:
    """The bench profile's tolerances at ``period_s`` tightened to fit the safety envelope
    (kneectl/config.py: every lost detection ≤ 200 ms): at 1 ms nothing changes; at the
    vcan stages' 5 or 50 ms, the counts are what 200 ms allows. Never looser than asked."""
    bench = profile_changes(BENCH_PROFILE)
    most = most_lost_cycles(period_s)
    out = dict(edits)
    for key in ("pdo_missing_cycles", "overruns_in_row", "window_cycles"):
        out[f"limits.{key}"] = min(bench[f"limits.{key}"], most)
    out["limits.held_cycles_max"] = min(bench["limits.held_cycles_max"], most - 1)
    window = out["limits.window_cycles"]
    for key in ("pdo_missing_in_window_max", "held_in_window_max",
                "encoder_disagreement_in_window_max"):
        out[f"limits.{key}"] = min(bench[f"limits.{key}"], window - 1)
    # not in the bench profile: the shipped values, held to the envelope and the window
    # where the period is long (the VM's 50 ms: 4 cycles; kneectl/config.py refuses the rest)
    shipped = load_config()
    for key in ("torque_following_cycles", "encoder_disagreement_cycles"):
        given = out.get(f"limits.{key}", bench.get(f"limits.{key}"))
        out[f"limits.{key}"] = min(given or getattr(shipped.limits, key), most)
    reversals = "limits.torque_reversals_in_window_max"
    given = out.get(reversals, bench.get(reversals))
    out[reversals] = min(given or shipped.limits.torque_reversals_in_window_max, window - 1)
    torque_free = "daemon.fault_torque_free_s"
    given_s = out.get(torque_free, bench.get(torque_free))
    out[torque_free] = min(given_s or shipped.daemon.fault_torque_free_s, LOST_DETECTION_MAX_S)
    for key in ("daemon.drive_heartbeat_ms", "daemon.sensor_heartbeat_ms",
                "bus.heartbeat_period_ms"):
        out[key] = min(out[key], max(10, SLOW_HEARTBEAT_MS))
    heartbeat_ms = max(out["daemon.drive_heartbeat_ms"], out["daemon.sensor_heartbeat_ms"])
    out["limits.heartbeat_lost_periods"] = min(
        bench["limits.heartbeat_lost_periods"],
        math.floor(LOST_DETECTION_MAX_S * 1000 / heartbeat_ms),
    )
    out["daemon.drive_heartbeat_consumer_ms"] = min(
        out["daemon.drive_heartbeat_consumer_ms"], round(LOST_DETECTION_MAX_S * 1000)
    )
    return out


def heartbeat_ms_at(period_s: float) -> int:
    """The master's and the nodes' heartbeat period at the test period: the exoskeleton's
    10 ms scaled with it, at most SLOW_HEARTBEAT_MS."""
    return min(max(10, round(10 * period_s / 0.001)), max(10, SLOW_HEARTBEAT_MS))


def exoskeleton_consumer_ms(period_s: float) -> int:
    """The drive's heartbeat consumer of etc/kneectl.yaml (50 ms) as a test at ``period_s``
    may run it: at the vcan stages' slow periods the master's heartbeat is up to
    SLOW_HEARTBEAT_MS (50 ms) and the consumer must be longer than that (kneectl/config.py),
    so there it is two of those periods (100 ms at 5 ms), within the envelope's 200 ms."""
    shipped = load_config().daemon.drive_heartbeat_consumer_ms
    return min(max(shipped, 2 * heartbeat_ms_at(period_s)), round(LOST_DETECTION_MAX_S * 1000))


def loosest_lost_detections(period_s: float, heartbeat_ms: int = 10) -> dict[str, Any]:
    """Every lost detection at the most the safety envelope allows (200 ms) at this period:
    for runs whose subject is not this machine's stalls (the soak, tools/starve_sim.py)."""
    most = most_lost_cycles(period_s)
    window = min(62, most)
    return {
        "limits.pdo_missing_cycles": most,
        "limits.overruns_in_row": most,
        "limits.held_cycles_max": most - 1,
        "limits.window_cycles": window,
        "limits.pdo_missing_in_window_max": window - 1,
        "limits.held_in_window_max": window - 1,
        "limits.heartbeat_lost_periods": math.floor(LOST_DETECTION_MAX_S * 1000 / heartbeat_ms),
    }


def daemon_config(tmp_path: Path, edits: dict[str, Any] | None = None) -> Path:
    """The bench profile (etc/kneectl-bench.yaml: etc/kneectl.yaml tolerant of this machine's
    stalls) at the test period (timeouts scaled with it), with ``edits`` on top; its path."""
    period = sync_period_s()
    scale = period / 0.001
    timing: dict[str, Any] = {
        "loop.period_s": period,
        "daemon.rx_window_s": 0.8 * period,
        "daemon.state_timeout_s": max(0.5, 500 * period),
        "daemon.boot_timeout_s": max(5.0, 5.0 * scale),
        "daemon.sdo_timeout_s": max(0.5, 0.5 * scale),
        "daemon.drive_heartbeat_ms": heartbeat_ms_at(period),
        "daemon.sensor_heartbeat_ms": heartbeat_ms_at(period),
        "daemon.drive_heartbeat_consumer_ms": max(50, round(50 * scale)),
        "bus.heartbeat_period_ms": heartbeat_ms_at(period),
        "simulator.master_heartbeat_timeout_ms": max(100, round(100 * scale)),
        "daemon.cpu": bench_cpu(),  # firmware_sim's too (tests/busutil.py)
    }
    if period > FAST_PERIOD_MAX_S:
        timing.update(slow_period_gains(period))
    if os.environ.get("KNEECTL_TEST_NO_RT"):
        timing["daemon.realtime_priority"] = 0
    out = tmp_path / "kneectl.yaml"
    out.write_text(
        edited_yaml(BENCH_PROFILE, {**within_envelope(tolerant(timing), period), **(edits or {})})
    )
    return out


@dataclass
class DaemonProcess:
    proc: subprocess.Popen[bytes]
    socket_path: str
    log_path: Path
    telemetry_dir: Path
    exit_code: int | None = None
    _client: Client | None = field(default=None, repr=False)

    def request(self, body: dict[str, Any], timeout_s: float = 5.0) -> dict[str, Any]:
        if self._client is not None:
            try:
                return self._client.request(body)
            except DaemonUnavailableError:  # closed for idling (server.IDLE_S): once more
                self.close_client()
        self._client = Client(self.socket_path, timeout_s)
        return self._client.request(body)

    def status(self) -> dict[str, Any]:
        reply = self.request({"cmd": "status"})
        assert reply["ok"], reply
        status: dict[str, Any] = reply["status"]
        return status

    def command(self, cmd: str, **args: Any) -> dict[str, Any]:
        """A command; a gait or jog detached unless ``detach=False`` is given (the tests poll
        the status at their own pace, not a keepalive's: see test_daemon_motion's lease tests)."""
        if cmd in ("gait", "jog"):
            args.setdefault("detach", True)
        return self.request({"cmd": cmd, **args})

    def wait_for(
        self, match: Callable[[dict[str, Any]], bool], timeout_s: float, what: str = "the condition"
    ) -> dict[str, Any]:
        end = time.monotonic() + timeout_s
        status = self.status()
        while not match(status):
            if time.monotonic() > end:
                raise AssertionError(
                    f"timed out after {timeout_s} s waiting for {what}; "
                    f"status: {json.dumps(status)}\n{self.log()[-3000:]}"
                )
            time.sleep(0.02)
            status = self.status()
        return status

    def wait_state(self, state: str, timeout_s: float = 10.0) -> dict[str, Any]:
        return self.wait_for(lambda s: s["state"] == state, timeout_s, f"state {state}")

    def log(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def events(self, name: str | None = None) -> list[dict[str, Any]]:
        """The daemon's JSON log lines (optionally only those with this event name)."""
        out = []
        for line in self.log().splitlines():
            try:
                entry = json.loads(line)
            except ValueError:
                continue
            if isinstance(entry, dict) and (name is None or entry.get("event") == name):
                out.append(entry)
        return out

    def telemetry_file(self) -> Path:
        files = sorted(self.telemetry_dir.glob("kneectl-*.csv"))
        assert files, f"no telemetry file in {self.telemetry_dir}"
        return files[-1]

    def close_client(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = STOP_TIMEOUT_S) -> int:
        self.close_client()
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.exit_code = self.proc.wait(timeout_s)
                return self.exit_code
            except subprocess.TimeoutExpired:
                self.proc.kill()
        self.exit_code = self.proc.wait(timeout_s)
        return self.exit_code


@contextmanager
def running_daemon(
    spec: BusSpec,
    tmp_path: Path,
    *,
    edits: dict[str, Any] | None = None,
    env: dict[str, str] | None = None,
    wait_ready: bool = True,
    state_dir: Path | None = None,
    comes_up_in: str = "READY",
    args: tuple[str, ...] = (),
) -> Iterator[DaemonProcess]:
    """``state_dir``: the fault latch's (default: tmp_path/state, so a second run in the same
    tmp_path finds the first's fault); ``comes_up_in``: the state start-up must end in;
    ``args``: added to `kneectl run`'s command line."""
    config = daemon_config(tmp_path, edits)
    socket_path = str(tmp_path / "control.sock")
    telemetry_dir = tmp_path / "telemetry"
    log_path = tmp_path / "daemon.log"
    log = log_path.open("wb")
    proc = subprocess.Popen(
        [
            *daemon_argv(config, spec, socket_path, telemetry_dir, state_dir or tmp_path / "state"),
            *args,
        ],
        stdout=log,
        stderr=subprocess.STDOUT,
        cwd=REPO_ROOT,
        env={**os.environ, **(env or {})},
    )
    daemon = DaemonProcess(proc, socket_path, log_path, telemetry_dir)
    try:
        end = time.monotonic() + START_TIMEOUT_S
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"kneectl run exited with {proc.returncode}:\n{daemon.log()}")
            try:
                status = daemon.status()
            except (DaemonUnavailableError, OSError):
                daemon.close_client()
                status = None
            if status is not None and (not wait_ready or status["state"] in ("READY", "FAULT")):
                break
            if time.monotonic() > end:
                raise RuntimeError(
                    f"kneectl run did not come up in {START_TIMEOUT_S} s:\n{daemon.log()}"
                )
            time.sleep(0.05)
        if wait_ready and status is not None and status["state"] != comes_up_in:
            raise RuntimeError(
                f"kneectl run came up in {status['state']}: {status['fault']}\n{daemon.log()}"
            )
        yield daemon
    finally:
        daemon.stop()
        log.close()


RECORDER_RCVBUF_BYTES = 4 << 20
SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)  # Linux


def _deepen_receive_queue(bus: can.BusABC) -> None:
    """A recorder must see every frame: on udp the default receive queue holds ~256
    datagrams (docs/vcan.md), 50 ms of this bus. One recording of the tracking-error trip
    (tools/fault_matrix.py, 1 of 3 runs) had no quick stop in it while the daemon reported
    the fault; a queue overflow in the busy pytest process is the likely cause. SocketCAN's
    queue is left as it is."""
    sock = getattr(getattr(bus, "_multicast", None), "_socket", None)
    if isinstance(sock, socket.socket):
        try:  # as root past net.core.rmem_max, which caps SO_RCVBUF silently
            sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, RECORDER_RCVBUF_BYTES)
        except PermissionError:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECORDER_RCVBUF_BYTES)


class BusWatch:
    """A recorder of every frame, and an SDO client for firmware_sim's fault injection."""

    def __init__(self, spec: BusSpec) -> None:
        self.bus = open_test_bus(spec)
        _deepen_receive_queue(self.bus)
        self.recorder = FrameRecorder()
        self.network = canopen.Network(self.bus)
        self.network.listeners.append(self.recorder)  # type: ignore[arg-type]
        self.network.connect()
        self.nodes: dict[int, canopen.RemoteNode] = {}

    def node(self, node_id: int) -> canopen.RemoteNode:
        if node_id not in self.nodes:
            node = canopen.RemoteNode(node_id, canopen.ObjectDictionary())  # type: ignore[no-untyped-call]
            node.sdo.RESPONSE_TIMEOUT = 1.0
            node.sdo.MAX_RETRIES = 3  # a datagram lost on a loaded machine: ask again
            self.network.add_node(node)
            self.nodes[node_id] = node
        return self.nodes[node_id]

    def inject(self, node_id: int, subindex: int, value: int | float) -> None:
        """Write firmware_sim's 0x5F00:subindex, encoded as the node's EDS says (as a person
        with any CANopen tool and the EDS would)."""
        entry = FAULT_ENTRIES[node_id][subindex]
        self.node(node_id).sdo.download(FAULT_OBJECT, subindex, entry.encode_raw(value))

    def frames(self, cob_id: int | None = None, since: int = 0) -> list[Frame]:
        return self.recorder.frames(cob_id, since)

    def mark(self) -> int:
        return self.recorder.mark()

    def close(self) -> None:
        self.network.disconnect()


@contextmanager
def watching(spec: BusSpec) -> Iterator[BusWatch]:
    watch = BusWatch(spec)
    try:
        yield watch
    finally:
        watch.close()


def controlword(frame: Frame) -> int:
    return int.from_bytes(frame.data[0:2], "little")


def rpdo_torque_permille(frame: Frame) -> int:
    return int.from_bytes(frame.data[2:4], "little", signed=True)


def drive_statusword(frame: Frame) -> int:
    return int.from_bytes(frame.data[0:2], "little")


def drive_torque_permille(frame: Frame) -> int:
    return int.from_bytes(frame.data[6:8], "little", signed=True)


__all__ = ["BusWatch", "DaemonProcess", "daemon_config", "running_daemon", "watching"]
