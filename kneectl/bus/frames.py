"""CAN frames on the wire, encoded and decoded in numba for the 1 kHz cycle.

Two wire formats, chosen by the bus's interface:

* ``WIRE_SOCKETCAN``: Linux ``struct can_frame`` (16 bytes, host byte order):
  u32 can_id (with the EFF/RTR/ERR flag bits), u8 len, 3 bytes padding, 8 data bytes.
* ``WIRE_UDP_MULTICAST``: one datagram per frame, the msgpack map python-can's
  ``udp_multicast`` interface sends (``can.interfaces.udp_multicast.utils.pack_message``):
  {timestamp, arbitration_id, is_extended_id, is_remote_frame, is_error_frame, channel, dlc,
  data, is_fd, bitrate_switch, error_state_indicator}. Any python-can process on the same
  group decodes what we send and we decode what it sends; the decoder accepts any key order
  and the msgpack integer widths a packer may choose.

A decoded frame is a small int64 vector (``F_*`` indices) the caller preallocates. Nothing
here allocates; malformed input returns a negative status instead of raising.

CANopen payloads (little-endian, CiA 301) are read and written by :func:`read_field` and
:func:`write_field`, with the ``(offset, bytes, signed)`` of a mapped object that the bus
layout table (kneectl/bus/layout.py) gives.
"""

from __future__ import annotations

import numpy as np

from kneectl.jit import njit

__all__ = [
    "FRAME_SIZE",
    "WIRE_SOCKETCAN",
    "WIRE_UDP_MULTICAST",
    "decode_frame",
    "encode_frame",
]

WIRE_SOCKETCAN = 0
WIRE_UDP_MULTICAST = 1

# decoded frame vector
F_ID = 0
F_DLC = 1
F_FLAGS = 2  # FLAG_* bits
F_DATA = 3  # F_DATA .. F_DATA + 7: data bytes
FRAME_SIZE = 11

FLAG_EXTENDED = 1
FLAG_REMOTE = 2
FLAG_ERROR = 4
FLAG_FD = 8

# decode status
DECODED = 0
BAD_LENGTH = -1
BAD_FORMAT = -2

# linux/can.h
CAN_EFF_FLAG = 0x80000000
CAN_RTR_FLAG = 0x40000000
CAN_ERR_FLAG = 0x20000000
CAN_EFF_MASK = 0x1FFFFFFF
CAN_SFF_MASK = 0x7FF
SOCKETCAN_FRAME_BYTES = 16

# msgpack type bytes
MP_NIL = 0xC0
MP_FALSE = 0xC2
MP_TRUE = 0xC3
MP_BIN8 = 0xC4
MP_BIN16 = 0xC5
MP_BIN32 = 0xC6
MP_FLOAT32 = 0xCA
MP_FLOAT64 = 0xCB
MP_UINT8 = 0xCC
MP_UINT16 = 0xCD
MP_UINT32 = 0xCE
MP_UINT64 = 0xCF
MP_INT8 = 0xD0
MP_INT16 = 0xD1
MP_INT32 = 0xD2
MP_INT64 = 0xD3
MP_STR8 = 0xD9
MP_STR16 = 0xDA
MP_STR32 = 0xDB
MP_MAP16 = 0xDE

# keys of the python-can message map, identified by (length, first byte, last byte)
K_OTHER = 0
K_ARBITRATION_ID = 1
K_IS_EXTENDED_ID = 2
K_IS_REMOTE_FRAME = 3
K_IS_ERROR_FRAME = 4
K_DLC = 5
K_DATA = 6
K_IS_FD = 7

UDP_MAX_DATAGRAM = 256

_KEYS = (
    "timestamp",
    "arbitration_id",
    "is_extended_id",
    "is_remote_frame",
    "is_error_frame",
    "channel",
    "dlc",
    "data",
    "is_fd",
    "bitrate_switch",
    "error_state_indicator",
)


def _key_table() -> np.ndarray:
    """The msgpack encodings of the keys, concatenated (built once, walked by _put_key)."""
    return np.frombuffer(b"".join(bytes([0xA0 | len(k)]) + k.encode() for k in _KEYS), np.uint8)


KEY_BYTES = _key_table()


