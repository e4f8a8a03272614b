"""Bus-test helpers shared by the simulator's tests and the daemon's integration tests.

* :func:`unique_bus_spec`: the bus of one test. ``$KNEECTL_TEST_BUS`` (e.g.
  ``socketcan:vcan0``, where every test shares the one bus: run them one at a time), else a
  udp_multicast group no other test of any process on this machine uses at the same time.
* :func:`sync_period_s`: the SYNC period of bus tests, ``$KNEECTL_TEST_PERIOD_S`` (default
  0.001 s), so a slow VM can run the same tests at a longer period.
* :func:`running_firmware_sim`: firmware_sim as a subprocess on a bus, yielded once both
  nodes' boot-up messages were seen on that bus (within ``$KNEECTL_TEST_BOOT_TIMEOUT_S``,
  default 60 s), and always stopped (SIGTERM, then SIGKILL) when the block ends, failing or
  not. Its cycle is pinned to :func:`bench_cpu`, the CPU of the daemon's cycle in the
  integration tests (``daemon.cpu``), unless the test gives ``--cpu`` itself.
* :func:`bench_cpu`: ``$KNEECTL_TEST_CPU``, default ``firmware_sim.cpus.shared_cpu()`` (this
  process's last CPU; -1, not pinned, on one CPU): a stall of that CPU stops master and
  drive together, as a host's stall does with real firmware (firmware_sim/cpus.py says why).
* :func:`threads_pinned_to`: the threads of a process pinned to one CPU alone.
* :class:`FrameRecorder`: a python-can listener that keeps every frame with its arrival time.

Open test buses with :func:`open_test_bus` (``firmware_sim.bus.open_bus``): on udp_multicast a
plain ``can.Bus`` hears every group of the port, i.e. every other test running at the time.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import can

from firmware_sim.bus import BusSpec, open_bus, parse_bus_spec
from firmware_sim.cpus import cpu_refusal, shared_cpu
from kneectl.bus.nmt import wait_for_bootups

__all__ = [
    "ENV_BOOT_TIMEOUT",
    "ENV_BUS",
    "ENV_CPU",
    "ENV_PERIOD",
    "REPO_ROOT",
    "Frame",
    "FrameRecorder",
    "SimProcess",
    "StartSim",
    "bench_cpu",
    "open_test_bus",
    "running_firmware_sim",
    "sync_period_s",
    "threads_pinned_to",
    "unique_bus_spec",
]

ENV_BUS = "KNEECTL_TEST_BUS"
ENV_PERIOD = "KNEECTL_TEST_PERIOD_S"
ENV_CPU = "KNEECTL_TEST_CPU"  # -1: neither cycle pinned
REPO_ROOT = Path(__file__).resolve().parent.parent
ENV_BOOT_TIMEOUT = "KNEECTL_TEST_BOOT_TIMEOUT_S"  # e.g. 900 in an emulated VM
BOOT_TIMEOUT_S = 60.0
STOP_TIMEOUT_S = 10.0
WARM_TIMEOUT_S = 1800.0  # a cold numba cache: a minute or two here, far longer in a VM

_used: set[str] = set()
_AVOID = {"239.74.163.1", "239.74.163.2"}  # etc/kneectl.yaml's bus, python-can's default


def sync_period_s() -> float:
    text = os.environ.get(ENV_PERIOD, "")
    period = float(text) if text else 0.001
    if not 1e-4 <= period <= 1.0:
        raise ValueError(f"{ENV_PERIOD}={text!r}: expected a period in [0.0001, 1] s")
    return period


def bench_cpu() -> int:
    """The CPU of both cycles in bus tests (see the module docstring)."""
    text = os.environ.get(ENV_CPU, "")
    if not text:
        return shared_cpu()
    try:
        cpu = int(text)
    except ValueError:
        raise ValueError(f"{ENV_CPU}={text!r}: expected a CPU number, or -1") from None
    refusal = cpu_refusal(cpu)
    if refusal is not None:
        raise ValueError(f"{ENV_CPU}={text!r}: {refusal}")
    return cpu


def threads_pinned_to(pid: int, cpu: int) -> list[int]:
    """The threads of process ``pid`` that may run on ``cpu`` and nowhere else."""
    tids = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
    return [t for t in tids if os.sched_getaffinity(t) == {cpu}]


def unique_bus_spec() -> BusSpec:
    """The bus for one test (see the module docstring)."""
    text = os.environ.get(ENV_BUS)
    if text:
        return parse_bus_spec(text)
    while True:
        # 24 random bits, none used twice in this process: groups of tests that run at the
        # same time (in this process or another) differ. Not the pid: with pid_max 32768
        # here pids come round again within a busy hour, and a simulator a killed run left
        # behind keeps sending to its group (seen: another run's SYNC and TPDOs in a fresh
        # listener); nor a counter of 8 bits, which a full suite wraps.
        n = int.from_bytes(os.urandom(3), "big")
        group = f"239.{(n >> 16) & 0xFF}.{(n >> 8) & 0xFF}.{n & 0xFF}"
        if group not in _AVOID and group not in _used:
            _used.add(group)
            return BusSpec("udp_multicast", group)


def open_test_bus(spec: BusSpec) -> can.BusABC:
    return open_bus(spec)


@dataclass(frozen=True, slots=True)
class Frame:
    cob_id: int
    data: bytes
    time_s: float  # time.monotonic() on arrival in this process
    # the kernel's receive stamp (python-can's msg.timestamp: SO_TIMESTAMP(NS) on socketcan
    # and udp_multicast; wall clock, for differences only): unlike time_s, not late when this
    # process's listener thread is
    wire_time_s: float = math.nan


class FrameRecorder(can.Listener):
    """Every frame seen on the bus (standard frames, not error frames), in order."""

    def __init__(self) -> None:
        self._frames: list[Frame] = []
        self.errors = 0
        self._cond = threading.Condition()

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_error_frame or msg.is_extended_id:
            return
        frame = Frame(msg.arbitration_id, bytes(msg.data), time.monotonic(), msg.timestamp)
        with self._cond:
            self._frames.append(frame)
            self._cond.notify_all()

    def on_error(self, exc: Exception) -> None:
        """A datagram that is no frame (fuzzing sends them): count it, keep listening (a
        listener without on_error lets python-can's Notifier thread die on it)."""
        self.errors += 1

    def mark(self) -> int:
        """A position: frames after it are the ones that came later."""
        with self._cond:
            return len(self._frames)

    def frames(self, cob_id: int | None = None, since: int = 0) -> list[Frame]:
        with self._cond:
            chosen = self._frames[since:]
        return [f for f in chosen if cob_id is None or f.cob_id == cob_id]

    def wait_for(
        self, match: Callable[[Frame], bool], timeout_s: float, since: int = 0
    ) -> Frame | None:
        """The first frame after ``since`` that matches, waiting up to ``timeout_s``."""
        end = time.monotonic() + timeout_s
        checked = since
        with self._cond:
            while True:
                for frame in self._frames[checked:]:
                    if match(frame):
                        return frame
                checked = len(self._frames)
                left = end - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)


