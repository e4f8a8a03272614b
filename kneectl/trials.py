"""Trials on disk: one telemetry file and one JSON sidecar per trial, within a disk budget.

A trial starts at ``enable`` and ends at ``disable``, a fault or the daemon's shutdown
(kneectl/daemon/telemetry.py cuts them from the telemetry ring's state column). While it
runs, its rows go raw into ``<trial>.npy`` (the ring's record, appended; a killed daemon
leaves a file that :func:`read_trial` reads up to its last whole row, and the next start
packs it). When it ends, ``python -m kneectl.trials pack`` (a process of its own, so that
pyarrow never enters the daemon) writes ``<trial>.parquet`` and removes the ``.npy``.

The Parquet file holds each column as an integer in a unit named in the column
(``actual_mdeg``: millidegrees, ``wake_latency_us``: whole microseconds; :data:`FILE_COLUMNS`),
zstd-compressed: pandas (``pd.read_parquet``) and pyarrow read it directly, and
:func:`read_trial` gives back the ring's columns in their float units. Why integers: the noise
of a measured float does not compress (float32 with byte-stream split: 136 MB per hour of
gait; these integers: 55 MB, docs/trials.md). A millidegree is finer than the sensor's count
(360°/65536 = 5.5 mdeg). Format 2 (:data:`LAYOUTS`) stores a few columns less a column they
follow (``work_us-rx_us``), named so, with the recipe in the file's metadata: 39 MB.

Idle time (READY, STARTING, FAULT after the first second) is not a trial: a 10 Hz heartbeat of
it goes into the run's CSV (``kneectl-<stamp>-<pid>.csv``), every row of the ring's layout.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kneectl.daemon.layout import TELEMETRY, TELEMETRY_COLUMNS

__all__ = [
    "FILE_COLUMNS",
    "FORMAT_VERSION",
    "TrialInfo",
    "list_trials",
    "pack_trial",
    "read_run",
    "read_run_of",
    "read_trial",
    "sidecar_path",
]

# ring column -> (file column, the file's unit in the ring's unit; 0: kept as is)
FILE_COLUMNS: dict[str, tuple[str, float]] = {
    "t_s": ("t_us", 1e-6),
    "cycle": ("cycle", 0.0),
    "state": ("state", 0.0),
    "desired_deg": ("desired_mdeg", 1e-3),
    "actual_deg": ("actual_mdeg", 1e-3),
    "velocity_dps": ("velocity_mdps", 1e-3),
    "z1_deg": ("z1_mdeg", 1e-3),
    "z2_rad_s": ("z2_rad_s_e4", 1e-4),
    "u_nm": ("u_mnm", 1e-3),
    "f_hat_nm": ("f_hat_mnm", 1e-3),
    "w_norm": ("w_norm_e4", 1e-4),
    "statusword": ("statusword", 0.0),
    "torque_actual_nm": ("torque_actual_mnm", 1e-3),
    "encoder_angle_deg": ("encoder_angle_mdeg", 1e-3),
    "wake_latency_us": ("wake_latency_us", 1.0),
    "sync_late_us": ("sync_late_us", 1.0),
    "rx_us": ("rx_us", 1.0),
    "work_us": ("work_us", 1.0),
    "missing": ("missing", 0.0),
}
assert tuple(FILE_COLUMNS) == TELEMETRY_COLUMNS, "every ring column has its file column"

NPY_SHAPE_WIDTH = 20  # the row count's field in the .npy header, rewritten in place
ZSTD_LEVEL = 9  # level 3 → 9: 2 % smaller, 10 ms per 14 s of gait either way


# --- the raw .npy of a trial in progress ---------------------------------------------------


def npy_header(rows: int) -> bytes:
    """A .npy (format 1.0) header for ``rows`` TELEMETRY records, always the same length, so
    that the count can be rewritten in place when the trial ends."""
    descr = np.lib.format.dtype_to_descr(TELEMETRY)
    shape = f"({rows:{NPY_SHAPE_WIDTH}d},)"
    text = f"{{'descr': {descr!r}, 'fortran_order': False, 'shape': {shape}, }}"
    prefix = b"\x93NUMPY\x01\x00"
    total = len(prefix) + 2 + len(text) + 1
    text += " " * (-total % 64) + "\n"
    return prefix + len(text).to_bytes(2, "little") + text.encode("latin1")


HEADER_BYTES = len(npy_header(0))


def read_npy(path: Path) -> np.ndarray:
    """The whole rows of a trial's .npy, also of one whose writer was killed."""
    with path.open("rb") as fh:
        fh.seek(HEADER_BYTES)
        raw = fh.read()
    rows = len(raw) // TELEMETRY.itemsize
    return np.frombuffer(raw[: rows * TELEMETRY.itemsize], dtype=TELEMETRY).copy()