@njit(cache=True, nogil=True)
def _key_kind(buf: np.ndarray, start: int, length: int) -> int:  # pragma: no cover - jitted
    """Which key a msgpack string of ``length`` bytes at ``start`` is."""
    first = buf[start]
    last = buf[start + length - 1]
    if length == 14:
        if first == 97:  # "arbitration_id"
            return K_ARBITRATION_ID
        if first == 105 and last == 100 and buf[start + 3] == 101:  # "is_extended_id"
            return K_IS_EXTENDED_ID
        if first == 105 and last == 101:  # "is_error_frame"
            return K_IS_ERROR_FRAME
        return K_OTHER
    if length == 15 and first == 105:  # "is_remote_frame"
        return K_IS_REMOTE_FRAME
    if length == 3 and first == 100:  # "dlc"
        return K_DLC
    if length == 4 and first == 100:  # "data"
        return K_DATA
    if length == 5 and first == 105 and buf[start + 3] == 102:  # "is_fd"
        return K_IS_FD
    return K_OTHER


@njit(cache=True, nogil=True)
def _read_uint(buf: np.ndarray, pos: int, nbytes: int) -> int:  # pragma: no cover
    value = 0
    for i in range(nbytes):
        value = (value << 8) | int(buf[pos + i])
    return value


@njit(cache=True, nogil=True)
def _decode_udp(buf: np.ndarray, n: int, frame: np.ndarray) -> int:  # pragma: no cover
    """Decode one python-can udp_multicast datagram of ``n`` bytes into ``frame``."""
    if n < 1:
        return BAD_LENGTH
    head = int(buf[0])
    pos = 1
    if 0x80 <= head <= 0x8F:
        entries = head & 0x0F
    elif head == MP_MAP16:
        if n < 3:
            return BAD_LENGTH
        entries = _read_uint(buf, 1, 2)
        pos = 3
    else:
        return BAD_FORMAT
    can_id = -1
    dlc = -1
    flags = 0
    data_start = -1
    data_len = -1
    for _ in range(entries):
        # key: a string
        if pos >= n:
            return BAD_LENGTH
        t = int(buf[pos])
        if 0xA0 <= t <= 0xBF:
            klen = t & 0x1F
            pos += 1
        elif t == MP_STR8:
            if pos + 1 >= n:
                return BAD_LENGTH
            klen = int(buf[pos + 1])
            pos += 2
        else:
            return BAD_FORMAT
        if klen == 0 or pos + klen > n:
            return BAD_LENGTH
        kind = _key_kind(buf, pos, klen)
        pos += klen
        # value
        if pos >= n:
            return BAD_LENGTH
        t = int(buf[pos])
        pos += 1
        ivalue = 0
        is_int = False
        is_bool = False
        if t <= 0x7F:
            ivalue = t
            is_int = True
        elif t >= 0xE0:
            ivalue = t - 256
            is_int = True
        elif t == MP_NIL:
            pass
        elif t in (MP_FALSE, MP_TRUE):
            ivalue = 1 if t == MP_TRUE else 0
            is_bool = True
        elif MP_UINT8 <= t <= MP_INT64:
            signed = t >= MP_INT8
            width = 1 << (t - (MP_INT8 if signed else MP_UINT8))
            if pos + width > n:
                return BAD_LENGTH
            if width == 8:  # wider than any CAN field: only its low word if the high is 0
                ivalue = _read_uint(buf, pos + 4, 4) if _read_uint(buf, pos, 4) == 0 else -1
            else:
                ivalue = _read_uint(buf, pos, width)
                if signed and ivalue >= (1 << (8 * width - 1)):
                    ivalue -= 1 << (8 * width)
            is_int = True
            pos += width
        elif t == MP_FLOAT32:
            pos += 4
        elif t == MP_FLOAT64:
            pos += 8
        elif t in (MP_BIN8, MP_STR8):
            if pos >= n:
                return BAD_LENGTH
            blen = int(buf[pos])
            if kind == K_DATA and t == MP_BIN8:
                data_start = pos + 1
                data_len = blen
            pos += 1 + blen
        elif t in (MP_BIN16, MP_STR16):
            if pos + 2 > n:
                return BAD_LENGTH
            blen = _read_uint(buf, pos, 2)
            if kind == K_DATA and t == MP_BIN16:
                data_start = pos + 2
                data_len = blen
            pos += 2 + blen
        elif 0xA0 <= t <= 0xBF:
            pos += t & 0x1F
        else:
            return BAD_FORMAT  # arrays, maps, ext types: not in a python-can message
        if pos > n:
            return BAD_LENGTH
        if kind == K_ARBITRATION_ID and is_int:
            can_id = ivalue
        elif kind == K_DLC and is_int:
            dlc = ivalue
        elif kind == K_IS_EXTENDED_ID and is_bool and ivalue:
            flags |= FLAG_EXTENDED
        elif kind == K_IS_REMOTE_FRAME and is_bool and ivalue:
            flags |= FLAG_REMOTE
        elif kind == K_IS_ERROR_FRAME and is_bool and ivalue:
            flags |= FLAG_ERROR
        elif kind == K_IS_FD and is_bool and ivalue:
            flags |= FLAG_FD
    if can_id < 0 or can_id > CAN_EFF_MASK or data_len < 0:
        return BAD_FORMAT
    if dlc < 0:
        dlc = data_len
    frame[F_ID] = can_id
    frame[F_DLC] = dlc
    frame[F_FLAGS] = flags
    for i in range(8):
        frame[F_DATA + i] = int(buf[data_start + i]) if i < data_len and i < 8 else 0
    if data_len > 8 or dlc > 8:
        return BAD_LENGTH  # CAN FD: not a frame this bus carries
    if dlc != data_len and not (flags & FLAG_REMOTE and data_len == 0):
        return BAD_LENGTH  # a remote frame has a DLC and no data; any other mismatch is bad
    return DECODED


