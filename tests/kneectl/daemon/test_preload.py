"""The cycle compiled on a thread while the bus comes up (kneectl/daemon/preload.py)."""

from __future__ import annotations

import os
from pathlib import Path

import numba
import pytest

from kneectl import cli
from kneectl.bus import native
from kneectl.bus.spec import BusSpec
from kneectl.config import default_config_path, edited_yaml, load_config
from kneectl.daemon import engine
from kneectl.daemon.loop import run_loop
from kneectl.daemon.preload import CyclePreload


def test_the_preload_compiles_the_cycle_for_the_arrays_of_the_daemons_socket() -> None:
    cfg = load_config()
    assert CyclePreload(cfg).start().join() >= 0.0
    pid = os.getpid() & 0xFFFF
    sock = native.open_bus_socket(BusSpec("udp_multicast", f"239.205.{pid >> 8}.{pid & 0xFF}"))
    try:
        loop = engine.ControlLoop(cfg, sock)
        signature = tuple(numba.typeof(a) for a in loop._args())  # type: ignore[no-untyped-call]
        # the stand-in's types are the real socket's: the daemon's compile finds it done
        assert signature in run_loop.overloads
        compiled = len(run_loop.overloads)
        loop.compile()
        assert len(run_loop.overloads) == compiled
    finally:
        sock.close()


def test_what_the_thread_raised_is_raised_by_join(monkeypatch: pytest.MonkeyPatch) -> None:
    def broken(cfg: object) -> float:
        raise OSError("numba's cache directory is not writable")

    monkeypatch.setattr(engine, "compile_cycle", broken)
    preload = CyclePreload(load_config()).start()
    with pytest.raises(OSError, match="not writable"):
        preload.join()


def test_a_bad_config_starts_no_preload(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    started: list[CyclePreload] = []

    def start(self: CyclePreload) -> CyclePreload:
        started.append(self)
        return self

    monkeypatch.setattr(CyclePreload, "start", start)
    bad = tmp_path / "bad.yaml"
    bad.write_text(edited_yaml(default_config_path(), {"loop.period_s": -0.001}))
    code = cli.main(["run", "--config", str(bad), "--bus", "virtual:x"])
    assert code == 2
    assert "period_s" in capsys.readouterr().err
    assert started == []
