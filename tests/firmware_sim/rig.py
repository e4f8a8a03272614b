"""firmware_sim in this process, without a bus: the compiled cycle on one end of a datagram
socket pair (``udp=True``: two connected UDP sockets on loopback, whose frames the kernel
stamps with their receive time), the test on the other (frames in python-can's
udp_multicast encoding), run step
by step in the test's thread (``Simulator.step``: the cycle until nothing waits, the Python
side's work in between). What a test writes before a step is what piled up in the socket
meanwhile, as for a process that was stopped."""

from __future__ import annotations

import socket
from dataclasses import dataclass

import can
import numpy as np
from can.interfaces.udp_multicast.utils import pack_message, unpack_message

from firmware_sim.runtime import Simulator
from kneectl.bus import native
from kneectl.bus.frames import WIRE_UDP_MULTICAST
from kneectl.config import Config, load_config

CFG = load_config()
SYNC = 0x080
NMT_START_ALL = bytes([0x01, 0x00])


@dataclass(frozen=True)
class Sent:
    cob_id: int
    data: bytes
    step: int  # the step it was read after


def frame(cob_id: int, data: bytes = b"") -> bytes:
    return bytes(pack_message(can.Message(arbitration_id=cob_id, data=data, is_extended_id=False)))


def udp_pair() -> tuple[socket.socket, socket.socket]:
    """Two UDP sockets on loopback, each connected to the other."""
    a, b = (socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2))
    for s in (a, b):
        s.bind(("127.0.0.1", 0))
    a.connect(b.getsockname())
    b.connect(a.getsockname())
    return a, b


def offline_simulator(subject: str = "none", cfg: Config = CFG, **kwargs: object) -> Simulator:
    """A simulator with no socket and no thread: its nodes, stores and SDO servers work,
    requests to the cycle run in this thread."""
    return Simulator(cfg, subject, **kwargs)  # type: ignore[arg-type]


class Rig:
    def __init__(self, subject: str = "A", *, wire_time: bool = False, cfg: Config = CFG,
                 start: bool = True, udp: bool = False) -> None:
        self.sim = offline_simulator(subject, cfg, wire_time=wire_time)
        self._ours, self._theirs = udp_pair() if udp else socket.socketpair(
            socket.AF_UNIX, socket.SOCK_DGRAM
        )
        for s in (self._ours, self._theirs):
            s.setblocking(False)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sim.attach(
            native.BusSocket(self._theirs, WIRE_UDP_MULTICAST, np.zeros(0, np.uint8),
                             np.zeros(8, np.uint8), "socket pair")
        )
        self.steps = 0
        self.sent: list[Sent] = []
        self.sim.boot()
        self.step()
        if start:
            self.send(0x000, NMT_START_ALL)
            self.step()

    def close(self) -> None:
        self._ours.close()
        self._theirs.close()
        self.sim.link.close()

    def __enter__(self) -> Rig:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def send(self, cob_id: int, data: bytes = b"") -> None:
        self._ours.send(frame(cob_id, data))

    def step(self) -> list[Sent]:
        """Run until nothing waits; what the simulator sent meanwhile."""
        self.sim.step()
        self.steps += 1
        new = []
        while True:
            try:
                datagram = self._ours.recv(512)
            except BlockingIOError:
                break
            msg = unpack_message(datagram)
            new.append(Sent(msg.arbitration_id, bytes(msg.data), self.steps))
        self.sent += new
        return new


def tpdos(sent: list[Sent]) -> list[int]:
    return [s.cob_id for s in sent if 0x180 <= s.cob_id < 0x580]
