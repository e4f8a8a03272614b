"""Start-up refusals that need no bus: the exoskeleton's config without memory locking."""

from __future__ import annotations

from pathlib import Path

import pytest

from kneectl.bus import native
from kneectl.bus.spec import BusSpec
from kneectl.config import BENCH_PROFILE, SOURCE_TREE_CONFIG, load_config
from kneectl.daemon import service


@pytest.mark.parametrize("source", [SOURCE_TREE_CONFIG, BENCH_PROFILE])
def test_no_mlockall_refuses_the_exoskeletons_config_before_the_bus(
    source: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    opened: list[object] = []
    monkeypatch.setattr(native, "lock_memory", lambda: 12)  # ENOMEM, as RLIMIT_MEMLOCK gives
    monkeypatch.setattr(service, "open_bus", lambda spec: opened.append(spec))
    cfg = load_config(source)
    daemon = service.Daemon(
        cfg, BusSpec("virtual", "x"), str(tmp_path / "c.sock"), tmp_path, tmp_path / "state"
    )
    try:
        if cfg.daemon.require_realtime:
            with pytest.raises(service.StartupError, match=r"no mlockall.*require_realtime"):
                daemon.start()
            assert opened == []  # refused before the bus is touched
        else:  # the bench profile warns and goes on to the bus
            with pytest.raises(Exception):  # noqa: B017 - the fake bus is None
                daemon.start()
            assert opened
    finally:
        daemon.shutdown()
