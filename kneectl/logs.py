"""Structured logs: JSON lines on stdout for journald, readable text on a terminal.

Only start-up steps, state changes, faults and commands are logged, always from Python
threads: the cycle itself never logs (its events reach the log through the event ring).

Under systemd, stdout is a stream into the journal, which gives every line the unit's
default priority (info) unless the line begins with a syslog level prefix such as ``<3>``
(sd-daemon(3); ``SyslogLevelPrefix=`` is on by default): the prefix is taken off and becomes
the entry's PRIORITY. So when stdout is the journal (``$JOURNAL_STREAM`` names it,
systemd.exec(5)), each line starts with its level's prefix and ``journalctl -p err`` finds
the faults.
"""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Callable
from typing import Any

import structlog

__all__ = ["JOURNAL_PRIORITY", "configure_logging", "get_logger", "stream_is_journal"]

# structlog's level names → syslog priorities (RFC 5424; journalctl -p takes the same numbers)
JOURNAL_PRIORITY = {
    "critical": 2,
    "exception": 3,
    "error": 3,
    "warning": 4,
    "warn": 4,
    "info": 6,
    "debug": 7,
}
DEFAULT_PRIORITY = 6


def stream_is_journal(stream: Any) -> bool:
    """True when ``stream`` is the journal stream systemd connected (``$JOURNAL_STREAM`` is
    the ``device:inode`` of that stream)."""
    expected = os.environ.get("JOURNAL_STREAM", "")
    if not expected:
        return False
    try:
        st = os.fstat(stream.fileno())
    except (AttributeError, OSError, ValueError):
        return False
    return expected == f"{st.st_dev}:{st.st_ino}"


def _with_priority_prefix(render: Callable[..., Any]) -> Callable[..., str]:
    def render_line(logger: Any, name: str, event_dict: dict[str, Any]) -> str:
        priority = JOURNAL_PRIORITY.get(str(event_dict.get("level", "")), DEFAULT_PRIORITY)
        return f"<{priority}>{render(logger, name, event_dict)}"

    return render_line


def configure_logging(
    json_lines: bool | None = None,
    level: int = logging.INFO,
    stream: Any = None,
    journal: bool | None = None,
) -> None:
    """``json_lines`` None: JSON unless the stream (default stdout) is a terminal.
    ``journal`` None: level prefixes (``<3>`` …) when the stream is the journal."""
    stream = stream or sys.stdout
    if json_lines is None:
        json_lines = not stream.isatty()
    if journal is None:
        journal = stream_is_journal(stream)
    processors: list[Any] = [
        structlog.contextvars.merge_contextvars,
        structlog.processors.add_log_level,
        structlog.processors.TimeStamper(fmt="iso", utc=True),
    ]
    renderer: Any = (
        structlog.processors.JSONRenderer()
        if json_lines
        else structlog.dev.ConsoleRenderer(colors=stream.isatty())
    )
    if journal:
        renderer = _with_priority_prefix(renderer)
    structlog.configure(
        processors=[*processors, renderer],
        wrapper_class=structlog.make_filtering_bound_logger(level),
        logger_factory=structlog.PrintLoggerFactory(file=stream),
        cache_logger_on_first_use=False,
    )


def get_logger(**context: Any) -> Any:
    return structlog.get_logger("kneectl").bind(**context)