@dataclass
class SimProcess:
    spec: BusSpec
    proc: subprocess.Popen[bytes]
    log_path: Path

    def log(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    @property
    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = STOP_TIMEOUT_S) -> int:
        """Signal the process and wait; SIGKILL if it does not end. Its exit status."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                return self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        return self.proc.wait(timeout_s)


StartSim = Callable[..., SimProcess]  # the start_firmware_sim fixture


def _command(args: Sequence[str]) -> list[str]:
    return [sys.executable, "-m", "firmware_sim", *args]


_warmed: list[bool] = []


def warm_numba_cache() -> None:
    """Once per process: compile the daemon's and firmware_sim's cycles into numba's cache
    (tools/warm_numba_cache.py), so that no start-up in a test waits for a compiler (a cold
    cache takes longer than a boot timeout). Quick when the cache is warm. Not where
    ``$KNEECTL_TEST_BOOT_TIMEOUT_S`` is set: a slow VM's runner warms the cache itself
    (tools/vcan-vm, docs/vcan.md), and there a second warm-up would take minutes."""
    if not _warmed and not os.environ.get(ENV_BOOT_TIMEOUT):
        subprocess.run(
            [sys.executable, str(REPO_ROOT / "tools" / "warm_numba_cache.py")],
            check=True, cwd=REPO_ROOT, timeout=WARM_TIMEOUT_S, stdout=subprocess.DEVNULL,
        )
        _warmed.append(True)


@contextmanager
def running_firmware_sim(
    spec: BusSpec,
    *args: str,
    log_path: Path,
    boot_nodes: Sequence[int] = (1, 2),
    boot_timeout_s: float | None = None,
) -> Iterator[SimProcess]:
    """firmware_sim on ``spec`` (extra command-line ``args``), yielded after the boot-up
    message (0x700 + id, data 00) of every node in ``boot_nodes`` was seen on the bus; it is
    stopped however the block ends. Its stdout and stderr go to ``log_path``."""
    if boot_timeout_s is None:
        boot_timeout_s = float(os.environ.get(ENV_BOOT_TIMEOUT) or BOOT_TIMEOUT_S)
    warm_numba_cache()
    watcher = open_test_bus(spec)
    log = log_path.open("wb")
    pin = () if "--cpu" in args else ("--cpu", str(bench_cpu()))
    proc = subprocess.Popen(
        _command(["--bus", str(spec), *pin, *args]),
        stdout=log,
        stderr=subprocess.STDOUT,
        cwd=REPO_ROOT,
    )
    sim = SimProcess(spec, proc, log_path)
    try:
        silent = wait_for_bootups(watcher, boot_nodes, boot_timeout_s, lambda: sim.alive)
        watcher.shutdown()
        if silent:
            raise RuntimeError(
                f"firmware_sim on {spec} did not boot (no boot-up from node "
                f"{', '.join(map(str, sorted(silent)))}, exit status {proc.poll()}); its "
                f"output:\n{sim.log()}"
            )
        yield sim
    finally:
        watcher.shutdown()
        sim.stop()
        log.close()
