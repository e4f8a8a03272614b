"""The telemetry writer: trials cut from the ring's state column, the idle heartbeat, the
sidecars, packing, a killed trial, and the disk budget (no daemon: a ring fed by hand)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from kneectl import trials
from kneectl.config import SOURCE_TREE_CONFIG, Config, edited_yaml, parse_config
from kneectl.daemon.layout import EVENT, RESULT_ACCEPTED, TELEMETRY, Command, Event, State
from kneectl.daemon.telemetry import TelemetryWriter

PERIOD_S = 0.001


class FakeLoop:
    """What the writer takes from a ControlLoop: the ring's new rows."""

    def __init__(self) -> None:
        self.pending: list[np.ndarray] = []

    def drain_telemetry(self) -> np.ndarray:
        rows = np.concatenate(self.pending) if self.pending else np.zeros(0, TELEMETRY)
        self.pending = []
        return rows


def config(edits: dict[str, Any] | None = None) -> Config:
    return parse_config(edited_yaml(SOURCE_TREE_CONFIG, edits or {}))


def segment(start_cycle: int, seconds: float, state: State) -> np.ndarray:
    n = round(seconds / PERIOD_S)
    rows = np.zeros(n, TELEMETRY)
    rows["cycle"] = np.arange(start_cycle, start_cycle + n)
    rows["t_s"] = rows["cycle"] * PERIOD_S
    rows["state"] = state
    rng = np.random.default_rng(start_cycle)
    rows["actual_deg"] = 30 + 10 * np.sin(rows["t_s"]) + rng.normal(0, 0.01, n)
    rows["z1_deg"] = rng.normal(0, 0.2, n)
    rows["wake_latency_us"] = rng.uniform(5, 80, n)
    return rows


def script(*parts: tuple[float, State]) -> list[np.ndarray]:
    out, cycle = [], 0
    for seconds, state in parts:
        out.append(segment(cycle, seconds, state))
        cycle += len(out[-1])
    return out


def writer(tmp_path: Path, cfg: Config | None = None) -> tuple[TelemetryWriter, FakeLoop]:
    loop = FakeLoop()
    return TelemetryWriter(loop, tmp_path, cfg or config()), loop  # type: ignore[arg-type]


def feed(w: TelemetryWriter, loop: FakeLoop, parts: list[np.ndarray], chunk: int = 137) -> None:
    """The rows in chunks of any size, as the writer's drains would find them."""
    rows = np.concatenate(parts)
    for i in range(0, len(rows), chunk):
        loop.pending.append(rows[i : i + chunk])
        w._take(loop.drain_telemetry())


def test_trials_cut_at_enable_disable_and_fault_idle_at_10_hz(tmp_path: Path) -> None:
    w, loop = writer(tmp_path, config({"telemetry.subject": "S07"}))
    parts = script(
        (1.0, State.READY),
        (0.01, State.ENABLING),
        (2.0, State.ENABLED),
        (0.01, State.DISABLING),
        (1.5, State.READY),
        (0.01, State.ENABLING),
        (1.0, State.RUNNING),
        (3.0, State.FAULT),  # the trial keeps its first second
        (0.5, State.READY),
    )
    feed(w, loop, parts)
    w.close()
    found = trials.list_trials(tmp_path)
    assert [t.info["end_reason"] for t in found] == ["disable", "fault"]
    first, second = (trials.read_trial(t.base) for t in found)
    assert set(np.unique(first["state"])) == {State.ENABLING, State.ENABLED, State.DISABLING}
    assert len(first) == 2020
    assert np.sum(second["state"] == State.FAULT) == 1000
    assert np.all(np.diff(second["cycle"]) == 1)
    info = found[0].info
    assert info["subject"]["label"] == "S07"
    assert info["config"]["telemetry"]["subject"] == "S07"
    assert info["config_hash"].startswith("sha256:")
    assert info["format"] == "parquet" and info["rows"] == 2020
    # idle: READY, and FAULT after the trial's second, at 10 Hz
    idle = trials.read_idle_csv(w.path)
    assert np.all(idle["cycle"] % 100 == 0)
    assert set(np.unique(idle["state"])) == {State.READY, State.FAULT}
    expected_idle = (
        sum(int(np.sum(p["cycle"] % 100 == 0)) for p in parts if p["state"][0] == State.READY) + 20
    )  # the last 2 s of FAULT
    assert len(idle) == expected_idle
    # the run back together, in cycle order
    run = trials.read_run(tmp_path)
    assert len(run) == len(first) + len(second) + len(idle)
    assert np.all(np.diff(run["cycle"]) > 0)


