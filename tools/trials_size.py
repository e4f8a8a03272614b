#!/usr/bin/env python3
"""Trial files' size by format: each recorded trial read (any format, or its raw .npy) and
written again in every format kneectl.trials knows, on the same rows in the same run: bytes,
MB per hour of trial, the packer's write time (median of ``--repeat``), the bytes of each
file column, and the check that every format reads back exactly the same rows.

    .venv/bin/python tools/trials_size.py TRIAL_OR_DIR... [--repeat 5] [--columns]

A directory stands for its trials (tools/trials_run.py's ``out/trials_run/telemetry``).
Markdown on stdout, for docs/trials.md and docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from kneectl import trials  # noqa: E402
from kneectl.daemon.layout import TELEMETRY_COLUMNS  # noqa: E402


def trial_bases(paths: list[Path]) -> list[Path]:
    out: list[Path] = []
    for p in paths:
        if p.is_dir():
            out += [t.base for t in trials.list_trials(p)]
        else:
            out.append(p.with_suffix(""))
    return out


def duration_s(base: Path, rows: np.ndarray) -> float:
    """The sidecar's duration (what tools/trials_run.py divides by), else the rows' span."""
    try:
        return float(trials.read_sidecar(base)["duration_s"])
    except (OSError, KeyError, ValueError):
        return float(rows["t_s"][-1] - rows["t_s"][0]) if len(rows) else 0.0


def column_bytes(path: Path) -> dict[str, int]:
    import pyarrow.parquet as pq

    meta = pq.ParquetFile(path).metadata
    out: dict[str, int] = {}
    for g in range(meta.num_row_groups):
        for c in range(meta.num_columns):
            col = meta.row_group(g).column(c)
            out[col.path_in_schema] = out.get(col.path_in_schema, 0) + col.total_compressed_size
    return out


def same_rows(a: np.ndarray, b: np.ndarray) -> bool:
    return len(a) == len(b) and all(np.array_equal(a[c], b[c]) for c in TELEMETRY_COLUMNS)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("trials", type=Path, nargs="+")
    parser.add_argument("--repeat", type=int, default=5, help="writes timed per format")
    parser.add_argument("--columns", action="store_true", help="bytes of each file column")
    args = parser.parse_args()
    bases = trial_bases(args.trials)
    if not bases:
        print("no trials", file=sys.stderr)
        return 2
    versions = sorted(trials.LAYOUTS)
    load = Path("/proc/loadavg").read_text().split()[:3]
    print(f"load average at the start {' '.join(load)}\n")
    head = " | ".join(f"format {v}: MB, MB/h, write ms" for v in versions)
    print(f"| trial | duration (s) | rows | recorded file (MB) | {head} | read back equal |")
    print("|---|---|---|---|" + "---|" * len(versions) + "---|")
    total_s = 0.0
    total: dict[int, int] = dict.fromkeys(versions, 0)
    write_ms: dict[int, list[float]] = {v: [] for v in versions}
    columns: dict[int, dict[str, int]] = {v: {} for v in versions}
    with tempfile.TemporaryDirectory(prefix="trials-size-") as tmp:
        for base in bases:
            found = trials.trial_data_path(base)
            if found is None:
                print(f"{base}: no .parquet or .npy", file=sys.stderr)
                return 2
            rows = trials.read_trial(found)
            # the rows as a file gives them back (the quanta): what every format must return
            rows = trials.from_file_columns(trials.to_file_columns(rows))
            seconds = duration_s(base, rows)
            total_s += seconds
            cells = []
            equal = True
            paths = {v: Path(tmp) / f"{base.name}-format{v}.parquet" for v in versions}
            times: dict[int, list[float]] = {v: [] for v in versions}
            for _ in range(args.repeat):  # the formats in turn: the machine's load on both
                for v in versions:
                    t0 = time.perf_counter()
                    trials.write_parquet(paths[v], rows, {"trial": base.name}, version=v)
                    times[v].append((time.perf_counter() - t0) * 1e3)
            for v in versions:
                out = paths[v]
                size = out.stat().st_size
                total[v] += size
                write_ms[v] += times[v]
                for name, n in column_bytes(out).items():
                    columns[v][name] = columns[v].get(name, 0) + n
                equal &= same_rows(trials.read_parquet(out), rows)
                cells.append(
                    f"{size / 1e6:.3f}, {size / 1e6 / (seconds / 3600):.1f}, "
                    f"{statistics.median(times[v]):.0f}"
                )
            print(
                f"| {base.name} | {seconds:.1f} | {len(rows)} | {found.stat().st_size / 1e6:.3f} "
                f"({found.suffix}) | {' | '.join(cells)} | {'yes' if equal else '**NO**'} |"
            )
            if not equal:
                return 1
    print(f"\nall {len(bases)} trials, {total_s:.0f} s of trial:")
    for v in versions:
        ms = write_ms[v]
        print(
            f"- format {v}: {total[v] / 1e6:.2f} MB, **{total[v] / 1e6 / (total_s / 3600):.1f} MB "
            f"per hour**; write (pyarrow, zstd {trials.ZSTD_LEVEL}) median "
            f"{statistics.median(ms):.0f} ms per trial, "
            f"{statistics.median(ms) / (total_s / len(bases)):.2f} ms per second of trial"
        )
    if args.columns:
        print("\n| format | file column | bytes | share |\n|---|---|---|---|")
        for v in versions:
            for name, n in sorted(columns[v].items(), key=lambda kv: -kv[1]):
                print(f"| {v} | `{name}` | {n} | {100 * n / sum(columns[v].values()):.1f} % |")
    load = Path("/proc/loadavg").read_text().split()[:3]
    print(f"\nload average at the end {' '.join(load)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
