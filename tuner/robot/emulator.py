"""A fake DARwIn-OP bus on a pseudo-terminal: a CM-730 and 20 MX-28 servos, byte for byte.

Why: nobody here has the robot. A pty looks like the robot's USB serial port to any client
(ours, the official SDK, the ROBOTIS framework), so deploys, tests and users rehearse on the
same wire protocol the robot speaks. Each device keeps a byte-level control table with the real
defaults (devices.py); replies follow the status return level, broadcasts are never answered,
BULK_READ replies come in list order and stop at the first device that is silent (each device
waits for the one before it), and bad checksums, out-of-range values and goals outside the
CW/CCW limits set their error bits. A servo's present position follows its goal with a
first-order lag (20 ms) capped at the MX-28 no-load speed, so ramps can be watched. The servos
answer only while the CM-730 powers the bus (address 24 = 1), as on the robot. A
:class:`ServoBackend` replaces that lag and the still IMU with something that moves: the MuJoCo
robot of ``tuner.sim.physical_robot`` (``gait-tuner emulate --physics``, imported only then).

Fault injection (``FAULT_HELP``) makes the failures a deploy must survive happen on purpose.
Fault times count from the first SYNC_WRITE, i.e. from when the robot starts moving.
"""

from __future__ import annotations

import contextlib
import fcntl
import math
import os
import random
import select
import struct
import tempfile
import termios
import threading
import time
import tty
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from tuner.darwin import CONTROL_PERIOD, NO_LOAD_SPEED, RAD_PER_TICK
from tuner.errors import ParameterError, TunerError
from tuner.robot.bus import raise_thread_priority, sleep_until
from tuner.robot.devices import (
    CM730,
    CM730_ID,
    CM730_MODEL,
    MX28,
    MX28_MODEL,
    SERVO_IDS,
    accel_g_to_counts,
    gyro_dps_to_counts,
    word,
    word_bytes,
)
from tuner.robot.protocol import (
    BROADCAST_ID,
    BULK_READ,
    ERROR_ANGLE_LIMIT,
    ERROR_CHECKSUM,
    ERROR_INSTRUCTION,
    ERROR_RANGE,
    ERROR_VOLTAGE,
    PING,
    READ,
    SYNC_WRITE,
    WIRE_TIME_PER_BYTE,
    WRITE,
    Packet,
    decode_all,
    encode,
)

FAULT_HELP = """\
fault injection, repeatable (--fault KIND:ARG); times T count from the first SYNC_WRITE (motion start):
  drop:P[@T]      drop each reply with probability P (0..1), from T s after motion starts (no @T: always)
  corrupt:P[@T]   flip one byte of each reply with probability P (0..1), from T s (no @T: always)
  mute:ID[@T]     servo ID (1..20) stops answering T s after motion starts (no @T: never answers)
  low-voltage:T   T s after motion starts the supply sags to 9.5 V (CM-730 and servos report it)
  fall:T          T s after motion starts the robot tips forward: the accelerometer turns from +z
                  to -x over 0.3 s
  close:T         T s after motion starts the emulator closes the port (like a pulled USB cable)
examples: --fault drop:0.01 --fault mute:13@2.5 --fault fall:3.0"""

SUPPLY_VOLTAGE = 12.0
"""Bench supply of a DARwIn-OP; V."""
LOW_VOLTAGE = 9.5
"""What ``low-voltage`` sags the supply to; V."""
FALL_DURATION = 0.3
"""How long the emulated fall takes to reach lying face down; s."""
SERVO_TIME_CONSTANT = 0.02
"""First-order lag of the emulated servo's position loop; s."""
SERVO_MAX_SPEED = NO_LOAD_SPEED / RAD_PER_TICK
"""MX-28 no-load speed at 12 V in ticks/s (~3755)."""
_MOVING_SPEED_UNIT = 0.114 / 60 * 4096
"""Moving speed register unit: 0.114 rpm in ticks/s."""
CLI_PRIORITY = 30
"""SCHED_RR priority of ``gait-tuner emulate`` when allowed: just below a deploy's 31."""
_STEP = 0.002
"""Integration step of the servo model; s."""


