"""Log lines carry the journal's priority when stdout is the journal (kneectl/logs.py)."""

from __future__ import annotations

import io
import json
import os
from pathlib import Path

import pytest
import structlog

from kneectl.logs import configure_logging, get_logger, stream_is_journal


@pytest.fixture(autouse=True)
def _reset_structlog() -> object:
    yield
    structlog.reset_defaults()


def lines(stream: io.StringIO) -> list[str]:
    return stream.getvalue().splitlines()


def test_each_level_gets_its_syslog_priority_prefix() -> None:
    out = io.StringIO()
    configure_logging(json_lines=True, stream=out, journal=True)
    log = get_logger(component="daemon")
    log.error("fault", reason="angle_high")
    log.warning("emergency message")
    log.info("ready")
    log.critical("critical")
    error, warning, info, critical = lines(out)
    assert error.startswith("<3>{") and json.loads(error[3:])["event"] == "fault"
    assert warning.startswith("<4>{")
    assert info.startswith("<6>{")
    assert critical.startswith("<2>{")


def test_an_exception_is_an_error() -> None:
    out = io.StringIO()
    configure_logging(json_lines=True, stream=out, journal=True)
    try:
        raise ValueError("boom")
    except ValueError:
        get_logger().exception("request failed")
    assert lines(out)[0].startswith("<3>{")


def test_no_prefix_off_the_journal() -> None:
    out = io.StringIO()
    configure_logging(json_lines=True, stream=out, journal=False)
    get_logger().error("fault")
    assert lines(out)[0].startswith("{")


def test_the_journal_is_recognised_by_its_device_and_inode(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    with (tmp_path / "stream").open("w") as stream, (tmp_path / "other").open("w") as other:
        st = os.fstat(stream.fileno())
        monkeypatch.setenv("JOURNAL_STREAM", f"{st.st_dev}:{st.st_ino}")
        assert stream_is_journal(stream)
        assert not stream_is_journal(other)
        assert not stream_is_journal(io.StringIO())  # no file descriptor
        configure_logging(json_lines=True, stream=stream)  # journal: detected
        get_logger().error("fault")
        monkeypatch.delenv("JOURNAL_STREAM")
        assert not stream_is_journal(stream)
    assert (tmp_path / "stream").read_text().startswith("<3>{")


def test_the_daemons_fault_event_reaches_the_journal_at_priority_3(tmp_path: Path) -> None:
    """The line the daemon writes for a fault the cycle latched (its event ring, drained by
    Daemon._pump_events) starts with <3>: `journalctl -p err` shows it."""
    import numpy as np

    from kneectl.bus.spec import BusSpec
    from kneectl.config import load_config
    from kneectl.daemon.layout import EVENT, Event
    from kneectl.daemon.service import Daemon

    events = np.zeros(1, EVENT)
    events[0] = (1.25, Event.FAULT, 1, 1.2, 0, 1.1)

    class Loop:
        def drain_events(self) -> np.ndarray:
            return events

    out = io.StringIO()
    configure_logging(json_lines=True, stream=out, journal=True)
    daemon = Daemon(load_config(), BusSpec("virtual", "x"), str(tmp_path / "c.sock"), tmp_path)
    daemon.loop = Loop()  # type: ignore[assignment]
    daemon._pump_events()
    (line,) = lines(out)
    assert line.startswith("<3>{"), line
    entry = json.loads(line[3:])
    assert entry["event"] == "fault" and entry["level"] == "error" and entry["loop_time_s"] == 1.25
