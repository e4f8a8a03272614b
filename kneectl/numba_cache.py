"""numba's cache, in a directory named by the source it was compiled from.

numba checks a cached function against the time stamp of its own file only. A function
compiled into another one (the controller step into the cycle's ``run_loop``, a layout
table's constants into every stage, the plant into firmware_sim's cycle) is not recompiled
when its file changes: the stale machine code runs, with the old array layouts. It happened
twice while the cycle was being rebuilt: a cycle compiled against the old kernel's
parameter layout read past the end of its parameter vector. So the cache is kept under a
directory named by a digest of every source file of kneectl and firmware_sim (path, size,
modification time): a change to any of them starts a fresh cache (everything compiles again
once), an unchanged tree reuses its cache.

The base directory is ``$NUMBA_CACHE_DIR`` when it is given (the service unit's
/var/cache/kneectl/numba; tools that time a cold start give an empty one), else
``.numba-cache`` beside the packages when that is writable (a source checkout), else
``~/.cache/kneectl/numba``. :func:`configure` runs when kneectl is first imported, before
numba reads its configuration; a process started from this one inherits the digested
directory, and one running another tree (another digest) gets its own beside it.
"""

from __future__ import annotations

import hashlib
import os
import sys
from collections.abc import Mapping
from pathlib import Path

__all__ = ["configure", "source_digest"]

ENV_CACHE_DIR = "NUMBA_CACHE_DIR"
ENV_DIGESTED = "KNEECTL_NUMBA_CACHE_DIR"  # the NUMBA_CACHE_DIR configure() set, if it did
TREE = Path(__file__).resolve().parent.parent  # holds kneectl/ and firmware_sim/
PACKAGES = ("kneectl", "firmware_sim")
DIGEST_CHARS = 16


def source_digest(tree: Path = TREE) -> str:
    """A digest of every Python source file of the packages: its path, size and modification
    time (what numba itself checks, for one file; a stat per file, ~1 ms for the tree)."""
    digest = hashlib.sha256()
    for package in PACKAGES:
        for path in sorted((tree / package).rglob("*.py")):
            stat = path.stat()
            digest.update(f"{path.relative_to(tree).as_posix()}\0{stat.st_size}\0"
                          f"{stat.st_mtime_ns}\0".encode())
    return digest.hexdigest()[:DIGEST_CHARS]


def _default_base(tree: Path) -> Path:
    local = tree / ".numba-cache"
    if os.access(tree, os.W_OK) or (local.is_dir() and os.access(local, os.W_OK)):
        return local
    cache_home = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(cache_home) / "kneectl" / "numba"


def cache_dir(environ: Mapping[str, str], tree: Path = TREE) -> Path:
    """Where this tree's compiled code goes, given the environment."""
    given = environ.get(ENV_CACHE_DIR, "")
    if given and given == environ.get(ENV_DIGESTED):
        base = Path(given).parent  # inherited from a kneectl process: digested already
    elif given:
        base = Path(given)
    else:
        base = _default_base(tree)
    return base / source_digest(tree)


def configure() -> Path:
    """Point numba at this tree's cache directory (see the module docstring)."""
    path = cache_dir(os.environ)
    os.environ[ENV_CACHE_DIR] = os.environ[ENV_DIGESTED] = str(path)
    config = sys.modules.get("numba.core.config")
    if config is not None:  # numba was imported first: it has read the environment already
        config.CACHE_DIR = str(path)  # type: ignore[attr-defined]
    return path
