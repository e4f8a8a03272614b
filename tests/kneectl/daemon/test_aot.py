"""kneectl/daemon/aot.py without a build: which cycle `kneectl run --cycle ...` gets, and a
build that does not fit is refused before it is loaded. (The build itself, and a daemon
running it on the bus: tests/integration/test_daemon_aot.py.)"""

from __future__ import annotations

import json
import shutil
import socket
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from kneectl.bus import native
from kneectl.bus.frames import WIRE_UDP_MULTICAST
from kneectl.config import load_config
from kneectl.daemon import aot
from kneectl.daemon.engine import ControlLoop


@pytest.fixture
def loop() -> Iterator[ControlLoop]:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    bus = native.BusSocket(
        sock, WIRE_UDP_MULTICAST, np.zeros(16, np.uint8), np.zeros(8, np.uint8), "test"
    )
    yield ControlLoop(load_config(), bus)
    sock.close()


def fake_build(
    directory: Path, runtime: dict[str, str] | None = None, layout: object = None
) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    aot.extension_path(directory).write_bytes(b"not an extension")
    manifest = {"runtime": runtime or aot._runtime(), "layout": layout or []}
    aot.manifest_path(directory).write_text(json.dumps(manifest))


def test_numba_when_asked_without_looking(tmp_path: Path) -> None:
    fake_build(tmp_path)
    choice = aot.choose("numba", {aot.ENV_DIR: str(tmp_path)})
    assert choice.kind == aot.NUMBA and "--cycle numba" in choice.reason


def test_auto_without_a_build_is_numba_and_says_where_it_looked(tmp_path: Path) -> None:
    choice = aot.choose("auto", {aot.ENV_DIR: str(tmp_path / "none")})
    assert choice.kind == aot.NUMBA
    assert choice.reason == f"no ahead-of-time build in {tmp_path / 'none'}"


def test_ahead_of_time_without_a_build_is_refused(tmp_path: Path) -> None:
    with pytest.raises(aot.CycleChoiceError, match="no ahead-of-time build in"):
        aot.choose("ahead-of-time", {aot.ENV_DIR: str(tmp_path)})
    with pytest.raises(aot.CycleChoiceError, match="one of auto, numba, ahead-of-time"):
        aot.choose("fast", {})


@pytest.mark.parametrize("key", ["ext_suffix", "python", "numpy", "source_digest", "cpu"])
def test_a_build_for_another_interpreter_is_not_used(tmp_path: Path, key: str) -> None:
    runtime = {**aot._runtime(), key: "0.0-other"}
    fake_build(tmp_path, runtime)
    choice = aot.choose("auto", {aot.ENV_DIR: str(tmp_path)})
    assert choice.kind == aot.NUMBA
    assert f"is for {key} 0.0-other" in choice.reason and "rebuild it" in choice.reason
    with pytest.raises(aot.CycleChoiceError, match=f"is for {key} 0.0-other"):
        aot.choose("ahead-of-time", {aot.ENV_DIR: str(tmp_path)})


def test_auto_with_a_build_that_does_not_load_is_numba_and_says_why(tmp_path: Path) -> None:
    fake_build(tmp_path)  # its manifest fits; the extension is no extension
    choice = aot.choose("auto", {aot.ENV_DIR: str(tmp_path)})
    assert choice.kind == aot.NUMBA and "does not load" in choice.reason, choice
    with pytest.raises(aot.CycleChoiceError, match="does not load"):
        aot.choose("ahead-of-time", {aot.ENV_DIR: str(tmp_path)})


def test_the_cpu_identity_is_this_cpus_and_stable() -> None:
    assert aot.cpu_identity() == aot.cpu_identity()
    assert len(aot.cpu_identity()) == 16


def test_an_unreadable_manifest_is_no_build(tmp_path: Path) -> None:
    fake_build(tmp_path)
    aot.manifest_path(tmp_path).write_text("{")
    assert aot.usable_build(tmp_path)[0] is None
    assert "unreadable" in aot.usable_build(tmp_path)[2]


def test_the_build_directory_follows_the_source_digest(tmp_path: Path) -> None:
    assert aot.build_dir({aot.ENV_DIR: str(tmp_path)}) == tmp_path
    cache = aot.build_dir({"NUMBA_CACHE_DIR": str(tmp_path / "cache")})
    assert cache.parent.parent == tmp_path / "cache" and cache.name == "aot"


