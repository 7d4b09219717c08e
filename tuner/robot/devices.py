"""The two devices on a DARwIn-OP bus: the CM-730 sub-controller and the MX-28 servo.

Control-table addresses, sizes, defaults and unit conversions (facts/darwin-op-bus-and-tuners.md
§2–§3). Shared by the deploy code and the emulator, so both read the same table; the official
SDK in the tests is the independent check on it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tuner.darwin import JOINT_IDS

CM730_ID = 200
CM730_MODEL = 0x7300
MX28_MODEL = 29
SERVO_IDS: tuple[int, ...] = JOINT_IDS
"""The 20 MX-28 IDs, 1..20, in the column order of a gait's ``q``."""


class CM730:
    """CM-730 control-table addresses (ID 200)."""

    MODEL_NUMBER = 0  # word
    VERSION = 2
    ID = 3
    BAUD_RATE = 4
    RETURN_DELAY_TIME = 5
    """2 µs per unit."""
    STATUS_RETURN_LEVEL = 16
    DXL_POWER = 24
    """0 = every servo on the CM-730 unpowered, 1 = powered."""
    LED_PANEL = 25
    LED_HEAD = 26  # word, RGB555
    LED_EYE = 28  # word, RGB555
    BUTTON = 30
    """Bit 0 = MODE, bit 1 = START."""
    GYRO_Z = 38  # word
    GYRO_Y = 40  # word
    GYRO_X = 42  # word
    ACCEL_X = 44  # word
    ACCEL_Y = 46  # word
    ACCEL_Z = 48  # word
    VOLTAGE = 50
    """Supply voltage × 10."""
    TABLE_SIZE = 81
    SENSOR_START = GYRO_Z
    SENSOR_LENGTH = VOLTAGE - GYRO_Z + 1
    """Gyro, accelerometer and voltage in one read: addresses 38..50, 13 bytes."""


class MX28:
    """MX-28 control-table addresses (Protocol 1.0, 4096 mode)."""

    MODEL_NUMBER = 0  # word
    FIRMWARE = 2
    ID = 3
    BAUD_RATE = 4
    RETURN_DELAY_TIME = 5
    """2 µs per unit; factory 250 = 500 µs."""
    CW_ANGLE_LIMIT = 6  # word
    CCW_ANGLE_LIMIT = 8  # word
    TEMPERATURE_LIMIT = 11
    MIN_VOLTAGE = 12
    MAX_VOLTAGE = 13
    MAX_TORQUE = 14  # word
    STATUS_RETURN_LEVEL = 16
    ALARM_LED = 17
    SHUTDOWN = 18
    TORQUE_ENABLE = 24
    LED = 25
    D_GAIN = 26
    I_GAIN = 27
    P_GAIN = 28
    GOAL_POSITION = 30  # word
    MOVING_SPEED = 32  # word; 0 = no speed limit
    TORQUE_LIMIT = 34  # word
    PRESENT_POSITION = 36  # word
    PRESENT_SPEED = 38  # word, bit 10 = CW
    PRESENT_LOAD = 40  # word, bit 10 = CW
    PRESENT_VOLTAGE = 42
    PRESENT_TEMPERATURE = 43
    REGISTERED = 44
    MOVING = 46
    LOCK = 47
    PUNCH = 48  # word
    GOAL_ACCELERATION = 73
    TABLE_SIZE = 74
    INFO_LENGTH = STATUS_RETURN_LEVEL + 1
    """Addresses 0..16 in one read: model, firmware, ID, baud, return delay, limits, SRL."""
    STATE_START = PRESENT_POSITION
    STATE_LENGTH = PRESENT_TEMPERATURE - PRESENT_POSITION + 1
    """Position, speed, load, voltage, temperature in one read: addresses 36..43, 8 bytes."""
    STREAM_START = D_GAIN
    STREAM_LENGTH = 6
    """The framework's per-cycle write: D, I, P, 0, goal low, goal high at address 26."""


RETURN_DELAY_UNIT = 2e-6
"""Return delay time register unit; s."""
ACCEL_COUNTS_PER_G = 512 / 4.0
"""10-bit accelerometer, centre 512, ±4 g full scale: 128 counts per g."""
GYRO_COUNTS_PER_DPS = 512 / 500.0
"""10-bit gyro, centre 512, ±500 °/s full scale."""
SENSOR_CENTRE = 512


def word(data: bytes | bytearray, offset: int = 0) -> int:
    """Little-endian 16-bit value at ``offset``."""
    return data[offset] | data[offset + 1] << 8


def word_bytes(value: int) -> bytes:
    """A 16-bit value as its two little-endian bytes."""
    return bytes((value & 0xFF, value >> 8 & 0xFF))


def accel_counts_to_g(counts: np.ndarray | int) -> np.ndarray:
    """CM-730 accelerometer counts (0..1023) -> specific force in g."""
    return (np.asarray(counts, dtype=float) - SENSOR_CENTRE) / ACCEL_COUNTS_PER_G


