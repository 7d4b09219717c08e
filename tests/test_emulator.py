"""The fake CM-730 + 20 MX-28, checked with the official dynamixel-sdk as an independent client.

The SDK is ROBOTIS' own codec, so a bug shared by our protocol.py and our emulator would show up
here. Its Protocol 1.0 GroupBulkRead is broken in 4.1.0 and is not used; bulk reads are checked
with raw bytes instead.
"""

import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import serial
from conftest import PATIENT

from tuner.errors import ParameterError
from tuner.robot.bus import Bus, BusTimeout
from tuner.robot.devices import CM730, CM730_ID, CM730_MODEL, MX28, MX28_MODEL, SensorReading, word_bytes
from tuner.robot.emulator import SERVO_MAX_SPEED, Emulator, parse_fault
from tuner.robot.protocol import (
    ERROR_CHECKSUM,
    ERROR_RANGE,
    ChecksumError,
    decode_all,
    encode,
    encode_bulk_read,
)

sdk = pytest.importorskip("dynamixel_sdk")
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def emulator_process() -> Iterator[str]:
    """``gait-tuner emulate`` in its own process (the SDK busy-polls holding the GIL, which would
    starve an in-process emulator thread on a loaded machine); yields the pty path."""
    code = "import sys; from tuner.robot.emulator import emulate_cli; sys.exit(emulate_cli(False, []))"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, env=env)
    try:
        yield proc.stdout.readline().rsplit(" on ", 1)[1].strip()
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(5)


@pytest.fixture
def client(emulator_process: str, monkeypatch: pytest.MonkeyPatch) -> Iterator[tuple[object, object]]:
    # The SDK's reply timeout is 2 × LATENCY_TIMER + 2 ms; widen it so a busy CI machine that
    # deschedules the emulator for a moment does not fail the test (the codec is unchanged).
    monkeypatch.setattr(sdk.port_handler, "LATENCY_TIMER", 100)
    port = sdk.PortHandler(emulator_process)
    assert port.openPort() and port.setBaudRate(1_000_000)
    yield port, sdk.PacketHandler(1.0)
    port.closePort()


@pytest.fixture
def raw(emulator: Emulator) -> Iterator[serial.Serial]:
    with serial.Serial(emulator.port, 1_000_000, timeout=0.05) as s:
        yield s


def _exchange(s: serial.Serial, packet: bytes, replies: int) -> list:
    """Send raw bytes; the status packets that come back (waits up to 0.5 s for ``replies``)."""
    s.reset_input_buffer()
    s.write(packet)
    buf = b""
    deadline = time.perf_counter() + (0.03 if replies == 0 else 0.5)
    while time.perf_counter() < deadline:
        buf += s.read(4096)
        packets, _ = decode_all(buf)
        if replies and len(packets) >= replies:
            return packets
    return decode_all(buf)[0]


def test_sdk_pings_cm730_then_servos_after_power(client: tuple) -> None:
    port, pk = client
    model, result, _ = pk.ping(port, CM730_ID)
    assert result == sdk.COMM_SUCCESS and model == CM730_MODEL
    _, result, _ = pk.ping(port, 1)
    assert result == sdk.COMM_RX_TIMEOUT  # the Dynamixel bus is unpowered at start
    result, error = pk.write1ByteTxRx(port, CM730_ID, CM730.DXL_POWER, 1)
    assert (result, error) == (sdk.COMM_SUCCESS, 0)
    for i in (1, 13, 20):
        model, result, _ = pk.ping(port, i)
        assert result == sdk.COMM_SUCCESS and model == MX28_MODEL


def test_sdk_reads_the_real_defaults(client: tuple) -> None:
    port, pk = client
    pk.write1ByteTxRx(port, CM730_ID, CM730.DXL_POWER, 1)
    assert pk.read1ByteTxRx(port, 7, MX28.RETURN_DELAY_TIME)[0] == 250
    assert pk.read1ByteTxRx(port, 7, MX28.STATUS_RETURN_LEVEL)[0] == 2
    assert pk.read1ByteTxRx(port, 7, MX28.P_GAIN)[0] == 32
    assert pk.read2ByteTxRx(port, 7, MX28.CCW_ANGLE_LIMIT)[0] == 4095
    assert pk.read2ByteTxRx(port, 7, MX28.PRESENT_POSITION)[0] == 2048
    assert pk.read1ByteTxRx(port, CM730_ID, CM730.RETURN_DELAY_TIME)[0] == 0
    assert pk.read1ByteTxRx(port, CM730_ID, CM730.VOLTAGE)[0] == 120


