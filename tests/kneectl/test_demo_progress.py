"""The demo's start-up display, from a daemon log written by hand."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from kneectl.demo import COMPILING_AFTER, follow_startup


class Running:
    def poll(self) -> None:
        return None


def log_line(event: str, **fields: Any) -> str:
    return json.dumps({"event": event, "level": "info", **fields}) + "\n"


def test_each_step_once_and_the_compile_time_while_it_compiles(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log = tmp_path / "daemon.log"
    log.write_text(
        log_line("starting")
        + log_line("boot-up received")
        + log_line("identity verified")
        + log_line("PDO mappings written and read back")
        + log_line(COMPILING_AFTER)
    )

    def finish() -> None:
        time.sleep(1.3)
        with log.open("a") as fh:
            fh.write(log_line("control cycle compiled", seconds=1.3))
            fh.write('{"event": "ready", "lev')  # a line being written: not read yet
            fh.flush()
            time.sleep(0.3)
            fh.write('el": "info"}\n')

    writer = threading.Thread(target=finish)
    writer.start()
    seen = follow_startup(log, Running(), 10.0, tty=True)  # type: ignore[arg-type]
    writer.join()
    assert seen == [
        "boot-up received",
        "identity verified",
        "PDO mappings written and read back",
        COMPILING_AFTER,
        "control cycle compiled",
        "ready",
    ]
    out = capsys.readouterr().out
    assert "compiling the control cycle (numba) … 1 s" in out
    assert out.count("cycle compiled") == 1 and out.rstrip().endswith("READY")