def test_packed_trial_reads_back_within_its_units(tmp_path: Path) -> None:
    w, loop = writer(tmp_path)
    parts = script((0.5, State.READY), (2.0, State.ENABLED), (0.1, State.READY))
    feed(w, loop, parts)
    w.close()
    (t,) = trials.list_trials(tmp_path)
    assert not t.base.with_suffix(".npy").exists()
    back = trials.read_trial(t.base.with_suffix(".parquet"))
    sent = parts[1]
    assert np.array_equal(back["cycle"], sent["cycle"])
    assert np.max(np.abs(back["actual_deg"] - sent["actual_deg"])) <= 0.5e-3 + 1e-12
    assert np.max(np.abs(back["t_s"] - sent["t_s"])) <= 0.5e-6
    assert np.max(np.abs(back["wake_latency_us"] - sent["wake_latency_us"])) <= 0.5
    # pandas-free: pyarrow reads the file directly, its columns named with their units
    import pyarrow.parquet as pq

    table = pq.read_table(t.base.with_suffix(".parquet"))
    assert "actual_mdeg" in table.column_names
    assert json.loads(table.schema.metadata[b"kneectl"])["trial"] == t.name


def test_gait_cycles_and_faults_in_the_sidecar(tmp_path: Path) -> None:
    w, loop = writer(tmp_path)
    parts = script(
        (0.2, State.READY),
        (0.3, State.ENABLED),
        (3.0, State.RUNNING),
        (0.2, State.ENABLED),
        (1.2, State.FAULT),
    )
    t_gait = float(parts[2]["t_s"][0])
    events = np.zeros(5, EVENT)
    events[0] = (t_gait, Event.COMMAND, Command.GAIT, RESULT_ACCEPTED, State.RUNNING, 0.0)
    events[1] = (t_gait + 1.4, Event.GAIT_CYCLE, 1, np.radians(0.5), 0, 0.0)
    events[2] = (t_gait + 2.8, Event.GAIT_CYCLE, 2, np.radians(0.4), 0, 0.0)
    events[3] = (t_gait + 2.9, Event.MOTION_DONE, 3, np.radians(0.1), 0, 0.0)
    events[4] = (float(parts[4]["t_s"][0]), Event.FAULT, 1, 1.2, 0, 1.0)
    w.note_request("gait", {"speed_kph": 2.0, "cycles": 2}, 1.4)
    feed(w, loop, parts)
    w.note_events(events)
    w.close()
    (t,) = trials.list_trials(tmp_path)
    info = t.info
    assert info["end_reason"] == "fault"
    (gait,) = info["motions"]
    assert gait["kind"] == "gait" and gait["speed_kph"] == 2.0 and gait["cycle_s"] == 1.4
    assert gait["end_loop_s"] == pytest.approx(t_gait + 2.9)
    assert [c["cycle"] for c in info["gait_cycles"]] == [1, 2]
    for c in info["gait_cycles"]:
        assert abs(c["samples"] - 1400) <= 1  # the ends fall on a sample or between two
        assert 0.1 < c["rms_error_deg"] < 0.3 < c["max_abs_error_deg"]
    (fault,) = info["faults"]
    assert fault["t_s"] == pytest.approx(float(parts[4]["t_s"][0]))


def test_a_killed_trial_reads_back_and_is_packed_at_the_next_start(tmp_path: Path) -> None:
    w, loop = writer(tmp_path)
    feed(w, loop, script((0.1, State.READY), (1.0, State.ENABLED)))
    assert w.trial is not None
    w.trial.file.flush()
    npy = w.trial.path
    npy.write_bytes(npy.read_bytes() + b"\x01" * 50)  # a torn last row
    rows = trials.read_trial(npy)  # its header still says 0 rows
    assert len(rows) == 1000 and np.all(np.diff(rows["cycle"]) == 1)
    w2, _ = writer(tmp_path)  # the next daemon's start
    w2.close()
    assert not npy.exists()
    (t,) = trials.list_trials(tmp_path)
    assert t.info["rows"] == 1000 and t.info["format"] == "parquet"


