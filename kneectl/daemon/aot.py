"""The cycle built ahead of time: ``kneectl.daemon.loop.run_loop`` as a CPython extension, so
that the daemon runs it without importing numba (kneectl/jit.py).

    python -m kneectl.daemon.aot build [--config FILE]    # tools/install runs it
    python -m kneectl.daemon.aot check                    # is there a build this tree can use?

Why: numba's import, its CPU target's set-up and the cycle's load from numba's cache are
most of the daemon's warm start-up (a release on a 2-vCPU EPYC: 0.69 s with numba's cycle,
0.34 s with this build, docs/deployment.md); a
process that imports the extension instead starts without them, and without llvmlite's
~150 MB of mappings. The same source is compiled (numba.pycc, numba's ahead-of-time
compiler) for the same argument types, with the GIL released as ``nogil=True`` releases it.

Where a build lives: ``aot/`` in the cache directory of kneectl/numba_cache.py, whose name is
a digest of every source file, so a build from other sources is never found: a stale build
is an absent one. ``$KNEECTL_CYCLE_DIR`` names another directory (tests, a read-only
image). Beside the extension, ``kneectl_cycle.json`` says what it was built for: Python's
extension suffix and numpy's version (checked before anything of the daemon is imported),
and the layout of the cycle's arguments, each array's dtype, dimensions, order and
writability (checked against the daemon's own arrays before the first call: pycc's wrapper
does not check them, and a mismatch would read one record's fields as another's).

The build needs numba, setuptools and a C compiler (pycc links with them); the daemon that
runs it needs none of the three. Without a build, ``kneectl run`` runs the cycle with numba
as before (``--cycle numba`` asks for that; ``--cycle ahead-of-time`` refuses to start
without a build).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import json
import os
import shutil
import subprocess
import sys
import sysconfig
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from kneectl import numba_cache

__all__ = [
    "CycleChoice",
    "CycleChoiceError",
    "arg_layout",
    "build",
    "build_dir",
    "choose",
    "load_run_loop",
]

MODULE = "kneectl_cycle"
ENV_DIR = "KNEECTL_CYCLE_DIR"
CHOICES = ("auto", "numba", "ahead-of-time")
NUMBA = "numba"
AHEAD_OF_TIME = "ahead-of-time"


class CycleChoiceError(RuntimeError):
    """The cycle asked for cannot be had (no usable build for ``--cycle ahead-of-time``, or a
    build for other arrays)."""


def build_dir(environ: Mapping[str, str] = os.environ) -> Path:
    """Where this tree's build is (or goes): $KNEECTL_CYCLE_DIR, else aot/ in its cache."""
    given = environ.get(ENV_DIR, "")
    return Path(given) if given else numba_cache.cache_dir(environ) / "aot"


def extension_path(directory: Path) -> Path:
    return directory / f"{MODULE}{sysconfig.get_config_var('EXT_SUFFIX')}"


def manifest_path(directory: Path) -> Path:
    return directory / f"{MODULE}.json"


# ControlLoop._args(), in order
ARG_NAMES = ("params", "io", "records", "controller", "shared")


def cycle_layout(args: tuple[Any, ...]) -> dict[str, Any]:
    """The layout (:func:`arg_layout`) of the cycle's arguments, by name."""
    return {name: arg_layout(value) for name, value in zip(ARG_NAMES, args, strict=True)}


def arg_layout(value: Any) -> Any:
    """What numba types a cycle's argument by, as plain data (JSON): for a NamedTuple of
    kneectl/daemon/layout.py its fields by name, for an array its dtype (fields, offsets,
    alignment), dimensions, order and writability. Sizes are not in it: the build takes
    arrays of any length."""
    import numpy as np

    if isinstance(value, tuple) and hasattr(value, "_fields"):
        return {"tuple": type(value).__name__,
                **{name: arg_layout(item) for name, item in zip(value._fields, value, strict=True)}}
    if isinstance(value, np.ndarray):
        order = "C" if value.flags.c_contiguous else "F" if value.flags.f_contiguous else "A"
        return {
            "dtype": str(value.dtype.descr),
            "aligned": bool(value.dtype.isalignedstruct),
            "ndim": value.ndim,
            "order": order,
            "writeable": bool(value.flags.writeable),
        }
    raise TypeError(f"the cycle takes arrays and tuples of them, not {type(value).__name__}")


