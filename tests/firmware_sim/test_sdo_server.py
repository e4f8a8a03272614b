"""The SDO server protocol on the drive's object dictionary, request bytes in, response bytes
out (no bus): expedited and segmented both ways, and every abort code it gives."""

from __future__ import annotations

import struct
from collections.abc import Iterator

import pytest

from firmware_sim.sdo_server import SdoServer
from tests.firmware_sim.rig import offline_simulator


@pytest.fixture
def server() -> Iterator[SdoServer]:
    """The drive's SDO server (its 0x1003/0x1016/PDO rules and the drive's), no bus."""
    sim = offline_simulator()
    yield sim.drive_node.sdo
    sim.link.close()


def upload(index: int, sub: int) -> bytes:
    return struct.pack("<BHB4x", 0x40, index, sub)


def download(index: int, sub: int, data: bytes) -> bytes:
    command = 0x23 | ((4 - len(data)) << 2)
    return struct.pack("<BHB", command, index, sub) + data.ljust(4, b"\0")


def abort_code(response: bytes | None) -> int:
    assert response is not None and response[0] == 0x80, response
    return int(struct.unpack_from("<I", response, 4)[0])


def test_expedited_upload(server: SdoServer) -> None:
    response = server.handle(upload(0x1000, 0), 0.0)
    assert response == bytes([0x43, 0x00, 0x10, 0x00]) + struct.pack("<I", 0x00020192)
    response = server.handle(upload(0x1018, 1), 0.0)
    assert response is not None and response[0] == 0x43
    assert struct.unpack_from("<I", response, 4)[0] == 0xFB
    response = server.handle(upload(0x1001, 0), 0.0)  # 1 byte: n = 3
    assert response is not None and response[0] == 0x4F


def test_expedited_download_and_read_back(server: SdoServer) -> None:
    assert server.handle(download(0x605A, 0, struct.pack("<h", 5)), 0.0) == bytes(
        [0x60, 0x5A, 0x60, 0x00, 0, 0, 0, 0]
    )
    response = server.handle(upload(0x605A, 0), 0.0)
    assert response is not None and struct.unpack_from("<h", response, 4)[0] == 5


def test_segmented_upload_of_the_device_name(server: SdoServer) -> None:
    name = server.store.get((0x1008, 0))
    assert isinstance(name, str)
    response = server.handle(upload(0x1008, 0), 0.0)
    assert response is not None and response[0] == 0x41
    assert struct.unpack_from("<I", response, 4)[0] == len(name)
    data = b""
    toggle = 0
    while True:
        segment = server.handle(bytes([0x60 | toggle]) + b"\0" * 7, 0.1)
        assert segment is not None and segment[0] & 0x10 == toggle
        unused = (segment[0] >> 1) & 0x7
        data += segment[1 : 8 - unused]
        if segment[0] & 0x01:
            break
        toggle ^= 0x10
    assert data.decode() == name


def test_segmented_download(server: SdoServer) -> None:
    value = struct.pack("<I", 0x12345)
    assert server.handle(struct.pack("<BHBI", 0x21, 0x6085, 0, 4), 0.0) is not None
    response = server.handle(bytes([0x00 | (3 << 1) | 0x01]) + value + b"\0\0\0", 0.0)
    assert response == bytes([0x20]) + b"\0" * 7
    assert server.store.get((0x6085, 0)) == 0x12345


@pytest.mark.parametrize(("request_bytes", "code"), [
    (upload(0x2000, 0), 0x06020000),  # object does not exist
    (upload(0x1018, 9), 0x06090011),  # sub-index does not exist
    (upload(0x1000, 1), 0x06090011),  # a VAR has sub-index 0 only
    (download(0x1000, 0, b"\0\0\0\0"), 0x06010002),  # read-only
    (download(0x1008, 0, b"abcd"), 0x06010002),  # const
    (upload(0x5F00, 6), 0x06010001),  # write-only
    (download(0x6085, 0, b"\0\0"), 0x06070013),  # 2 bytes for a u32
    (struct.pack("<BHB", 0x21, 0x605A, 0) + struct.pack("<I", 4), 0x06070012),  # 4 for i16
    (download(0x605A, 0, struct.pack("<h", 9)), 0x06090031),  # above HighLimit
    (download(0x605A, 0, struct.pack("<h", -1)), 0x06090032),  # below LowLimit
    (download(0x1003, 0, b"\x02"), 0x06090030),  # error history: only 0 clears
    (bytes([0xE0]) + b"\0" * 7, 0x05040001),  # unknown command specifier
    (struct.pack("<BHB4x", 0xA0, 0x1008, 0), 0x05040001),  # block upload: not offered
    (struct.pack("<BHB4x", 0xC2, 0x1008, 0), 0x05040001),  # block download: not offered
    (bytes([0x60]) + b"\0" * 7, 0x05040001),  # upload segment without an upload
    (bytes([0x00]) + b"\0" * 7, 0x05040001),  # download segment without a download
])
def test_abort_codes(server: SdoServer, request_bytes: bytes, code: int) -> None:
    assert abort_code(server.handle(request_bytes, 0.0)) == code


def test_abort_names_the_object(server: SdoServer) -> None:
    response = server.handle(upload(0x1018, 9), 0.0)
    assert response is not None and response[1:4] == bytes([0x18, 0x10, 0x09])


def test_toggle_error(server: SdoServer) -> None:
    server.handle(upload(0x1008, 0), 0.0)
    assert abort_code(server.handle(bytes([0x70]) + b"\0" * 7, 0.0)) == 0x05030000


def test_segmented_download_with_a_wrong_total_size(server: SdoServer) -> None:
    server.handle(struct.pack("<BHBI", 0x21, 0x6085, 0, 4), 0.0)
    response = server.handle(bytes([0x00 | (5 << 1) | 0x01]) + b"\1\2" + b"\0" * 5, 0.0)
    assert abort_code(response) == 0x06070013


def test_timeout_of_a_stalled_transfer(server: SdoServer) -> None:
    server.handle(upload(0x1008, 0), 10.0)
    assert server.check_timeout(10.5) is None
    assert abort_code(server.check_timeout(11.1)) == 0x05040000
    assert not server.busy


def test_client_abort_ends_the_transfer_silently(server: SdoServer) -> None:
    server.handle(upload(0x1008, 0), 0.0)
    assert server.handle(struct.pack("<BHBI", 0x80, 0x1008, 0, 0x05040000), 0.0) is None
    assert not server.busy


def test_frames_that_are_not_8_bytes_are_ignored(server: SdoServer) -> None:
    assert server.handle(b"\x40\x00\x10\x00", 0.0) is None