@njit(cache=True, nogil=True)
def _decode_socketcan(buf: np.ndarray, n: int, frame: np.ndarray) -> int:  # pragma: no cover
    if n != SOCKETCAN_FRAME_BYTES:
        return BAD_LENGTH
    raw_id = _read_uint_le(buf, 0, 4)
    flags = 0
    if raw_id & CAN_EFF_FLAG:
        flags |= FLAG_EXTENDED
        can_id = raw_id & CAN_EFF_MASK
    else:
        can_id = raw_id & CAN_SFF_MASK
    if raw_id & CAN_RTR_FLAG:
        flags |= FLAG_REMOTE
    if raw_id & CAN_ERR_FLAG:
        flags |= FLAG_ERROR
    dlc = int(buf[4])
    frame[F_ID] = can_id
    frame[F_DLC] = dlc
    frame[F_FLAGS] = flags
    for i in range(8):
        frame[F_DATA + i] = int(buf[8 + i]) if i < dlc else 0
    if dlc > 8:
        return BAD_LENGTH
    return DECODED


@njit(cache=True, nogil=True)
def _read_uint_le(buf: np.ndarray, pos: int, nbytes: int) -> int:  # pragma: no cover
    value = 0
    for i in range(nbytes - 1, -1, -1):
        value = (value << 8) | int(buf[pos + i])
    return value


@njit(cache=True, nogil=True)
def decode_frame(wire: int, buf: np.ndarray, n: int, frame: np.ndarray) -> int:  # pragma: no cover
    """Decode ``n`` received bytes; DECODED (0) or a negative status."""
    if wire == WIRE_SOCKETCAN:
        return _decode_socketcan(buf, n, frame)
    return _decode_udp(buf, n, frame)


@njit(cache=True, nogil=True)
def _put_key(out: np.ndarray, pos: int, index: int) -> int:  # pragma: no cover
    """Copy the msgpack encoding of key number ``index`` of _KEYS; return the new position."""
    # walk the concatenated table to the key (11 short keys: cheaper than an offset table)
    p = 0
    for _ in range(index):
        p += 1 + (KEY_BYTES[p] & 0x1F)
    length = 1 + (KEY_BYTES[p] & 0x1F)
    for i in range(length):
        out[pos + i] = KEY_BYTES[p + i]
    return int(pos + length)


@njit(cache=True, nogil=True)
def _encode_udp(
    can_id: int, dlc: int, data: np.ndarray, out: np.ndarray
) -> int:  # pragma: no cover
    pos = 0
    out[pos] = 0x80 | 11
    pos += 1
    pos = _put_key(out, pos, 0)  # timestamp: 0.0, as a fresh can.Message has
    out[pos] = MP_FLOAT64
    for i in range(8):
        out[pos + 1 + i] = 0
    pos += 9
    pos = _put_key(out, pos, 1)  # arbitration_id
    if can_id <= 0x7F:
        out[pos] = can_id
        pos += 1
    elif can_id <= 0xFF:
        out[pos] = MP_UINT8
        out[pos + 1] = can_id
        pos += 2
    elif can_id <= 0xFFFF:
        out[pos] = MP_UINT16
        out[pos + 1] = (can_id >> 8) & 0xFF
        out[pos + 2] = can_id & 0xFF
        pos += 3
    else:
        out[pos] = MP_UINT32
        for i in range(4):
            out[pos + 1 + i] = (can_id >> (24 - 8 * i)) & 0xFF
        pos += 5
    pos = _put_key(out, pos, 2)  # is_extended_id
    out[pos] = MP_TRUE if can_id > CAN_SFF_MASK else MP_FALSE
    pos += 1
    pos = _put_key(out, pos, 3)  # is_remote_frame
    out[pos] = MP_FALSE
    pos += 1
    pos = _put_key(out, pos, 4)  # is_error_frame
    out[pos] = MP_FALSE
    pos += 1
    pos = _put_key(out, pos, 5)  # channel
    out[pos] = MP_NIL
    pos += 1
    pos = _put_key(out, pos, 6)  # dlc
    out[pos] = dlc
    pos += 1
    pos = _put_key(out, pos, 7)  # data
    out[pos] = MP_BIN8
    out[pos + 1] = dlc
    for i in range(dlc):
        out[pos + 2 + i] = data[i]
    pos += 2 + dlc
    for key in range(8, 11):  # is_fd, bitrate_switch, error_state_indicator
        pos = _put_key(out, pos, key)
        out[pos] = MP_FALSE
        pos += 1
    return pos


