"""Put an accepted gait on a DARwIn-OP: check it, ramp into it, stream it, stop safely.

The sequence (DESIGN.md §8):

1. **Check the gait before anything moves** (:func:`check_gait`): its simulated verdict must be
   "walked" (``force`` waives only this check); every angle finite and inside the joint's limits
   (tuner.darwin); every goal inside 0..4095 after the calibration offsets; no joint faster than
   ``speed_fraction`` × the MX-28 no-load speed between two 8 ms ticks. A refusal names the joint,
   the time, the value and what is allowed.
2. **Connect** (:func:`connect`): ping the CM-730, power the Dynamixel bus (address 24, then wait
   300 ms as the framework does), read every servo's model, return delay, status return level and
   CW/CCW limits. A deployment refuses if any of the 20 servos is missing or is not an MX-28 — a
   walking gait commands all 20 and a robot with a dead joint falls, so there is no override — or
   if a goal lies outside a servo's own CW/CCW limits (the servo would refuse it).
3. **Move** (:class:`Deployment`, its own thread): read the present pose; send it as the first goal
   (with the gains) so torque-on cannot jump; moving speed 0 (no servo-side limit, as the framework);
   torque on; a cosine ramp from the present pose to the gait's first frame lasting at least
   ``ramp_min_duration`` and long enough that no joint exceeds ``ramp_speed_fraction`` of the
   no-load speed; then the gait. Gains follow the framework's Walking module: P 32 on the legs,
   P 8 on the arms (soft arms), P 32 on the head, I = D = 0.
4. **Stream**: one SYNC_WRITE per 8 ms at address 26 (D, I, P, 0, goal — what MotionManager sends),
   on absolute deadlines ``start + k × 8 ms`` (sleep, then spin the last 0.2 ms; SCHED_RR when
   permitted, as the framework's motion timer), and a BULK_READ of the CM-730's gyro /
   accelerometer / voltage plus one servo's state (the 20 in turn, so each servo's error bits are
   seen every 160 ms) after each write.
5. **Stop** at the end, on :meth:`Deployment.stop`, or on a fault: the port vanishing, a device
   reporting error bits, no valid CM-730 reading for ``sensor_timeout`` or a servo failing
   ``max_servo_read_failures`` of its reads in a row (timeouts, bad checksums: isolated losses
   are tolerated; a sensor read never waits past the next cycle's deadline), the supply below
   ``min_voltage`` or the accelerometer tilted past ``fall_tilt`` (each averaged over
   ``sensor_window``). After a stop **nothing more is sent**: torque stays on and every servo
   holds the last goal it was given, which was at most one speed-checked tick away from the one
   before — never a jump, never a limp robot.
6. **Keep the record**: every row sent and every reading is in :attr:`Deployment.log`
   (:class:`DeployLog`); ``gait-tuner deploy`` saves it (:meth:`DeployLog.save`, an .npz) however
   the stream ended, Ctrl-C included.

Only numpy, pyserial and the standard library are imported here, so this runs on the robot's own
small PC. The gait file is read with numpy directly (tuner.gait needs scipy); the keys read are
``format`` (= "darwin-op-gait"), ``t`` (n,) s, ``q`` (n, 20) rad in ID order and, optionally,
``verdict_json`` (a JSON object with at least ``"walked": bool``; ``fell``, ``fall_time``,
``fall_direction``, ``unbuildable`` are quoted when present).
"""

from __future__ import annotations

import json
import math
import os
import sys
import threading
import time
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import serial.tools.list_ports

from tuner.darwin import (
    CONTROL_PERIOD,
    JOINTS,
    LOWER_LIMITS,
    NO_LOAD_SPEED,
    NUM_JOINTS,
    RAD_PER_TICK,
    TICK_MAX,
    UPPER_LIMITS,
    angle_to_ticks,
)
from tuner.errors import FileFormatError, TunerError
from tuner.files import is_npz, write_atomically
from tuner.robot.bus import Bus, BusTimeout, PortGone, raise_thread_priority, sleep_until
from tuner.robot.calibration import load_offsets
from tuner.robot.devices import (
    CM730,
    CM730_ID,
    MX28,
    MX28_MODEL,
    SERVO_IDS,
    SensorReading,
    ServoInfo,
    ServoState,
    stream_entry,
    word,
    word_bytes,
)
from tuner.robot.protocol import BusError, ChecksumError, ServoError, encode_sync_write

