"""Integration fixtures (firmware_sim's are tests/conftest.py's: its cycle runs under
SCHED_FIFO by default, as a drive's firmware is never delayed by the host's load)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Iterator[None]:
    """Keep each phase's report on the test item (``item.rep_call``), so that a fixture's
    teardown knows whether the test passed (the fault matrix takes figures only from
    passing tests)."""
    outcome = yield
    report = outcome.get_result()  # type: ignore[attr-defined]
    setattr(item, f"rep_{report.when}", report)
