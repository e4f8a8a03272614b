"""open_bus on udp_multicast: a bus hears its own group only, from its first frame on."""

from __future__ import annotations

import os
import socket
import struct
import time
from pathlib import Path
from typing import Any

import can
import pytest
from can.interfaces.udp_multicast.utils import pack_message

from kneectl.bus import native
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


def _tx_packets_off_loopback() -> int:
    """Packets this machine's network cards (all but lo) have sent."""
    stats = Path("/sys/class/net")
    return sum(
        int((card / "statistics" / "tx_packets").read_text())
        for card in stats.iterdir()
        if card.name != "lo" and (card / "statistics" / "tx_packets").exists()
    )


def _plain_python_can_socket(group: str) -> socket.socket:
    """A socket as a plain python-can udp_multicast bus makes it: joined by the default
    route, IP_MULTICAST_ALL left at 1, sending by the default route."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    sock.bind(("", PORT))
    sock.setsockopt(
        socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, socket.inet_aton(group) + struct.pack("@I", 0)
    )
    sock.setblocking(False)
    return sock


def _count_received(sock: socket.socket, datagram: bytes | None = None) -> int:
    """Datagrams waiting (those equal to ``datagram``, if given: a plain socket hears every
    group of the host, another test run's too)."""
    n = 0
    while True:
        try:
            got = sock.recv(65536, socket.MSG_DONTWAIT)
        except BlockingIOError:
            return n
        n += datagram is None or got == datagram


FRAMES_BACK_TO_BACK = 1000  # a send buffer's worth several times over (212 992 B, ~0.8 kB each)


def test_the_bus_stays_on_loopback_and_a_burst_of_sends_never_fails() -> None:
    """Both kinds of socket send on lo (bus_send_failed came from eth0's transmit ring
    backing up: kneectl/bus/spec.py, keep_on_loopback); 1000 frames back to back are all
    sent, none leaves the machine, each arrives once at our sockets and at a plain
    python-can socket, and a plain socket's frame (sent by the default route) still reaches
    ours once."""
    spec = unique_bus_spec()
    if spec.interface != "udp_multicast":
        pytest.skip(f"udp_multicast only: the bus is {spec}")
    cycle = native.open_bus_socket(spec)
    listener = native.open_bus_socket(spec)
    bus = bus_spec.open_bus(spec)
    plain = _plain_python_can_socket(spec.channel)
    try:
        bus_sock = bus._multicast._socket  # type: ignore[attr-defined]
        for sock in (cycle.sock, bus_sock):
            chosen = sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, 4)
            assert socket.inet_ntoa(chosen) == "127.0.0.1"
        mark = os.urandom(8)  # this test's frames, told apart from any other group's
        frame = pack_message(can.Message(arbitration_id=0x080, data=mark, is_extended_id=False))
        before = _tx_packets_off_loopback()
        for i in range(FRAMES_BACK_TO_BACK):
            try:
                cycle.sock.sendto(frame, socket.MSG_DONTWAIT, (spec.channel, PORT))
            except BlockingIOError:
                pytest.fail(f"send {i} of {FRAMES_BACK_TO_BACK} failed: the send buffer filled")
        off_loopback = _tx_packets_off_loopback() - before
        time.sleep(0.1)
        assert _count_received(listener.sock) == FRAMES_BACK_TO_BACK
        assert _count_received(plain, frame) == FRAMES_BACK_TO_BACK
        assert off_loopback < FRAMES_BACK_TO_BACK // 10  # what else the machine sent meanwhile
        _count_received(bus_sock)  # python-can's smaller receive buffer may have dropped some
        plain.sendto(frame, (spec.channel, PORT))
        time.sleep(0.05)
        assert _count_received(listener.sock) == 1
        heard = bus.recv(0.5)
        assert heard is not None and bytes(heard.data) == mark
        assert bus.recv(0.05) is None
    finally:
        plain.close()
        bus.shutdown()
        listener.close()
        cycle.close()


def test_a_socket_already_on_loopback_keeps_its_one_membership() -> None:
    """Where the group's default route is lo (UML's guest), python-can's membership is on lo
    already: keep_on_loopback takes it as its own, and a frame arrives once."""
    spec = unique_bus_spec()
    if spec.interface != "udp_multicast":
        pytest.skip(f"udp_multicast only: the bus is {spec}")
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        sock.setsockopt(socket.IPPROTO_IP, bus_spec.IP_MULTICAST_ALL, 0)
        sock.bind(("", PORT))
        on_lo = socket.inet_aton(spec.channel) + socket.inet_aton("127.0.0.1")
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, on_lo)  # as in UML
        bus_spec.keep_on_loopback(sock, spec.channel)
        bus_spec.keep_on_loopback(sock, spec.channel)  # and again: still no error
        sock.sendto(b"x", (spec.channel, PORT))
        time.sleep(0.05)
        assert _count_received(sock) == 1
    finally:
        sock.close()
