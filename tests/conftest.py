"""Fixtures for tests on a bus (see tests/busutil.py).

* ``bus_spec``: a bus of this test's own (``$KNEECTL_TEST_BUS`` overrides it).
* ``sync_period``: the SYNC period of bus tests (``$KNEECTL_TEST_PERIOD_S``, default 1 ms).
* ``firmware_sim``: firmware_sim running on ``bus_spec``, booted; extra command-line
  arguments from ``@pytest.mark.firmware_sim_args("--inject", "drive.silent", ...)``.
* ``start_firmware_sim``: a function starting more of them (``start_firmware_sim(*args,
  boot_nodes=(1,))``), all stopped at the end of the test.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import ExitStack

import pytest
from hypothesis import settings

from firmware_sim.bus import BusSpec
from tests.busutil import (
    SimProcess,
    StartSim,
    running_firmware_sim,
    sync_period_s,
    unique_bus_spec,
)

# No per-example deadline (Hypothesis's default is 200 ms): a property test is not a timing
# test, and the first example of a jitted function pays the numba cache's load, which in
# UML is slow. test_encoder_counts_round_trip_within_one_count failed once there (2026-12-23,
# not seen in 6 runs after); the deadline is the only timing it has.
settings.register_profile("kneectl", deadline=None)
settings.load_profile("kneectl")


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers", "firmware_sim_args(*args): command-line arguments of the firmware_sim fixture"
    )
    config.addinivalue_line(
        "markers", "daemon_edits(edits): config edits (dotted keys) of the daemon under test"
    )


@pytest.fixture
def bus_spec() -> BusSpec:
    return unique_bus_spec()


@pytest.fixture
def sync_period() -> float:
    return sync_period_s()


@pytest.fixture
def start_firmware_sim(
    bus_spec: BusSpec, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[StartSim]:
    with ExitStack() as stack:
        count = 0

        def start(*args: str, boot_nodes: Sequence[int] = (1, 2)) -> SimProcess:
            nonlocal count
            count += 1
            log = tmp_path_factory.mktemp("firmware_sim") / f"firmware_sim-{count}.log"
            return stack.enter_context(
                running_firmware_sim(bus_spec, *args, log_path=log, boot_nodes=boot_nodes)
            )

        yield start


@pytest.fixture
def firmware_sim(request: pytest.FixtureRequest, start_firmware_sim: StartSim) -> SimProcess:
    marker = request.node.get_closest_marker("firmware_sim_args")
    args: tuple[str, ...] = tuple(marker.args) if marker else ()
    return start_firmware_sim(*args)
