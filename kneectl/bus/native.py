"""Bus I/O and clocks for code that runs inside numba, with the GIL released.

The 1 kHz cycle never enters the Python interpreter: it sleeps, sends and receives through
libc directly (``clock_nanosleep`` on an absolute CLOCK_MONOTONIC deadline, ``sendto``,
``recv``, ``ppoll``), called from numba through ctypes function pointers. Python code only
opens the socket (:func:`open_bus_socket`) and hands its descriptor and a few preallocated
byte arrays to the loop.

python-can is used everywhere else (start-up, tests, tools); docs/design.md says why the
cycle does not use it (measured: a ``can.Message`` per frame and the interpreter per call).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import socket
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kneectl.bus.frames import (
    UDP_MAX_DATAGRAM,
    WIRE_SOCKETCAN,
    WIRE_UDP_MULTICAST,
)
from kneectl.bus.spec import IP_MULTICAST_ALL, IPV6_MULTICAST_ALL, BusSpec, keep_on_loopback
from kneectl.jit import NUMBA, njit, numba_only, numba_types

__all__ = ["BusSocket", "monotonic_ns", "open_bus_socket"]

_libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)

# libc functions the cycle calls, declared by symbol (resolved when the code is linked into
# this process, which has libc loaded): unlike ctypes pointers, these let numba cache the
# compiled cycle, so the daemon starts in a fraction of a second after the first run.
# Without numba (kneectl/jit.py) the cycle runs from its ahead-of-time build, and these are
# stand-ins that refuse a call from Python.
c_clock_gettime: Any
c_clock_nanosleep: Any
c_sendto: Any
c_recv: Any
c_ppoll: Any
c_ioctl: Any
if NUMBA:
    _t = numba_types()
    _i32, _u32, _intp, _uintp, _vp = _t.int32, _t.uint32, _t.intp, _t.uintp, _t.voidptr
    c_clock_gettime = _t.ExternalFunction("clock_gettime", _i32(_i32, _vp))
    c_clock_nanosleep = _t.ExternalFunction("clock_nanosleep", _i32(_i32, _i32, _vp, _vp))
    c_sendto = _t.ExternalFunction("sendto", _intp(_i32, _vp, _uintp, _i32, _vp, _u32))
    c_recv = _t.ExternalFunction("recv", _intp(_i32, _vp, _uintp, _i32))
    c_ppoll = _t.ExternalFunction("ppoll", _i32(_vp, _t.uint64, _vp, _vp))
    c_ioctl = _t.ExternalFunction("ioctl", _i32(_i32, _t.uint64, _vp))
else:
    c_clock_gettime = numba_only("clock_gettime")
    c_clock_nanosleep = numba_only("clock_nanosleep")
    c_sendto = numba_only("sendto")
    c_recv = numba_only("recv")
    c_ppoll = numba_only("ppoll")
    c_ioctl = numba_only("ioctl")

c_prctl = _libc.prctl
c_prctl.argtypes = [ctypes.c_int, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong]
c_prctl.restype = ctypes.c_int

c_mlockall = _libc.mlockall
c_mlockall.argtypes = [ctypes.c_int]
c_mlockall.restype = ctypes.c_int

c_mlock = _libc.mlock
c_mlock.argtypes = [ctypes.c_void_p, ctypes.c_size_t]
c_mlock.restype = ctypes.c_int

c_munlock = _libc.munlock
c_munlock.argtypes = [ctypes.c_void_p, ctypes.c_size_t]
c_munlock.restype = ctypes.c_int
c_madvise = _libc.madvise
c_madvise.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
c_madvise.restype = ctypes.c_int
MADV_DONTNEED = 4

c_pthread_self = _libc.pthread_self
c_pthread_self.argtypes = []
c_pthread_self.restype = ctypes.c_ulong
c_pthread_getattr_np = _libc.pthread_getattr_np
c_pthread_getattr_np.argtypes = [ctypes.c_ulong, ctypes.c_void_p]
c_pthread_getattr_np.restype = ctypes.c_int
c_pthread_attr_getstack = _libc.pthread_attr_getstack
c_pthread_attr_getstack.argtypes = [
    ctypes.c_void_p,
    ctypes.POINTER(ctypes.c_void_p),
    ctypes.POINTER(ctypes.c_size_t),
]
c_pthread_attr_getstack.restype = ctypes.c_int
c_pthread_attr_destroy = _libc.pthread_attr_destroy
c_pthread_attr_destroy.argtypes = [ctypes.c_void_p]
c_pthread_attr_destroy.restype = ctypes.c_int
PTHREAD_ATTR_BYTES = 128  # sizeof(pthread_attr_t) is 56 (x86-64) or 64 (aarch64)

CLOCK_REALTIME = 0
CLOCK_MONOTONIC = 1
TIMER_ABSTIME = 1
SIOCGSTAMPNS = 0x8907  # the receive time of the last datagram/frame read, a timespec
MSG_DONTWAIT = 0x40
POLLIN = 0x0001
PR_SET_TIMERSLACK = 29
MCL_CURRENT = 1
MCL_FUTURE = 2
MCL_ONFAULT = 4

NS_PER_S = 1_000_000_000

# scratch vector layout for the clock helpers: a struct timespec (two int64 on Linux x86-64)
TS_SEC = 0
TS_NSEC = 1
TS_SIZE = 2


@njit(cache=True, nogil=True)
def now_ns(ts: np.ndarray) -> int:  # pragma: no cover - jitted
    """CLOCK_MONOTONIC in ns; ``ts`` is an int64[2] scratch timespec."""
    c_clock_gettime(CLOCK_MONOTONIC, ts.ctypes.data)
    return int(ts[TS_SEC]) * NS_PER_S + int(ts[TS_NSEC])


@njit(cache=True, nogil=True)
def sleep_until_ns(ts: np.ndarray, deadline_ns: int) -> None:  # pragma: no cover - jitted
    """Sleep until the absolute CLOCK_MONOTONIC time (no drift: deadlines are absolute)."""
    ts[TS_SEC] = deadline_ns // NS_PER_S
    ts[TS_NSEC] = deadline_ns % NS_PER_S
    while c_clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, ts.ctypes.data, 0) != 0:
        pass  # EINTR: sleep again to the same absolute deadline


@njit(cache=True, nogil=True)
def wait_readable_ns(
    pollfd: np.ndarray, ts: np.ndarray, timeout_ns: int
) -> bool:  # pragma: no cover
    """ppoll the socket for up to ``timeout_ns``; True when a frame is waiting."""
    if timeout_ns < 0:
        timeout_ns = 0
    ts[TS_SEC] = timeout_ns // NS_PER_S
    ts[TS_NSEC] = timeout_ns % NS_PER_S
    pollfd[6] = 0  # revents
    pollfd[7] = 0
    return bool(c_ppoll(pollfd.ctypes.data, 1, ts.ctypes.data, 0) > 0)


@njit(cache=True, nogil=True)
def send_bytes(
    fd: int, buf: np.ndarray, n: int, addr: np.ndarray, addr_len: int
) -> bool:  # pragma: no cover
    """Send one datagram/frame; ``addr_len`` 0 for a bound SocketCAN socket."""
    if addr_len == 0:
        return bool(c_sendto(fd, buf.ctypes.data, n, MSG_DONTWAIT, 0, 0) == n)
    return bool(c_sendto(fd, buf.ctypes.data, n, MSG_DONTWAIT, addr.ctypes.data, addr_len) == n)


@njit(cache=True, nogil=True)
def recv_bytes(fd: int, buf: np.ndarray) -> int:  # pragma: no cover
    """Receive one datagram/frame without blocking; its length, or -1 when none waits."""
    return int(c_recv(fd, buf.ctypes.data, buf.size, MSG_DONTWAIT))


@njit(cache=True, nogil=True)
def realtime_ns(ts: np.ndarray) -> int:  # pragma: no cover - jitted
    """CLOCK_REALTIME in ns (the clock of the kernel's receive times)."""
    c_clock_gettime(CLOCK_REALTIME, ts.ctypes.data)
    return int(ts[TS_SEC]) * NS_PER_S + int(ts[TS_NSEC])


@njit(cache=True, nogil=True)
def clock_offset_ns(ts: np.ndarray) -> int:  # pragma: no cover - jitted
    """CLOCK_REALTIME minus CLOCK_MONOTONIC now, the two read back to back."""
    monotonic = now_ns(ts)
    return realtime_ns(ts) - monotonic


@njit(cache=True, nogil=True)
def received_at_ns(
    fd: int, ts: np.ndarray, read_ns: int, offset_ns: int
) -> int:  # pragma: no cover - jitted
    """When the frame :func:`recv_bytes` returned last reached the socket, on
    CLOCK_MONOTONIC (``read_ns`` is that clock's time just after the read): the kernel's
    receive time (SIOCGSTAMPNS, CLOCK_REALTIME) less ``offset_ns`` (:func:`clock_offset_ns`,
    read once per batch of frames: it moves by the real-time clock's slew only), never later
    than ``read_ns`` (a step of the real-time clock cannot put a frame in the future).
    ``read_ns`` itself where the kernel gives none (the socket's stamps not enabled:
    :func:`enable_receive_times`)."""
    if c_ioctl(fd, SIOCGSTAMPNS, ts.ctypes.data) != 0:
        return read_ns
    arrived = int(ts[TS_SEC]) * NS_PER_S + int(ts[TS_NSEC]) - offset_ns
    return arrived if arrived < read_ns else read_ns


def enable_receive_times(sock: socket.socket) -> bool:
    """Have the kernel stamp every datagram/frame this socket receives from now on, for
    :func:`received_at_ns` (the first SIOCGSTAMPNS turns stamping on and, with no frame read
    yet, answers ENOENT). False where the socket has no receive times (AF_UNIX pairs)."""
    import errno
    import fcntl

    try:
        fcntl.ioctl(sock.fileno(), SIOCGSTAMPNS, bytes(16))
    except OSError as exc:
        return exc.errno == errno.ENOENT
    return True


def monotonic_ns() -> int:
    """The loop's clock, for Python code that compares with the loop's timestamps."""
    import time

    return time.clock_gettime_ns(time.CLOCK_MONOTONIC)


def set_timer_slack_ns(slack_ns: int) -> bool:
    """Timer slack of the calling thread (default 50 µs; 1 ns for the cycle thread)."""
    return bool(c_prctl(PR_SET_TIMERSLACK, slack_ns, 0, 0, 0) == 0)


# What stays in RAM (docs/deployment.md, "Footprint"). mlockall(MCL_CURRENT | MCL_FUTURE)
# faulted in and locked every page the process maps, used or not: all of libllvmlite and
# every reserved heap and stack page, 417 MB. With MCL_ONFAULT a page is locked when it is
# first touched: whatever the cycle has run or written stays resident, nothing else is
# brought in. The cycle's own arrays and the top of its thread's stack are then faulted in
# and locked up front (lock_arrays, lock_thread_stack), so that its first pass over the
# telemetry ring or a deeper call takes no page fault either.
CYCLE_STACK_BYTES = 256 * 1024  # the cycle thread's stack locked from its top


def lock_memory() -> int:
    """mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT); 0 on success, else errno."""
    if c_mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT) == 0:
        return 0
    return ctypes.get_errno()


