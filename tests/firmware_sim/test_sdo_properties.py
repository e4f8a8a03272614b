"""Property-based: the simulator's SDO server answers any 8 bytes a client could send, in any
order, with a well-formed response or an abort, and never raises."""

from __future__ import annotations

import struct

from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_sim.runtime import Simulator
from firmware_sim.sdo_server import SdoServer
from tests.firmware_sim.rig import offline_simulator

KNOWN_ABORTS = {
    0x05030000, 0x05040000, 0x05040001, 0x06010000, 0x06010001, 0x06010002, 0x06020000,
    0x06040041, 0x06040042, 0x06040043, 0x06060000, 0x06070010, 0x06070012, 0x06070013,
    0x06090011, 0x06090030, 0x06090031, 0x06090032, 0x08000000, 0x08000020, 0x08000022,
}


_SIMULATOR: list[Simulator] = []


def server(node: str) -> SdoServer:
    """The node's SDO server, idle; one simulator for all examples (building one per example
    would take most of the run), so the examples also see what earlier ones wrote."""
    if not _SIMULATOR:
        _SIMULATOR.append(offline_simulator())
    s = _SIMULATOR[0].node_of(node).sdo
    s.reset()
    return s


# requests biased towards objects that exist, so that real transfers happen too
indices = st.sampled_from([0x1000, 0x1008, 0x1017, 0x1018, 0x1400, 0x1600, 0x1800, 0x1A00,
                           0x5F00, 0x6040, 0x6060, 0x6071, 0x6076, 0x6004]) | st.integers(0, 0xFFFF)
requests = st.one_of(
    st.binary(min_size=8, max_size=8),
    st.builds(lambda cs, idx, sub, data: struct.pack("<BHB", cs, idx, sub) + data,
              st.integers(0, 255), indices, st.integers(0, 255),
              st.binary(min_size=4, max_size=4)),
)


def check(response: bytes | None) -> None:
    if response is None:
        return
    assert len(response) == 8
    if response[0] == 0x80:
        code = struct.unpack_from("<I", response, 4)[0]
        assert code in KNOWN_ABORTS, hex(code)


@settings(max_examples=300, deadline=None)
@given(sequence=st.lists(requests, min_size=1, max_size=40))
def test_drive_sdo_server_answers_any_request_sequence(sequence: list[bytes]) -> None:
    s = server("drive")
    now = 0.0
    for request in sequence:
        now += 0.001
        check(s.handle(request, now))
    check(s.check_timeout(now + 10.0))


@settings(max_examples=150, deadline=None)
@given(sequence=st.lists(requests, min_size=1, max_size=40))
def test_sensor_sdo_server_answers_any_request_sequence(sequence: list[bytes]) -> None:
    s = server("sensor")
    for i, request in enumerate(sequence):
        check(s.handle(request, i * 0.001))


@settings(max_examples=100, deadline=None)
@given(data=st.binary(min_size=0, max_size=16))
def test_short_and_long_requests_are_answered_or_ignored(data: bytes) -> None:
    check(server("drive").handle(data, 0.0))