# --- the packed Parquet file ---------------------------------------------------------------

# The file's layout, by version; the version and the recipe of every column are written into
# the file's metadata (``kneectl``: ``format_version``, ``columns``), so that a reader needs
# no table of its own to decode a file. Format 1 (no ``format_version``): every
# FILE_COLUMNS column as it is, int64, delta-encoded. Format 2: a column that follows
# another of the same row is stored less it (``sync_late_us-wake_latency_us``: the SYNC's
# lateness is the wake latency plus a few µs), as int32 where the values fit, each with the
# encoding that measured smallest on a recorded 10-minute run (docs/trials.md: 55.3 → 39 MB
# per hour of gait; tools/trials_size.py).
FORMAT_VERSION = 2
DELTA = "DELTA_BINARY_PACKED"  # slow signals: the differences of neighbouring rows are small
SPLIT = "BYTE_STREAM_SPLIT"  # noise around a level (timings): zstd finds the bytes' patterns
PLAIN = "PLAIN"


@dataclass(frozen=True)
class Layout:
    """How a file stores the FILE_COLUMNS quanta: each file column is one quanta column less
    the sum of ``coefficient × other quanta column`` of the same row, in int64 arithmetic
    (which wraps, so that the reader's sum gives back every value exactly)."""

    version: int
    minus: dict[str, dict[str, int]]  # quanta column -> {quanta column: coefficient}
    encoding: dict[str, str]  # quanta column -> Parquet encoding (default DELTA)
    narrow: bool  # int32 where a column's stored values fit

    def file_name(self, column: str) -> str:
        terms = self.minus.get(column, {})
        return column + "".join(("-" if k > 0 else "+") + ref for ref, k in terms.items())


LAYOUTS: dict[int, Layout] = {
    1: Layout(1, {}, {}, narrow=False),
    2: Layout(
        2,
        minus={
            "sync_late_us": {"wake_latency_us": 1},
            "work_us": {"rx_us": 1},
            # eq. 21, z1 = x1 − x1d (x1: the angle the controller was given, near actual_deg)
            "z1_mdeg": {"actual_mdeg": 1, "desired_mdeg": -1},
            "encoder_angle_mdeg": {"actual_mdeg": 1},
        },
        encoding={
            "state": PLAIN,
            "statusword": PLAIN,
            "desired_mdeg": SPLIT,  # the same gait cycle over again: zstd's matches
            "z1_mdeg": PLAIN,
            "encoder_angle_mdeg": SPLIT,
            "wake_latency_us": SPLIT,
            "sync_late_us": SPLIT,
            "rx_us": SPLIT,
            "work_us": SPLIT,
            "missing": SPLIT,
        },
        narrow=True,
    ),
}
INT32 = np.iinfo(np.int32)


def to_file_columns(rows: np.ndarray) -> dict[str, np.ndarray]:
    """The ring's rows as the integer quanta of FILE_COLUMNS (format 1's columns)."""
    out: dict[str, np.ndarray] = {}
    for name, (file_name, unit) in FILE_COLUMNS.items():
        v = rows[name]
        if unit:
            v = np.rint(np.nan_to_num(v, nan=0.0, posinf=0.0, neginf=0.0) / unit)
            out[file_name] = np.clip(v, -(2**62), 2**62).astype(np.int64)
        else:
            out[file_name] = v.astype(np.int64)
    return out