T = TypeVar("T")
ARM_IDS = frozenset(range(1, 7))
GIL_SWITCH_INTERVAL = 5e-4
"""Python thread switch interval while a deployment streams (the default is 5 ms); s."""
HEAD_IDS = frozenset((19, 20))


class DeployRefused(TunerError):
    """The gait or the robot failed a check; nothing was moved."""


@dataclass(frozen=True)
class DeployConfig:
    """Safety margins and gains of a deployment."""

    period: float = CONTROL_PERIOD
    """Streaming period (the framework's motion tick); s."""
    speed_fraction: float = 0.9
    """Largest allowed joint speed in the gait, as a fraction of the MX-28 no-load speed; 1."""
    ramp_min_duration: float = 2.0
    """Shortest ramp from the present pose to the first frame; s."""
    ramp_speed_fraction: float = 0.25
    """Peak joint speed of the ramp, as a fraction of the no-load speed; 1."""
    leg_p_gain: int = 32
    """P gain of IDs 7..18 (framework Walking P_GAIN); MX-28 units (Kp = P/8)."""
    arm_p_gain: int = 8
    """P gain of IDs 1..6 (the framework's soft arms); MX-28 units."""
    head_p_gain: int = 32
    """P gain of IDs 19, 20; MX-28 units."""
    min_voltage: float = 10.0
    """Stop below this supply (3S LiPo near empty); V."""
    fall_tilt: float = math.radians(45.0)
    """Stop when the measured gravity is tilted this far from the CM-730's +z axis; rad."""
    sensor_window: float = 0.1
    """Voltage and tilt are averaged over this long before they are judged; s."""
    sensor_timeout: float = 0.1
    """Stop when the CM-730 has given no valid reading for this long (~12 cycles); s."""
    max_servo_read_failures: int = 2
    """A servo failing this many of its state reads in a row (one every 20 cycles) stops the stream; count."""
    power_wait: float = 0.3
    """Wait after powering the Dynamixel bus before talking to the servos; s."""
    usb_allowance: float | None = None
    """Extra wait on every reply for the USB round trip; None = the bus default (3 ms; 50 ms on a pty); s."""
    realtime_priority: int = 31
    """SCHED_RR priority of the streaming thread, as the framework's motion timer (0 = normal scheduling;
    needs root or CAP_SYS_NICE, otherwise the deployment logs that it runs without)."""
    connect_attempts: int = 3
    """Tries of each connect-time transaction (one lost byte must not make a servo look missing); count."""

    def p_gain(self, servo_id: int) -> int:
        """The P gain streamed to ``servo_id``."""
        if servo_id in ARM_IDS:
            return self.arm_p_gain
        return self.head_p_gain if servo_id in HEAD_IDS else self.leg_p_gain


@dataclass(frozen=True)
class GaitFrames:
    """What a deploy needs of a gait: joint angles over time and the simulated verdict."""

    t: np.ndarray
    """Sample times, increasing; s."""
    q: np.ndarray
    """(n, 20) servo angles, columns in ID order 1..20; rad."""
    verdict: dict | None = None
    """The simulated verdict (``Verdict.to_dict()``), at least {"walked": bool}; None if never simulated."""
    name: str = ""


GAIT_FORMAT = "darwin-op-gait"
"""The ``format`` key tuner.gait writes into a saved gait."""


def load_gait(path: Path | str) -> GaitFrames:
    """Read a saved gait (.npz) with numpy only: ``format``, ``t``, ``q`` and optional ``verdict_json``."""
    path = Path(path)
    try:
        if not is_npz(path):
            raise FileFormatError(f"{path} is not a saved gait (not an .npz archive)")
        with np.load(path, allow_pickle=False) as npz:
            if "format" not in npz or str(npz["format"]) != GAIT_FORMAT or "t" not in npz or "q" not in npz:
                raise FileFormatError(f"{path} is not a saved gait (needs format={GAIT_FORMAT!r}, t and q)")
            t = np.asarray(npz["t"], dtype=float)
            q = np.asarray(npz["q"], dtype=float)
            verdict_text = str(npz["verdict_json"]) if "verdict_json" in npz else None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise FileFormatError(f"cannot read gait file {path}: {exc}") from exc
    verdict = None
    if verdict_text is not None:
        try:
            verdict = json.loads(verdict_text)
        except json.JSONDecodeError as exc:
            raise FileFormatError(f"{path}: verdict_json is not JSON: {exc}") from exc
        if not isinstance(verdict, dict) or not isinstance(verdict.get("walked"), bool):
            raise FileFormatError(f'{path}: verdict_json must be an object with "walked": true/false')
    return GaitFrames(t, q, verdict, path.stem)


