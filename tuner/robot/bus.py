"""One serial port to the Dynamixel bus: transactions with timeouts sized to each packet.

Why not a fixed timeout: at 1 Mbps a status packet of n bytes takes n × 10 µs on the wire, a
servo waits its return delay (address 5) before answering, and a USB serial adapter adds its
latency. A fixed 34 ms (the SDK's figure) turns one missing servo into four lost 8 ms cycles;
sizing the wait to the packet keeps a timeout inside the cycle it happened in.

One I/O owner: every transaction (write the instruction, collect its replies) runs under one
lock, so two threads can never interleave bytes on the half-duplex bus. During a deployment the
streaming thread is the only user; anything else that calls the bus simply waits its turn.

Waiting never blocks in the tty layer (Linux and macOS, where the robot PC and USB2Dynamixel
users are): the port is opened non-blocking, a reply is looked for every ``POLL_INTERVAL`` by
asking how many bytes have arrived (FIONREAD) and reading exactly those, and a write waits only
for bytes the driver did not take. Why not ``select`` and ``read(4096)``: both wait inside the
kernel for the tty flip-buffer worker whenever bytes are in flight (``n_tty_poll`` /
``n_tty_read`` → ``tty_buffer_flush_work``), and that worker runs at normal priority, so on a
busy machine the real-time stream thread sat behind it for tens of milliseconds and overran its
cycle (issue 14: p99 period error 4–6 ms at load 15, now 0.04–0.2 ms; benchmarks/bench_deploy.py).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import fcntl
import os
import select
import struct
import termios
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import serial

from tuner.robot.protocol import (
    BROADCAST_ID,
    OVERHEAD,
    WIRE_TIME_PER_BYTE,
    BusError,
    ChecksumError,
    Packet,
    ServoError,
    decode_all,
    encode_bulk_read,
    encode_ping,
    encode_read,
    encode_sync_write,
    encode_write,
)

BAUDRATE = 1_000_000
DEFAULT_RETURN_DELAY = 500e-6
"""Assumed until a device's address 5 has been read: the MX-28 factory value (250 × 2 µs); s."""
DEFAULT_USB_ALLOWANCE = 3e-3
"""USB round trip allowance with the adapter's latency timer at 1 ms (two frames + scheduling); s."""
PTY_ALLOWANCE = 50e-3
"""Allowance on a pseudo-terminal: the "device" is a process (the emulator) that a busy machine
may not schedule for several milliseconds; s."""
POLL_INTERVAL = 1e-4
"""How often a reply is looked for while it is awaited (a FIONREAD each time); s."""
WRITE_TIMEOUT = 0.1
"""Longest wait for the port to take a packet before it counts as gone; s."""
WIRE_MARGIN = 1.5
"""Multiplier on wire time (the framework budgets 12 bit-times per 10-bit byte; we add more)."""

_PORT_FAILURES = (serial.SerialException, OSError, ValueError, termios.error)
"""What pyserial, the OS and termios raise when a port disappears under us."""

__all__ = ["Bus", "BusError", "BusTimeout", "ChecksumError", "PortGone", "ServoError"]


class BusTimeout(BusError):
    """A device did not answer within the time its reply should take.

    ``received`` holds the data of the devices that did answer before it (a BULK_READ)."""

    def __init__(
        self,
        device_id: int,
        what: str,
        timeout: float,
        partial: int = 0,
        received: Sequence[bytes] = (),
        *,
        pty: bool = False,
    ) -> None:
        """``pty``: the link is a pseudo-terminal (the emulator), so the hint names a busy machine,
        not a USB adapter's latency timer."""
        self.device_id = device_id
        self.timeout = timeout
        self.received = tuple(received)
        garbled = f"; {partial} unusable bytes arrived" if partial else ""
        hint = (
            "is the emulator running? a busy machine may not schedule it in time"
            if pty
            else "is it connected and powered? is the USB latency timer at 1 ms? see docs/robot.md"
        )
        super().__init__(
            f"no reply from ID {device_id} to {what} within {timeout * 1e3:.1f} ms{garbled} ({hint})"
        )