def test_sdk_sync_write_of_the_framework_cycle(client: tuple) -> None:
    port, pk = client
    pk.write1ByteTxRx(port, CM730_ID, CM730.DXL_POWER, 1)
    sync = sdk.GroupSyncWrite(port, pk, MX28.D_GAIN, 6)
    goals = {i: 1500 + 50 * i for i in range(1, 21)}
    for i, goal in goals.items():
        assert sync.addParam(i, [0, 0, 8 if i <= 6 else 32, 0, goal & 0xFF, goal >> 8])
    assert sync.txPacket() == sdk.COMM_SUCCESS
    for i in range(1, 21):
        assert pk.read2ByteTxRx(port, i, MX28.GOAL_POSITION)[0] == goals[i]
        assert pk.read1ByteTxRx(port, i, MX28.P_GAIN)[0] == (8 if i <= 6 else 32)


def test_sdk_sees_range_error_bits(client: tuple) -> None:
    port, pk = client
    pk.write1ByteTxRx(port, CM730_ID, CM730.DXL_POWER, 1)
    result, error = pk.write2ByteTxRx(port, 3, MX28.GOAL_POSITION, 5000)
    assert result == sdk.COMM_SUCCESS and error == ERROR_RANGE
    assert pk.read2ByteTxRx(port, 3, MX28.GOAL_POSITION)[0] == 2048  # nothing written


def test_bad_checksum_answered_with_checksum_bit(raw: serial.Serial) -> None:
    packet = bytearray(encode(CM730_ID, 0x01))
    packet[-1] ^= 0x01
    (reply,) = _exchange(raw, bytes(packet), 1)
    assert reply.id == CM730_ID and reply.code == ERROR_CHECKSUM


def test_broadcast_is_silent_and_bulk_read_answers_in_list_order(raw: serial.Serial) -> None:
    assert _exchange(raw, encode(0xFE, 0x03, bytes((CM730.DXL_POWER, 1))), 0) == []
    packets = _exchange(
        raw, encode_bulk_read([(12, MX28.ID, 1), (CM730_ID, CM730.ID, 1), (4, MX28.ID, 1)]), 3
    )
    assert [(p.id, p.params) for p in packets] == [
        (12, b"\x0c"),
        (CM730_ID, bytes((CM730_ID,))),
        (4, b"\x04"),
    ]


def test_status_return_level_zero_answers_ping_only(emulator: Emulator) -> None:
    with Bus(emulator.port, usb_allowance=PATIENT) as bus:
        bus.write(CM730_ID, CM730.DXL_POWER, b"\x01")
        bus.sync_write(MX28.STATUS_RETURN_LEVEL, 1, [(8, b"\x00")])
        bus.ping(8)
        with pytest.raises(BusTimeout):
            bus.read(8, MX28.ID, 1)


def test_present_position_follows_goal_at_servo_speed(emulator: Emulator) -> None:
    with Bus(emulator.port, usb_allowance=PATIENT) as bus:
        bus.write(CM730_ID, CM730.DXL_POWER, b"\x01")
        bus.write(5, MX28.GOAL_POSITION, word_bytes(3000))
        time.sleep(0.05)
        assert bus.read(5, MX28.PRESENT_POSITION, 2) == word_bytes(2048)  # torque off: nothing moves
        start = time.perf_counter()  # before the write: the emulator may apply it before it answers
        bus.write(5, MX28.TORQUE_ENABLE, b"\x01")
        time.sleep(0.1)
        moving = int.from_bytes(bus.read(5, MX28.PRESENT_POSITION, 2), "little")
        elapsed = time.perf_counter() - start
        assert 2048 + 100 < moving <= 2048 + SERVO_MAX_SPEED * elapsed + 2
        time.sleep(0.4)
        assert abs(int.from_bytes(bus.read(5, MX28.PRESENT_POSITION, 2), "little") - 3000) <= 1


def test_accelerometer_and_voltage_defaults(emulator: Emulator) -> None:
    with Bus(emulator.port, usb_allowance=PATIENT) as bus:
        reading = SensorReading.from_bytes(bus.read(CM730_ID, CM730.SENSOR_START, CM730.SENSOR_LENGTH))
    assert reading.accel == (0.0, 0.0, 1.0) and reading.gyro == (0.0, 0.0, 0.0) and reading.voltage == 12.0