def lock_range(address: int, nbytes: int) -> int:
    """mlock: fault in and lock the pages of ``nbytes`` at ``address``; 0, else errno."""
    if nbytes <= 0 or c_mlock(address, nbytes) == 0:
        return 0
    return ctypes.get_errno()


def arrays_in(group: object) -> Iterator[np.ndarray]:
    """Every array in a (nested) tuple of arrays, such as the cycle's arguments."""
    if isinstance(group, np.ndarray):
        yield group
    elif isinstance(group, tuple):
        for item in group:
            yield from arrays_in(item)


def lock_arrays(arrays: Iterable[np.ndarray]) -> int:
    """Fault in and lock every page of these arrays' buffers; 0, else the first errno."""
    for a in arrays:
        error = lock_range(a.ctypes.data, a.nbytes)
        if error:
            return error
    return 0


def release_library(name: str, smaps: str = "/proc/self/smaps") -> int:
    """Unlock and drop this process's pages of a shared library's code and constants when
    nothing runs it any more (LLVM, once the cycle is linked): the pages stay in the page
    cache, shared and reclaimable, and come back if touched. Only mappings that hold the
    file's own bytes are dropped: none that is writable or has a private copy of a page
    (the dynamic loader's relocations, made read-only after), whose contents would be lost.
    Returns the bytes of the mappings released."""
    released = 0
    vma: tuple[int, int] | None = None
    for line in Path(smaps).read_text().splitlines():
        fields = line.split()
        if fields and "-" in fields[0] and not fields[0].endswith(":"):
            ours = len(fields) == 6 and Path(fields[5]).name == name and "w" not in fields[1]
            start, end = (int(x, 16) for x in fields[0].split("-"))
            vma = (start, end) if ours else None
        elif vma is not None and fields[:1] == ["Anonymous:"]:
            start, end = vma
            clean = int(fields[1]) == 0
            if clean and c_munlock(start, end - start) == 0:
                released += (end - start) * (c_madvise(start, end - start, MADV_DONTNEED) == 0)
            vma = None
    return released