@dataclass(frozen=True)
class Fault:
    """One injected fault (see ``FAULT_HELP``)."""

    kind: str
    value: float
    """Probability (drop, corrupt), servo ID (mute) or seconds after motion start (the rest)."""
    at: float = -math.inf
    """drop, corrupt, mute: active from this many seconds after motion start; -inf = from power-up."""


_WITH_START = ("drop", "corrupt", "mute")
_TIMED = ("low-voltage", "fall", "close")


def _fault_grammars() -> dict[str, str]:
    """:data:`FAULT_HELP`'s table: each kind's grammar (``drop:P[@T]``) → its description, one line."""
    entries: dict[str, str] = {}
    for line in FAULT_HELP.splitlines()[1:-1]:
        if line[2] != " ":
            grammar, description = line.split(maxsplit=1)
            entries[grammar] = description
        else:  # a continuation of the one above
            entries[grammar] += " " + line.strip()
    return entries


def _fault_usage(kind: str) -> str:
    """What ``--fault`` allows for ``kind`` (or, for an unknown kind, the kinds), in one line."""
    grammars = _fault_grammars()
    for grammar, description in grammars.items():
        if grammar.startswith(f"{kind}:"):
            return f"{grammar}: {description}"
    return f"KIND:ARG, one of {', '.join(grammars)} (gait-tuner emulate --help)"


def parse_fault(text: str) -> Fault:
    """Parse one ``--fault`` string; ParameterError says, in one line, what is allowed for its kind
    (the whole of :data:`FAULT_HELP` would be cut to its first line, which names no kind)."""
    kind, _, arg = text.strip().partition(":")
    if kind not in (*_WITH_START, *_TIMED) or not arg:
        raise ParameterError("--fault", text, _fault_usage(kind))
    value_text, _, at_text = arg.partition("@") if kind in _WITH_START else (arg, "", "")
    try:
        value = int(value_text) if kind == "mute" else float(value_text)
        at = float(at_text) if at_text else -math.inf
    except ValueError:
        raise ParameterError("--fault", text, _fault_usage(kind)) from None
    valid = {
        "mute": value in SERVO_IDS,
        "drop": 0.0 <= value <= 1.0,
        "corrupt": 0.0 <= value <= 1.0,
    }.get(kind, 0.0 <= value < math.inf)  # a time: at inf the fault never comes
    if not valid or not -math.inf <= at < math.inf or (math.isfinite(at) and at < 0):
        raise ParameterError("--fault", text, _fault_usage(kind))
    return Fault(kind, value, at)


class ServoBackend(Protocol):
    """What moves the servos and what the CM-730's gyro and accelerometer feel.

    The default (no backend) is the first-order kinematic lag of :class:`EmulatedServo` with a still
    IMU; ``tuner.sim.physical_robot.PhysicalRobot`` is the MuJoCo robot. The serving thread calls
    these; the backend reads the servos' command registers itself (goal, P gain, torque enable,
    torque limit), so the bus side knows nothing of its model.
    """

    def start(self) -> None:
        """Begin (the emulator is about to serve)."""

    def stop(self) -> None:
        """End (the emulator stopped serving)."""

    def command(self, now: float, servos: Mapping[int, EmulatedServo], tick: bool) -> None:
        """Command registers of ``servos`` may have changed at ``now`` (perf_counter s); ``tick``: it
        was a SYNC_WRITE of goal positions, the framework's 8 ms control tick."""

    def servo_state(self, servo_id: int, now: float) -> tuple[float, float, float]:
        """Present position (ticks), speed (ticks/s) and load (fraction of max torque, CCW positive)."""
        ...

    def imu(self, now: float) -> tuple[np.ndarray, np.ndarray]:
        """(3,) angular rate, °/s, and (3,) specific force, g, in the CM-730 frame (x fwd, y left, z up)."""
        ...


