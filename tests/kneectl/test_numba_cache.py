"""numba's cache directory follows the source (kneectl/numba_cache.py): a change to any file
of kneectl or firmware_sim gives a fresh directory, so no stale compiled cycle runs."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

from kneectl import numba_cache
from tests.busutil import REPO_ROOT


def copy_tree(dst: Path) -> Path:
    for package in numba_cache.PACKAGES:
        shutil.copytree(
            REPO_ROOT / package, dst / package, ignore=shutil.ignore_patterns("__pycache__")
        )
    return dst


def test_a_change_to_any_source_file_changes_the_directory(tmp_path: Path) -> None:
    tree = copy_tree(tmp_path / "tree")
    before = numba_cache.source_digest(tree)
    assert numba_cache.source_digest(tree) == before
    layout = tree / "kneectl" / "daemon" / "layout.py"
    layout.write_text(layout.read_text() + "\n# one more line\n")
    assert numba_cache.source_digest(tree) != before
    (tree / "firmware_sim" / "extra.py").write_text("X = 1\n")
    assert len({before, numba_cache.source_digest(tree)}) == 2


def test_the_base_is_the_given_directory_else_the_tree(tmp_path: Path) -> None:
    tree = copy_tree(tmp_path / "tree")
    digest = numba_cache.source_digest(tree)
    given = str(tmp_path / "cache")
    assert numba_cache.cache_dir({"NUMBA_CACHE_DIR": given}, tree) == Path(given) / digest
    assert numba_cache.cache_dir({}, tree) == tree / ".numba-cache" / digest


def test_an_inherited_directory_is_not_digested_twice(tmp_path: Path) -> None:
    tree = copy_tree(tmp_path / "tree")
    first = numba_cache.cache_dir({"NUMBA_CACHE_DIR": str(tmp_path / "c")}, tree)
    inherited = {"NUMBA_CACHE_DIR": str(first), "KNEECTL_NUMBA_CACHE_DIR": str(first)}
    assert numba_cache.cache_dir(inherited, tree) == first
    other = copy_tree(tmp_path / "other")
    (other / "kneectl" / "extra.py").write_text("Y = 2\n")
    assert numba_cache.cache_dir(inherited, other) == first.parent / numba_cache.source_digest(
        other
    )


def test_a_process_importing_either_package_compiles_into_the_digested_directory(
    tmp_path: Path,
) -> None:
    env = {k: v for k, v in os.environ.items() if not k.endswith("NUMBA_CACHE_DIR")}
    env["NUMBA_CACHE_DIR"] = str(tmp_path / "cache")
    expected = tmp_path / "cache" / numba_cache.source_digest()
    for package in ("kneectl", "firmware_sim"):
        out = subprocess.run(
            [sys.executable, "-c",
             f"import numba.core.config as c, {package}, os; "
             "print(c.CACHE_DIR); print(os.environ['NUMBA_CACHE_DIR'])"],
            env=env, cwd=REPO_ROOT, capture_output=True, text=True, check=True,
        ).stdout.split()
        assert out == [str(expected)] * 2, (package, out)
