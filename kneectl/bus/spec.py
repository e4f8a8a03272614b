"""Where the bus is (``INTERFACE:CHANNEL`` as python-can spells them) and how to open it so
that udp_multicast buses on different groups really are different buses.

python-can's udp_multicast binds every bus to the same UDP port (43113) on all addresses and
joins its group. Linux then delivers to that socket every datagram sent to the port for
*any* group some socket of the host has joined (``IP_MULTICAST_ALL`` defaults to 1), so two
tests on two groups would hear each other. :func:`open_bus` clears ``IP_MULTICAST_ALL`` on
the socket: it then receives its own group only. The cycle's own socket
(kneectl/bus/native.py) does the same.

An IPv4 group is also kept on the loopback interface (:func:`keep_on_loopback`): left to
the kernel, a group is routed by the default route, and every frame of the bus went out of
the machine's network card.
"""

from __future__ import annotations

import errno
import ipaddress
import socket
import time
from dataclasses import dataclass
from typing import Any

import can

from kneectl.config import BusConfig

__all__ = ["INTERFACES", "BusSpec", "BusSpecError", "keep_on_loopback", "open_bus", "parse_bus"]

INTERFACES = ("socketcan", "udp_multicast", "virtual")
IP_MULTICAST_ALL = getattr(socket, "IP_MULTICAST_ALL", 49)  # linux/in.h
IPV6_MULTICAST_ALL = getattr(socket, "IPV6_MULTICAST_ALL", 29)  # linux/in6.h
LOOPBACK_V4 = socket.inet_aton("127.0.0.1")
SETTLE_S = 0.002  # after IP_MULTICAST_ALL is cleared, what still comes is dropped (see below)


class BusSpecError(ValueError):
    pass


@dataclass(frozen=True, slots=True)
class BusSpec:
    interface: str
    channel: str

    def __str__(self) -> str:
        return f"{self.interface}:{self.channel}"

    @classmethod
    def from_config(cls, bus: BusConfig) -> BusSpec:
        return parse_bus(f"{bus.interface}:{bus.channel}")


def parse_bus(text: str) -> BusSpec:
    """``udp_multicast:239.1.2.3``, ``socketcan:vcan0``; refuses what cannot be a bus."""
    interface, sep, channel = text.partition(":")
    if not sep or not channel:
        raise BusSpecError(f"bus {text!r}: expected INTERFACE:CHANNEL, e.g. socketcan:can0")
    if interface not in INTERFACES:
        raise BusSpecError(
            f"bus {text!r}: interface {interface!r} is not one of {', '.join(INTERFACES)}"
        )
    if interface == "udp_multicast":
        try:
            address = ipaddress.ip_address(channel)
        except ValueError:
            raise BusSpecError(f"bus {text!r}: {channel!r} is not an IP address") from None
        if not address.is_multicast:
            raise BusSpecError(f"bus {text!r}: {channel} is not a multicast address")
    return BusSpec(interface, channel)


def open_bus(spec: BusSpec, **kwargs: Any) -> can.BusABC:
    """A python-can bus for ``spec``; for udp_multicast, one that hears its group only."""
    bus = can.Bus(interface=spec.interface, channel=spec.channel, **kwargs)
    if spec.interface == "udp_multicast":
        multicast = getattr(bus, "_multicast", None)
        sock = getattr(multicast, "_socket", None)
        if not isinstance(sock, socket.socket):
            bus.shutdown()
            raise RuntimeError(
                "python-can's udp_multicast bus has no _multicast._socket any more: "
                "kneectl.bus.spec.open_bus cannot isolate multicast groups"
            )
        if ipaddress.ip_address(spec.channel).version == 4:
            sock.setsockopt(socket.IPPROTO_IP, IP_MULTICAST_ALL, 0)
            keep_on_loopback(sock, spec.channel)
        else:
            sock.setsockopt(socket.IPPROTO_IPV6, IPV6_MULTICAST_ALL, 0)
        _drop_queued(sock)
    return bus


def keep_on_loopback(sock: socket.socket, group: str) -> None:
    """Send on the loopback interface, and hear ``group`` (IPv4) there too.

    The kernel routes a multicast group by the default route: on these machines every frame
    of a udp_multicast bus went out of eth0, a virtio card (8.3 M packets in 3 h of tests).
    When the hypervisor drains its transmit ring late, the frames stay charged to the
    sending socket, its send buffer fills, and a send fails with EAGAIN: the daemon faulted
    ``bus_send_failed`` after 137 and 307 such failures in one CI run, and 1000 sends back
    to back from a plain socket failed the same way (once in two tries). On lo a datagram
    is handed to its receivers inside the send, and its buffer is freed there. The
    membership python-can made on the default interface stays, so that a plain python-can
    tool on the group (its IP_MULTICAST_ALL left at 1) still hears the bus and is heard;
    each frame still arrives once, on the interface it was sent on
    (tests/kneectl/bus/test_spec.py). Where the default route of the group is lo already
    (UML's guest, a machine with no network card), that membership is this one."""
    try:
        sock.setsockopt(
            socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, socket.inet_aton(group) + LOOPBACK_V4
        )
    except OSError as e:
        if e.errno != errno.EADDRINUSE:  # joined on lo already: the default route is lo
            raise
    sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, LOOPBACK_V4)


def _drop_queued(sock: socket.socket) -> None:
    """Discard what the socket received before IP_MULTICAST_ALL was cleared: python-can binds
    and joins inside its constructor, so for a moment the socket heard every group of the
    host (seen with several test runs at once: another bus's SYNC in a fresh listener). A
    frame of our own group queued in that instant is dropped with them: a bus opened on a
    busy bus starts at the next frame. Datagrams the kernel had admitted before the option
    changed still come in after it: measured with IP_PKTINFO, 125 foreign datagrams in 100
    fresh listeners after one drain, the last 0.3 ms after open_bus returned; so what comes
    in the first ``SETTLE_S`` is dropped too."""
    deadline = time.monotonic() + SETTLE_S
    while True:
        try:
            sock.recv(65536, socket.MSG_DONTWAIT)
            continue
        except (BlockingIOError, InterruptedError):
            pass
        if time.monotonic() >= deadline:
            return
        time.sleep(SETTLE_S / 4)