def _joint(i: int) -> str:
    return f"{JOINTS[i].name} (ID {JOINTS[i].id})"


def _check_verdict(verdict: dict | None, force: bool) -> str | None:
    """Refuse a gait that did not walk in simulation unless forced; the warning text if forced."""
    if verdict is None:
        problem = "the gait has no simulated verdict (save one with `gait-tuner simulate -o` or Accept)"
    elif verdict["walked"]:
        return None
    elif verdict.get("unbuildable"):
        problem = f"the gait cannot be built: {verdict['unbuildable']}"
    else:
        when = verdict.get("fall_time")
        which = verdict.get("fall_direction")
        detail = "".join(
            (f" {which}" if which else "", f" at t={when:.2f} s" if isinstance(when, int | float) else "")
        )
        problem = f"the simulated walk fell{detail}"
    if not force:
        raise DeployRefused(f"{problem}; refusing to deploy (--force deploys anyway)")
    return f"deploying despite: {problem} (forced)"


def check_gait(
    frames: GaitFrames,
    offsets: np.ndarray | None = None,
    *,
    force: bool = False,
    config: DeployConfig = DeployConfig(),
) -> np.ndarray:
    """Check a gait against the robot's limits; the (k, 20) goal ticks streamed every period.

    Raises DeployRefused naming the joint, time, value and what is allowed. The goals are
    ``round(2048 + q / rad_per_tick) + offset`` (DESIGN.md §2), resampled to the streaming period
    if the gait was sampled differently.
    """
    _check_verdict(frames.verdict, force)
    t, q = np.asarray(frames.t, dtype=float), np.asarray(frames.q, dtype=float)
    offsets = np.zeros(NUM_JOINTS, dtype=np.int64) if offsets is None else np.asarray(offsets, dtype=np.int64)
    if q.ndim != 2 or q.shape[1] != NUM_JOINTS or t.shape != (q.shape[0],) or len(t) < 1:
        raise DeployRefused(
            f"gait arrays have shapes t {t.shape}, q {q.shape}; expected (n,) and (n, {NUM_JOINTS})"
        )
    if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise DeployRefused("gait times are not finite and strictly increasing")
    bad = ~np.isfinite(q)
    if bad.any():
        k, i = np.argwhere(bad)[0]
        raise DeployRefused(
            f"{_joint(i)} at t={t[k]:.3f} s (frame {k}) is {q[k, i]}; every angle must be finite"
        )
    for name, outside in (("below", q < LOWER_LIMITS), ("above", q > UPPER_LIMITS)):
        if outside.any():
            k, i = np.argwhere(outside)[0]
            lo, hi = LOWER_LIMITS[i], UPPER_LIMITS[i]
            raise DeployRefused(
                f"{_joint(i)} at t={t[k]:.3f} s (frame {k}) is {q[k, i]:.4f} rad "
                f"({math.degrees(q[k, i]):.1f}°), {name} its limits {lo:.3f}..{hi:.3f} rad "
                f"({math.degrees(lo):.1f}°..{math.degrees(hi):.1f}°)"
            )
    dt = np.diff(t)
    if len(t) > 1 and not np.allclose(dt, config.period, rtol=0, atol=1e-6):
        grid = t[0] + config.period * np.arange(int(np.floor((t[-1] - t[0]) / config.period + 1e-9)) + 1)
        q = np.stack([np.interp(grid, t, q[:, i]) for i in range(NUM_JOINTS)], axis=1)
        t = grid
    max_step = config.speed_fraction * NO_LOAD_SPEED * config.period
    steps = np.abs(np.diff(q, axis=0))
    if (steps > max_step).any():
        k, i = np.argwhere(steps > max_step)[0]
        raise DeployRefused(
            f"{_joint(i)} moves {steps[k, i]:.4f} rad between t={t[k]:.3f} and {t[k + 1]:.3f} s "
            f"({steps[k, i] / config.period:.2f} rad/s); allowed {max_step / config.period:.2f} rad/s "
            f"({config.speed_fraction:.0%} of the MX-28's {NO_LOAD_SPEED} rad/s)"
        )
    goals = angle_to_ticks(q) + offsets
    outside = (goals < 0) | (goals > TICK_MAX)
    if outside.any():
        k, i = np.argwhere(outside)[0]
        raise DeployRefused(
            f"{_joint(i)} at t={t[k]:.3f} s needs goal {goals[k, i]} ticks (offset {offsets[i]:+d}); "
            f"allowed 0..{TICK_MAX}"
        )
    return goals


