"""Trials on disk: one telemetry file and one JSON sidecar per trial, within a disk budget.

A trial starts at ``enable`` and ends at ``disable``, a fault or the daemon's shutdown
(kneectl/daemon/telemetry.py cuts them from the telemetry ring's state column). While it
runs, its rows go raw into ``<trial>.npy`` (the ring's record, appended; a killed daemon
leaves a file that :func:`read_trial` reads up to its last whole row, and the next start
packs it). When it ends, ``python -m kneectl.trials pack`` (a process of its own, so that
pyarrow never enters the daemon) writes ``<trial>.parquet`` and removes the ``.npy``.

The Parquet file holds each column as an integer in a unit named in the column
(``actual_mdeg``: millidegrees, ``wake_latency_us``: whole microseconds; :data:`FILE_COLUMNS`),
delta-encoded and zstd-compressed: pandas (``pd.read_parquet``) and pyarrow read it
directly, and :func:`read_trial` gives back the ring's columns in their float units. Why
integers: the noise of a measured float does not compress (float32 with byte-stream split:
136 MB per hour of gait; these integers: ~54 MB, docs/trials.md). A millidegree is finer
than the sensor's count (360°/65536 = 5.5 mdeg).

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


def to_file_columns(rows: np.ndarray) -> dict[str, np.ndarray]:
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


def write_parquet(path: Path, rows: np.ndarray, metadata: dict[str, Any]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.table(to_file_columns(rows))
    table = table.replace_schema_metadata({"kneectl": json.dumps(metadata)})
    tmp = path.with_name(path.name + ".tmp")
    pq.write_table(
        table,
        tmp,
        compression="zstd",
        compression_level=ZSTD_LEVEL,
        use_dictionary=False,
        column_encoding=dict.fromkeys(table.column_names, "DELTA_BINARY_PACKED"),
    )
    os.replace(tmp, path)


def read_parquet(path: Path) -> np.ndarray:
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    return from_file_columns({n: table.column(n).to_numpy() for n in table.column_names})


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