def from_file_columns(columns: dict[str, np.ndarray]) -> np.ndarray:
    rows = np.zeros(len(next(iter(columns.values()))), TELEMETRY)
    for name, (file_name, unit) in FILE_COLUMNS.items():
        v = np.asarray(columns[file_name])
        rows[name] = v * unit if unit else v
    return rows


def encode(quanta: dict[str, np.ndarray], layout: Layout) -> dict[str, np.ndarray]:
    """The file's columns of ``quanta`` in ``layout``, in FILE_COLUMNS order."""
    out: dict[str, np.ndarray] = {}
    with np.errstate(over="ignore"):
        for column, v in quanta.items():
            for ref, k in layout.minus.get(column, {}).items():
                v = v - np.int64(k) * quanta[ref]
            fits = not len(v) or (INT32.min <= v.min() and v.max() <= INT32.max)
            if layout.narrow and fits:
                v = v.astype(np.int32)
            out[layout.file_name(column)] = v
    return out


def decode(
    stored: dict[str, np.ndarray], recipe: dict[str, Any], where: Path
) -> dict[str, np.ndarray]:
    """The FILE_COLUMNS quanta from a file's columns, by the file's own recipe (``columns``:
    file column -> {"of": quanta column, "minus": {quanta column: coefficient}})."""
    quanta: dict[str, np.ndarray] = {}
    todo = dict(recipe)
    with np.errstate(over="ignore"):
        while todo:
            ready = [n for n, r in todo.items() if all(ref in quanta for ref in r.get("minus", {}))]
            if not ready:
                raise ValueError(f"{where}: columns {sorted(todo)} refer to no column of it")
            for n in ready:
                r = todo.pop(n)
                if n not in stored:
                    raise ValueError(f"{where}: column {n!r} of its recipe is missing")
                v: np.ndarray = stored[n].astype(np.int64)
                for ref, k in r.get("minus", {}).items():
                    v = v + np.int64(k) * quanta[ref]
                quanta[str(r["of"])] = v
    missing = [f for f, _ in FILE_COLUMNS.values() if f not in quanta]
    if missing:
        raise ValueError(f"{where}: no column for {missing}")
    return quanta


def write_parquet(
    path: Path, rows: np.ndarray, metadata: dict[str, Any], version: int = FORMAT_VERSION
) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    layout = LAYOUTS[version]
    quanta = to_file_columns(rows)
    columns = encode(quanta, layout)
    recipe = {
        layout.file_name(c): {"of": c, "minus": layout.minus[c]} if c in layout.minus else {"of": c}
        for c in quanta
    }
    meta = {**metadata, "format_version": version, "columns": recipe}
    table = pa.table(columns).replace_schema_metadata({"kneectl": json.dumps(meta)})
    tmp = path.with_name(path.name + ".tmp")
    pq.write_table(
        table,
        tmp,
        compression="zstd",
        compression_level=ZSTD_LEVEL,
        use_dictionary=False,
        column_encoding={layout.file_name(c): layout.encoding.get(c, DELTA) for c in quanta},
    )
    os.replace(tmp, path)


def read_parquet(path: Path) -> np.ndarray:
    """A packed trial's rows, of any format this version knows (a newer one is refused)."""
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    raw = (table.schema.metadata or {}).get(b"kneectl")
    meta: dict[str, Any] = json.loads(raw) if raw else {}
    version = meta.get("format_version", 1)  # format 1 wrote none
    if version not in LAYOUTS:
        raise ValueError(
            f"{path}: trial file format version {version}; this kneectl reads versions "
            f"{min(LAYOUTS)}-{max(LAYOUTS)} (a newer kneectl wrote it: upgrade to read it)"
        )
    recipe = meta["columns"] if version > 1 else {c: {"of": c} for c, _ in FILE_COLUMNS.values()}
    stored = {n: table.column(n).to_numpy() for n in table.column_names}
    return from_file_columns(decode(stored, recipe, path))


