"""Stream a checked gait to a connected robot from a real-time thread: ramp in, walk, stop safely.

The sequence (DESIGN.md §8), once :mod:`~tuner.robot.checks` and :mod:`~tuner.robot.connect` passed:

1. **Read the present pose twice** (torque off) and check it (:func:`~tuner.robot.checks.check_present`):
   a reading outside the servo's range, two reads that disagree, or a pose outside the goal
   limits (joint limits + offset, CW/CCW) **refuses** — nothing is sent.
2. **Build and check every row**: a cosine ramp from the present pose to the gait's first frame
   lasting at least ``ramp_min_duration`` and long enough that no joint exceeds
   ``ramp_speed_fraction`` of the no-load speed, then the gait; the final goal ticks of every row
   are checked against the limits and the per-period step (:func:`~tuner.robot.checks.check_rows`)
   before the first byte goes out.
3. **Move**: send the present pose as the first goal (with the gains) so torque-on cannot jump;
   moving speed 0 (no servo-side limit, as the framework); torque on. The gains are the robot
   profile's (:meth:`~tuner.robot.checks.DeployConfig.gains`; the shipped one follows the
   framework's Walking module: P 32 on the legs, P 8 on the arms, P 32 on the head, I = D = 0).
4. **Stream**: one SYNC_WRITE per 8 ms at address 26 (D, I, P, 0, goal — what MotionManager
   sends), on absolute deadlines ``start + k × 8 ms`` (sleep, then spin the last 0.2 ms) from a
   thread under SCHED_RR with the process's memory locked when permitted (as the framework's
   motion timer; one event line says which), and a BULK_READ of the CM-730's gyro / accelerometer
   / voltage plus one servo's state (the 20 in turn, so each servo's error bits are seen every
   160 ms) after each write, and the servos ``watch`` names for that row (identification reads
   the joints it excites every row).
5. **Stop** at the end, on :meth:`Deployment.stop`, or on a fault: the port vanishing, a device
   reporting error bits, no valid CM-730 reading for ``sensor_timeout`` or a servo failing
   ``max_servo_read_failures`` of its reads in a row (timeouts, bad checksums: isolated losses
   are tolerated; a sensor read never waits past the next cycle's deadline), the supply below
   ``min_voltage`` or the accelerometer tilted past ``fall_tilt`` (each averaged over
   ``sensor_window``). After a stop **nothing more is sent**: torque stays on and every servo
   holds the last goal it was given, which was at most one checked step away from the one
   before — never a jump, never a limp robot.
6. **Closed loop** (a :class:`~tuner.control.Controller` with balance feedback): each gait row is
   the controller's goal for that tick from the CM-730 reading of the previous cycle (the gyro and
   accelerometer of the BULK_READ above), computed before the deadline and sent on it. Its
   open-loop rows (the plan with any feed-forward) are checked with the ramp before the first byte;
   each corrected goal is checked again as it is made: a NaN stops the stream (hold), a goal outside
   the limits or more than ``max_step_ticks`` from the row before is clipped to them (an event
   counts the clipped rows), so no row leaves the checked envelope.
7. **Keep the record**: every row sent and every reading is in :attr:`Deployment.log`
   (:class:`~tuner.robot.log.DeployLog`) and, when a :class:`~tuner.robot.log.Journal` is given,
   appended to it as it streams.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from tuner.control import Controller, ImuReading
from tuner.darwin import NUM_JOINTS, TICK_MAX, angle_to_ticks
from tuner.robot.bus import (
    BusTimeout,
    PortGone,
    lock_memory,
    raise_thread_priority,
    sleep_until,
    unlock_memory,
)
from tuner.robot.checks import (
    DEFAULT_CONFIG,
    CheckedGait,
    DeployConfig,
    DeployRefused,
    GaitFrames,
    check_gait,
    check_present,
    check_rows,
    goal_limits,
    joint_name,
    ramp,
)
from tuner.robot.connect import Robot, check_robot
from tuner.robot.devices import (
    CM730,
    CM730_ID,
    MX28,
    SERVO_IDS,
    SensorReading,
    ServoState,
    stream_entry,
    word_bytes,
)
from tuner.robot.log import JOURNAL_CHUNK, DeployLog, Journal, journal_row
from tuner.robot.protocol import BusError, ChecksumError, ServoError, encode_sync_write

GIL_SWITCH_INTERVAL = 5e-4
"""Python thread switch interval while a deployment streams (the default is 5 ms); s."""


@dataclass
class _Recorder:
    """The mutable side of a DeployLog, filled by the streaming thread."""

    t: list[float] = field(default_factory=list)
    goals: list[np.ndarray] = field(default_factory=list)
    sensors: list[tuple[float, ...]] = field(default_factory=list)
    present: list[tuple[tuple[int, int, float], ...]] = field(default_factory=list)
    """Per row, (column, position ticks, load fraction) of each servo read after it."""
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
        gait: GaitFrames | CheckedGait,
        *,
        offsets: np.ndarray | None = None,
        force: bool = False,
        config: DeployConfig = DEFAULT_CONFIG,
        journal: Journal | None = None,
        watch: np.ndarray | None = None,
        controller: Controller | None = None,
    ) -> None:
        """``gait``: frames, checked here (:func:`check_gait` with ``offsets`` and ``force``), or a
        :class:`CheckedGait` the caller already checked with the same ``config`` (the CLI checks
        before connecting; the checks run once per deploy). :func:`check_robot` runs here.
        ``journal`` receives every row as it streams (:class:`Journal`; closed, not removed, at the end).
        ``watch``: (len(goals), m) columns (0..19, -1 none) read after each gait row besides the one
        read in turn (m <= 2 keeps a BULK_READ well inside the 8 ms cycle).
        ``controller`` (built from the same gait) streams its goals instead of the frames': with
        feedback, each from the previous cycle's IMU reading (module docstring, step 6)."""
        if isinstance(gait, CheckedGait):
            if offsets is not None or force:
                raise ValueError("a CheckedGait carries its offsets and verdict check already")
            checked = gait
        else:
            checked = check_gait(gait, offsets, force=force, config=config)
        self.robot = robot
        self.frames = checked.frames
        self.config = config
        self.goals = checked.goals
        self.controller = controller
        if controller is not None:
            self.goals = _controller_rows(controller, checked, config)
        self.offsets = checked.offsets
        self.warning = checked.warning
        check_robot(robot, self.goals, config)
        self.watch = None if watch is None else np.asarray(watch, dtype=np.int64).reshape(len(self.goals), -1)
        self.limits = goal_limits(checked.offsets, robot.servo_limits())
        """Per servo, the lowest and highest goal any row may carry (:func:`goal_limits`); ticks."""
        self.journal = journal
        self._journaled = (0, 0)  # rows, events already in the journal
        self._stop = threading.Event()
        self._finished = threading.Event()
        self._lock = threading.Lock()
        self._rec = _Recorder()
        self._outcome, self._reason = "running", ""
        self._port_lost = False
        self._moved = False
        self._status = (
            f"ready: {len(self.goals)} frames ({len(self.goals) * config.period:.1f} s) on {robot.port}"
        )
        self._progress = 0.0
        self._gait_start = 0
        self._thread: threading.Thread | None = None
        self._t0 = 0.0
        self._switch_interval = sys.getswitchinterval()
        self._imu = ImuReading.upright()
        self._clipped = 0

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
    def moved(self) -> bool:
        """Torque was turned on: the robot may have moved (the exit code and the UI say so)."""
        return self._moved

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
            load = np.full((k, NUM_JOINTS), np.nan)
            for row, reads in enumerate(rec.present):
                for col, ticks, fraction in reads:
                    present[row, col], load[row, col] = ticks, fraction
            return DeployLog(
                t=np.array(rec.t, dtype=float),
                goal_ticks=np.array(rec.goals, dtype=np.int64).reshape(k, NUM_JOINTS),
                accel=sensors[:, 0:3],
                gyro=sensors[:, 3:6],
                voltage=sensors[:, 6],
                present_ticks=present,
                present_load=load,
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
            held = "holding the last commanded pose" if self._moved else "nothing was moved"
            self._status = f"{outcome}: {reason}; {held}"
            self._rec.events.append((self._now(), f"{outcome}: {reason}"))
        self._write_journal(final=True)
        if self.config.lock_memory:
            unlock_memory()
        sys.setswitchinterval(self._switch_interval)
        self._finished.set()

    def _write_journal(self, final: bool = False) -> None:
        """Append the rows and events not yet in the journal (a row once its reads are in)."""
        if self.journal is None:
            return
        with self._lock:
            rec = self._rec
            rows_done, events_done = self._journaled
            rows_end = len(rec.t) if final else max(len(rec.t) - 1, rows_done)
            lines: list = [{"event": list(e)} for e in rec.events[events_done:]]
            lines += [
                journal_row(rec.t[k], rec.goals[k], rec.sensors[k], rec.present[k])
                for k in range(rows_done, rows_end)
            ]
            if final:
                lines += [
                    {"gait_start": self._gait_start},
                    {"outcome": self._outcome, "reason": self._reason},
                ]
            self._journaled = (rows_end, len(rec.events))
        failed_before = self.journal.failure is not None
        self.journal.write(lines)
        if final:
            self.journal.close()
        elif not failed_before and self.journal.failure is not None:
            self._event(f"journal {self.journal.path} stopped: {self.journal.failure}; the stream goes on")

    def _run(self) -> None:
        priority = raise_thread_priority(self.config.realtime_priority)
        memory = lock_memory() if self.config.lock_memory else "memory not locked (lock_memory off)"
        self._event(f"streaming thread: {priority}; {memory}")
        try:
            outcome, reason = self._stream()
        except DeployRefused as exc:
            outcome, reason = "refused", str(exc)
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
        first = self.robot.present_ticks()
        present = check_present(first, self.robot.present_ticks(), self.limits, cfg)
        rows = ramp(present, self.goals[0], cfg)
        self._gait_start = len(rows)
        rows = np.vstack([rows, self.goals])
        check_rows(rows, self.limits, cfg)  # the final ticks of every packet, before the first goes out
        self._event(
            f"present pose read; ramp {self._gait_start * cfg.period:.2f} s to the first frame, "
            f"then {len(self.goals) * cfg.period:.2f} s of gait"
        )
        gains = [cfg.gains(i) for i in SERVO_IDS]
        watch = _ReadWatch(time.perf_counter(), dict.fromkeys(SERVO_IDS, 0))
        window = max(1, round(cfg.sensor_window / cfg.period))
        if self._stop.is_set():
            return "stopped", "stop requested before moving"
        self._send(rows[0], gains)  # goal = present pose before torque-on: no jump
        self._read_sensors(0, watch, cfg.period)
        bus.sync_write(MX28.MOVING_SPEED, 2, [(i, word_bytes(0)) for i in SERVO_IDS])
        self._moved = True  # from the first torque-on write: a servo may hold against a load now
        for i in SERVO_IDS:
            bus.write(i, MX28.TORQUE_ENABLE, b"\x01")
        self._event(f"gains set ({cfg.describe_gains()}; profile {cfg.profile.name!r}); torque on")
        start = time.perf_counter()
        controller = self.controller if self.controller is not None and self.controller.feedback else None
        if controller is not None:
            self._event("closed loop: each gait row from the previous cycle's gyro and accelerometer")
            controller.reset()
        for k in range(1, len(rows)):
            if self._stop.is_set():
                return "stopped", f"stop requested at row {k} of {len(rows)}"
            if controller is not None and k >= self._gait_start:
                row = self._corrected_row(controller, k - self._gait_start, self._rec.goals[-1])
                if row is None:
                    return "fault", f"the controller's goal for row {k} is not finite; holding the last goal"
                rows[k] = row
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
            if k % JOURNAL_CHUNK == 0:
                self._write_journal()
            phase = "ramp" if k < self._gait_start else "walking"
            self._set_status(f"{phase}: {self._now():.1f} s, row {k + 1} of {len(rows)}", (k + 1) / len(rows))
        if self._clipped:
            self._event(
                f"closed loop: {self._clipped} rows had a corrected goal clipped to the limits or the step"
            )
        return "completed", f"streamed all {len(rows)} rows ({len(rows) * cfg.period:.2f} s)"

    def _corrected_row(self, controller: Controller, tick: int, previous: np.ndarray) -> np.ndarray | None:
        """The controller's goal ticks for gait tick ``tick`` from the latest reading, clipped into
        the goal limits and within ``max_step_ticks`` of ``previous``; None if it is not finite."""
        q = controller.step(tick, self._imu)
        if not np.all(np.isfinite(q)):
            return None
        wanted = angle_to_ticks(q) + self.offsets
        lo, hi = self.limits
        step = self.config.max_step_ticks
        row = np.clip(np.clip(wanted, previous - step, previous + step), lo, hi)
        if np.any(row != wanted):
            self._clipped += 1
        return row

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
            self._rec.present.append(())

    def _read_sensors(self, row: int, watch: _ReadWatch, budget: float) -> str | None:
        """BULK_READ the CM-730 and servo ``row % 20`` within ``budget`` s; a fault text when one
        has been silent too long (the CM-730 for ``sensor_timeout``, a servo for
        ``max_servo_read_failures`` of its reads)."""
        col = row % NUM_JOINTS
        servo = SERVO_IDS[col]
        gait_row = row - self._gait_start
        extra = () if self.watch is None or gait_row < 0 else self.watch[gait_row]
        cols = [col, *(int(c) for c in extra if c >= 0 and c != col)]
        entries = [(CM730_ID, CM730.SENSOR_START, CM730.SENSOR_LENGTH)]
        entries += [(SERVO_IDS[c], MX28.STATE_START, MX28.STATE_LENGTH) for c in cols]
        received: Sequence[bytes] = ()
        try:
            received = self.robot.bus.bulk_read(entries, budget=budget)
        except BusTimeout as exc:
            received = exc.received
            error: BusTimeout | ChecksumError = exc
        except ChecksumError as exc:
            error = exc
        now = time.perf_counter()
        cm = received[0] if received else None
        state = received[1] if len(received) > 1 else None
        if cm is not None:
            watch.cm730_seen = now
            reading = SensorReading.from_bytes(cm)
            self._imu = ImuReading(np.radians(reading.gyro), np.asarray(reading.accel))
            with self._lock:
                self._rec.sensors[-1] = (*reading.accel, *reading.gyro, reading.voltage)
        else:
            self._imu = ImuReading.lost()
        if received[1:]:
            states = [ServoState.from_bytes(data) for data in received[1:]]
            with self._lock:
                self._rec.present[-1] = tuple(
                    (c, s.position, s.load / 1000) for c, s in zip(cols, states, strict=False)
                )
        if state is not None and len(received) == len(entries):
            watch.servo_failures[servo] = 0
            return None
        if state is not None:  # the servo in turn answered; a watched one after it did not
            self._event(f"read failed, tolerated: {error}")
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
            return f"low voltage: supply {volts:.2f} V is below the {self.config.min_voltage:.1f} V minimum"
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


def _controller_rows(controller: Controller, checked: CheckedGait, config: DeployConfig) -> np.ndarray:
    """The controller's open-loop goals as goal ticks (offsets included), or DeployRefused."""
    if controller.n != len(checked.goals):
        raise DeployRefused(
            f"the controller has {controller.n} ticks but the gait streams {len(checked.goals)} rows: "
            f"a controller needs the gait sampled every {config.period * 1e3:.0f} ms"
        )
    if not np.all(np.isfinite(controller.goals)):
        raise DeployRefused("the controller's goals are not all finite; nothing was moved")
    goals = angle_to_ticks(controller.goals) + checked.offsets
    outside = (goals < 0) | (goals > TICK_MAX)
    if outside.any():
        k, i = np.argwhere(outside)[0]
        raise DeployRefused(f"{joint_name(i)} row {k} needs goal {goals[k, i]} ticks; allowed 0..{TICK_MAX}")
    return goals


def sync_write_packet(goal: np.ndarray, config: DeployConfig = DEFAULT_CONFIG) -> bytes:
    """The bytes of one streamed row (for benchmarks and tests): SYNC_WRITE at 26, 6 bytes per servo."""
    entries = [(i, stream_entry(*config.gains(i), int(g))) for i, g in zip(SERVO_IDS, goal, strict=True)]
    return encode_sync_write(MX28.STREAM_START, MX28.STREAM_LENGTH, entries)