def test_the_layout_names_each_array_by_dtype_order_and_writability(loop: ControlLoop) -> None:
    layout = aot.cycle_layout(loop._args())
    assert list(layout) == ["params", "io", "records", "controller", "shared"]
    assert layout["records"]["tuple"] == "CycleRecords"
    assert layout["shared"]["events"]["rows"]["ndim"] == 1
    assert layout["params"] == {
        "dtype": str(loop.params.dtype.descr), "aligned": loop.params.dtype.isalignedstruct,
        "ndim": 1, "order": "C", "writeable": True,
    }
    json.dumps(layout)  # plain data: it goes into the manifest
    changed = np.zeros(1, [("other", np.int64)])
    assert aot.arg_layout(changed) != aot.arg_layout(loop.params)
    readonly = loop.params.copy()
    readonly.flags.writeable = False
    assert aot.arg_layout(readonly)["writeable"] is False
    with pytest.raises(TypeError, match="not list"):
        aot.arg_layout([1])
    with pytest.raises(TypeError, match="not tuple"):
        aot.arg_layout((1, 2))


def test_a_build_for_other_arrays_is_refused_naming_the_first_difference(
    loop: ControlLoop, tmp_path: Path
) -> None:
    layout = json.loads(json.dumps(aot.cycle_layout(loop._args())))
    layout["records"]["measurement"]["dtype"] = "[('old', '<f8')]"
    fake_build(tmp_path, layout=layout)
    ext, built, _ = aot.usable_build(tmp_path)
    assert ext is not None
    choice = aot.CycleChoice(aot.AHEAD_OF_TIME, "test", ext, built)
    with pytest.raises(aot.CycleChoiceError, match=r"\(records\.measurement: built for"):
        aot.load_run_loop(choice, loop._args())


def test_a_build_that_does_not_load_is_refused_not_a_traceback(
    loop: ControlLoop, tmp_path: Path
) -> None:
    fake_build(tmp_path, layout=json.loads(json.dumps(aot.cycle_layout(loop._args()))))
    ext, built, _ = aot.usable_build(tmp_path)
    assert ext is not None
    choice = aot.CycleChoice(aot.AHEAD_OF_TIME, "test", ext, built)
    with pytest.raises(aot.CycleChoiceError, match=r"does not load .*--cycle numba"):
        aot.load_run_loop(choice, loop._args())


def fake_compiler(tmp_path: Path, takes_cxx: bool) -> Path:
    """A ``cc`` that compiles C, and C++ only when ``takes_cxx`` (gcc without g++: no cc1plus)."""
    cc = tmp_path / "cc"
    status = 0 if takes_cxx else 1
    cc.write_text(f'#!/bin/sh\n[ "$1 $2" = "-x c++" ] && exit {status}\nexit 0\n')
    cc.chmod(0o755)
    return cc


@pytest.mark.parametrize("takes_cxx", [True, False])
def test_a_compiler_without_cxx_is_named_as_what_the_build_lacks(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, takes_cxx: bool
) -> None:
    """numba.pycc checks that the compiler takes a .cxx file before it builds anything: a
    guest with gcc but not g++ failed the build with pycc's own conda advice (install-vm,
    2026-12-24); the check names the C++ compiler instead, before the build."""
    cc = fake_compiler(tmp_path, takes_cxx)
    monkeypatch.setattr(shutil, "which", lambda name: str(cc))
    assert aot.compiles_cxx(str(cc)) is takes_cxx
    missing = aot.missing_toolchain()
    assert ("a C++ compiler" in missing) is not takes_cxx, missing


def test_a_cpu_that_cannot_be_told_uses_no_build_and_builds_none(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Under ProcSubset=pid /proc/cpuinfo is hidden: the build's CPU cannot be checked, so
    it is not used, and the reason says why (not "is for cpu X, this is Y"); nor is a build
    made that could not be checked."""
    fake_build(tmp_path)
    monkeypatch.setattr(aot, "CPUINFO", tmp_path / "no-cpuinfo")
    assert aot.cpu_identity() == ""
    choice = aot.choose("auto", {aot.ENV_DIR: str(tmp_path)})
    assert choice.kind == aot.NUMBA and choice.reason == aot.CPU_UNKNOWN
    assert "the CPU's feature flags" in aot.missing_toolchain()