# --- one trial -----------------------------------------------------------------------------


def sidecar_path(trial: Path) -> Path:
    return trial.with_suffix(".json")


def trial_data_path(base: Path) -> Path | None:
    """The trial's data file: the packed .parquet, else the raw .npy (in progress, or left by a
    killed daemon), else None."""
    for suffix in (".parquet", ".npy"):
        p = base.with_suffix(suffix)
        if p.exists():
            return p
    return None


def read_trial(path: Path) -> np.ndarray:
    """A trial's rows in the ring's layout and units (``path``: its .parquet, .npy or .json)."""
    found = trial_data_path(path.with_suffix(""))
    if found is None:
        raise FileNotFoundError(f"no trial data for {path} (.parquet or .npy)")
    return read_parquet(found) if found.suffix == ".parquet" else read_npy(found)


def read_sidecar(path: Path) -> dict[str, Any]:
    data: dict[str, Any] = json.loads(sidecar_path(path.with_suffix("")).read_text())
    return data


def read_run(directory: Path, run: str | None = None) -> np.ndarray:
    """Every row of a daemon run (``run``: its ``kneectl-<stamp>-<pid>`` name; default the
    newest in ``directory``): the idle heartbeat of its CSV and its trials, in cycle order."""
    if run is None:
        runs = sorted(directory.glob("kneectl-*.csv"))
        if not runs:
            raise FileNotFoundError(f"no kneectl run in {directory}")
        run = runs[-1].stem
    parts = [read_idle_csv(directory / f"{run}.csv")]
    for sidecar in sorted(directory.glob(f"{run}-t*.json")):
        with contextlib.suppress(FileNotFoundError):
            parts.append(read_trial(sidecar))
    rows = np.concatenate(parts)
    return rows[np.argsort(rows["cycle"], kind="stable")]


def read_run_of(csv: Path) -> np.ndarray:
    """Every row of the run whose idle heartbeat is ``csv`` (``kneectl-<stamp>-<pid>.csv``)."""
    return read_run(csv.parent, csv.stem)


def read_idle_csv(path: Path) -> np.ndarray:
    text = path.read_text().splitlines()
    lines = [line for line in text[1:] if line.count(",") == len(TELEMETRY_COLUMNS) - 1]
    rows = np.zeros(len(lines), TELEMETRY)
    if lines:
        values = np.array([line.split(",") for line in lines], dtype=np.float64)
        for i, name in enumerate(TELEMETRY_COLUMNS):
            rows[name] = values[:, i]
    return rows


def gait_cycle_errors(rows: np.ndarray, info: dict[str, Any]) -> list[dict[str, Any]]:
    """Max and RMS of |z1| in each completed gait cycle: the cycle's end is its event's loop
    time, its start one gait period earlier (the period from the gait's request)."""
    out = []
    t = rows["t_s"]
    for mark in info.get("motions", []):
        cycle_s = mark.get("cycle_s")
        if mark.get("kind") != "gait" or not cycle_s:
            continue
        for ev in mark.get("cycles", []):
            end = float(ev["t_s"])
            sel = (t > end - cycle_s) & (t <= end)
            z = rows["z1_deg"][sel]
            if not len(z):
                continue
            out.append(
                {
                    "gait": mark["index"],
                    "cycle": int(ev["cycle"]),
                    "t_end_s": end,
                    "speed_kph": mark.get("speed_kph"),
                    "max_abs_error_deg": round(float(np.max(np.abs(z))), 5),
                    "rms_error_deg": round(float(np.sqrt(np.mean(z * z))), 5),
                    "samples": len(z),
                }
            )
    return out