class PortGone(BusError):
    """The serial port could not be opened, or vanished (cable pulled, adapter reset, emulator closed)."""


class Bus:
    """A Protocol 1.0 bus on one serial port at 1 Mbps; see the module docstring for the rules."""

    def __init__(self, port: str, *, usb_allowance: float | None = None) -> None:
        """Open ``port``; ``usb_allowance`` (s) defaults to DEFAULT_USB_ALLOWANCE, PTY_ALLOWANCE on a pty."""
        self.port = port
        self.return_delay: dict[int, float] = {}
        """Per-ID return delay once read from the device; s."""
        self.status_return_level: dict[int, int] = {}
        """Per-ID status return level (0 ping only, 1 + reads, 2 all) once read; 2 assumed."""
        self.notes: list[str] = []
        """Human-readable remarks from opening the port (latency timer)."""
        self._lock = threading.Lock()
        try:
            self._serial = serial.Serial(
                port, BAUDRATE, timeout=0, write_timeout=WRITE_TIMEOUT, exclusive=True
            )
        except (serial.SerialException, OSError, ValueError) as exc:
            raise PortGone(f"cannot open serial port {port!r}: {exc}") from exc
        self._fd = self._serial.fileno()
        self.is_pty = _is_pty(self._fd)
        """The link is a pseudo-terminal (an emulator), not a USB serial adapter."""
        if usb_allowance is None:
            usb_allowance = PTY_ALLOWANCE if self.is_pty else DEFAULT_USB_ALLOWANCE
        self.usb_allowance = usb_allowance
        self._set_low_latency()

    def _set_low_latency(self) -> None:
        try:
            self._serial.set_low_latency_mode(True)
        except (ValueError, OSError, NotImplementedError, AttributeError):
            pass  # a pty or a driver without ASYNC_LOW_LATENCY: nothing to set
        timer = Path("/sys/bus/usb-serial/devices") / Path(self.port).resolve().name / "latency_timer"
        try:
            latency_ms = int(timer.read_text().strip())
        except (OSError, ValueError):
            return
        if latency_ms > 1:
            self.notes.append(
                f"{timer} is {latency_ms} ms: every reply waits that long. Set it to 1 "
                f"(echo 1 | sudo tee {timer}; docs/robot.md has a udev rule)."
            )

    # -- context manager -------------------------------------------------------------------------

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Close the port (safe to call twice)."""
        with self._lock:
            self._serial.close()

    @property
    def is_open(self) -> bool:
        return self._serial.is_open

    # -- timing ----------------------------------------------------------------------------------

    def reply_timeout(self, sent_bytes: int, replies: Sequence[tuple[int, int]]) -> float:
        """Seconds to wait for ``replies`` [(ID, parameter bytes)] after sending ``sent_bytes``.

        The request drains at wire speed, each device waits its return delay and then sends
        params + 6 bytes; wire times get a margin and the USB round trip an allowance.
        """
        wire = sent_bytes + sum(n + OVERHEAD for _, n in replies)
        delays = sum(self.return_delay.get(i, DEFAULT_RETURN_DELAY) for i, _ in replies)
        return wire * WIRE_TIME_PER_BYTE * WIRE_MARGIN + delays + self.usb_allowance

    # -- transactions ----------------------------------------------------------------------------

    def ping(self, device_id: int) -> None:
        """PING a device; raises :class:`BusTimeout` if it does not answer."""
        self._transact(encode_ping(device_id), [(device_id, 0)], "PING")

    def read(self, device_id: int, address: int, length: int) -> bytes:
        """READ ``length`` bytes at ``address``; raises on timeout, checksum or error bits."""
        what = f"READ {length} bytes at {address}"
        return self._transact(encode_read(device_id, address, length), [(device_id, length)], what)[0]

    def write(self, device_id: int, address: int, data: bytes) -> None:
        """WRITE ``data`` at ``address``; waits for the status when the device sends one."""
        packet = encode_write(device_id, address, data)
        answers = device_id != BROADCAST_ID and self.status_return_level.get(device_id, 2) >= 2
        self._transact(packet, [(device_id, 0)] if answers else [], f"WRITE {len(data)} bytes at {address}")

    def sync_write(self, address: int, length: int, entries: Sequence[tuple[int, bytes]]) -> None:
        """SYNC_WRITE the same span to many devices (never answered)."""
        self._transact(encode_sync_write(address, length, entries), [], "SYNC_WRITE")

    def bulk_read(self, entries: Sequence[tuple[int, int, int]], budget: float | None = None) -> list[bytes]:
        """BULK_READ [(ID, address, length)]; the data of each, in list order (IDs must be unique).

        ``budget`` caps the wait (s) below the sized timeout, e.g. to keep a control cycle's deadline.
        """
        ids = [e[0] for e in entries]
        if len(set(ids)) != len(ids):
            raise ValueError(f"BULK_READ serves a repeated ID only once: {ids}")
        expect = [(i, n) for i, _, n in entries]
        return self._transact(encode_bulk_read(entries), expect, "BULK_READ", budget)

    def _transact(
        self, packet: bytes, expect: list[tuple[int, int]], what: str, budget: float | None = None
    ) -> list[bytes]:
        with self._lock:
            try:
                # Discard stale bytes (a late reply) by reading them, not with tcflush: on a pty,
                # tcflush can wait for the kernel's tty worker, which a busy machine may delay.
                self._read_available()
                self._write(packet)
            except _PORT_FAILURES as exc:
                raise PortGone(f"serial port {self.port} failed on {what}: {exc}") from exc
            if not expect:
                return []
            timeout = self.reply_timeout(len(packet), expect)
            return self._collect(expect, timeout if budget is None else min(timeout, budget), what)

    def _read_available(self) -> bytes:
        """The bytes already received, read without waiting: exactly as many as FIONREAD reports.

        A tty read that asks for more than is there waits in the kernel for the flip-buffer worker
        (see the module docstring). A port whose other end hung up fails the ioctl (EIO: PortGone).
        """
        count = struct.unpack("i", fcntl.ioctl(self._fd, termios.FIONREAD, b"\0\0\0\0"))[0]
        return os.read(self._fd, count) if count > 0 else b""

    def _write(self, packet: bytes) -> None:
        """Write ``packet`` to the non-blocking port, waiting (up to WRITE_TIMEOUT) only for bytes
        the driver did not take. pyserial's own write waits for writability after every write, even a
        complete one: on a pty that wait follows a kernel worker the stream's priority cannot speed up."""
        deadline = time.perf_counter() + WRITE_TIMEOUT
        view = memoryview(packet)
        while view:
            try:
                view = view[os.write(self._fd, view) :]
            except BlockingIOError:
                pass
            if not view:
                return
            remaining = deadline - time.perf_counter()
            if remaining <= 0 or not select.select([], [self._fd], [], remaining)[1]:
                raise serial.SerialTimeoutException(f"write timeout ({WRITE_TIMEOUT * 1e3:.0f} ms)")

    def _collect(self, expect: list[tuple[int, int]], timeout: float, what: str) -> list[bytes]:
        deadline = time.perf_counter() + timeout
        buf = bytearray()
        out: list[bytes] = []
        last_look = False
        while True:
            packets, used = decode_all(buf)
            del buf[:used]
            for p in packets:
                device_id, length = expect[len(out)]
                if p.id != device_id or (p.checksum_ok and not p.code and len(p.params) != length):
                    # a late reply to an earlier request (e.g. a BULK_READ whose budget ran out,
                    # answered during the next WRITE), or noise that looked like one
                    continue
                out.append(self._check(p, length, what))
                if len(out) == len(expect):
                    return out
            if last_look:
                raise BusTimeout(expect[len(out)][0], what, timeout, len(buf), out, pty=self.is_pty)
            remaining = deadline - time.perf_counter()
            # Past the deadline, look once more without waiting: if this process was descheduled,
            # the reply may be sitting in the buffer already.
            last_look = remaining <= 0
            # Poll, don't select: select on a tty waits in the kernel for the normal-priority
            # flip-buffer worker whenever bytes are in flight (n_tty_poll), so a real-time thread
            # overran its budget by tens of ms on a busy machine. Polling keeps the deadline.
            try:
                chunk = self._read_available()
            except _PORT_FAILURES as exc:
                raise PortGone(f"serial port {self.port} vanished during {what}: {exc}") from exc
            if chunk:
                buf += chunk
            elif not last_look:
                time.sleep(min(POLL_INTERVAL, remaining))

    @staticmethod
    def _check(p: Packet, length: int, what: str) -> bytes:
        if not p.checksum_ok:
            raise ChecksumError(p.id, f"reply from ID {p.id} to {what} failed its checksum")
        if p.code:
            raise ServoError(p.id, p.code, what)
        if len(p.params) != length:
            raise ChecksumError(
                p.id, f"reply from ID {p.id} to {what} has {len(p.params)} data bytes, expected {length}"
            )
        return p.params