class EmulatedDevice:
    """A control table with write checks: ``ranges`` maps address -> (size, lo, hi)."""

    backend: ServoBackend | None = None
    """Where the live registers come from (None: the kinematic servo, a still IMU)."""

    def __init__(self, size: int, readonly: Iterable[int], ranges: dict[int, tuple[int, int, int]]) -> None:
        self.table = bytearray(size)
        self.readonly = frozenset(readonly)
        self.ranges = ranges
        self.angle_error = False

    @property
    def id(self) -> int:
        return self.table[3]

    @property
    def status_return_level(self) -> int:
        return self.table[16]

    @property
    def return_delay(self) -> float:
        return self.table[5] * 2e-6

    def refresh(self, now: float) -> None:
        """Bring the live registers up to ``now`` (perf_counter seconds)."""

    def error_bits(self) -> int:
        """Error bits every status from this device carries right now."""
        return ERROR_ANGLE_LIMIT if self.angle_error else 0

    def read(self, address: int, length: int) -> bytes | None:
        if address + length > len(self.table) or length == 0:
            return None
        return bytes(self.table[address : address + length])

    def write(self, address: int, data: bytes) -> int:
        """Apply a write; returns the error bits (nothing is written on a range error)."""
        end = address + len(data)
        if end > len(self.table) or not data or any(a in self.readonly for a in range(address, end)):
            return ERROR_RANGE
        staged = self.table.copy()
        staged[address:end] = data
        for field, (size, lo, hi) in self.ranges.items():
            if address <= field and field + size <= end:
                value = staged[field] if size == 1 else word(staged, field)
                if not lo <= value <= hi:
                    return ERROR_RANGE
        self.table = staged
        return self.after_write(address, end)

    def after_write(self, start: int, end: int) -> int:
        """Hook for side effects of a write to [start, end); returns extra error bits."""
        return 0


