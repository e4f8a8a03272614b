"""Telemetry: the cycle's ring cut into trials, within a disk budget (kneectl/trials.py).

The writer thread drains the ring (kneectl/daemon/layout.py) every ``DRAIN_PERIOD_S`` and
sorts its rows by their state column:

- a trial opens at the first row of ENABLING (or any state with torque on) and takes every
  row until the state is READY again (``disable``), or one second after FAULT (the quick
  stop is in it), or the daemon stops; its rows go raw into ``<run>-tNN.npy`` and, when it
  ends, a process of its own packs them into ``<run>-tNN.parquet``;
- idle rows (READY, STARTING, FAULT after that second, RESETTING) are kept at 10 Hz, as
  CSV lines in the run's ``<run>.csv``.

The service hands the writer the cycle's events (``note_events``: faults, gait cycles,
motions done) and the requests it accepted (``note_request``: the gait's speed and cycles),
which go into the trial's sidecar. The cycle never waits for the writer: a full ring drops
the sample and counts it (status ``telemetry_drops``). The writer never fills the disk: the
oldest trials go first when the directory would pass ``telemetry.max_total_mb``, and when the
present trial alone would, it stops writing (counted, ``budget_dropped_rows``).
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from kneectl import __version__, trials
from kneectl.config import Config
from kneectl.daemon.engine import ControlLoop
from kneectl.daemon.layout import (
    COMMAND_NAMES,
    MOTION_NAMES,
    RESULT_ACCEPTED,
    STATE_NAMES,
    TELEMETRY_COLUMNS,
    TELEMETRY_TABLE,
    Event,
    State,
)
from kneectl.daemon.safety import describe_fault

__all__ = ["TelemetryWriter", "run_name"]

DRAIN_PERIOD_S = 0.05
FLUSH_PERIOD_S = 0.5
ROOM_BYTES = 1 << 20  # written between two looks at the directory
WRITER_NICE = 10
PACKER_NICE = 19
IDLE_PERIOD_S = 0.1  # the idle heartbeat: 10 Hz
FAULT_TAIL_S = 1.0  # a trial keeps the first second of FAULT: the quick stop and the run-out
EVENT_GRACE_S = 0.5  # a trial's sidecar waits this long for the events of its last rows
# at shutdown, for the packer still running: within the unit's TimeoutStopSec (10 s) after
# the run-out and the quick stop; what is not packed by then stays as .npy (readable), and the
# next start packs it
PACK_WAIT_S = 4.0
MIN_FREE_BYTES = 64 << 20  # leave the file system this much, whatever the budget says

TORQUE_STATES = frozenset(
    {State.ENABLING, State.ENABLED, State.RUNNING, State.STOPPING, State.DISABLING}
)
ROW_FORMAT = ",".join(column.format for column in TELEMETRY_TABLE)


def run_name(started: float | None = None) -> str:
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(started or time.time()))
    return f"kneectl-{stamp}-{os.getpid()}"


def config_document(cfg: Config) -> dict[str, Any]:
    doc: dict[str, Any] = asdict(cfg)
    return doc


def config_hash(doc: dict[str, Any]) -> str:
    text = json.dumps(doc, sort_keys=True, separators=(",", ":"), default=str)
    return "sha256:" + hashlib.sha256(text.encode()).hexdigest()


class _Trial:
    def __init__(self, base: Path, index: int, first: np.void, run: str, cfg: Config) -> None:
        self.base = base
        self.path = base.with_suffix(".npy")
        self.file = self.path.open("wb", buffering=1 << 20)
        self.file.write(trials.npy_header(0))
        self.rows = 0
        self.dropped_rows = 0
        self.fault_since: float | None = None
        self.t0 = float(first["t_s"])
        self.t1 = self.t0
        self.first_cycle = int(first["cycle"])
        doc = config_document(cfg)
        self.info: dict[str, Any] = {
            "trial": base.name,
            "run": run,
            "index": index,
            "version": __version__,
            "subject": {
                "label": cfg.telemetry.subject,
                "worn": cfg.wearer.worn,
                "height_m": cfg.wearer.height_m,
                "mass_kg": cfg.wearer.mass_kg,
            },
            "start_unix": time.time(),
            "start_utc": _utc(time.time()),
            "start_loop_s": self.t0,
            "period_s": cfg.loop.period_s,
            "config_hash": config_hash(doc),
            "config": doc,
            "format": "npy",
            "motions": [],
            "faults": [],
        }
        trials.write_json(trials.sidecar_path(base), self.info)

    def write(self, rows: np.ndarray) -> None:
        if len(rows):
            self.file.write(rows.tobytes())
            self.rows += len(rows)
            self.t1 = float(rows["t_s"][-1])

    def close(self, reason: str) -> None:
        self.file.flush()
        self.file.seek(0)
        self.file.write(trials.npy_header(self.rows))
        self.file.flush()
        os.fsync(self.file.fileno())
        self.file.close()
        now = time.time()
        self.info.update(
            end_unix=now,
            end_utc=_utc(now),
            end_loop_s=self.t1,
            duration_s=round(self.t1 - self.t0, 6),
            end_reason=reason,
            rows=self.rows,
            budget_dropped_rows=self.dropped_rows,
        )


def _utc(t: float) -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t))


class TelemetryWriter:
    """Drains the cycle's ring into ``directory`` on its own thread."""

    def __init__(self, loop: ControlLoop, directory: Path, cfg: Config) -> None:
        self.loop = loop
        self.cfg = cfg
        self.directory = directory
        directory.mkdir(parents=True, exist_ok=True)
        self.run = run_name()
        self.path = directory / f"{self.run}.csv"  # the idle heartbeat
        self._idle = self.path.open("w", encoding="ascii", buffering=1 << 16)
        self._idle.write(",".join(TELEMETRY_COLUMNS) + "\n")
        self._idle.flush()
        self.budget_bytes = int(cfg.telemetry.max_total_mb * 1e6)
        self.idle_every = max(1, round(IDLE_PERIOD_S / cfg.loop.period_s))
        self.rows_written = 0
        self.idle_rows_dropped = 0
        self.trial: _Trial | None = None
        self.trials_deleted: list[Path] = []
        self._trial_count = 0
        self._closing: list[tuple[float, _Trial]] = []  # ended, waiting for their events
        self._packer: subprocess.Popen[bytes] | None = None  # one at a time
        self._to_pack: list[Path] = []
        self._lock = threading.Lock()  # the events and requests from the service's thread
        self._events: list[dict[str, Any]] = []
        self._requests: list[dict[str, Any]] = []
        self._room = 0  # bytes that may still be written before the next budget check
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="kneectl-telemetry", daemon=True)
        self._pack_leftovers()

    @property
    def trial_path(self) -> Path | None:
        trial = self.trial
        return trial.path if trial is not None else None

    def start(self) -> None:
        self._thread.start()

    # --- from the service's thread ---------------------------------------------------------

    def note_events(self, rows: np.ndarray) -> None:
        """The cycle's events as the service drained them (for the trials' sidecars)."""
        out = []
        for row in rows:
            kind = int(row["kind"])
            t_s = float(row["t_s"])
            a, b, c, d = int(row["a"]), float(row["b"]), int(row["c"]), float(row["d"])
            if kind == Event.FAULT:
                out.append({"kind": "fault", "t_s": t_s, **describe_fault(a, b, c, d)})
            elif kind == Event.GAIT_CYCLE:
                out.append(
                    {
                        "kind": "gait_cycle",
                        "t_s": t_s,
                        "cycle": a,
                        "max_abs_error_deg": round(float(np.degrees(b)), 5),
                    }
                )
            elif kind == Event.MOTION_DONE:
                out.append(
                    {
                        "kind": "motion_done",
                        "t_s": t_s,
                        "motion": MOTION_NAMES.get(a),
                        "final_abs_error_deg": round(float(np.degrees(b)), 5),
                    }
                )
            elif kind == Event.COMMAND and int(b) == RESULT_ACCEPTED:
                out.append(
                    {
                        "kind": "command",
                        "t_s": t_s,
                        "command": COMMAND_NAMES.get(a),
                        "state": STATE_NAMES[c],
                    }
                )
        if out:
            with self._lock:
                self._events.extend(out)

    def note_request(self, cmd: str, args: dict[str, Any], cycle_s: float | None) -> None:
        """An accepted gait or jog (its loop time is that of its COMMAND event)."""
        with self._lock:
            self._requests.append(
                {"kind": cmd, **args, "cycle_s": cycle_s, "utc": _utc(time.time())}
            )

    # --- the writer's thread ---------------------------------------------------------------

    def _run(self) -> None:
        # Never urgent (the ring holds daemon.telemetry_ring_s of samples): let anything
        # else on the machine go first.
        with contextlib.suppress(OSError):
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), WRITER_NICE)
        last_flush = time.monotonic()
        while not self._stop.wait(DRAIN_PERIOD_S):
            self._take(self.loop.drain_telemetry())
            self._finish_due(time.monotonic())
            if time.monotonic() - last_flush >= FLUSH_PERIOD_S:
                self._idle.flush()
                if self.trial is not None:
                    self.trial.file.flush()
                last_flush = time.monotonic()

    def _take(self, rows: np.ndarray) -> None:
        """Rows into the open trial or the idle heartbeat, in order, split at each change of
        the trial's state."""
        if not len(rows):
            return
        state = rows["state"]
        start = 0
        while start < len(rows):
            trial = self.trial
            if trial is None:
                on = np.isin(state[start:], list(TORQUE_STATES))
                stop = start + (int(np.argmax(on)) if on.any() else len(on))
                self._idle_rows(rows[start:stop])
                if stop < len(rows):
                    self._open(rows[stop])
                start = stop
                continue
            # an open trial: it runs while the torque may be on; in FAULT, one second more
            end, reason = self._trial_end(rows, start)
            self._trial_rows(rows[start:end])
            if reason is not None:
                self._close(reason)
            start = end

    def _trial_end(self, rows: np.ndarray, start: int) -> tuple[int, str | None]:
        trial = self.trial
        assert trial is not None
        for i in range(start, len(rows)):
            s = int(rows["state"][i])
            if s in TORQUE_STATES or s == State.SHUTTING_DOWN:
                trial.fault_since = None
                continue
            if s == State.FAULT:
                t = float(rows["t_s"][i])
                if trial.fault_since is None:
                    trial.fault_since = t
                if t - trial.fault_since < FAULT_TAIL_S:
                    continue
                return i, "fault"
            reason = "fault" if trial.fault_since is not None else "disable"
            return i, "shutdown" if s == State.STOPPED else reason
        return len(rows), None

    def _idle_rows(self, rows: np.ndarray) -> None:
        rows = rows[rows["cycle"] % self.idle_every == 0]
        if not len(rows):
            return
        buf = io.StringIO()
        np.savetxt(buf, rows, fmt=ROW_FORMAT, delimiter=",")
        text = buf.getvalue()
        if not self._fits(len(text)):
            self.idle_rows_dropped += len(rows)
            return
        self._idle.write(text)
        self.rows_written += len(rows)

    def _trial_rows(self, rows: np.ndarray) -> None:
        trial = self.trial
        assert trial is not None
        if not self._fits(rows.nbytes):
            trial.dropped_rows += len(rows)
            return
        trial.write(rows)
        self.rows_written += len(rows)

    def _fits(self, nbytes: int, also_keep: Path | None = None) -> bool:
        """Whether ``nbytes`` more stay within the budget and the file system's free space
        (after deleting the oldest trials, never the open one)."""
        if nbytes <= self._room:
            self._room -= nbytes
            return True
        self._idle.flush()  # what the directory holds, buffers included
        if self.trial is not None:
            self.trial.file.flush()
        keep = [self.path] + ([self.trial.base] if self.trial else [])
        keep += [t.base for _, t in self._closing] + ([also_keep] if also_keep else [])
        self.trials_deleted += trials.enforce_budget(
            self.directory, self.budget_bytes, keep, incoming_bytes=nbytes
        )
        room = self.budget_bytes - trials.directory_bytes(self.directory)
        with contextlib.suppress(OSError):
            st = os.statvfs(self.directory)
            room = min(room, st.f_bavail * st.f_frsize - MIN_FREE_BYTES)
        if nbytes > room:
            self._room = 0
            return False
        self._room = min(room - nbytes, ROOM_BYTES)
        return True

    def _open(self, first: np.void) -> None:
        self._trial_count += 1
        base = self.directory / f"{self.run}-t{self._trial_count:02d}"
        self.trial = _Trial(base, self._trial_count, first, self.run, self.cfg)

    def _close(self, reason: str) -> None:
        trial = self.trial
        assert trial is not None
        self.trial = None
        trial.close(reason)
        self._closing.append((time.monotonic() + EVENT_GRACE_S, trial))

    def _finish_due(self, now: float, force: bool = False) -> None:
        due = [(t, tr) for t, tr in self._closing if force or t <= now]
        for item in due:
            self._closing.remove(item)
            self._finish(item[1])
        if self._packer is not None and self._packer.poll() is not None:
            self._packer = None
        if self._packer is None and self._to_pack:
            self._start_packer()

    def _finish(self, trial: _Trial) -> None:
        """The events and requests of the trial's time into its sidecar, then pack it."""
        with self._lock:
            events = [e for e in self._events if trial.t0 <= e["t_s"] <= trial.t1 + 1e-9]
            self._events = [e for e in self._events if e["t_s"] > trial.t1]
            requests, self._requests = self._requests, []
        info = trial.info
        info["faults"] = [e for e in events if e["kind"] == "fault"]
        info["events"] = [e for e in events if e["kind"] != "fault"]
        info["motions"] = _motions(events, requests)
        trials.write_json(trials.sidecar_path(trial.base), info)
        # the packed file beside the raw one until it is done: room for it first (Parquet
        # of these integers is a tenth of the raw rows, docs/trials.md; a half is asked)
        if self._fits(trial.path.stat().st_size // 2, also_keep=trial.base):
            self._pack([trial.path])

    def _pack(self, paths: list[Path]) -> None:
        """Queued: one packer process at a time takes all that waits (trials that end every
        second, as a fuzzer's enable/disable makes them, never start a process each)."""
        self._to_pack += paths

    def _start_packer(self) -> None:
        paths, self._to_pack = self._to_pack, []
        nice = shutil.which("nice")  # from its first instruction, not after its imports
        argv = [sys.executable, "-m", "kneectl.trials", "pack", *map(str, paths)]
        with contextlib.suppress(OSError):
            self._packer = subprocess.Popen(
                [nice, "-n", str(PACKER_NICE), *argv] if nice else argv,
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )

    def _pack_leftovers(self) -> None:
        """The .npy of trials whose daemon was killed: their header's count made right, packed."""
        left = sorted(self.directory.glob("kneectl-*-t*.npy"))
        for path in left:
            rows = trials.read_npy(path)
            with path.open("r+b") as fh:
                fh.write(trials.npy_header(len(rows)))
                fh.truncate(trials.HEADER_BYTES + rows.nbytes)
            side = trials.sidecar_path(path.with_suffix(""))
            with contextlib.suppress(OSError, ValueError):
                info = json.loads(side.read_text())
                info.setdefault("end_reason", "killed (packed at the next start)")
                info["rows"] = len(rows)
                trials.write_json(side, info)
        if left:
            self._pack(left)
            self._start_packer()

    def close(self) -> None:
        """Write what is left, end the open trial, flush; wait for the packers (bounded)."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
        self._take(self.loop.drain_telemetry())
        if self.trial is not None:
            self._close("shutdown")
        self._finish_due(time.monotonic(), force=True)
        self._idle.flush()
        os.fsync(self._idle.fileno())
        self._idle.close()
        deadline = time.monotonic() + PACK_WAIT_S
        while self._packer is not None or self._to_pack:
            if self._packer is None:
                self._start_packer()
                if self._packer is None:  # could not start one: the .npy stay, readable
                    break
            with contextlib.suppress(subprocess.TimeoutExpired):
                self._packer.wait(max(0.0, deadline - time.monotonic()))
            if self._packer.poll() is None:  # past the wait: the next start packs the rest
                break
            self._packer = None


def _motions(events: list[dict[str, Any]], requests: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Each gait or jog of the trial: its request, its start and end in loop time and, for a
    gait, its cycles' events."""
    starts = [e for e in events if e["kind"] == "command" and e["command"] in ("gait", "jog")]
    motions: list[dict[str, Any]] = []
    for i, start in enumerate(starts):
        kind = start["command"]
        req = next((r for r in requests if r["kind"] == kind), {})
        if req:
            requests.remove(req)
        t_next = starts[i + 1]["t_s"] if i + 1 < len(starts) else float("inf")
        inside = [e for e in events if start["t_s"] <= e["t_s"] < t_next]
        done = next((e for e in inside if e["kind"] == "motion_done" and e["motion"] == kind), None)
        motion = {
            "index": i + 1,
            "kind": kind,
            **{k: v for k, v in req.items() if k != "kind"},
            "start_loop_s": start["t_s"],
            "end_loop_s": done["t_s"] if done else None,
            "cycles": [
                {"cycle": e["cycle"], "t_s": e["t_s"], "max_abs_error_deg": e["max_abs_error_deg"]}
                for e in inside
                if e["kind"] == "gait_cycle"
            ],
        }
        motions.append(motion)
    return motions