def _is_pty(fd: int) -> bool:
    """True for a pseudo-terminal slave (Linux /dev/pts/N, macOS /dev/ttysNNN)."""
    try:
        name = os.ttyname(fd)
    except OSError:
        return False
    return name.startswith("/dev/pts/") or name.startswith("/dev/ttys")


def raise_thread_priority(priority: int) -> str:
    """Put the calling thread under SCHED_RR at ``priority`` (Linux; pid 0 = this thread); says what happened.

    The framework's motion timer runs this way (SCHED_RR 31): without it, a busy machine can leave
    a woken I/O thread unscheduled for tens of milliseconds. Needs root or CAP_SYS_NICE.
    """
    if priority <= 0:
        return "normal scheduling"
    try:
        os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(priority))
    except (AttributeError, OSError) as exc:
        return f"real-time priority unavailable ({exc}); normal scheduling"
    return f"SCHED_RR priority {priority}"


_MCL_CURRENT, _MCL_FUTURE = 1, 2
"""mlockall(2) flags (Linux)."""


def _libc() -> ctypes.CDLL | None:
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    except OSError:
        return None


def lock_memory() -> str:
    """Lock the process's pages in RAM (``mlockall``, current and future); says what happened.

    Why: a page of the stream's code or data swapped out (a busy robot PC with little RAM) costs a
    disk read inside an 8 ms cycle. Needs root, CAP_IPC_LOCK or a large RLIMIT_MEMLOCK; released by
    :func:`unlock_memory` when the stream ends, so a long-running browser tuner does not keep it.
    """
    libc = _libc()
    if libc is None or not hasattr(libc, "mlockall"):
        return "memory not locked (no mlockall here)"
    if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
        return f"memory not locked ({os.strerror(ctypes.get_errno())})"
    return "memory locked"


def unlock_memory() -> None:
    """Undo :func:`lock_memory` (harmless if it had failed)."""
    libc = _libc()
    if libc is not None and hasattr(libc, "munlockall"):
        libc.munlockall()


SPIN = 2e-4
"""The last stretch before a deadline is spun, not slept: sleep can overshoot by ~0.1 ms; s."""


def sleep_until(deadline: float) -> float:
    """Sleep until ``SPIN`` before ``deadline`` (perf_counter s), spin the rest; how late we woke; s."""
    remaining = deadline - time.perf_counter()
    if remaining > SPIN:
        time.sleep(remaining - SPIN)
    while (now := time.perf_counter()) < deadline:
        pass
    return now - deadline
