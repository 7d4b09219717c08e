"""The robot link: Dynamixel Protocol 1.0 over serial, the CM-730 and MX-28, deploy, and an emulator.

Modules, lowest first: protocol (packets) → bus (one serial port) → devices (control tables) →
calibration (offsets) → checks (gait and goal checks, DeployConfig) → connect (survey, Robot) →
log (DeployLog, the journal) → stream (Deployment); emulator (a fake bus on a pty). The
``gait-tuner deploy`` command is in tuner.cli.

Imports only numpy, pyserial and the standard library (plus tuner.darwin / tuner.errors), so the
deploy path runs on the robot's own small PC (DESIGN.md §8).
"""

from tuner.robot.bus import Bus, BusTimeout, PortGone
from tuner.robot.calibration import load_offsets, parse_offsets
from tuner.robot.checks import DeployConfig, DeployRefused, GaitFrames, check_gait
from tuner.robot.connect import Robot, connect, list_ports
from tuner.robot.emulator import FAULT_HELP, Emulator, emulate_cli
from tuner.robot.log import DeployLog
from tuner.robot.protocol import BusError, ChecksumError, ServoError
from tuner.robot.stream import Deployment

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
    "emulate_cli",
    "list_ports",
    "load_offsets",
    "parse_offsets",
]