class EmulatedServo(EmulatedDevice):
    """An MX-28 with a speed-limited first-order position loop."""

    def __init__(self, device_id: int, supply: list[float]) -> None:
        readonly = [0, 1, 2, *range(MX28.PRESENT_POSITION, MX28.MOVING + 1)]
        ranges = {
            MX28.TORQUE_ENABLE: (1, 0, 1),
            MX28.LED: (1, 0, 1),
            MX28.D_GAIN: (1, 0, 254),
            MX28.I_GAIN: (1, 0, 254),
            MX28.P_GAIN: (1, 0, 254),
            MX28.GOAL_POSITION: (2, 0, 4095),
            MX28.MOVING_SPEED: (2, 0, 1023),
            MX28.TORQUE_LIMIT: (2, 0, 1023),
        }
        super().__init__(MX28.TABLE_SIZE, readonly, ranges)
        t = self.table
        t[0:2] = word_bytes(MX28_MODEL)
        t[MX28.FIRMWARE] = 0x1E
        t[MX28.ID] = device_id
        t[MX28.BAUD_RATE] = 1
        t[MX28.RETURN_DELAY_TIME] = 250
        t[MX28.CCW_ANGLE_LIMIT : MX28.CCW_ANGLE_LIMIT + 2] = word_bytes(4095)
        t[MX28.TEMPERATURE_LIMIT] = 80
        t[MX28.MIN_VOLTAGE] = 60
        t[MX28.MAX_VOLTAGE] = 160
        t[MX28.MAX_TORQUE : MX28.MAX_TORQUE + 2] = word_bytes(1023)
        t[MX28.STATUS_RETURN_LEVEL] = 2
        t[MX28.ALARM_LED] = 36
        t[MX28.SHUTDOWN] = 36
        t[MX28.P_GAIN] = 32
        t[MX28.TORQUE_LIMIT : MX28.TORQUE_LIMIT + 2] = word_bytes(1023)
        t[MX28.PRESENT_TEMPERATURE] = 40
        t[MX28.PUNCH : MX28.PUNCH + 2] = word_bytes(0)
        self._supply = supply
        self.position = 2048.0
        t[MX28.GOAL_POSITION : MX28.GOAL_POSITION + 2] = word_bytes(2048)
        self._last = time.perf_counter()
        self._velocity = 0.0
        self.refresh(self._last)

    def refresh(self, now: float) -> None:
        t = self.table
        elapsed = dt = now - self._last
        self._last = now
        goal = word(t, MX28.GOAL_POSITION)
        load = 0.0
        if self.backend is not None:
            self.position, self._velocity, load = self.backend.servo_state(self.id, now)
        elif t[MX28.TORQUE_ENABLE] and dt > 0:
            limit = word(t, MX28.MOVING_SPEED) * _MOVING_SPEED_UNIT or SERVO_MAX_SPEED
            limit = min(limit, SERVO_MAX_SPEED)
            start = self.position
            for _ in range(min(math.ceil(dt / _STEP), 500)):
                h = min(_STEP, dt)
                rate = max(-limit, min(limit, (goal - self.position) / SERVO_TIME_CONSTANT))
                self.position += rate * h
                dt -= h
            if dt > 0:  # idle for more than a second: the loop has long settled
                self.position = float(goal)
            self._velocity = (self.position - start) / elapsed
        else:
            self._velocity = 0.0
        position = min(4095, max(0, round(self.position)))
        t[MX28.PRESENT_POSITION : MX28.PRESENT_POSITION + 2] = word_bytes(position)
        speed = min(1023, round(abs(self._velocity) / _MOVING_SPEED_UNIT))
        t[MX28.PRESENT_SPEED : MX28.PRESENT_SPEED + 2] = word_bytes(
            speed | (0x400 if self._velocity < 0 else 0)
        )
        load_units = min(1023, round(abs(load) * 1000))
        t[MX28.PRESENT_LOAD : MX28.PRESENT_LOAD + 2] = word_bytes(load_units | (0x400 if load < 0 else 0))
        t[MX28.PRESENT_VOLTAGE] = round(self._supply[0] * 10)
        t[MX28.MOVING] = int(abs(goal - self.position) > 1)

    def error_bits(self) -> int:
        volts = self.table[MX28.PRESENT_VOLTAGE]
        low_high = not self.table[MX28.MIN_VOLTAGE] <= volts <= self.table[MX28.MAX_VOLTAGE]
        return super().error_bits() | (ERROR_VOLTAGE if low_high else 0)

    def after_write(self, start: int, end: int) -> int:
        goal_at = MX28.GOAL_POSITION
        if not (start <= goal_at + 1 and goal_at < end):
            return 0
        goal = word(self.table, goal_at)
        cw, ccw = word(self.table, MX28.CW_ANGLE_LIMIT), word(self.table, MX28.CCW_ANGLE_LIMIT)
        joint_mode = (cw, ccw) not in ((0, 0), (4095, 4095))
        self.angle_error = joint_mode and not cw <= goal <= ccw
        if self.angle_error:
            clipped = min(ccw, max(cw, goal))
            self.table[goal_at : goal_at + 2] = word_bytes(clipped)
            return ERROR_ANGLE_LIMIT
        return 0

    def power_off(self) -> None:
        self.table[MX28.TORQUE_ENABLE] = 0


