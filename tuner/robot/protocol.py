"""Dynamixel Protocol 1.0: pure encode/decode functions, no I/O.

Why hand-written: the hot path of a deploy needs only PING, READ, WRITE, SYNC_WRITE and BULK_READ,
with whole-reply parsing and timeouts we choose (DESIGN.md §8); the official SDK's Protocol 1.0
bulk read is broken in 4.1.0 and its timeouts are fixed at ~34 ms.

Packet layout (facts/darwin-op-bus-and-tuners.md §1), instruction and status alike::

    0xFF 0xFF  ID  LEN  INST|ERROR  P1 .. PN  CHK      LEN = N + 2, CHK = ~(ID+LEN+INST+ΣP) & 0xFF

A status packet's error byte never has bit 7 set; one that does means we locked onto a false
header inside other bytes, so the decoder skips a byte and searches again.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from tuner.errors import TunerError

HEADER = b"\xff\xff"
BROADCAST_ID = 0xFE
MAX_ID = 253
"""Highest addressable device ID (254 is broadcast)."""

PING = 0x01
READ = 0x02
WRITE = 0x03
SYNC_WRITE = 0x83
BULK_READ = 0x92
INSTRUCTION_NAMES = {
    PING: "PING",
    READ: "READ",
    WRITE: "WRITE",
    SYNC_WRITE: "SYNC_WRITE",
    BULK_READ: "BULK_READ",
}

ERROR_VOLTAGE = 1
ERROR_ANGLE_LIMIT = 2
ERROR_OVERHEATING = 4
ERROR_RANGE = 8
ERROR_CHECKSUM = 16
ERROR_OVERLOAD = 32
ERROR_INSTRUCTION = 64
ERROR_NAMES: dict[int, str] = {
    ERROR_VOLTAGE: "input voltage out of limits",
    ERROR_ANGLE_LIMIT: "angle limit (goal outside CW/CCW limits)",
    ERROR_OVERHEATING: "overheating",
    ERROR_RANGE: "parameter out of range",
    ERROR_CHECKSUM: "instruction checksum wrong",
    ERROR_OVERLOAD: "overload",
    ERROR_INSTRUCTION: "instruction error",
}

OVERHEAD = 6
"""Bytes of a packet that are not parameters (header 2, ID, LEN, INST/ERROR, CHK)."""
WIRE_TIME_PER_BYTE = 10e-6
"""8N1 at 1 Mbps: 10 bit-times per byte; s."""


class BusError(TunerError):
    """Anything that went wrong talking to the Dynamixel bus."""


class ChecksumError(BusError):
    """A reply from ``device_id`` was malformed: checksum mismatch (noise, a collision) or wrong length."""

    def __init__(self, device_id: int, message: str) -> None:
        self.device_id = device_id
        super().__init__(message)


class ServoError(BusError):
    """A device answered with error bits set; ``bits`` is the raw error byte, ``names`` decoded."""

    def __init__(self, device_id: int, bits: int, context: str = "") -> None:
        self.device_id = device_id
        self.bits = bits
        self.names = error_names(bits)
        where = f" ({context})" if context else ""
        super().__init__(f"ID {device_id} reported error 0x{bits:02X}: {', '.join(self.names)}{where}")


@dataclass(frozen=True)
class Packet:
    """One decoded packet (instruction or status: the layouts are the same)."""

    id: int
    code: int
    """Instruction code (instruction packet) or error byte (status packet)."""
    params: bytes
    checksum_ok: bool

    @property
    def wire_length(self) -> int:
        """Bytes of this packet on the wire."""
        return len(self.params) + OVERHEAD


def checksum(body: bytes | bytearray | Iterable[int]) -> int:
    """~(ID + LEN + INST/ERROR + ΣP) & 0xFF over the bytes after the header."""
    return ~sum(body) & 0xFF


def encode(device_id: int, code: int, params: bytes | bytearray = b"") -> bytes:
    """Frame one packet; used for instructions (code = instruction) and status (code = error byte)."""
    if not 0 <= device_id <= BROADCAST_ID:
        raise ValueError(f"device ID {device_id} outside 0..{BROADCAST_ID}")
    if len(params) > 253:
        raise ValueError(f"{len(params)} parameter bytes exceed the 253 a LEN byte can frame")
    body = bytes((device_id, len(params) + 2, code)) + bytes(params)
    return HEADER + body + bytes((checksum(body),))


def encode_ping(device_id: int) -> bytes:
    """PING: always answered (whatever the status return level), except when broadcast."""
    return encode(device_id, PING)


def encode_read(device_id: int, address: int, length: int) -> bytes:
    """READ ``length`` bytes from ``address``."""
    return encode(device_id, READ, bytes((address, length)))


def encode_write(device_id: int, address: int, data: bytes | bytearray) -> bytes:
    """WRITE ``data`` starting at ``address``."""
    return encode(device_id, WRITE, bytes((address,)) + bytes(data))


def encode_sync_write(address: int, length: int, entries: Sequence[tuple[int, bytes]]) -> bytes:
    """SYNC_WRITE (broadcast, never answered): ``length`` bytes at ``address`` for each (ID, data)."""
    out = bytearray((address, length))
    for device_id, data in entries:
        if len(data) != length:
            raise ValueError(f"SYNC_WRITE entry for ID {device_id} has {len(data)} bytes, expected {length}")
        out.append(device_id)
        out += data
    return encode(BROADCAST_ID, SYNC_WRITE, out)


def encode_bulk_read(entries: Sequence[tuple[int, int, int]]) -> bytes:
    """BULK_READ of (ID, address, length) per device; they reply one after another, in list order."""
    out = bytearray((0x00,))
    for device_id, address, length in entries:
        out += bytes((length, device_id, address))
    return encode(BROADCAST_ID, BULK_READ, out)


def error_names(bits: int) -> tuple[str, ...]:
    """Decode a status error byte to the names of its set bits (bit 7 is never set by a device)."""
    names = tuple(name for bit, name in ERROR_NAMES.items() if bits & bit)
    return names + (("bit 7 (invalid)",) if bits & 0x80 else ())


def decode(buf: bytes | bytearray, *, status: bool = True) -> tuple[Packet | None, int]:
    """Find the first packet in ``buf``; return it (or None if incomplete) and the bytes consumed.

    Garbage before a header is skipped (and counted as consumed), so calling this repeatedly on a
    stream resynchronises. A header followed by ID 0xFF, a LEN below 2 or (``status=True``) an
    error byte above 0x7F is a false header: skip one byte and search again. A whole packet whose
    checksum is wrong is returned with ``checksum_ok=False`` — it is the caller's call whether
    that is an error (a client) or an error status to send back (a device).
    """
    start = 0
    n = len(buf)
    while True:
        start = buf.find(HEADER, start)
        if start < 0:
            # Keep a trailing 0xFF: it may be the first half of a header still arriving.
            keep = 1 if n and buf[-1] == 0xFF else 0
            return None, n - keep
        if n - start < 5:
            return None, start
        device_id, length, code = buf[start + 2], buf[start + 3], buf[start + 4]
        if device_id == 0xFF or length < 2 or (status and code > 0x7F):
            start += 1
            continue
        end = start + length + 4
        if n < end:
            return None, start
        params = bytes(buf[start + 5 : end - 1])
        ok = checksum(buf[start + 2 : end - 1]) == buf[end - 1]
        return Packet(device_id, code, params, ok), end


def decode_all(buf: bytes | bytearray, *, status: bool = True) -> tuple[list[Packet], int]:
    """Every whole packet in ``buf`` and the bytes consumed (see :func:`decode`)."""
    packets: list[Packet] = []
    used = 0
    while True:
        packet, n = decode(buf[used:], status=status)
        used += n
        if packet is None:
            return packets, used
        packets.append(packet)
