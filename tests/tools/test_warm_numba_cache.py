"""tools/warm_numba_cache.py's stamp rounding, which .ci/run does first on a fresh clone."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from tests.tools import tool_module

STAMP_NS = 1_700_000_000_123_456_789


def _tree(root: Path) -> list[Path]:
    paths = []
    for package in ("kneectl", "firmware_sim"):
        (root / package / "sub").mkdir(parents=True)
        for path in (root / package / "a.py", root / package / "sub" / "b.py"):
            path.write_text("x = 1\n")
            os.utime(path, ns=(0, STAMP_NS))
            paths.append(path)
    (root / "README.md").write_text("not a package source\n")
    os.utime(root / "README.md", ns=(0, STAMP_NS))
    return paths


def test_mtimes_only_rounds_the_package_sources_and_compiles_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    tool = tool_module("warm_numba_cache")
    sources = _tree(tmp_path)
    monkeypatch.setattr(tool, "ROOT", tmp_path)
    assert tool.main(["--whole-second-mtimes", "--mtimes-only"]) == 0
    out = capsys.readouterr().out
    assert "modification times of 4 source files set to their whole second" in out
    assert "numba cache" not in out  # it compiled nothing
    assert {p.stat().st_mtime_ns for p in sources} == {STAMP_NS - STAMP_NS % 1_000_000_000}
    assert (tmp_path / "README.md").stat().st_mtime_ns == STAMP_NS  # not a package's source
    assert tool.main(["--whole-second-mtimes", "--mtimes-only"]) == 0  # again: nothing moves
    assert "of 0 source files" in capsys.readouterr().out


def test_mtimes_only_alone_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        tool_module("warm_numba_cache").main(["--mtimes-only"])
    assert exit_.value.code == 2
    assert "--mtimes-only goes with --whole-second-mtimes" in capsys.readouterr().err