def thread_stack() -> tuple[int, int]:
    """The calling thread's stack as (lowest address, size in bytes); it grows down."""
    attr = ctypes.create_string_buffer(PTHREAD_ATTR_BYTES)
    error = c_pthread_getattr_np(c_pthread_self(), attr)
    if error:
        raise OSError(error, "pthread_getattr_np failed")
    try:
        low = ctypes.c_void_p()
        size = ctypes.c_size_t()
        error = c_pthread_attr_getstack(attr, ctypes.byref(low), ctypes.byref(size))
        if error:
            raise OSError(error, "pthread_attr_getstack failed")
        return int(low.value or 0), int(size.value)
    finally:
        c_pthread_attr_destroy(attr)


def lock_thread_stack(nbytes: int = CYCLE_STACK_BYTES) -> int:
    """Fault in and lock the top ``nbytes`` of the calling thread's stack; 0, else errno."""
    low, size = thread_stack()
    nbytes = min(nbytes, size)
    return lock_range(low + size - nbytes, nbytes)


@dataclass
class BusSocket:
    """A socket the cycle owns, and what the jitted I/O needs to use it."""

    sock: socket.socket
    wire: int
    addr: np.ndarray  # sockaddr for sendto (empty for SocketCAN)
    pollfd: np.ndarray  # struct pollfd as 8 bytes
    description: str

    @property
    def fd(self) -> int:
        return self.sock.fileno()

    @property
    def addr_len(self) -> int:
        return int(self.addr.size)

    def close(self) -> None:
        self.sock.close()