def ramp(
    start_ticks: np.ndarray, target_ticks: np.ndarray, config: DeployConfig = DeployConfig()
) -> np.ndarray:
    """Cosine ramp (m, 20) ticks: row 0 = ``start_ticks``, ending one period before ``target_ticks``.

    A cosine move over T peaks at π/2 · Δ/T, so T = max(ramp_min_duration, π·Δmax / (2·v)) with
    v = ramp_speed_fraction × no-load speed; whole periods, rounded up.
    """
    start = np.asarray(start_ticks, dtype=float)
    delta = np.asarray(target_ticks, dtype=float) - start
    speed = config.ramp_speed_fraction * NO_LOAD_SPEED
    duration = max(config.ramp_min_duration, math.pi * np.abs(delta).max() * RAD_PER_TICK / (2 * speed))
    m = math.ceil(duration / config.period - 1e-9)
    s = (1 - np.cos(np.pi * np.arange(m) / m)) / 2
    return np.rint(start + s[:, None] * delta).astype(np.int64)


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


def connect(port: str, config: DeployConfig = DeployConfig()) -> Robot:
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


def check_robot(robot: Robot, goals: np.ndarray) -> None:
    """Refuse if a servo is missing, is not an MX-28, or would reject a goal (its CW/CCW limits)."""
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
                f"{_joint(col)} needs goals {low}..{high} ticks, outside its own CW/CCW limits "
                f"{servo.cw_limit}..{servo.ccw_limit}"
            )


@dataclass(frozen=True)
class DeployLog:
    """Everything a deployment sent and read, for the session record (plain arrays and strings)."""

    t: np.ndarray
    """(k,) when each goal row's SYNC_WRITE was issued, since the deployment started; s."""
    goal_ticks: np.ndarray
    """(k, 20) goals sent (offsets included), ID order; ticks. Row 0 = the present pose, before torque-on."""
    accel: np.ndarray
    """(k, 3) CM-730 accelerometer after each row, NaN if that read failed; g."""
    gyro: np.ndarray
    """(k, 3) CM-730 gyro after each row, NaN if that read failed; °/s."""
    voltage: np.ndarray
    """(k,) supply voltage after each row, NaN if that read failed; V."""
    present_ticks: np.ndarray
    """(k, 20) present position of the one servo read after each row, -1 elsewhere; ticks."""
    gait_start: int
    """Row of the gait's first frame; rows before it are the ramp; count."""
    events: tuple[tuple[float, str], ...]
    """(t, text) of everything that is not a row: connect facts, torque-on, warnings, the stop; s."""
    outcome: str
    """"running", "completed", "stopped" (on request) or "fault"."""
    reason: str
    """Why it ended, for a person ("" while running)."""
    port: str
    gait_name: str

    def save(self, path: Path | str) -> None:
        """Write the log as ``.npz`` (numpy only, no pickle), atomically: every array under its
        field name, ``events`` as ``event_t`` (m,) s + ``event_text`` (m,), the strings as 0-d
        arrays, plus ``format`` = :data:`LOG_FORMAT` and ``version`` = :data:`LOG_VERSION`."""
        arrays: dict[str, Any] = {
            "format": np.array(LOG_FORMAT),
            "version": np.array(LOG_VERSION),
            **{name: np.asarray(getattr(self, name)) for name in _LOG_WIDTH},
            "gait_start": np.array(self.gait_start),
            "event_t": np.array([t for t, _ in self.events], dtype=float),
            "event_text": np.array([text for _, text in self.events], dtype=str),
            **{name: np.array(getattr(self, name), dtype=str) for name in _LOG_TEXTS},
        }
        write_atomically(path, lambda fh: np.savez_compressed(fh, **arrays))

    @classmethod
    def load(cls, path: Path | str) -> DeployLog:
        """Read a log written by :meth:`save`; FileFormatError for a corrupt or foreign file."""
        path = Path(path)
        try:
            if not is_npz(path):
                raise FileFormatError(f"{path} is not a deployment log (not an .npz archive)")
            with np.load(path, allow_pickle=False) as npz:
                if "format" not in npz or str(npz["format"]) != LOG_FORMAT:
                    raise FileFormatError(f"{path} is not a deployment log (needs format={LOG_FORMAT!r})")
                if int(npz["version"]) != LOG_VERSION:
                    raise FileFormatError(
                        f"{path} has deployment log version {int(npz['version'])}; this reads {LOG_VERSION}"
                    )
                arrays: dict[str, Any] = {name: np.array(npz[name]) for name in _LOG_WIDTH}
                event_t, event_text = np.array(npz["event_t"], dtype=float), npz["event_text"]
                texts: dict[str, Any] = {name: str(npz[name]) for name in _LOG_TEXTS}
                gait_start = int(npz["gait_start"])
        except FileFormatError:
            raise
        except (OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile) as exc:
            raise FileFormatError(f"cannot read deployment log {path}: {exc}") from exc
        k = len(arrays["t"])
        for name, width in _LOG_WIDTH.items():
            expected = (k,) if width is None else (k, width)
            if arrays[name].shape != expected:
                raise FileFormatError(f"{path}: {name} has shape {arrays[name].shape}, expected {expected}")
        if event_t.shape != event_text.shape or event_t.ndim != 1:
            raise FileFormatError(f"{path}: event_t {event_t.shape} and event_text {event_text.shape} differ")
        events = tuple((float(t), str(text)) for t, text in zip(event_t, event_text, strict=True))
        return cls(**arrays, gait_start=gait_start, events=events, **texts)