def _start_motion(bus: Bus) -> None:
    bus.write(CM730_ID, CM730.DXL_POWER, b"\x01")
    bus.sync_write(MX28.D_GAIN, 6, [(1, bytes((0, 0, 32, 0, 0, 8)))])


def test_timed_faults_count_from_motion_start() -> None:
    with Emulator(faults=["low-voltage:0.05", "fall:0.0", "mute:13@0.05"]) as emu:
        with Bus(emu.port, usb_allowance=PATIENT) as bus:
            bus.write(CM730_ID, CM730.DXL_POWER, b"\x01")
            time.sleep(0.1)
            bus.ping(13)  # no motion yet: no faults
            assert SensorReading.from_bytes(bus.read(CM730_ID, 38, 13)).voltage == 12.0
            _start_motion(bus)
            time.sleep(0.4)
            reading = SensorReading.from_bytes(bus.read(CM730_ID, 38, 13))
            assert reading.voltage == 9.5
            assert reading.accel[0] == pytest.approx(-1.0, abs=0.01) and abs(reading.accel[2]) < 0.01
            with pytest.raises(BusTimeout):
                bus.ping(13)


def test_drop_corrupt_and_close_faults() -> None:
    with Emulator(faults=["drop:1.0"]) as emu, Bus(emu.port, usb_allowance=0.005) as bus:
        with pytest.raises(BusTimeout):
            bus.ping(CM730_ID)
    with Emulator(faults=["corrupt:1.0"]) as emu, Bus(emu.port, usb_allowance=0.005) as bus:
        with pytest.raises((ChecksumError, BusTimeout)):
            bus.ping(CM730_ID)
    with Emulator(faults=["close:0.05"]) as emu, Bus(emu.port, usb_allowance=PATIENT) as bus:
        _start_motion(bus)
        assert emu.closed_by_fault.wait(1.0)


def test_wire_time_delays_replies(emulator: Emulator) -> None:
    with Emulator(wire_time=True) as slow, Bus(slow.port, usb_allowance=PATIENT) as bus:
        bus.write(CM730_ID, CM730.DXL_POWER, b"\x01")
        start = time.perf_counter()
        for _ in range(20):
            bus.read(1, MX28.ID, 1)  # 500 µs return delay + 8 + 7 bytes at 10 µs
        assert (time.perf_counter() - start) / 20 >= 500e-6 + 15 * 10e-6


@pytest.mark.parametrize(
    "text",
    ["drop:2", "mute:21", "mute:x", "melt:1", "fall", "close:-1", "mute:3@-1", "fall:1@2", "drop:0.1@x"],
)
def test_bad_fault_strings(text: str) -> None:
    with pytest.raises(ParameterError, match="--fault"):
        parse_fault(text)


@pytest.mark.parametrize(
    ("text", "allowed"),
    [
        ("drop:2", "drop:P[@T]: drop each reply with probability P (0..1)"),
        ("melt:1", "one of drop:P[@T], corrupt:P[@T], mute:ID[@T], low-voltage:T, fall:T, close:T"),
        (
            "fall",
            "fall:T: T s after motion starts the robot tips forward: the accelerometer turns from +z to -x",
        ),
        ("low-voltage:inf", "low-voltage:T"),  # was accepted: a fault that never comes
        ("mute:13@inf", "mute:ID[@T]"),
    ],
)
def test_a_bad_fault_says_what_its_kind_allows_in_one_line(text: str, allowed: str) -> None:
    """It said only FAULT_HELP's first line, which names no kind ("… (motion start):")."""
    with pytest.raises(ParameterError) as err:
        parse_fault(text)
    assert allowed in str(err.value) and "\n" not in str(err.value)


def test_fault_strings() -> None:
    assert parse_fault("mute:13@2.5").at == 2.5 and parse_fault("mute:13").at == -np.inf
    assert parse_fault("drop:0.01").value == 0.01 and parse_fault("corrupt:0.5@1").at == 1.0


def test_emulate_cli_prints_the_port_and_stops_on_ctrl_c() -> None:
    code = (
        "import sys; from tuner.robot.emulator import emulate_cli; sys.exit(emulate_cli(False, ['drop:0.5']))"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, env=env)
    try:
        first = proc.stdout.readline()
        assert "20 MX-28" in first
        port = first.rsplit(" on ", 1)[1].strip()
        assert Path(port).exists()
        assert "drop" in proc.stdout.readline()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(5) == 0
    finally:
        proc.kill()