def _pollfd(fd: int) -> np.ndarray:
    return np.frombuffer(struct.pack("=ihh", fd, POLLIN, 0), np.uint8).copy()


UDP_MULTICAST_PORT = 43113  # python-can's default for udp_multicast


def _open_udp_multicast(group: str, port: int) -> BusSocket:
    """A socket on the same group and port, with the same options, as python-can's
    UdpMulticastBus (can/interfaces/udp_multicast/bus.py), so both see each other."""
    family = socket.AF_INET6 if ":" in group else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_DGRAM)
    try:
        hops = struct.pack("@I", 1)
        if family == socket.AF_INET:
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, hops)
        else:
            sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_HOPS, hops)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        # Linux delivers to a socket bound to the port the datagrams of every group any
        # socket of the host joined, unless IP_MULTICAST_ALL is cleared: without this, two
        # buses on two groups (two tests at once) would hear each other.
        if family == socket.AF_INET:
            sock.setsockopt(socket.IPPROTO_IP, IP_MULTICAST_ALL, 0)
        else:
            sock.setsockopt(socket.IPPROTO_IPV6, IPV6_MULTICAST_ALL, 0)
        sock.bind(("", port))
        group_bin = socket.inet_pton(family, group)
        if family == socket.AF_INET:
            sock.setsockopt(
                socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, group_bin + struct.pack("@I", 0)
            )
            keep_on_loopback(sock, group)  # as open_bus does (kneectl/bus/spec.py)
            addr = struct.pack("=H", socket.AF_INET) + struct.pack("!H", port) + group_bin
            addr += bytes(16 - len(addr))
        else:
            sock.setsockopt(
                socket.IPPROTO_IPV6, socket.IPV6_JOIN_GROUP, group_bin + struct.pack("@I", 0)
            )
            addr = (
                struct.pack("=H", socket.AF_INET6)
                + struct.pack("!HI", port, 0)
                + group_bin
                + struct.pack("=I", 0)
            )
        sock.setblocking(False)
    except OSError:
        sock.close()
        raise
    return BusSocket(
        sock,
        WIRE_UDP_MULTICAST,
        np.frombuffer(addr, np.uint8).copy(),
        _pollfd(sock.fileno()),
        f"udp_multicast:{group}",
    )


CAN_RAW_FILTER = 1
CAN_RAW_ERR_FILTER = 2
CAN_ERR_MASK = 0x1FFFFFFF
CAN_ERR_FLAG = 0x20000000


def _open_socketcan(channel: str, receive_ids: tuple[int, ...]) -> BusSocket:
    sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    try:
        if receive_ids:  # kernel receive filters: the cycle sees only what it handles
            filters = b"".join(
                struct.pack("=II", cob, 0x7FF | 0x80000000 | 0x40000000) for cob in receive_ids
            )
            sock.setsockopt(socket.SOL_CAN_RAW, CAN_RAW_FILTER, filters)
        sock.setsockopt(socket.SOL_CAN_RAW, CAN_RAW_ERR_FILTER, struct.pack("=I", CAN_ERR_MASK))
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        sock.bind((channel,))
        sock.setblocking(False)
    except OSError:
        sock.close()
        raise
    return BusSocket(
        sock, WIRE_SOCKETCAN, np.zeros(0, np.uint8), _pollfd(sock.fileno()), f"socketcan:{channel}"
    )


def open_bus_socket(spec: BusSpec, receive_ids: tuple[int, ...] = ()) -> BusSocket:
    """Open the cycle's own socket on the bus. ``receive_ids`` become kernel filters on
    SocketCAN (udp_multicast has none: the loop filters by COB-ID itself)."""
    if spec.interface == "udp_multicast":
        return _open_udp_multicast(spec.channel, UDP_MULTICAST_PORT)
    if spec.interface == "socketcan":
        return _open_socketcan(spec.channel, receive_ids)
    raise ValueError(
        f"the control loop cannot run on interface {spec.interface!r}: "
        "use socketcan or udp_multicast"
    )


def receive_buffer() -> np.ndarray:
    return np.zeros(max(UDP_MAX_DATAGRAM, 16), np.uint8)