class EmulatedCM730(EmulatedDevice):
    """The CM-730: bus power switch, LEDs, buttons, gyro, accelerometer, voltage."""

    def __init__(self, supply: list[float], servos: Sequence[EmulatedServo]) -> None:
        super().__init__(
            CM730.TABLE_SIZE, [0, 1, 2, *range(CM730.BUTTON, CM730.TABLE_SIZE)], {CM730.DXL_POWER: (1, 0, 1)}
        )
        t = self.table
        t[0:2] = word_bytes(CM730_MODEL)
        t[CM730.VERSION] = 0x13
        t[CM730.ID] = CM730_ID
        t[CM730.BAUD_RATE] = 1
        t[CM730.RETURN_DELAY_TIME] = 0
        t[CM730.STATUS_RETURN_LEVEL] = 2
        for address in range(CM730.GYRO_Z, CM730.VOLTAGE, 2):
            t[address : address + 2] = word_bytes(512)
        for address in range(51, CM730.TABLE_SIZE - 1, 2):
            t[address : address + 2] = word_bytes(512)
        self._supply = supply
        self._servos = servos
        self.accel = np.array([0.0, 0.0, 1.0])
        """Specific force the accelerometer reports; g."""
        self.refresh(time.perf_counter())

    @property
    def bus_powered(self) -> bool:
        return bool(self.table[CM730.DXL_POWER])

    def refresh(self, now: float) -> None:
        if self.backend is not None:
            gyro, self.accel = self.backend.imu(now)
            for axis, address in enumerate((CM730.GYRO_X, CM730.GYRO_Y, CM730.GYRO_Z)):
                self.table[address : address + 2] = word_bytes(int(gyro_dps_to_counts(gyro[axis])))
        for axis, address in enumerate((CM730.ACCEL_X, CM730.ACCEL_Y, CM730.ACCEL_Z)):
            self.table[address : address + 2] = word_bytes(int(accel_g_to_counts(self.accel[axis])))
        self.table[CM730.VOLTAGE] = round(self._supply[0] * 10)

    def after_write(self, start: int, end: int) -> int:
        if start <= CM730.DXL_POWER < end and not self.bus_powered:
            for servo in self._servos:
                servo.power_off()
        return 0


