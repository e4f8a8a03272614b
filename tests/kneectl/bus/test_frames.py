"""The numba wire codecs against python-can's own packing and Linux's struct can_frame."""

from __future__ import annotations

import struct

import can
import msgpack
import numpy as np
import pytest
from can.interfaces.udp_multicast.utils import pack_message, unpack_message
from hypothesis import given, settings
from hypothesis import strategies as st

from kneectl.bus import frames

frame_ids = st.integers(0, 0x7FF)
payloads = st.binary(min_size=0, max_size=8)


def decode(wire: int, raw: bytes) -> tuple[int, np.ndarray]:
    buf = np.zeros(512, np.uint8)
    buf[: len(raw)] = np.frombuffer(raw, np.uint8)
    frame = np.zeros(frames.FRAME_SIZE, np.int64)
    return frames.decode_frame(wire, buf, len(raw), frame), frame


def encode(wire: int, can_id: int, payload: bytes) -> bytes:
    data = np.zeros(8, np.uint8)
    data[: len(payload)] = np.frombuffer(payload, np.uint8)
    out = np.zeros(512, np.uint8)
    n = frames.encode_frame(wire, can_id, len(payload), data, out)
    return out[:n].tobytes()


@settings(max_examples=300, deadline=None)
@given(can_id=frame_ids, payload=payloads)
def test_udp_encoding_is_what_python_can_sends(can_id: int, payload: bytes) -> None:
    ours = encode(frames.WIRE_UDP_MULTICAST, can_id, payload)
    theirs = pack_message(can.Message(arbitration_id=can_id, data=payload, is_extended_id=False))
    assert ours == theirs
    message = unpack_message(ours, check=True)
    assert message.arbitration_id == can_id and bytes(message.data) == payload


@settings(max_examples=300, deadline=None)
@given(
    can_id=st.integers(0, 0x1FFFFFFF),
    payload=payloads,
    extended=st.booleans(),
    remote=st.booleans(),
    timestamp=st.floats(0, 2e9),
)
def test_udp_decoding_of_what_python_can_sends(
    can_id: int, payload: bytes, extended: bool, remote: bool, timestamp: float
) -> None:
    if can_id > 0x7FF:
        extended = True
    msg = can.Message(
        arbitration_id=can_id,
        data=payload,
        is_extended_id=extended,
        is_remote_frame=remote,
        timestamp=timestamp,
        channel="vcan0",
    )
    status, frame = decode(frames.WIRE_UDP_MULTICAST, pack_message(msg))
    assert status == frames.DECODED
    assert frame[frames.F_ID] == can_id
    assert frame[frames.F_DLC] == msg.dlc
    assert bool(frame[frames.F_FLAGS] & frames.FLAG_EXTENDED) == msg.is_extended_id
    assert bool(frame[frames.F_FLAGS] & frames.FLAG_REMOTE) == remote
    if not remote:
        data = frame[frames.F_DATA : frames.F_DATA + len(payload)]
        assert bytes(data.astype(np.uint8)) == payload


@settings(max_examples=200, deadline=None)
@given(can_id=frame_ids, payload=payloads, order=st.permutations(range(11)), wide=st.booleans())
def test_udp_decoder_takes_any_key_order_and_integer_width(
    can_id: int, payload: bytes, order: list[int], wide: bool
) -> None:
    fields = {
        "timestamp": 1.5,
        "arbitration_id": can_id,
        "is_extended_id": False,
        "is_remote_frame": False,
        "is_error_frame": False,
        "channel": None,
        "dlc": len(payload),
        "data": payload,
        "is_fd": False,
        "bitrate_switch": False,
        "error_state_indicator": False,
    }
    keys = list(fields)
    shuffled = {keys[i]: fields[keys[i]] for i in order}
    raw = msgpack.packb(shuffled, use_bin_type=True)
    if wide:  # an arbitration id packed as uint32 on purpose
        raw = raw.replace(
            msgpack.packb("arbitration_id") + msgpack.packb(can_id),
            msgpack.packb("arbitration_id") + b"\xce" + struct.pack(">I", can_id),
        )
    status, frame = decode(frames.WIRE_UDP_MULTICAST, raw)
    assert status == frames.DECODED
    assert frame[frames.F_ID] == can_id