def pack_trial(base: Path) -> Path:
    """The .npy of ``base`` into its .parquet, the per-cycle errors into its sidecar, the .npy
    removed; the path of what is there now (the .npy where pyarrow is missing)."""
    npy = base.with_suffix(".npy")
    side = sidecar_path(base)
    info: dict[str, Any] = json.loads(side.read_text()) if side.exists() else {}
    rows = read_npy(npy)
    info["rows"] = len(rows)
    info["gait_cycles"] = gait_cycle_errors(rows, info)
    try:
        import pyarrow  # noqa: F401
    except ImportError:
        info["format"] = "npy"
        write_json(side, info)
        return npy
    parquet = base.with_suffix(".parquet")
    write_parquet(parquet, rows, {k: info.get(k) for k in ("trial", "run", "version")})
    info["format"] = "parquet"
    info["format_version"] = FORMAT_VERSION
    info["bytes"] = parquet.stat().st_size
    write_json(side, info)
    npy.unlink()
    return parquet


def write_json(path: Path, data: dict[str, Any]) -> None:
    """``data`` into ``path`` whole or not at all (a temporary file renamed over it)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1, default=_json_default) + "\n")
    os.replace(tmp, path)


def _json_default(v: Any) -> Any:
    if isinstance(v, np.generic):
        return v.item()
    raise TypeError(f"not JSON: {type(v).__name__}")


# --- the directory: listing and the disk budget ----------------------------------------------


@dataclass(frozen=True)
class TrialInfo:
    base: Path
    info: dict[str, Any]
    bytes: int

    @property
    def name(self) -> str:
        return self.base.name


def trial_files(base: Path) -> list[Path]:
    return [
        p
        for p in (base.with_suffix(s) for s in (".json", ".npy", ".parquet", ".parquet.tmp"))
        if p.exists()
    ]


def list_trials(directory: Path) -> list[TrialInfo]:
    """The trials in ``directory``, oldest first (by start time, then name)."""
    out = []
    for side in directory.glob("kneectl-*-t*.json"):
        base = side.with_suffix("")
        try:
            info = json.loads(side.read_text())
        except (OSError, ValueError):
            info = {}
        size = sum(p.stat().st_size for p in trial_files(base))
        out.append(TrialInfo(base, info, size))
    return sorted(out, key=lambda t: (float(t.info.get("start_unix", 0.0)), t.name))


def directory_bytes(directory: Path) -> int:
    total = 0
    with contextlib.suppress(FileNotFoundError):
        for entry in os.scandir(directory):
            if entry.is_file(follow_symlinks=False):
                total += entry.stat(follow_symlinks=False).st_size
    return total


def enforce_budget(
    directory: Path, budget_bytes: int, keep: Iterable[Path] = (), incoming_bytes: int = 0
) -> list[Path]:
    """Delete the oldest trials (never those in ``keep``) until the directory holds
    ``incoming_bytes`` more within ``budget_bytes``; the trials deleted."""
    kept = {Path(p).with_suffix("") for p in keep}
    deleted: list[Path] = []
    total = directory_bytes(directory)
    for trial in list_trials(directory):
        if total + incoming_bytes <= budget_bytes:
            break
        if trial.base in kept:
            continue
        for p in trial_files(trial.base):
            with contextlib.suppress(FileNotFoundError):
                p.unlink()
        total -= trial.bytes
        deleted.append(trial.base)
    return deleted


# --- python -m kneectl.trials pack FILE ----------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m kneectl.trials")
    sub = parser.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("pack", help="a trial's raw .npy into its .parquet")
    p.add_argument("files", type=Path, nargs="+")
    args = parser.parse_args(argv)
    with contextlib.suppress(OSError):
        os.nice(19)  # never urgent; the daemon's cycle runs beside it
    status = 0
    for f in args.files:
        t0 = time.perf_counter()
        try:
            out = pack_trial(f.with_suffix(""))
        except (OSError, ValueError) as exc:
            print(f"pack {f}: {exc}", file=sys.stderr)
            status = 1
            continue
        print(f"{out} ({time.perf_counter() - t0:.2f} s)")
    return status


if __name__ == "__main__":
    sys.exit(main())