class Emulator:
    """The fake bus, served from a thread: ``with Emulator() as emu: connect(emu.port)``."""

    def __init__(
        self,
        *,
        wire_time: bool = False,
        faults: Sequence[Fault | str] = (),
        seed: int = 0,
        realtime_priority: int = 0,
        backend: ServoBackend | None = None,
    ) -> None:
        """``realtime_priority`` > 0 serves under SCHED_RR (as hardware would answer: promptly);
        ``backend`` moves the servos and feeds the IMU (None: the kinematic lag, a still IMU)."""
        self.wire_time = wire_time
        self.realtime_priority = realtime_priority
        self.scheduling = "not started"
        self.faults = tuple(parse_fault(f) if isinstance(f, str) else f for f in faults)
        self._rng = random.Random(seed)
        self._supply = [SUPPLY_VOLTAGE]
        self.servos = {i: EmulatedServo(i, self._supply) for i in SERVO_IDS}
        self.cm730 = EmulatedCM730(self._supply, list(self.servos.values()))
        self.backend = backend
        if backend is not None:
            if any(f.kind == "fall" for f in self.faults):
                raise ParameterError(
                    "--fault", "fall", "no fall fault with a physics backend (its robot falls by itself)"
                )
            for device in (self.cm730, *self.servos.values()):
                device.backend = backend
        self.goal_log: list[tuple[float, np.ndarray]] = []
        """After every SYNC_WRITE that sets goals: (perf_counter s, the 20 goal registers in ID order)."""
        self.closed_by_fault = threading.Event()
        self.motion_start: float | None = None
        """perf_counter time of the first SYNC_WRITE; fault times count from here."""
        self._bus_free_at = self._wire_end = 0.0
        self._master = self._slave = -1
        self._thread: threading.Thread | None = None
        self._running = threading.Event()
        self.port = ""

    # -- lifecycle -------------------------------------------------------------------------------

    def start(self) -> Emulator:
        """Open the pty and serve it from a daemon thread; the client opens ``self.port``."""
        self._master, self._slave = os.openpty()
        tty.setraw(self._master)
        tty.setraw(self._slave)  # the emulator holds the slave open so the master never sees EIO
        self.port = os.ttyname(self._slave)
        if self.backend is not None:
            self.backend.start()
        self._running.set()
        self._thread = threading.Thread(target=self._serve, name="dxl-emulator", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop serving and close the pty."""
        self._running.clear()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self.backend is not None:
            self.backend.stop()
        self._close_fds()

    def __enter__(self) -> Emulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _close_fds(self) -> None:
        for fd in (self._master, self._slave):
            if fd >= 0:
                os.close(fd)
        self._master = self._slave = -1

    # -- faults ----------------------------------------------------------------------------------

    def _since_motion(self, now: float) -> float:
        return -math.inf if self.motion_start is None else now - self.motion_start

    def _apply_timed_faults(self, now: float) -> None:
        since = self._since_motion(now)
        for f in self.faults:
            if f.kind == "low-voltage" and since >= f.value:
                self._supply[0] = LOW_VOLTAGE
            elif f.kind == "fall" and since >= f.value:
                tilt = math.pi / 2 * min(1.0, (since - f.value) / FALL_DURATION)
                self.cm730.accel = np.array([-math.sin(tilt), 0.0, math.cos(tilt)])

    def _close_due(self, now: float) -> bool:
        since = self._since_motion(now)
        return any(f.kind == "close" and since >= f.value for f in self.faults)

    def _muted(self, device_id: int, now: float) -> bool:
        since = self._since_motion(now)
        return any(f.kind == "mute" and f.value == device_id and since >= f.at for f in self.faults)

    def _mangle(self, reply: bytes, now: float) -> bytes | None:
        since = self._since_motion(now)
        for f in self.faults:
            if f.kind not in ("drop", "corrupt") or since < f.at:
                continue
            if f.kind == "drop" and self._rng.random() < f.value:
                return None
            if f.kind == "corrupt" and self._rng.random() < f.value:
                out = bytearray(reply)
                out[self._rng.randrange(2, len(out))] ^= self._rng.randrange(1, 256)
                return bytes(out)
        return reply

    # -- serving ---------------------------------------------------------------------------------

    def _serve(self) -> None:
        self.scheduling = raise_thread_priority(self.realtime_priority)
        buf = bytearray()
        while self._running.is_set():
            now = time.perf_counter()
            if self._close_due(now):
                self._close_fds()
                self.closed_by_fault.set()
                return
            ready, _, _ = select.select([self._master], [], [], CONTROL_PERIOD)
            if not ready:
                continue
            try:
                # Exactly what has arrived: a larger tty read waits in the kernel for the
                # normal-priority flip-buffer worker (see Bus._read_available).
                waiting = struct.unpack("i", fcntl.ioctl(self._master, termios.FIONREAD, b"\0\0\0\0"))[0]
                data = os.read(self._master, waiting) if waiting > 0 else b""
            except OSError:
                time.sleep(CONTROL_PERIOD)
                continue
            arrived = time.perf_counter()
            buf += data
            packets, used = decode_all(buf, status=False)
            del buf[:used]
            for packet in packets:
                self._apply_timed_faults(arrived)
                self._handle(packet, arrived)

    def _device(self, device_id: int, now: float) -> EmulatedDevice | None:
        """The device answering to ``device_id`` right now, or None (absent, unpowered, muted)."""
        if device_id == CM730_ID:
            device: EmulatedDevice = self.cm730
        elif device_id in self.servos and self.cm730.bus_powered and not self._muted(device_id, now):
            device = self.servos[device_id]
        else:
            return None
        return device if device.table[4] == 1 else None  # a device at another baud rate hears noise

    def _handle(self, p: Packet, arrived: float) -> None:
        self._wire_end = max(arrived, self._bus_free_at) + p.wire_length * WIRE_TIME_PER_BYTE
        if p.id == BROADCAST_ID:
            if p.checksum_ok:
                self._broadcast(p, arrived)
            return
        device = self._device(p.id, arrived)
        if device is None:
            return
        device.refresh(arrived)
        if not p.checksum_ok:
            self._reply(device, ERROR_CHECKSUM)
        elif p.code == PING:
            self._reply(device, 0)
        elif p.code == READ and len(p.params) == 2:
            data = device.read(p.params[0], p.params[1])
            if device.status_return_level >= 1:
                self._reply(device, ERROR_RANGE if data is None else 0, data or b"")
        elif p.code == WRITE and len(p.params) >= 2:
            error = device.write(p.params[0], p.params[1:])
            self._commanded(arrived)
            if device.status_return_level >= 2:
                self._reply(device, error)
        elif device.status_return_level >= 2:
            self._reply(device, ERROR_INSTRUCTION)

    def _broadcast(self, p: Packet, now: float) -> None:
        if p.code == SYNC_WRITE and len(p.params) >= 2:
            address, length = p.params[0], p.params[1]
            body = p.params[2:]
            if self.motion_start is None:
                self.motion_start = now
            for k in range(0, len(body) - length, length + 1):
                device = self._device(body[k], now)
                if device is not None:
                    device.refresh(now)
                    device.write(address, body[k + 1 : k + 1 + length])
            sets_goals = address <= MX28.GOAL_POSITION < address + length
            if sets_goals:
                goals = [word(self.servos[i].table, MX28.GOAL_POSITION) for i in SERVO_IDS]
                self.goal_log.append((now, np.array(goals)))
            self._commanded(now, tick=sets_goals)
        elif p.code == BULK_READ and len(p.params) % 3 == 1:
            served: set[int] = set()
            for k in range(1, len(p.params), 3):
                length, device_id, address = p.params[k : k + 3]
                if device_id in served:
                    continue
                served.add(device_id)
                device = self._device(device_id, now)
                if device is None:
                    return  # the next device waits for this one's reply forever
                device.refresh(now)
                data = device.read(address, length)
                self._reply(device, ERROR_RANGE if data is None else 0, data or b"")
        elif p.code == WRITE and len(p.params) >= 2:
            for device_id in (CM730_ID, *SERVO_IDS):
                device = self._device(device_id, now)
                if device is not None:
                    device.write(p.params[0], p.params[1:])
            self._commanded(now)

    def _commanded(self, now: float, tick: bool = False) -> None:
        """Tell the backend that command registers may have changed (see :meth:`ServoBackend.command`)."""
        if self.backend is not None:
            self.backend.command(now, self.servos, tick)

    def _reply(self, device: EmulatedDevice, error: int, data: bytes = b"") -> None:
        reply = encode(device.id, error | device.error_bits(), data)
        if self.wire_time:
            start = self._wire_end + device.return_delay
            self._wire_end = start + len(reply) * WIRE_TIME_PER_BYTE
            self._bus_free_at = self._wire_end
            sleep_until(self._wire_end)
        mangled = self._mangle(reply, time.perf_counter())
        if mangled is None:
            return
        try:
            os.write(self._master, mangled)
        except OSError:
            pass  # the client went away mid-reply; the next read will notice


def registry_dir() -> Path:
    """Where each running ``gait-tuner emulate`` names its pty (one file per process, named by its pid),
    so the tuner's Deploy folder can offer it: $XDG_RUNTIME_DIR/gait-tuner-emulators (per user, wiped
    at logout), else a per-user folder in the temp directory."""
    base = os.environ.get("XDG_RUNTIME_DIR")
    if base:
        return Path(base) / "gait-tuner-emulators"
    return Path(tempfile.gettempdir()) / f"gait-tuner-emulators-{os.getuid()}"


@contextlib.contextmanager
def registered(port: str) -> Iterator[Path]:
    """List ``port`` in :func:`registry_dir` while the block runs (removed at exit, Ctrl-C included)."""
    folder = registry_dir()
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    entry = folder / str(os.getpid())
    entry.write_text(port + "\n")
    try:
        yield entry
    finally:
        entry.unlink(missing_ok=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process with that pid: alive, though not ours
        return True
    return True


def running_ports() -> list[str]:
    """The ptys of the running emulators, newest first. An entry whose process or pty is gone (an
    emulator killed with SIGKILL never removes its own) is deleted."""
    folder = registry_dir()
    if not folder.is_dir():
        return []
    found: list[tuple[float, str]] = []
    for entry in folder.iterdir():
        try:
            pid, port, when = int(entry.name), entry.read_text().strip(), entry.stat().st_mtime
        except (ValueError, OSError):
            continue
        if _alive(pid) and port and Path(port).exists():
            found.append((when, port))
        else:
            entry.unlink(missing_ok=True)
    return [port for _when, port in sorted(found, reverse=True)]


def emulate_cli(
    wire_time: bool,
    faults: list[str],
    physics: bool = False,
    hang: bool = False,
    lockstep: bool = False,
    robot: Path | None = None,
) -> int:
    """``gait-tuner emulate``: serve the fake bus until Ctrl-C (or a ``close`` fault); prints the port.

    ``physics``: the servos and the IMU are the MuJoCo robot (tuner.sim.physical_robot, imported only
    then), on the floor or ``hang``-ing by the torso, on the wall clock or in ``lockstep`` with the bus,
    built from the robot profile ``robot`` (default: the shipped one), e.g. a hidden one to identify.
    """
    given = [flag for flag, on in (("--hang", hang), ("--lockstep", lockstep), ("--robot", robot)) if on]
    if not physics and given:
        raise TunerError(f"{', '.join(given)}: only with --physics (options of the physics emulator)")
    physical = None
    if physics:
        from tuner.profile import RobotProfile
        from tuner.sim.model import ModelVariant
        from tuner.sim.physical_robot import PhysicalRobot

        profile = RobotProfile.default() if robot is None else RobotProfile.load(robot)
        physical = PhysicalRobot.for_variant(
            ModelVariant(profile=profile), hang=hang, lockstep=lockstep, realtime_priority=CLI_PRIORITY
        )
    emulator = Emulator(
        wire_time=wire_time, faults=faults, realtime_priority=CLI_PRIORITY, backend=physical
    ).start()
    try:
        with registered(emulator.port):  # the tuner's Deploy folder offers this port meanwhile
            print(f"Emulated CM-730 (ID {CM730_ID}) + 20 MX-28 (IDs 1..20) on {emulator.port}", flush=True)
            if physical is not None:
                support = "hung by the torso" if hang else "standing on the floor"
                clock = (
                    "in lockstep with the bus (one 8 ms tick per goal SYNC_WRITE)"
                    if lockstep
                    else "in real time"
                )
                print(f"  servos and IMU: the MuJoCo robot ({profile.name}), {support}, {clock}", flush=True)
            for f in emulator.faults:
                at = f" from {f.at:g} s after motion start" if math.isfinite(f.at) else ""
                print(f"  fault: {f.kind} {f.value:g}{at}", flush=True)
            print(
                f"deploy with: gait-tuner deploy GAIT.npz --port {emulator.port}   (Ctrl-C stops)", flush=True
            )
            # Block without waking: a main thread that wakes holds the GIL for a moment, and if the OS
            # preempts it then, the real-time serving thread waits for it (priority inversion).
            emulator.closed_by_fault.wait()
            print("port closed by the 'close' fault", flush=True)
            return 0
    except KeyboardInterrupt:
        return 0
    finally:
        emulator.stop()
        if physical is not None:
            print(physical.describe_robot(), flush=True)
            print(physical.report().describe(), flush=True)
