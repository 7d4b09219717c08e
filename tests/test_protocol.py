"""Dynamixel Protocol 1.0 codec: published example packets, round trips, resynchronisation."""

import pytest
from hypothesis import given
from hypothesis import strategies as st

from tuner.robot import protocol as p


def test_published_ping_and_reply() -> None:
    assert p.encode_ping(1) == bytes.fromhex("FF FF 01 02 01 FB")
    packet, used = p.decode(bytes.fromhex("FF FF 01 02 00 FC"))
    assert packet == p.Packet(1, 0, b"", True)
    assert used == 6


def test_published_cm730_disconnect_write() -> None:
    # The framework's exit write: word 0x03E0 (green) to address 26 of the CM-730 (ID 200).
    assert p.encode_write(200, 26, bytes((0xE0, 0x03))) == bytes.fromhex("FF FF C8 05 03 1A E0 03 32")


def test_read_sync_write_and_bulk_read_layout() -> None:
    assert p.encode_read(1, 36, 2) == bytes.fromhex("FF FF 01 04 02 24 02 D2")
    sw = p.encode_sync_write(26, 6, [(i, bytes(6)) for i in range(1, 21)])
    assert len(sw) == 8 + 20 * 7  # the framework's 148-byte cycle write
    assert sw[2:5] == bytes((p.BROADCAST_ID, (6 + 1) * 20 + 4, p.SYNC_WRITE))
    assert sw[5:7] == bytes((26, 6))
    br = p.encode_bulk_read([(200, 24, 30), (112, 26, 10)])
    assert br[3] == 3 * 2 + 3
    assert br[5:12] == bytes((0, 30, 200, 24, 10, 112, 26))
    with pytest.raises(ValueError, match="expected 6"):
        p.encode_sync_write(26, 6, [(1, bytes(5))])


def test_error_bits_decoded_to_names() -> None:
    assert p.error_names(0) == ()
    assert p.error_names(p.ERROR_ANGLE_LIMIT | p.ERROR_OVERLOAD) == (
        "angle limit (goal outside CW/CCW limits)",
        "overload",
    )
    err = p.ServoError(13, 0x24)
    assert "overheating" in str(err) and "overload" in str(err) and err.device_id == 13


ids = st.integers(0, p.MAX_ID)
params = st.binary(max_size=60)


@given(ids, st.integers(0, 0x7F), params)
def test_status_round_trip(device_id: int, error: int, data: bytes) -> None:
    packet, used = p.decode(p.encode(device_id, error, data))
    assert packet == p.Packet(device_id, error, data, True)
    assert used == len(data) + p.OVERHEAD


@given(ids, st.sampled_from([p.PING, p.READ, p.WRITE, p.SYNC_WRITE, p.BULK_READ]), params)
def test_instruction_round_trip(device_id: int, code: int, data: bytes) -> None:
    # Instruction codes above 0x7F (SYNC_WRITE, BULK_READ) are valid when decoding instructions.
    packet, _ = p.decode(p.encode(device_id, code, data), status=False)
    assert packet == p.Packet(device_id, code, data, True)


noise = st.lists(st.integers(0, 0xFE), max_size=40).map(bytes)


@given(noise, ids, params)
def test_resynchronises_after_garbage(garbage: bytes, device_id: int, data: bytes) -> None:
    """Line noise without a header before it never hides a whole valid status packet."""
    wire = p.encode(device_id, 0, data)
    packets, used = p.decode_all(garbage + wire)
    assert packets and packets[-1] == p.Packet(device_id, 0, data, True)
    assert used == len(garbage) + len(wire)


def test_misaligned_error_byte_and_false_headers_skipped() -> None:
    # FF FF FF: the first FF is noise. Error byte 0x80+: a false header inside a packet.
    good = p.encode(3, 0, b"\x10")
    packets, _ = p.decode_all(b"\xff" + good)
    assert packets == [p.Packet(3, 0, b"\x10", True)]
    false_header = bytes((0xFF, 0xFF, 0x05, 0x02, 0x90, 0x00))
    packets, _ = p.decode_all(false_header + good)
    assert packets[-1] == p.Packet(3, 0, b"\x10", True)
    assert all(pk.code <= 0x7F for pk in packets)


def test_bad_checksum_flagged_not_dropped() -> None:
    wire = bytearray(p.encode(7, 0, b"\x01\x02"))
    wire[-1] ^= 0xFF
    packet, used = p.decode(bytes(wire))
    assert packet is not None and not packet.checksum_ok and used == len(wire)


def test_incomplete_packet_waits_and_keeps_a_trailing_header_byte() -> None:
    wire = p.encode(1, 0, b"\x00\x08")
    for cut in range(1, len(wire)):
        packet, used = p.decode(wire[:cut])
        assert packet is None and used == 0
    assert p.decode(b"\x00\x01\xff") == (None, 2)


def test_encode_rejects_impossible_packets() -> None:
    with pytest.raises(ValueError):
        p.encode(255, p.PING)
    with pytest.raises(ValueError):
        p.encode(1, p.WRITE, bytes(254))