def accel_g_to_counts(g: np.ndarray | float) -> np.ndarray:
    """Specific force in g -> the counts the CM-730 reports (clipped to 10 bits)."""
    return np.clip(np.rint(SENSOR_CENTRE + np.asarray(g, dtype=float) * ACCEL_COUNTS_PER_G), 0, 1023).astype(
        int
    )


def gyro_counts_to_dps(counts: np.ndarray | int) -> np.ndarray:
    """CM-730 gyro counts (0..1023) -> angular rate in °/s."""
    return (np.asarray(counts, dtype=float) - SENSOR_CENTRE) / GYRO_COUNTS_PER_DPS


def gyro_dps_to_counts(dps: np.ndarray | float) -> np.ndarray:
    """Angular rate in °/s -> the counts the CM-730 reports (clipped to 10 bits)."""
    return np.clip(
        np.rint(SENSOR_CENTRE + np.asarray(dps, dtype=float) * GYRO_COUNTS_PER_DPS), 0, 1023
    ).astype(int)


def voltage_from_register(value: int) -> float:
    """Voltage register (V × 10) -> V."""
    return value / 10.0


def signed_magnitude(value: int) -> int:
    """Present speed/load registers: bits 0..9 magnitude, bit 10 = CW (reported negative)."""
    magnitude = value & 0x3FF
    return -magnitude if value & 0x400 else magnitude


@dataclass(frozen=True)
class SensorReading:
    """One CM-730 sensor sample (addresses 38..50)."""

    gyro: tuple[float, float, float]
    """Angular rate about x, y, z; °/s."""
    accel: tuple[float, float, float]
    """Specific force along x, y, z (≈ +1 on z standing still, upright); g."""
    voltage: float
    """Supply voltage; V."""

    @classmethod
    def from_bytes(cls, data: bytes) -> SensorReading:
        """Decode the 13 bytes read from CM-730 address 38 (gyro z/y/x, accel x/y/z, voltage)."""
        if len(data) != CM730.SENSOR_LENGTH:
            raise ValueError(f"CM-730 sensor block is {CM730.SENSOR_LENGTH} bytes, got {len(data)}")
        gz, gy, gx = (word(data, i) for i in (0, 2, 4))
        ax, ay, az = (word(data, i) for i in (6, 8, 10))
        gyro = gyro_counts_to_dps(np.array([gx, gy, gz]))
        accel = accel_counts_to_g(np.array([ax, ay, az]))
        return cls(tuple(gyro.tolist()), tuple(accel.tolist()), voltage_from_register(data[12]))


@dataclass(frozen=True)
class ServoState:
    """One MX-28 state sample (addresses 36..43)."""

    position: int
    """Present position; ticks."""
    speed: int
    """Present speed, CW negative; 0.114 rpm units."""
    load: int
    """Present load, CW negative; 0.1 % of max torque."""
    voltage: float
    """Present voltage; V."""
    temperature: int
    """Present temperature; °C."""

    @classmethod
    def from_bytes(cls, data: bytes) -> ServoState:
        """Decode the 8 bytes read from MX-28 address 36."""
        if len(data) != MX28.STATE_LENGTH:
            raise ValueError(f"MX-28 state block is {MX28.STATE_LENGTH} bytes, got {len(data)}")
        return cls(
            word(data, 0),
            signed_magnitude(word(data, 2)),
            signed_magnitude(word(data, 4)),
            voltage_from_register(data[6]),
            data[7],
        )


@dataclass(frozen=True)
class ServoInfo:
    """What a servo says about itself at connect (addresses 0..16)."""

    id: int
    model: int
    firmware: int
    return_delay: float
    """Return delay time; s."""
    cw_limit: int
    """CW angle limit; ticks."""
    ccw_limit: int
    """CCW angle limit; ticks."""
    status_return_level: int

    @classmethod
    def from_bytes(cls, device_id: int, data: bytes) -> ServoInfo:
        """Decode the 17 bytes read from MX-28 address 0."""
        if len(data) != MX28.INFO_LENGTH:
            raise ValueError(f"MX-28 info block is {MX28.INFO_LENGTH} bytes, got {len(data)}")
        return cls(
            device_id,
            word(data, MX28.MODEL_NUMBER),
            data[MX28.FIRMWARE],
            data[MX28.RETURN_DELAY_TIME] * RETURN_DELAY_UNIT,
            word(data, MX28.CW_ANGLE_LIMIT),
            word(data, MX28.CCW_ANGLE_LIMIT),
            data[MX28.STATUS_RETURN_LEVEL],
        )


def stream_entry(d_gain: int, i_gain: int, p_gain: int, goal: int) -> bytes:
    """The 6 bytes per servo of the framework's cycle write at address 26: D, I, P, 0, goal (word)."""
    return bytes((d_gain, i_gain, p_gain, 0, goal & 0xFF, goal >> 8 & 0xFF))
