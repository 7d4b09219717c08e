"""The robot link: Dynamixel Protocol 1.0 over serial, the CM-730 and MX-28, deploy, and an emulator.

Imports only numpy, pyserial and the standard library (plus tuner.darwin / tuner.errors), so the
deploy path runs on the robot's own small PC (DESIGN.md §8).
"""

from tuner.robot.bus import Bus, BusTimeout, PortGone
from tuner.robot.calibration import load_offsets, parse_offsets
from tuner.robot.deploy import (
    DeployConfig,
    DeployLog,
    Deployment,
    DeployRefused,
    GaitFrames,
    Robot,
    check_gait,
    connect,
    deploy_cli,
    list_ports,
    load_gait,
)
from tuner.robot.emulator import FAULT_HELP, Emulator, emulate_cli
from tuner.robot.protocol import BusError, ChecksumError, ServoError

__all__ = [
    "FAULT_HELP",
    "Bus",
    "BusError",
    "BusTimeout",
    "ChecksumError",
    "DeployConfig",
    "DeployLog",
    "DeployRefused",
    "Deployment",
    "Emulator",
    "GaitFrames",
    "PortGone",
    "Robot",
    "ServoError",
    "check_gait",
    "connect",
    "deploy_cli",
    "emulate_cli",
    "list_ports",
    "load_gait",
    "load_offsets",
    "parse_offsets",
]