@settings(max_examples=500, deadline=None)
@given(raw=st.binary(min_size=0, max_size=300))
def test_udp_decoder_never_crashes_on_garbage(raw: bytes) -> None:
    status, _frame = decode(frames.WIRE_UDP_MULTICAST, raw)
    assert status in (frames.DECODED, frames.BAD_LENGTH, frames.BAD_FORMAT)


@settings(max_examples=300, deadline=None)
@given(good=st.tuples(frame_ids, payloads), cut=st.integers(1, 60))
def test_udp_truncated_datagrams_are_refused(good: tuple[int, bytes], cut: int) -> None:
    raw = encode(frames.WIRE_UDP_MULTICAST, *good)
    status, _ = decode(frames.WIRE_UDP_MULTICAST, raw[: max(0, len(raw) - cut)])
    assert status != frames.DECODED


def test_udp_fd_and_long_frames_are_refused() -> None:
    msg = can.Message(arbitration_id=0x181, data=bytes(12), is_fd=True)
    status, _ = decode(frames.WIRE_UDP_MULTICAST, pack_message(msg))
    assert status == frames.BAD_LENGTH


@settings(max_examples=300, deadline=None)
@given(can_id=st.integers(0, 0x1FFFFFFF), payload=payloads)
def test_socketcan_layout_is_struct_can_frame(can_id: int, payload: bytes) -> None:
    raw = encode(frames.WIRE_SOCKETCAN, can_id, payload)
    flag = 0x80000000 if can_id > 0x7FF else 0
    assert raw == struct.pack("=IB3x8s", can_id | flag, len(payload), payload.ljust(8, b"\0"))
    status, frame = decode(frames.WIRE_SOCKETCAN, raw)
    assert status == frames.DECODED
    assert frame[frames.F_ID] == can_id and frame[frames.F_DLC] == len(payload)


def test_socketcan_flags_and_bad_lengths() -> None:
    status, frame = decode(frames.WIRE_SOCKETCAN, struct.pack("=IB3x8s", 0x20000004, 8, bytes(8)))
    assert status == frames.DECODED and frame[frames.F_FLAGS] & frames.FLAG_ERROR
    status, frame = decode(frames.WIRE_SOCKETCAN, struct.pack("=IB3x8s", 0x40000181, 0, bytes(8)))
    assert frame[frames.F_FLAGS] & frames.FLAG_REMOTE and frame[frames.F_ID] == 0x181
    assert decode(frames.WIRE_SOCKETCAN, bytes(15))[0] == frames.BAD_LENGTH
    nine_bytes = struct.pack("=IB3x8s", 1, 9, bytes(8))
    assert decode(frames.WIRE_SOCKETCAN, nine_bytes)[0] == frames.BAD_LENGTH


@pytest.mark.parametrize("value", [0, 1, 0x7FFF, 0x8000, 0xFFFF])
def test_u16_i16_round_trip(value: int) -> None:
    data = np.zeros(8, np.uint8)
    frames.put_u16(data, 2, value)
    frame = np.zeros(frames.FRAME_SIZE, np.int64)
    frame[frames.F_DATA : frames.F_DATA + 8] = data
    assert frames.frame_u16(frame, 2) == value
    assert frames.frame_i16(frame, 2) == struct.unpack("<h", struct.pack("<H", value))[0]


@pytest.mark.parametrize("value", [0, 1, 0x7FFFFFFF, 0x80000000, 0xFFFFFFFF, -5])
def test_u32_i32_round_trip(value: int) -> None:
    data = np.zeros(8, np.uint8)
    frames.put_u32(data, 4, value)
    frame = np.zeros(frames.FRAME_SIZE, np.int64)
    frame[frames.F_DATA : frames.F_DATA + 8] = data
    assert frames.frame_u32(frame, 4) == value & 0xFFFFFFFF
    signed = struct.unpack("<i", struct.pack("<I", value & 0xFFFFFFFF))[0]
    assert frames.frame_i32(frame, 4) == signed