def test_tiny_budget_deletes_the_oldest_never_the_current_never_passes(tmp_path: Path) -> None:
    """telemetry.max_total_mb of 1 MB; two old trials of 0.3 MB each; a new trial of 1.5 MB
    raw: the old ones go (oldest first), the current one stops where the budget ends."""
    for i, start in enumerate((100.0, 200.0)):
        base = tmp_path / f"kneectl-20200101-00000{i}-1-t01"
        base.with_suffix(".parquet").write_bytes(b"\0" * 300_000)
        trials.write_json(base.with_suffix(".json"), {"trial": base.name, "start_unix": start})
    w, loop = writer(tmp_path, config({"telemetry.max_total_mb": 1.0}))
    totals = []
    rows = np.concatenate(script((0.1, State.READY), (10.0, State.ENABLED)))
    for i in range(0, len(rows), 500):
        loop.pending.append(rows[i : i + 500])
        w._take(loop.drain_telemetry())
        totals.append(trials.directory_bytes(tmp_path))
    assert max(totals) <= 1_000_000, totals
    assert [p.name for p in w.trials_deleted] == [
        "kneectl-20200101-000000-1-t01",
        "kneectl-20200101-000001-1-t01",
    ]
    assert w.trial is not None and w.trial.path.exists()  # the current one stays
    assert 0 < w.trial.dropped_rows < 10_000
    w.close()
    (t,) = trials.list_trials(tmp_path)
    assert t.info["budget_dropped_rows"] > 0
    assert trials.directory_bytes(tmp_path) <= 1_000_000


def test_trials_that_end_every_second_share_one_packer(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A socket fuzzer's enable/disable makes a trial a second: never a process each."""
    import subprocess

    started: list[list[str]] = []
    real = subprocess.Popen

    def popen(argv: list[str], **kwargs: Any) -> Any:
        started.append(argv)
        return real(argv, **kwargs)

    monkeypatch.setattr("kneectl.daemon.telemetry.subprocess.Popen", popen)
    w, loop = writer(tmp_path)
    parts = []
    for _ in range(12):
        parts += [(0.05, State.READY), (0.2, State.ENABLED)]
    for i, rows in enumerate(script(*parts, (0.05, State.READY))):
        loop.pending.append(rows)
        w._take(loop.drain_telemetry())
        w._finish_due(1e12 if i % 2 else 0.0)  # every trial's grace over at once
    w.close()
    found = trials.list_trials(tmp_path)
    assert len(found) == 12 and all(t.info["format"] == "parquet" for t in found)
    assert 1 <= len(started) <= 3, [len(a) for a in started]
    assert all(a[1:3] == ["-n", "19"] for a in started)  # nice from the first instruction


def test_packing_runs_in_its_own_process_and_writes_the_current_format(tmp_path: Path) -> None:
    """The writer's process (the daemon's) never imports pyarrow: the encoding's CPU is spent
    in the packer's process (nice 19), not beside the cycle."""
    code = (
        "import sys\n"
        "from pathlib import Path\n"
        "from tests.kneectl.daemon import test_telemetry as t\n"
        "from kneectl.daemon.layout import State\n"
        f"w, loop = t.writer(Path({str(tmp_path)!r}))\n"
        "t.feed(w, loop, t.script((0.2, State.READY), (1.0, State.ENABLED), (0.2, State.READY)))\n"
        "w.close()\n"
        "print('pyarrow' in sys.modules)\n"
    )
    root = Path(__file__).resolve().parents[3]
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=root, capture_output=True, text=True, check=True
    )
    assert done.stdout.strip() == "False", done.stderr
    (t,) = trials.list_trials(tmp_path)
    assert t.info["format"] == "parquet"
    assert t.info["format_version"] == trials.FORMAT_VERSION
    import pyarrow.parquet as pq

    meta = json.loads(pq.read_table(t.base.with_suffix(".parquet")).schema.metadata[b"kneectl"])
    assert meta["format_version"] == trials.FORMAT_VERSION