def _numpy_version() -> str:
    import numpy as np

    return str(np.__version__)


CPUINFO = Path("/proc/cpuinfo")
CPU_UNKNOWN = (
    f"this CPU cannot be told: {CPUINFO} has no feature flags here (a unit with "
    "ProcSubset=pid hides it), and a build for another CPU could run instructions this one lacks"
)


def cpu_identity() -> str:
    """This CPU's model and feature flags, as a short digest ("" when they cannot be read):
    the build is compiled for the CPU it is built on (``host``), and a build copied to
    another CPU could run instructions that CPU lacks (numba keys its own cache on the CPU
    for the same reason)."""
    import hashlib

    first: dict[str, str] = {}  # the first CPU's entries
    with contextlib.suppress(OSError):
        for line in CPUINFO.read_text().splitlines():
            key, _, value = line.partition(":")
            first.setdefault(key.strip(), value.strip())
    flags = " ".join(sorted((first.get("flags") or first.get("Features") or "").split()))
    if not flags:
        return ""
    text = f"{os.uname().machine}|{first.get('model name', '')}|{flags}"
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _runtime() -> dict[str, str]:
    """What an extension must have been built for to load into this process: the
    interpreter, numpy, the sources (kneectl/numba_cache.py's digest: a build in
    $KNEECTL_CYCLE_DIR is not in a digested directory) and the CPU."""
    return {
        "ext_suffix": str(sysconfig.get_config_var("EXT_SUFFIX")),
        "python": sys.version.split()[0],
        "numpy": _numpy_version(),
        "source_digest": numba_cache.source_digest(),
        "cpu": cpu_identity(),
    }


@dataclass(frozen=True)
class CycleChoice:
    """Which cycle this daemon runs, and why."""

    kind: str  # NUMBA or AHEAD_OF_TIME
    reason: str
    path: Path | None = None  # the extension (AHEAD_OF_TIME)
    layout: Any = None  # the argument layout it was built for (AHEAD_OF_TIME)
    run_loop: Callable[..., int] | None = None  # its run_loop, imported (AHEAD_OF_TIME)