@njit(cache=True, nogil=True)
def _encode_socketcan(
    can_id: int, dlc: int, data: np.ndarray, out: np.ndarray
) -> int:  # pragma: no cover
    raw = can_id | CAN_EFF_FLAG if can_id > CAN_SFF_MASK else can_id
    for i in range(4):
        out[i] = (raw >> (8 * i)) & 0xFF
    out[4] = dlc
    out[5] = 0
    out[6] = 0
    out[7] = 0
    for i in range(8):
        out[8 + i] = data[i] if i < dlc else 0
    return SOCKETCAN_FRAME_BYTES


@njit(cache=True, nogil=True)
def encode_frame(
    wire: int, can_id: int, dlc: int, data: np.ndarray, out: np.ndarray
) -> int:  # pragma: no cover
    """Encode a data frame into ``out``; returns the number of bytes to send."""
    if wire == WIRE_SOCKETCAN:
        return _encode_socketcan(can_id, dlc, data, out)
    return _encode_udp(can_id, dlc, data, out)


# --- CANopen payloads (little-endian) ---------------------------------------------------------


@njit(cache=True, nogil=True)
def frame_u16(frame: np.ndarray, offset: int) -> int:  # pragma: no cover
    return int(frame[F_DATA + offset]) | (int(frame[F_DATA + offset + 1]) << 8)


@njit(cache=True, nogil=True)
def frame_i16(frame: np.ndarray, offset: int) -> int:  # pragma: no cover
    v = frame_u16(frame, offset)
    return v - 0x10000 if v >= 0x8000 else v


@njit(cache=True, nogil=True)
def frame_u32(frame: np.ndarray, offset: int) -> int:  # pragma: no cover
    v = 0
    for i in range(3, -1, -1):
        v = (v << 8) | int(frame[F_DATA + offset + i])
    return v


@njit(cache=True, nogil=True)
def frame_i32(frame: np.ndarray, offset: int) -> int:  # pragma: no cover
    v = frame_u32(frame, offset)
    return v - 0x100000000 if v >= 0x80000000 else v


@njit(cache=True, nogil=True)
def read_field(frame: np.ndarray, field: tuple[int, int, int]) -> int:  # pragma: no cover
    """The value of a mapped object ``field = (offset, bytes, signed)`` in a decoded frame."""
    offset, size, signed = field
    if size == 1:
        v = int(frame[F_DATA + offset])
        return v - 0x100 if signed and v >= 0x80 else v
    if size == 2:
        return frame_i16(frame, offset) if signed else frame_u16(frame, offset)
    return frame_i32(frame, offset) if signed else frame_u32(frame, offset)


@njit(cache=True, nogil=True)
def write_field(  # pragma: no cover - jitted
    data: np.ndarray, field: tuple[int, int, int], value: int
) -> None:
    """Write ``value`` (two's complement when negative) as the mapped object ``field``."""
    offset, size, _signed = field
    if size == 1:
        data[offset] = value & 0xFF
    elif size == 2:
        put_u16(data, offset, value)
    else:
        put_u32(data, offset, value)


@njit(cache=True, nogil=True)
def put_u16(data: np.ndarray, offset: int, value: int) -> None:  # pragma: no cover
    v = value & 0xFFFF
    data[offset] = v & 0xFF
    data[offset + 1] = v >> 8


@njit(cache=True, nogil=True)
def put_u32(data: np.ndarray, offset: int, value: int) -> None:  # pragma: no cover
    v = value & 0xFFFFFFFF
    for i in range(4):
        data[offset + i] = (v >> (8 * i)) & 0xFF
