"""open_bus on udp_multicast: a bus hears its own group only, from its first frame on."""

from __future__ import annotations

import socket
import struct
import time
from typing import Any

import can
import pytest
from can.interfaces.udp_multicast.utils import pack_message

from kneectl.bus import spec as bus_spec
from tests.busutil import unique_bus_spec

PORT = 43113  # python-can's udp_multicast port, which every bus binds


def test_a_frame_of_another_group_queued_while_the_bus_opens_is_not_received(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    ours, other = unique_bus_spec(), unique_bus_spec()
    member = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # some socket of the host
    member.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    member.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
    member.bind(("", PORT))
    member.setsockopt(
        socket.IPPROTO_IP,
        socket.IP_ADD_MEMBERSHIP,
        socket.inet_aton(other.channel) + struct.pack("@I", 0),
    )
    real_bus = can.Bus

    def bus_with_a_foreign_frame_on_the_way(**kwargs: Any) -> can.BusABC:
        bus = real_bus(**kwargs)  # bound and joined: it hears every group for now
        foreign = pack_message(can.Message(arbitration_id=0x080, data=b""))
        member.sendto(foreign, (other.channel, PORT))
        time.sleep(0.05)  # delivered to every socket on the port before the option is set
        return bus

    monkeypatch.setattr(can, "Bus", bus_with_a_foreign_frame_on_the_way)
    bus = bus_spec.open_bus(ours)
    try:
        assert bus.recv(0.1) is None
    finally:
        bus.shutdown()
        member.close()