def usable_build(directory: Path) -> tuple[Path | None, Any, str]:
    """(extension, its argument layout, "") for a build this interpreter can load, else
    (None, None, why not)."""
    ext, manifest = extension_path(directory), manifest_path(directory)
    if not ext.is_file() or not manifest.is_file():
        return None, None, f"no ahead-of-time build in {directory}"
    try:
        built = json.loads(manifest.read_text())
        for_runtime, layout = built["runtime"], built["layout"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        return None, None, f"{manifest}: unreadable ({exc})"
    runtime = _runtime()
    if not runtime["cpu"]:
        return None, None, CPU_UNKNOWN
    for key, have in runtime.items():
        if for_runtime.get(key) != have:
            return None, None, (
                f"the ahead-of-time build in {directory} is for {key} {for_runtime.get(key)}, "
                f"this is {have}: rebuild it (python -m kneectl.daemon.aot build)"
            )
    return ext, layout, ""


def choose(asked: str, environ: Mapping[str, str] = os.environ) -> CycleChoice:
    """The cycle for ``kneectl run --cycle ASKED``. Call it before anything that imports the
    kernels: an ahead-of-time choice turns numba off for this process (jit.without_numba).
    Raises CycleChoiceError for ``ahead-of-time`` without a usable build."""
    if asked not in CHOICES:
        raise CycleChoiceError(f"--cycle {asked}: one of {', '.join(CHOICES)}")
    if asked == NUMBA:
        return CycleChoice(NUMBA, "asked for (--cycle numba)")
    directory = build_dir(environ)
    ext, layout, why_not = usable_build(directory)
    run_loop = None
    if ext is not None:
        try:  # it imports no numba: tried here, while numba's cycle can still be had
            run_loop = _import_run_loop(ext)
        except (ImportError, OSError, AttributeError) as exc:
            why_not = (
                f"the ahead-of-time build {ext} does not load ({exc}): rebuild it "
                "(python -m kneectl.daemon.aot build)"
            )
    if run_loop is None:
        if asked == AHEAD_OF_TIME:
            raise CycleChoiceError(f"--cycle ahead-of-time: {why_not}")
        return CycleChoice(NUMBA, why_not)
    from kneectl import jit

    jit.without_numba()
    return CycleChoice(
        AHEAD_OF_TIME, f"built for this tree ({directory})", ext, layout, run_loop
    )


def load_run_loop(choice: CycleChoice, args: tuple[Any, ...]) -> Callable[..., int]:
    """The extension's ``run_loop``, once ``args`` (ControlLoop._args()) are what it was
    built for; CycleChoiceError naming the first difference otherwise."""
    assert choice.kind == AHEAD_OF_TIME and choice.path is not None
    have = json.loads(json.dumps(cycle_layout(args)))  # as the manifest holds it
    if have != choice.layout:
        raise CycleChoiceError(
            f"the ahead-of-time build {choice.path} is for other arrays than this daemon's "
            f"({_first_difference(choice.layout, have)}): rebuild it "
            "(python -m kneectl.daemon.aot build) or run with --cycle numba"
        )
    try:
        return choice.run_loop or _import_run_loop(choice.path)
    except (ImportError, OSError, AttributeError) as exc:
        raise CycleChoiceError(
            f"the ahead-of-time build {choice.path} does not load ({exc}): rebuild it "
            "(python -m kneectl.daemon.aot build) or run with --cycle numba"
        ) from None


def _import_run_loop(path: Path) -> Callable[..., int]:
    spec = importlib.util.spec_from_file_location(MODULE, path)
    if spec is None or spec.loader is None:
        raise ImportError(f"{path}: not loadable as an extension")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    run_loop: Callable[..., int] = module.run_loop
    return run_loop


# a build is tried in an interpreter of its own, without numba, before it is put in place
_TRY_IMPORT = """
import sys
from kneectl import jit
jit.without_numba()
from kneectl.daemon.aot import _import_run_loop
from pathlib import Path
_import_run_loop(Path(sys.argv[1]))
assert "numba" not in sys.modules, "the extension imported numba"
"""


def _first_difference(built: Any, have: Any, where: str = "") -> str:
    """Where two layouts differ first: the argument's dotted name, and both sides."""
    nested = isinstance(built, dict) and isinstance(have, dict) and "dtype" not in built
    if nested and built.keys() == have.keys():
        for key in built:
            if built[key] != have[key]:
                return _first_difference(built[key], have[key], f"{where}.{key}".lstrip("."))
    return f"{where or 'the arguments'}: built for {built}, here {have}"


# --- the build ------------------------------------------------------------------------------


@contextlib.contextmanager
def _releasing_gil() -> Iterator[None]:
    """pycc's wrapper holds the GIL while the function runs unless its compile flags say
    ``release_gil`` (numba.pycc.compiler takes its Flags class at call time, and has no
    option for it): the cycle would stop every Python thread of the daemon for as long as it
    runs. Patched for the build's duration only."""
    import numba.pycc.compiler as pycc_compiler

    base = pycc_compiler.Flags  # type: ignore[attr-defined]

    class ReleasingFlags(base):  # type: ignore[misc, valid-type]
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            self.release_gil = True

    pycc_compiler.Flags = ReleasingFlags  # type: ignore[attr-defined]
    try:
        yield
    finally:
        pycc_compiler.Flags = base  # type: ignore[attr-defined]


def build(config: Path | None = None, directory: Path | None = None) -> dict[str, Any]:
    """Compile the cycle ahead of time for the arrays the daemon would give it (config
    ``config``) into ``directory`` (default :func:`build_dir`); what it did, as a dict.
    Replaces an older build atomically (a daemon starting meanwhile finds one or the other)."""
    import socket
    import warnings

    import numpy as np

    from kneectl import jit

    if not jit.NUMBA:
        raise RuntimeError("the ahead-of-time build needs numba (this process runs without)")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # numba.pycc's pending deprecation
        from numba.pycc import CC  # type: ignore[attr-defined]
    from kneectl.bus import native
    from kneectl.bus.frames import WIRE_UDP_MULTICAST
    from kneectl.config import load_config
    from kneectl.daemon.engine import ControlLoop
    from kneectl.daemon.loop import run_loop

    target = directory or build_dir()
    target.mkdir(parents=True, exist_ok=True)
    cfg = load_config(config)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # for its descriptor only
    try:
        bus = native.BusSocket(
            sock, WIRE_UDP_MULTICAST, np.zeros(16, np.uint8), np.zeros(8, np.uint8), "aot"
        )
        args = ControlLoop(cfg, bus)._args()
    finally:
        sock.close()
    signature = jit.numba_types().int64(*(jit.typeof(a) for a in args))
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix=".build-", dir=target) as scratch:
        cc = CC(MODULE)  # type: ignore[no-untyped-call]
        cc.output_dir = scratch
        cc.target_cpu = "host"  # as the jitted cycle: built on the machine that runs it
        cc.export("run_loop", signature)(run_loop.py_func)  # type: ignore[attr-defined, no-untyped-call]
        with _releasing_gil():
            cc.compile()
        built = Path(scratch) / extension_path(target).name
        tried = subprocess.run(
            [sys.executable, "-c", _TRY_IMPORT, str(built)], capture_output=True, text=True
        )
        if tried.returncode != 0:
            raise RuntimeError(f"the build {built.name} does not load:\n{tried.stderr[-2000:]}")
        manifest = {
            "runtime": _runtime(),
            "layout": cycle_layout(args),
            "built_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
        staged_manifest = Path(scratch) / manifest_path(target).name
        staged_manifest.write_text(json.dumps(manifest, indent=1) + "\n")
        # the manifest goes last: until it is there, a starting daemon finds no build
        with contextlib.suppress(FileNotFoundError):
            manifest_path(target).unlink()
        os.replace(built, extension_path(target))
        os.replace(staged_manifest, manifest_path(target))
    return {
        "extension": str(extension_path(target)),
        "bytes": extension_path(target).stat().st_size,
        "compile_s": round(time.perf_counter() - t0, 2),
        "cpu": "host",
    }


def compiles_cxx(compiler: str) -> bool:
    """Whether ``compiler`` compiles C++: numba.pycc refuses to build unless the compiler
    takes a .cxx file too (gcc without g++ does not: no cc1plus)."""
    try:
        proc = subprocess.run(
            [compiler, "-x", "c++", "-fsyntax-only", "-"],
            input="int main(void) { return 0; }\n",
            capture_output=True,
            text=True,
            timeout=120,
        )
    except (OSError, subprocess.TimeoutExpired):
        return False
    return proc.returncode == 0


def missing_toolchain() -> str:
    """What the build lacks of setuptools, a C (and C++) compiler and Python's headers (""
    when none): pycc compiles a C file of its own against Python.h and links with the
    compiler, after checking that the compiler takes C++ too."""
    missing = []
    if importlib.util.find_spec("setuptools") is None:
        missing.append("setuptools")
    named = (sysconfig.get_config_var("CC") or "cc").split()[0]
    compiler = shutil.which(named) or shutil.which("cc")
    if compiler is None:
        missing.append(f"a C compiler ({named})")
    elif not compiles_cxx(compiler):
        missing.append(f"a C++ compiler ({compiler} -x c++ fails; pycc checks for one: g++)")
    headers = Path(sysconfig.get_path("include")) / "Python.h"
    if not headers.is_file():
        missing.append(f"Python's headers ({headers}: python3-dev)")
    if not cpu_identity():
        missing.append(f"the CPU's feature flags ({CPUINFO}: the CPU the build is for)")
    return ", ".join(missing)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m kneectl.daemon.aot", description=(__doc__ or "").splitlines()[0]
    )
    sub = parser.add_subparsers(dest="what", required=True)
    b = sub.add_parser("build", help="compile the cycle into this tree's build directory")
    b.add_argument("--config", type=Path, help="config file (default: as kneectl run)")
    b.add_argument("--dir", type=Path, help=f"where (default: ${ENV_DIR}, else the cache's aot/)")
    c = sub.add_parser("check", help="say whether kneectl run would find a usable build")
    c.add_argument("--dir", type=Path, help=f"where (default: ${ENV_DIR}, else the cache's aot/)")
    args = parser.parse_args(argv)
    directory = args.dir or build_dir()
    if args.what == "check":
        ext, _layout, why_not = usable_build(directory)
        print(f"ahead-of-time cycle: {ext}" if ext else f"no usable build: {why_not}")
        return 0 if ext else 1
    missing = missing_toolchain()
    if missing:
        print(f"the ahead-of-time build needs {missing}; the daemon will run the cycle with "
              "numba", file=sys.stderr)
        return 3
    done = build(args.config, directory)
    print(json.dumps(done))
    return 0


if __name__ == "__main__":
    sys.exit(main())
