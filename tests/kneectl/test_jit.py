"""kneectl/jit.py: a process without numba (the daemon on the cycle built ahead of time) imports
the daemon without numba, computes its start-up arrays as numba would, and refuses, by
name, a call from Python to what only numba can run."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from kneectl import jit
from kneectl.config import load_config
from kneectl.daemon.engine import controller_arrays
from tests.busutil import REPO_ROOT

WITHOUT_NUMBA = """
import json, sys
from kneectl import jit
jit.without_numba()
import kneectl.daemon.service
from kneectl.bus import native
from kneectl.config import load_config
from kneectl.daemon import layout
from kneectl.daemon.engine import controller_arrays
refused = {}
for name, call in (("now_ns", lambda: native.now_ns(native.np.zeros(2, native.np.int64))),
                   ("compiler_barrier", layout.compiler_barrier)):
    try:
        call()
        refused[name] = None
    except jit.NumbaOnlyError as exc:
        refused[name] = str(exc)
ctl = controller_arrays(load_config())
print(json.dumps({
    "numba": "numba" in sys.modules, "llvmlite": "llvmlite" in sys.modules,
    "refused": refused,
    "arrays": {name: getattr(ctl, name).tolist() for name in ctl._fields},
}))
"""


def run_without_numba() -> dict[str, object]:
    proc = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(WITHOUT_NUMBA)],
        capture_output=True, text=True, timeout=120, cwd=REPO_ROOT, check=False,
    )
    assert proc.returncode == 0, proc.stderr
    result: dict[str, object] = json.loads(proc.stdout.splitlines()[-1])
    return result


@pytest.fixture(scope="module")
def without_numba() -> dict[str, object]:
    return run_without_numba()


def test_the_daemon_imports_without_numba(without_numba: dict[str, object]) -> None:
    assert without_numba["numba"] is False
    assert without_numba["llvmlite"] is False


def test_what_only_numba_runs_is_refused_by_name(without_numba: dict[str, object]) -> None:
    refused = without_numba["refused"]
    assert isinstance(refused, dict)
    assert refused["now_ns"] is not None and "clock_gettime" in refused["now_ns"]
    assert refused["compiler_barrier"] is not None
    assert "compiler_barrier" in refused["compiler_barrier"]
    assert "without numba" in refused["now_ns"]


def test_the_start_up_arrays_are_numbas_in_plain_python(without_numba: dict[str, object]) -> None:
    """controller_arrays runs the trajectory's and the kernel's helpers (jitted here, plain
    Python there): the cycle gets the same numbers either way."""
    ctl = controller_arrays(load_config())
    arrays = without_numba["arrays"]
    assert isinstance(arrays, dict)
    for name in ctl._fields:
        np.testing.assert_array_equal(np.array(arrays[name]), getattr(ctl, name), err_msg=name)


def test_numba_cannot_be_turned_off_once_the_kernels_are_imported() -> None:
    assert jit.NUMBA  # this process imported them with numba (above)
    with pytest.raises(RuntimeError, match=r"kneectl\.bus\.native"):
        jit.without_numba()
    assert jit.NUMBA