LOG_FORMAT = "darwin-op-deploy-log"
"""The ``format`` key of a saved :class:`DeployLog`."""
LOG_VERSION = 1
"""The ``version`` key of a saved :class:`DeployLog`; bumped when the layout changes."""
_LOG_WIDTH: dict[str, int | None] = {
    "t": None,
    "goal_ticks": NUM_JOINTS,
    "accel": 3,
    "gyro": 3,
    "voltage": None,
    "present_ticks": NUM_JOINTS,
}
"""Column count of each array of a DeployLog (None = one value per row)."""
_LOG_TEXTS = ("outcome", "reason", "port", "gait_name")


@dataclass
class _Recorder:
    """The mutable side of a DeployLog, filled by the streaming thread."""

    t: list[float] = field(default_factory=list)
    goals: list[np.ndarray] = field(default_factory=list)
    sensors: list[tuple[float, ...]] = field(default_factory=list)
    present: list[tuple[int, int]] = field(default_factory=list)
    events: list[tuple[float, str]] = field(default_factory=list)


_NAN_SENSORS = (math.nan,) * 7
READ_MARGIN = 5e-4
"""Time kept free before the next cycle's deadline when a sensor read is waiting; s."""


@dataclass
class _ReadWatch:
    """When the CM-730 last answered (perf_counter s) and each servo's failed state reads in a row."""

    cm730_seen: float
    servo_failures: dict[int, int]


