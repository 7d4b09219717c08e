"""The serial bus over a real pty, against the emulator: transactions, timeouts, errors."""

import threading
import time
from collections.abc import Iterator

import pytest
from conftest import PATIENT

from tuner.robot.bus import (
    DEFAULT_RETURN_DELAY,
    DEFAULT_USB_ALLOWANCE,
    PTY_ALLOWANCE,
    Bus,
    BusTimeout,
    PortGone,
)
from tuner.robot.devices import CM730, CM730_ID, MX28, MX28_MODEL, word, word_bytes
from tuner.robot.emulator import Emulator
from tuner.robot.protocol import ERROR_ANGLE_LIMIT, ERROR_RANGE, ChecksumError, ServoError


@pytest.fixture
def bus(emulator: Emulator) -> Iterator[Bus]:
    with Bus(emulator.port, usb_allowance=PATIENT) as b:
        b.write(CM730_ID, CM730.DXL_POWER, b"\x01")
        yield b


def test_ping_read_write(bus: Bus) -> None:
    bus.ping(CM730_ID)
    bus.ping(20)
    assert word(bus.read(5, MX28.MODEL_NUMBER, 2)) == MX28_MODEL
    bus.write(5, MX28.GOAL_POSITION, word_bytes(1234))
    assert word(bus.read(5, MX28.GOAL_POSITION, 2)) == 1234


def test_servos_silent_until_the_cm730_powers_the_bus(emulator: Emulator) -> None:
    with Bus(emulator.port, usb_allowance=PATIENT) as b:
        with pytest.raises(BusTimeout, match="ID 1 to PING") as info:
            b.ping(1)
        # The hint fits the link: a pty is the emulator, it has no USB latency timer.
        assert b.is_pty and "busy machine" in str(info.value) and "latency timer" not in str(info.value)
        b.write(CM730_ID, CM730.DXL_POWER, b"\x01")
        b.ping(1)


def test_a_usb_timeout_hints_at_the_latency_timer() -> None:
    assert "USB latency timer" in str(BusTimeout(7, "PING", 0.004))
    assert "latency" not in str(BusTimeout(7, "PING", 0.004, pty=True))


def test_timeout_is_sized_to_the_packet(emulator: Emulator) -> None:
    with Bus(emulator.port) as b:
        assert b.usb_allowance == PTY_ALLOWANCE  # a pty's "device" is a process: be patient
    with Bus(emulator.port, usb_allowance=DEFAULT_USB_ALLOWANCE) as b:
        ping = b.reply_timeout(6, [(1, 0)])
        # 12 bytes on the wire × 10 µs × 1.5, the factory return delay, the USB allowance.
        assert ping == pytest.approx(12 * 10e-6 * 1.5 + DEFAULT_RETURN_DELAY + 3e-3)
        b.return_delay[1] = 0.0
        assert b.reply_timeout(6, [(1, 0)]) == pytest.approx(ping - DEFAULT_RETURN_DELAY)
        assert b.reply_timeout(8, [(1, 100)]) > b.reply_timeout(8, [(1, 2)])
        start = time.perf_counter()
        with pytest.raises(BusTimeout) as info:
            b.ping(99)
        elapsed = time.perf_counter() - start
        assert info.value.device_id == 99
        # It waited the sized timeout (not the SDK's fixed 34 ms): the error names the wait it used,
        # and at least that long passed (an upper wall-clock bound would fail on a loaded machine).
        assert info.value.timeout == pytest.approx(ping) and ping < 0.034
        assert elapsed >= ping * 0.9


def test_checksum_error(emulator: Emulator, bus: Bus, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(emulator, "_mangle", lambda reply, now: reply[:-1] + bytes((reply[-1] ^ 0x55,)))
    with pytest.raises(ChecksumError, match="ID 3") as info:
        bus.read(3, MX28.PRESENT_POSITION, 2)
    assert info.value.device_id == 3


def test_servo_error_bits(bus: Bus) -> None:
    with pytest.raises(ServoError) as info:
        bus.write(4, MX28.GOAL_POSITION, word_bytes(5000))
    assert info.value.bits == ERROR_RANGE and info.value.names == ("parameter out of range",)
    bus.write(4, MX28.CW_ANGLE_LIMIT, word_bytes(1000) + word_bytes(3000))
    with pytest.raises(ServoError, match="angle limit") as info:
        bus.write(4, MX28.GOAL_POSITION, word_bytes(500))
    assert info.value.bits & ERROR_ANGLE_LIMIT


def test_status_return_level_one_gets_no_write_reply(bus: Bus, monkeypatch: pytest.MonkeyPatch) -> None:
    bus.sync_write(MX28.STATUS_RETURN_LEVEL, 1, [(6, b"\x01")])
    bus.status_return_level[6] = 1
    waits: list[float] = []
    collect = bus._collect
    monkeypatch.setattr(bus, "_collect", lambda *a: waits.append(a[1]) or collect(*a))
    bus.write(6, MX28.LED, b"\x01")  # returns at once: no status to wait for
    assert waits == []
    assert bus.read(6, MX28.LED, 1) == b"\x01"


def test_bulk_read_in_list_order(emulator: Emulator, bus: Bus) -> None:
    data = bus.bulk_read([(9, MX28.ID, 1), (CM730_ID, CM730.ID, 1), (2, MX28.ID, 1)])
    assert data == [b"\x09", bytes((CM730_ID,)), b"\x02"]
    with pytest.raises(ValueError, match="repeated ID"):
        bus.bulk_read([(1, 0, 1), (1, 3, 1)])


def test_bulk_read_stops_at_a_silent_device() -> None:
    with Emulator(faults=["mute:7"]) as emu, Bus(emu.port, usb_allowance=PATIENT) as b:
        b.write(CM730_ID, CM730.DXL_POWER, b"\x01")
        with pytest.raises(BusTimeout) as info:
            b.bulk_read([(1, MX28.ID, 1), (7, MX28.ID, 1), (2, MX28.ID, 1)])
        assert info.value.device_id == 7


def test_port_gone(emulator: Emulator, bus: Bus) -> None:
    with pytest.raises(PortGone, match="cannot open"):
        Bus("/dev/does-not-exist")
    emulator.stop()
    with pytest.raises(PortGone):
        bus.ping(CM730_ID)


def test_one_io_owner_under_concurrent_use(bus: Bus) -> None:
    errors: list[str] = []

    def hammer(device_id: int) -> None:
        for _ in range(150):
            got = bus.read(device_id, MX28.ID, 1)[0]
            if got != device_id:
                errors.append(f"asked {device_id}, got {got}")

    threads = [threading.Thread(target=hammer, args=(i,)) for i in (3, 11, 17)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []


def test_a_late_reply_from_the_same_servo_is_skipped_not_taken_for_the_answer() -> None:
    """A BULK_READ whose budget ran out is answered during the next transaction: the torque-on WRITE
    to ID 1 then first sees ID 1's 8-byte state reply. It is a late reply, not a malformed answer."""
    import os
    import tty

    from tuner.robot.protocol import encode

    master, slave = os.openpty()
    tty.setraw(slave)
    stale, answer = encode(1, 0, bytes(8)), encode(1, 0)

    def robot() -> None:
        os.read(master, 64)  # the WRITE
        os.write(master, stale + answer)

    replier = threading.Thread(target=robot)
    replier.start()
    try:
        with Bus(os.ttyname(slave), usb_allowance=PATIENT) as b:
            b.write(1, MX28.TORQUE_ENABLE, b"\x01")
    finally:
        replier.join(5)
        os.close(master)
        os.close(slave)
