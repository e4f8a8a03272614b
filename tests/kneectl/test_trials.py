"""The packed trial file's formats: format 2 (columns stored less the column they follow) gives
back exactly the rows format 1 gave; a format-1 file recorded before format 2 existed still
reads; a newer format, or a recipe that does not add up, is refused with the reason."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from kneectl import trials
from kneectl.daemon.layout import TELEMETRY, TELEMETRY_COLUMNS

# 600 rows of a gait trial recorded by tools/trials_run.py and written by the format-1 writer
# (main at d25da0f, before format 2): rows 40000-40599 of kneectl-20261215-191105-3323-t02
FORMAT1_FIXTURE = Path(__file__).parent / "data" / "trial-format1.parquet"


def random_rows(n: int = 5000) -> np.ndarray:
    """Rows with every column noisy, and the extremes a file must survive: NaN and ±inf (stored
    as 0), values past int64's quanta (clipped to ±2**62) and past int32 (stored as int64)."""
    rng = np.random.default_rng(15)
    rows = np.zeros(n, TELEMETRY)
    for name in TELEMETRY_COLUMNS:
        rows[name] = rng.normal(0, 50, n)
    rows["cycle"] = np.arange(n)
    rows["t_s"] = rows["cycle"] * 1e-3
    rows["state"] = rng.integers(0, 7, n)
    rows["statusword"] = rng.integers(0, 2**16, n)
    rows["missing"] = rng.integers(0, 8, n)
    rows["actual_deg"][:3] = [np.nan, np.inf, -np.inf]
    rows["z1_deg"][3:5] = [1e20, -1e20]  # z1 − actual + desired: past int64 (it wraps)
    rows["desired_deg"][3:5] = [1e20, -1e20]
    rows["rx_us"][5] = 3e9  # past int32: that column stays int64
    return rows


def quanta_rows(rows: np.ndarray) -> np.ndarray:
    """The rows as a file gives them back: in the file's quanta (mdeg, µs, …)."""
    return trials.from_file_columns(trials.to_file_columns(rows))


def assert_same_rows(a: np.ndarray, b: np.ndarray) -> None:
    assert len(a) == len(b)
    for name in TELEMETRY_COLUMNS:
        assert np.array_equal(a[name], b[name]), name


@pytest.mark.parametrize("version", sorted(trials.LAYOUTS))
def test_every_format_gives_back_the_quanta_exactly(tmp_path: Path, version: int) -> None:
    rows = random_rows()
    path = tmp_path / "t.parquet"
    trials.write_parquet(path, rows, {"trial": "t"}, version=version)
    assert_same_rows(trials.read_parquet(path), quanta_rows(rows))


def test_format2_stores_the_differences_named_so_with_the_recipe(tmp_path: Path) -> None:
    rows = random_rows()
    path = tmp_path / "t.parquet"
    trials.write_parquet(path, rows, {"trial": "t"})
    table = pq.read_table(path)
    meta = json.loads(table.schema.metadata[b"kneectl"])
    assert meta["format_version"] == trials.FORMAT_VERSION == 2
    assert meta["trial"] == "t"
    assert meta["columns"]["sync_late_us-wake_latency_us"] == {
        "of": "sync_late_us",
        "minus": {"wake_latency_us": 1},
    }
    assert meta["columns"]["z1_mdeg-actual_mdeg+desired_mdeg"]["of"] == "z1_mdeg"
    q = trials.to_file_columns(rows)
    stored = table.column("work_us-rx_us").to_numpy()
    assert np.array_equal(stored, q["work_us"] - q["rx_us"])  # what a pandas user reads
    assert table.schema.field("wake_latency_us").type == pa.int32()
    assert table.schema.field("rx_us").type == pa.int64()  # one value past int32


def test_a_format1_file_recorded_before_format2_still_reads(tmp_path: Path) -> None:
    table = pq.read_table(FORMAT1_FIXTURE)
    assert "format_version" not in json.loads(table.schema.metadata[b"kneectl"])
    rows = trials.read_trial(FORMAT1_FIXTURE)
    assert len(rows) == 600
    assert (rows["t_s"][0], rows["t_s"][-1]) == pytest.approx((260.158, 260.818))
    assert (rows["cycle"][0], rows["cycle"][-1]) == (260158, 260818)  # 61 cycles skipped
    assert np.all(np.diff(rows["cycle"]) > 0)
    stored = {n: table.column(n).to_numpy() for n in table.column_names}
    for name, (file_name, unit) in trials.FILE_COLUMNS.items():
        expect = stored[file_name] * unit if unit else stored[file_name]
        assert np.array_equal(rows[name], expect), name
    # and written again as format 2: the same rows, in fewer bytes
    again = tmp_path / "t.parquet"
    trials.write_parquet(again, rows, {"trial": "t"})
    assert_same_rows(trials.read_parquet(again), rows)
    assert again.stat().st_size < FORMAT1_FIXTURE.stat().st_size


def rewrite_metadata(path: Path, **edits: object) -> None:
    table = pq.read_table(path)
    meta = json.loads(table.schema.metadata[b"kneectl"]) | edits
    pq.write_table(table.replace_schema_metadata({"kneectl": json.dumps(meta)}), path)


def test_a_newer_format_is_refused_naming_its_version(tmp_path: Path) -> None:
    path = tmp_path / "t.parquet"
    trials.write_parquet(path, random_rows(10), {"trial": "t"})
    rewrite_metadata(path, format_version=3)
    with pytest.raises(ValueError, match="format version 3; this kneectl reads versions 1-2"):
        trials.read_trial(path)


def test_a_recipe_that_does_not_add_up_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "t.parquet"
    trials.write_parquet(path, random_rows(10), {"trial": "t"})
    meta = json.loads(pq.read_table(path).schema.metadata[b"kneectl"])
    columns = dict(meta["columns"])
    columns["work_us-rx_us"] = {"of": "work_us", "minus": {"no_such_us": 1}}
    rewrite_metadata(path, columns=columns)
    with pytest.raises(ValueError, match=r"\['work_us-rx_us'\] refer to no column"):
        trials.read_trial(path)
    del columns["work_us-rx_us"]
    rewrite_metadata(path, columns=columns)
    with pytest.raises(ValueError, match=r"no column for \['work_us'\]"):
        trials.read_trial(path)