class Deployment:
    """One deployment of a gait to a connected robot, streamed from its own thread.

    Construction runs every check (raises :class:`DeployRefused`); nothing moves before
    :meth:`start`. ``status`` (text), ``progress`` (0..1), ``done`` and ``log`` are safe to read
    from any thread; :meth:`stop` is safe to call from any thread, any number of times.
    """

    def __init__(
        self,
        robot: Robot,
        frames: GaitFrames,
        *,
        offsets: np.ndarray | None = None,
        force: bool = False,
        config: DeployConfig = DeployConfig(),
    ) -> None:
        self.robot = robot
        self.frames = frames
        self.config = config
        self.goals = check_gait(frames, offsets, force=force, config=config)
        check_robot(robot, self.goals)
        self.warning = _check_verdict(frames.verdict, force)
        self._stop = threading.Event()
        self._finished = threading.Event()
        self._lock = threading.Lock()
        self._rec = _Recorder()
        self._outcome, self._reason = "running", ""
        self._port_lost = False
        self._status = (
            f"ready: {len(self.goals)} frames ({len(self.goals) * config.period:.1f} s) on {robot.port}"
        )
        self._progress = 0.0
        self._gait_start = 0
        self._thread: threading.Thread | None = None
        self._t0 = 0.0
        self._switch_interval = sys.getswitchinterval()

    # -- the UI side -----------------------------------------------------------------------------

    def start(self) -> None:
        """Start moving the robot (once)."""
        if self._thread is not None:
            raise RuntimeError("a Deployment starts only once")
        self._t0 = time.perf_counter()
        self._switch_interval = sys.getswitchinterval()
        # Another busy Python thread (a UI, a simulation) would hold the GIL for up to the switch
        # interval (5 ms) whenever the stream needs it; 0.5 ms keeps the 8 ms cycle.
        sys.setswitchinterval(min(self._switch_interval, GIL_SWITCH_INTERVAL))
        self._thread = threading.Thread(target=self._run, name="deploy", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Ask the stream to stop; the robot holds the last goal it was sent (within one period)."""
        self._stop.set()

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the deployment has ended (True) or ``timeout`` passed (False)."""
        return self._finished.wait(timeout)

    @property
    def done(self) -> bool:
        return self._finished.is_set()

    @property
    def port_lost(self) -> bool:
        """The deployment ended because the serial port vanished (the connection is gone too)."""
        return self._port_lost

    @property
    def status(self) -> str:
        with self._lock:
            return self._status

    @property
    def progress(self) -> float:
        """Fraction of all rows (ramp + gait) sent; 1."""
        with self._lock:
            return self._progress

    @property
    def log(self) -> DeployLog:
        """A snapshot of everything sent and read so far."""
        with self._lock:
            rec = self._rec
            k = len(rec.t)
            sensors = np.array(rec.sensors, dtype=float).reshape(k, 7)
            present = np.full((k, NUM_JOINTS), -1, dtype=np.int64)
            for row, (col, ticks) in enumerate(rec.present):
                if col >= 0:
                    present[row, col] = ticks
            return DeployLog(
                t=np.array(rec.t, dtype=float),
                goal_ticks=np.array(rec.goals, dtype=np.int64).reshape(k, NUM_JOINTS),
                accel=sensors[:, 0:3],
                gyro=sensors[:, 3:6],
                voltage=sensors[:, 6],
                present_ticks=present,
                gait_start=self._gait_start,
                events=tuple(rec.events),
                outcome=self._outcome,
                reason=self._reason,
                port=self.robot.port,
                gait_name=self.frames.name,
            )

    # -- the streaming thread --------------------------------------------------------------------

    def _now(self) -> float:
        return time.perf_counter() - self._t0

    def _event(self, text: str) -> None:
        with self._lock:
            self._rec.events.append((self._now(), text))

    def _set_status(self, text: str, progress: float | None = None) -> None:
        with self._lock:
            self._status = text
            if progress is not None:
                self._progress = progress

    def _finish(self, outcome: str, reason: str) -> None:
        with self._lock:
            self._outcome, self._reason = outcome, reason
            held = "holding the last commanded pose" if self._rec.t else "nothing was moved"
            self._status = f"{outcome}: {reason}; {held}"
            self._rec.events.append((self._now(), f"{outcome}: {reason}"))
        sys.setswitchinterval(self._switch_interval)
        self._finished.set()

    def _run(self) -> None:
        self._event(f"streaming thread: {raise_thread_priority(self.config.realtime_priority)}")
        try:
            outcome, reason = self._stream()
        except PortGone as exc:
            self._port_lost = True
            outcome, reason = "fault", f"serial port lost: {exc}"
        except ServoError as exc:
            outcome, reason = "fault", f"servo error: {exc}"
        except BusError as exc:
            outcome, reason = "fault", f"bus error: {exc}"
        except Exception as exc:  # a bug must still end the deployment visibly
            outcome, reason = "fault", f"internal error: {type(exc).__name__}: {exc}"
        self._finish(outcome, reason)

    def _stream(self) -> tuple[str, str]:
        cfg, bus = self.config, self.robot.bus
        if self.warning:
            self._event(self.warning)
        self._set_status("reading the present pose")
        present = self.robot.present_ticks()
        rows = ramp(present, self.goals[0], cfg)
        self._gait_start = len(rows)
        rows = np.vstack([rows, self.goals])
        self._event(
            f"present pose read; ramp {self._gait_start * cfg.period:.2f} s to the first frame, "
            f"then {len(self.goals) * cfg.period:.2f} s of gait"
        )
        gains = [(0, 0, cfg.p_gain(i)) for i in SERVO_IDS]
        watch = _ReadWatch(time.perf_counter(), dict.fromkeys(SERVO_IDS, 0))
        window = max(1, round(cfg.sensor_window / cfg.period))
        if self._stop.is_set():
            return "stopped", "stop requested before moving"
        self._send(rows[0], gains)  # goal = present pose before torque-on: no jump
        self._read_sensors(0, watch, cfg.period)
        bus.sync_write(MX28.MOVING_SPEED, 2, [(i, word_bytes(0)) for i in SERVO_IDS])
        for i in SERVO_IDS:
            bus.write(i, MX28.TORQUE_ENABLE, b"\x01")
        self._event(
            f"gains set (P legs/arms/head {cfg.leg_p_gain}/{cfg.arm_p_gain}/{cfg.head_p_gain}); torque on"
        )
        start = time.perf_counter()
        for k in range(1, len(rows)):
            if self._stop.is_set():
                return "stopped", f"stop requested at row {k} of {len(rows)}"
            deadline = start + (k - 1) * cfg.period
            late = sleep_until(deadline)
            if late > cfg.period:
                start += late  # re-anchor rather than rush frames out back to back
                self._event(f"late by {late * 1e3:.1f} ms at row {k}; schedule shifted")
            self._send(rows[k], gains)
            # The read may use what is left of this cycle, never the next one's deadline.
            budget = max(start + k * cfg.period - time.perf_counter() - READ_MARGIN, READ_MARGIN)
            fault = self._read_sensors(k, watch, budget)
            if fault is None:
                fault = self._judge(window)
            if fault:
                return "fault", f"{fault} (at row {k}, t={self._now():.2f} s)"
            phase = "ramp" if k < self._gait_start else "walking"
            self._set_status(f"{phase}: {self._now():.1f} s, row {k + 1} of {len(rows)}", (k + 1) / len(rows))
        return "completed", f"streamed all {len(rows)} rows ({len(rows) * cfg.period:.2f} s)"

    def _send(self, goal: np.ndarray, gains: Sequence[tuple[int, int, int]]) -> None:
        entries = [
            (i, stream_entry(d, ig, p, int(g)))
            for i, (d, ig, p), g in zip(SERVO_IDS, gains, goal, strict=True)
        ]
        sent = self._now()
        self.robot.bus.sync_write(MX28.STREAM_START, MX28.STREAM_LENGTH, entries)
        with self._lock:  # the row's readings stay NaN / -1 unless _read_sensors fills them in
            self._rec.t.append(sent)
            self._rec.goals.append(goal)
            self._rec.sensors.append(_NAN_SENSORS)
            self._rec.present.append((-1, -1))

    def _read_sensors(self, row: int, watch: _ReadWatch, budget: float) -> str | None:
        """BULK_READ the CM-730 and servo ``row % 20`` within ``budget`` s; a fault text when one
        has been silent too long (the CM-730 for ``sensor_timeout``, a servo for
        ``max_servo_read_failures`` of its reads)."""
        col = row % NUM_JOINTS
        servo = SERVO_IDS[col]
        entries = [
            (CM730_ID, CM730.SENSOR_START, CM730.SENSOR_LENGTH),
            (servo, MX28.STATE_START, MX28.STATE_LENGTH),
        ]
        cm = state = None
        try:
            cm, state = self.robot.bus.bulk_read(entries, budget=budget)
        except BusTimeout as exc:
            cm = exc.received[0] if exc.received else None
            error: BusTimeout | ChecksumError = exc
        except ChecksumError as exc:
            error = exc
        now = time.perf_counter()
        if cm is not None:
            watch.cm730_seen = now
            reading = SensorReading.from_bytes(cm)
            with self._lock:
                self._rec.sensors[-1] = (*reading.accel, *reading.gyro, reading.voltage)
        if state is not None:
            watch.servo_failures[servo] = 0
            with self._lock:
                self._rec.present[-1] = (col, ServoState.from_bytes(state).position)
            return None
        if cm is not None or error.device_id == servo:
            watch.servo_failures[servo] += 1
            if watch.servo_failures[servo] >= self.config.max_servo_read_failures:
                return f"ID {servo} failed {watch.servo_failures[servo]} reads in a row: {error}"
        silent = now - watch.cm730_seen
        if silent > self.config.sensor_timeout:
            limit = self.config.sensor_timeout
            return f"no valid CM-730 reading for {silent:.2f} s (limit {limit:.2f} s): {error}"
        self._event(f"read failed, tolerated: {error}")
        return None

    def _judge(self, window: int) -> str | None:
        """Low voltage or a fall, from the mean of the last ``window`` good readings."""
        with self._lock:
            recent = np.array(self._rec.sensors[-window:], dtype=float)
        recent = recent[np.isfinite(recent[:, 6])]
        if len(recent) < window:
            return None
        volts = recent[:, 6].mean()
        if volts < self.config.min_voltage:
            return f"low voltage: {volts:.1f} V, minimum {self.config.min_voltage:.1f} V"
        ax, ay, az = recent[:, 0:3].mean(axis=0)
        tilt = math.atan2(math.hypot(ax, ay), az)
        if tilt > self.config.fall_tilt:
            way = (
                ("forward" if ax < 0 else "backward")
                if abs(ax) >= abs(ay)
                else ("left" if ay < 0 else "right")
            )
            return (
                f"fall: tilted {math.degrees(tilt):.0f}° {way} (accel {ax:+.2f}, {ay:+.2f}, {az:+.2f} g), "
                f"limit {math.degrees(self.config.fall_tilt):.0f}°"
            )
        return None


def sync_write_packet(goal: np.ndarray, config: DeployConfig = DeployConfig()) -> bytes:
    """The bytes of one streamed row (for benchmarks and tests): SYNC_WRITE at 26, 6 bytes per servo."""
    entries = [
        (i, stream_entry(0, 0, config.p_gain(i), int(g))) for i, g in zip(SERVO_IDS, goal, strict=True)
    ]
    return encode_sync_write(MX28.STREAM_START, MX28.STREAM_LENGTH, entries)


CLI_CONFIG = DeployConfig()
"""The configuration ``gait-tuner deploy`` runs with."""


LOG_FOLDER = "deploy-logs"
"""Subfolder of the gait's folder where ``gait-tuner deploy`` keeps its logs: a log saved beside the
gait as another ``*.npz`` would show up in the browser's gait list (it globs the gaits folder)."""


def default_log_path(gait_path: Path | str) -> Path:
    """``<gait folder>/deploy-logs/<gait stem>-<YYYYmmdd-HHMMSS>.npz`` for a deployment starting now
    (``_2``, ``_3`` … if taken)."""
    gait_path = Path(gait_path)
    stem = f"{gait_path.stem}-{time.strftime('%Y%m%d-%H%M%S')}"
    folder = gait_path.parent / LOG_FOLDER
    path, n = folder / f"{stem}.npz", 2
    while path.exists():
        path, n = folder / f"{stem}_{n}.npz", n + 1
    return path


def _prepare_log_folder(log: Path) -> None:
    """Create the log's folder; refuse before connecting if the log could not be written there."""
    problem = None
    try:
        log.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        problem = str(exc)
    else:
        if not os.access(log.parent, os.W_OK):
            problem = f"{log.parent} is not writable"
    if problem is not None:
        raise DeployRefused(f"cannot keep the deployment log {log}: {problem} (--log elsewhere or --no-log)")


def deploy_cli(
    gait_path: Path, port: str, offsets: Path | None, yes: bool, force: bool, log: Path | None = None
) -> int:
    """``gait-tuner deploy``: check, connect, ask, stream; 0 if the whole gait ran, 1 otherwise.

    Once the robot has moved, the :class:`DeployLog` is saved to ``log`` (None = kept nowhere)
    however the stream ended: completed, a fault, or Ctrl-C (which stops the stream first).
    """
    frames = load_gait(gait_path)
    calibration = load_offsets(offsets) if offsets is not None else None
    goals = check_gait(frames, calibration, force=force, config=CLI_CONFIG)
    print(f"{gait_path}: {len(goals)} frames, {len(goals) * CLI_CONFIG.period:.2f} s, checks passed")
    if log is not None:
        _prepare_log_folder(log)
    robot = connect(port, CLI_CONFIG)
    try:
        print(robot.describe())
        deployment = Deployment(robot, frames, offsets=calibration, force=force, config=CLI_CONFIG)
        if deployment.warning:
            print(f"WARNING: {deployment.warning}")
        if not yes:
            if not sys.stdin or not sys.stdin.isatty():
                raise DeployRefused(
                    "cannot ask before moving: stdin is not a terminal (pass --yes to skip asking)"
                )
            if input("Move the robot? [y/N] ").strip().lower() not in ("y", "yes"):
                print("not moved")
                return 1
        deployment.start()
        try:
            while not deployment.wait(0.5):
                print(f"\r{deployment.status:<70}", end="", flush=True)
        except KeyboardInterrupt:
            print()
        finally:  # also on Ctrl-C or an unexpected error here: stop, then keep what was sent
            deployment.stop()
            deployment.wait()
            print(f"\r{deployment.status}")
            if log is not None:
                deployment.log.save(log)
                print(f"deployment log: {log}")
        return 0 if deployment.log.outcome == "completed" else 1
    finally:
        robot.close()
