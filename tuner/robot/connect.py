"""Connect to a DARwIn-OP and survey it (nothing moves): the :class:`Robot` and its checks.

Why apart: the browser connects long before it deploys (and shows what answered), the CLI
connects once per deploy; both survey the same way and refuse the same things (DESIGN.md §8):
ping the CM-730 and check its model number **before powering the Dynamixel bus** (another board
on the port would take our writes for its own registers), power the bus (address 24, then wait
300 ms as the framework does), read every servo's model, return delay, status return level and
CW/CCW limits. :func:`check_robot` refuses a deployment if any of the 20 servos is missing or is
not an MX-28 — a walking gait commands all 20 and a robot with a dead joint falls, so there is no
override —, if a goal lies outside a servo's own CW/CCW limits, or if the supply is below
``min_start_voltage``. All of it before torque-on.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
import serial.tools.list_ports

from tuner.darwin import JOINTS
from tuner.robot.bus import Bus, BusTimeout
from tuner.robot.checks import DEFAULT_CONFIG, DeployConfig, DeployRefused, joint_name
from tuner.robot.devices import (
    CM730,
    CM730_ID,
    CM730_MODEL,
    MX28,
    MX28_MODEL,
    SERVO_IDS,
    SensorReading,
    ServoInfo,
    word,
)
from tuner.robot.protocol import BusError, ChecksumError

T = TypeVar("T")


def list_ports() -> list[str]:
    """Serial ports on this machine (USB adapters first); a pty from the emulator is typed by hand."""
    ports = sorted(serial.tools.list_ports.comports(), key=lambda p: ("USB" not in p.device, p.device))
    return [p.device for p in ports]


@dataclass
class Robot:
    """A connected robot: the bus, and what each device said about itself at connect."""

    bus: Bus
    servos: dict[int, ServoInfo]
    """IDs that answered, with their info."""
    missing: dict[int, str]
    """IDs that did not answer properly, with why."""
    cm730_version: int

    @property
    def port(self) -> str:
        return self.bus.port

    def present_ticks(self) -> np.ndarray:
        """Present position (20,) ticks of every servo, read one by one."""
        return np.array([word(self.bus.read(i, MX28.PRESENT_POSITION, 2)) for i in SERVO_IDS], dtype=np.int64)

    def sensors(self) -> SensorReading:
        """One CM-730 gyro/accelerometer/voltage reading."""
        return SensorReading.from_bytes(self.bus.read(CM730_ID, CM730.SENSOR_START, CM730.SENSOR_LENGTH))

    def servo_limits(self) -> np.ndarray:
        """(20, 2) each servo's own CW and CCW angle limits, ID order; ticks."""
        return np.array([(self.servos[i].cw_limit, self.servos[i].ccw_limit) for i in SERVO_IDS])

    def describe(self) -> str:
        """A few lines for a person: what answered, what did not, the port notes."""
        lines = [
            f"CM-730 on {self.port} (firmware 0x{self.cm730_version:02X}), {len(self.servos)} of 20 servos"
        ]
        delays = sorted({round(s.return_delay * 1e6) for s in self.servos.values()})
        if delays:
            lines.append(f"servo return delay: {', '.join(f'{d} µs' for d in delays)}")
        lines += [f"missing ID {i}: {why}" for i, why in sorted(self.missing.items())]
        return "\n".join(lines + self.bus.notes)

    def close(self) -> None:
        self.bus.close()


def connect(port: str, config: DeployConfig = DEFAULT_CONFIG) -> Robot:
    """Open the port, ping the CM-730, power the bus and survey the 20 servos (nothing moves).

    Every connect-time transaction is tried ``connect_attempts`` times: a lost byte must not make
    a present servo look missing.
    """
    bus = Bus(port, usb_allowance=config.usb_allowance)

    def patiently(transaction: Callable[..., T], *args: int | bytes) -> T:
        for _ in range(config.connect_attempts - 1):
            try:
                return transaction(*args)
            except (BusTimeout, ChecksumError):
                pass
        return transaction(*args)

    try:
        try:
            patiently(bus.ping, CM730_ID)
        except BusTimeout as exc:
            raise BusTimeout(
                CM730_ID, "PING of the CM-730 (is this the robot's port? is it on?)", exc.timeout
            ) from exc
        info = patiently(bus.read, CM730_ID, 0, CM730.STATUS_RETURN_LEVEL + 1)
        if word(info, 0) != CM730_MODEL:
            raise DeployRefused(
                f"ID {CM730_ID} on {port} reports model 0x{word(info, 0):04X}, not a CM-730 "
                f"(0x{CM730_MODEL:04X}); the Dynamixel bus was not powered"
            )
        bus.return_delay[CM730_ID] = info[CM730.RETURN_DELAY_TIME] * 2e-6
        patiently(bus.write, CM730_ID, CM730.DXL_POWER, b"\x01")
        time.sleep(config.power_wait)
        servos: dict[int, ServoInfo] = {}
        missing: dict[int, str] = {}
        for i in SERVO_IDS:
            try:
                patiently(bus.ping, i)
            except (BusTimeout, ChecksumError) as exc:
                missing[i] = f"no answer to {config.connect_attempts} PINGs ({exc})"
                continue
            try:
                servo = ServoInfo.from_bytes(i, patiently(bus.read, i, 0, MX28.INFO_LENGTH))
            except BusError as exc:
                missing[i] = f"answers PING but not READ ({exc}); status return level must be ≥ 1"
                continue
            bus.return_delay[i] = servo.return_delay
            bus.status_return_level[i] = servo.status_return_level
            servos[i] = servo
        return Robot(bus, servos, missing, info[CM730.VERSION])
    except BaseException:
        bus.close()
        raise


def check_robot(robot: Robot, goals: np.ndarray, config: DeployConfig = DEFAULT_CONFIG) -> None:
    """Refuse if a servo is missing, is not an MX-28, would reject a goal (its CW/CCW limits), or
    the supply (read now) is below ``min_start_voltage``."""
    if robot.missing:
        lines = "; ".join(f"ID {i} ({JOINTS[i - 1].name}): {why}" for i, why in sorted(robot.missing.items()))
        raise DeployRefused(f"{len(robot.missing)} of 20 servos missing — a gait needs all 20: {lines}")
    for col, i in enumerate(SERVO_IDS):
        servo = robot.servos[i]
        if servo.model != MX28_MODEL:
            raise DeployRefused(f"ID {i} reports model {servo.model}, expected an MX-28 ({MX28_MODEL})")
        if (servo.cw_limit, servo.ccw_limit) in ((0, 0), (4095, 4095)):
            raise DeployRefused(
                f"ID {i} is in wheel/multi-turn mode (CW=CCW={servo.cw_limit}); joint mode needed"
            )
        low, high = int(goals[:, col].min()), int(goals[:, col].max())
        if low < servo.cw_limit or high > servo.ccw_limit:
            raise DeployRefused(
                f"{joint_name(col)} needs goals {low}..{high} ticks, outside its own CW/CCW limits "
                f"{servo.cw_limit}..{servo.ccw_limit}"
            )
    volts = robot.sensors().voltage
    if volts < config.min_start_voltage:
        raise DeployRefused(
            f"supply {volts:.1f} V is below the {config.min_start_voltage:.1f} V minimum to start "
            "(charge or change the battery; walking sags it further)"
        )
