"""What a deployment must pass before and while anything moves: the gait, the robot, every goal row.

Why here, apart from the streaming: every number that reaches a servo goes through one of these
checks, and each refusal names the joint, the time or row, the value and what is allowed
(DESIGN.md §8). The checks are layered so that nothing unchecked reaches a servo:

1. :func:`check_gait` — the file's gait: its verdict (``force`` waives only that), finite angles
   inside the joint limits, no joint faster than ``speed_fraction`` of the no-load speed, resampled
   onto the streaming period at the gait's planned speed, goal ticks inside 0..4095 after the offsets.
2. :func:`goal_limits` — per servo, the tick range every streamed goal must stay in: the joint's
   limits (tuner.darwin) + its offset, the servo's range 0..4095 and its own CW/CCW limits.
3. :func:`check_present` — the pose read before torque-on (read twice): inside the servo's range,
   the two reads agreeing, and inside :func:`goal_limits`. A pose outside the limits is **refused**,
   not moved into them: with torque off the only way there is a hand, a fall or a lying sensor,
   and a ramp computed from a reading we cannot trust is the one motion we cannot check
   (docs/robot.md, "What is refused").
4. :func:`check_rows` — the final rows, ramp included: inside :func:`goal_limits`, and no step
   between two rows larger than :meth:`DeployConfig.max_step_ticks`.

numpy and tuner.darwin only; the gait file is read by :mod:`tuner.gaitfile`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tuner import gaitfile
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
from tuner.errors import TunerError
from tuner.profile import Gains, RobotProfile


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
    profile: RobotProfile = field(default_factory=RobotProfile.default)
    """The robot: deploy writes its gains (:meth:`gains`), the only copy of them (``--robot``)."""
    min_voltage: float = 10.0
    """Stop below this supply while streaming (3S LiPo near empty, under the load of walking); V."""
    min_start_voltage: float = 10.5
    """Refuse to start below this supply (3.5 V a cell at rest): walking sags it by ~0.5 V, and a
    start just above ``min_voltage`` would stop within the first steps; V."""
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
    lock_memory: bool = True
    """Lock the process's memory while streaming (``mlockall``; needs root or CAP_IPC_LOCK). Right for
    ``gait-tuner deploy`` (numpy + pyserial: ~140 MB, 0.3 s); the browser tuner turns it off — its
    process maps MuJoCo, viser and rerun, and locking them took 7.6 s and left 1.5 GB resident."""
    connect_attempts: int = 3
    """Tries of each connect-time transaction (one lost byte must not make a servo look missing); count."""
    present_tolerance: int = 16
    """Two reads of the present pose (torque off) may differ by this much before the sensor is
    distrusted (a limb settling under gravity moves a few ticks); ticks."""

    def gains(self, servo_id: int) -> Gains:
        """The (D, I, P) registers streamed to ``servo_id`` at address 26: the profile's, exactly."""
        return self.profile.gains(servo_id)

    def describe_gains(self) -> str:
        """The gains for a person, runs of IDs with equal gains: ``"P 8 on IDs 1-6, P 32 on IDs 7-20,
        I = D = 0"`` (the shipped profile: the framework's Walking gains, soft arms)."""
        runs: list[tuple[int, int, Gains]] = []
        for i in range(1, NUM_JOINTS + 1):
            g = self.gains(i)
            if runs and runs[-1][2] == g and runs[-1][1] == i - 1:
                runs[-1] = (runs[-1][0], i, g)
            else:
                runs.append((i, i, g))
        zero_id = all(g.i == 0 and g.d == 0 for *_, g in runs)
        parts = [
            f"P {g.p}"
            + ("" if zero_id else f" I {g.i} D {g.d}")
            + f" on ID{'s' if a != b else ''} "
            + (f"{a}-{b}" if a != b else f"{a}")
            for a, b, g in runs
        ]
        return ", ".join(parts) + (", I = D = 0" if zero_id else "")

    @property
    def max_step_ticks(self) -> int:
        """Largest goal change between two streamed rows: ``speed_fraction`` of the no-load speed
        for one period, plus one tick of rounding; ticks."""
        return math.floor(self.speed_fraction * NO_LOAD_SPEED * self.period / RAD_PER_TICK) + 1


DEFAULT_CONFIG = DeployConfig()
"""The margins ``gait-tuner deploy`` and the browser's deploy panel run with."""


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

    @classmethod
    def read(cls, path: Path | str) -> GaitFrames:
        """The frames of a saved gait, read and checked by :func:`tuner.gaitfile.read`."""
        return cls.of(gaitfile.read(path), Path(path).stem)

    @classmethod
    def of(cls, saved: gaitfile.GaitFile, name: str) -> GaitFrames:
        """The frames of a gait file already read (deploy reads the file once)."""
        return cls(saved.t, saved.q, saved.verdict, name)


def joint_name(col: int) -> str:
    """``"r_knee (ID 13)"`` for column ``col``."""
    return f"{JOINTS[col].name} (ID {JOINTS[col].id})"


def check_verdict(verdict: dict | None, force: bool) -> str | None:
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


@dataclass(frozen=True)
class CheckedGait:
    """A gait that passed :func:`check_gait` (checked once per deploy): the goal rows to stream."""

    frames: GaitFrames
    offsets: np.ndarray
    """(20,) the calibration offsets the goals include; ticks."""
    goals: np.ndarray
    """(k, 20) goal ticks, one row per streaming period, offsets included."""
    warning: str | None
    """Why a gait that did not walk in simulation is deployed anyway (``force``); None if it walked."""


def resample(t: np.ndarray, q: np.ndarray, period: float) -> np.ndarray:
    """The gait's angles at ``t[0] + k·period`` for as many rows as its planned duration holds.

    A gait sampled every Ts plays sample i over [t_i, t_i + Ts), so its planned duration is
    n·Ts (``Gait.duration``), not t[-1] − t[0]: the rows are round(n·Ts / period), each the
    linear interpolation at its time (the last sample held), so any allowed sample time plays at
    its planned speed.
    """
    if len(t) > 1 and np.allclose(np.diff(t), period, rtol=0, atol=1e-6):
        return q
    ts = float(np.median(np.diff(t))) if len(t) > 1 else period
    rows = max(1, round(len(t) * ts / period))
    grid = t[0] + period * np.arange(rows)
    return np.stack([np.interp(grid, t, q[:, i]) for i in range(NUM_JOINTS)], axis=1)


def check_gait(
    frames: GaitFrames,
    offsets: np.ndarray | None = None,
    *,
    force: bool = False,
    config: DeployConfig = DEFAULT_CONFIG,
) -> CheckedGait:
    """Check a gait against the robot's limits; the goal rows streamed every period.

    Raises DeployRefused naming the joint, time, value and what is allowed. The goals are
    ``round(2048 + q / rad_per_tick) + offset`` (DESIGN.md §2), resampled to the streaming period
    (:func:`resample`) if the gait was sampled differently.
    """
    warning = check_verdict(frames.verdict, force)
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
            f"{joint_name(i)} at t={t[k]:.3f} s (frame {k}) is {q[k, i]}; every angle must be finite"
        )
    for name, outside in (("below", q < LOWER_LIMITS), ("above", q > UPPER_LIMITS)):
        if outside.any():
            k, i = np.argwhere(outside)[0]
            lo, hi = LOWER_LIMITS[i], UPPER_LIMITS[i]
            raise DeployRefused(
                f"{joint_name(i)} at t={t[k]:.3f} s (frame {k}) is {q[k, i]:.4f} rad "
                f"({math.degrees(q[k, i]):.1f}°), {name} its limits {lo:.3f}..{hi:.3f} rad "
                f"({math.degrees(lo):.1f}°..{math.degrees(hi):.1f}°)"
            )
    q = resample(t, q, config.period)
    max_step = config.speed_fraction * NO_LOAD_SPEED * config.period
    steps = np.abs(np.diff(q, axis=0))
    if (steps > max_step).any():
        k, i = np.argwhere(steps > max_step)[0]
        when = t[0] + k * config.period
        raise DeployRefused(
            f"{joint_name(i)} moves {steps[k, i]:.4f} rad between t={when:.3f} and "
            f"{when + config.period:.3f} s ({steps[k, i] / config.period:.2f} rad/s); allowed "
            f"{max_step / config.period:.2f} rad/s ({config.speed_fraction:.0%} of the MX-28's "
            f"{NO_LOAD_SPEED} rad/s)"
        )
    goals = angle_to_ticks(q) + offsets
    outside = (goals < 0) | (goals > TICK_MAX)
    if outside.any():
        k, i = np.argwhere(outside)[0]
        raise DeployRefused(
            f"{joint_name(i)} at t={t[0] + k * config.period:.3f} s needs goal {goals[k, i]} ticks "
            f"(offset {offsets[i]:+d}); allowed 0..{TICK_MAX}"
        )
    return CheckedGait(frames, offsets, goals, warning)


def goal_limits(
    offsets: np.ndarray | None, servo_limits: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Per servo (20,), the lowest and highest goal tick a deployment may send.

    The joint's limits in ticks (rounded inwards) plus its offset, within the servo's range
    0..4095 and, when given, its own CW/CCW limits ``servo_limits`` (20, 2).
    """
    offsets = np.zeros(NUM_JOINTS, dtype=np.int64) if offsets is None else np.asarray(offsets, dtype=np.int64)
    lo = np.ceil(2048 + LOWER_LIMITS / RAD_PER_TICK - 0.5).astype(np.int64) + offsets
    hi = np.floor(2048 + UPPER_LIMITS / RAD_PER_TICK + 0.5).astype(np.int64) + offsets
    lo, hi = np.maximum(lo, 0), np.minimum(hi, TICK_MAX)
    if servo_limits is not None:
        lo, hi = np.maximum(lo, servo_limits[:, 0]), np.minimum(hi, servo_limits[:, 1])
    return lo, hi


def check_present(
    first: np.ndarray, second: np.ndarray, limits: tuple[np.ndarray, np.ndarray], config: DeployConfig
) -> np.ndarray:
    """The present pose (20,) ticks from two reads, or DeployRefused (nothing has been sent yet)."""
    lo, hi = limits
    for col in range(NUM_JOINTS):
        a, b = int(first[col]), int(second[col])
        if not (0 <= a <= TICK_MAX and 0 <= b <= TICK_MAX):
            raise DeployRefused(
                f"{joint_name(col)} reports position {a if not 0 <= a <= TICK_MAX else b} ticks, outside "
                f"the servo's range 0..{TICK_MAX}: its sensor cannot be trusted; nothing was moved"
            )
        if abs(a - b) > config.present_tolerance:
            raise DeployRefused(
                f"{joint_name(col)} read {a} then {b} ticks with torque off (more than "
                f"{config.present_tolerance} apart): its sensor cannot be trusted; nothing was moved"
            )
        if not lo[col] <= b <= hi[col]:
            raise DeployRefused(
                f"{joint_name(col)} is at {b} ticks ({math.degrees((b - 2048) * RAD_PER_TICK):.1f}° "
                f"before offsets), outside its allowed goals {lo[col]}..{hi[col]} ticks (joint limits + "
                f"offset): refusing rather than moving it from a pose the gait was never checked "
                f"from; put the robot in its start pose by hand (torque is off) or check the sensor"
            )
    return np.asarray(second, dtype=np.int64)


def check_rows(rows: np.ndarray, limits: tuple[np.ndarray, np.ndarray], config: DeployConfig) -> None:
    """Every final goal row (ramp + gait): inside ``limits`` and no step over ``max_step_ticks``."""
    lo, hi = limits
    for name, outside in (("below", rows < lo), ("above", rows > hi)):
        if outside.any():
            k, col = np.argwhere(outside)[0]
            raise DeployRefused(
                f"row {k}: {joint_name(col)} goal {rows[k, col]} ticks is {name} its allowed "
                f"{lo[col]}..{hi[col]} ticks; nothing was moved"
            )
    steps = np.abs(np.diff(rows, axis=0))
    if steps.size and steps.max() > config.max_step_ticks:
        k, col = (int(v) for v in np.unravel_index(int(np.argmax(steps)), steps.shape))
        raise DeployRefused(
            f"rows {k}..{k + 1}: {joint_name(col)} would step {steps[k, col]} ticks in one period; "
            f"allowed {config.max_step_ticks}; nothing was moved"
        )


def ramp(
    start_ticks: np.ndarray, target_ticks: np.ndarray, config: DeployConfig = DEFAULT_CONFIG
) -> np.ndarray:
    """Cosine ramp (m, 20) ticks: row 0 = ``start_ticks``, ending one period before ``target_ticks``.

    A cosine move over T peaks at π/2 · Δ/T, so T = max(ramp_min_duration, π·Δmax / (2·v)) with
    v = ramp_speed_fraction × no-load speed; whole periods, rounded up. Every row lies between
    start and target, joint by joint, so two poses inside the limits give a ramp inside them.
    """
    start = np.asarray(start_ticks, dtype=float)
    delta = np.asarray(target_ticks, dtype=float) - start
    speed = config.ramp_speed_fraction * NO_LOAD_SPEED
    duration = max(config.ramp_min_duration, math.pi * np.abs(delta).max() * RAD_PER_TICK / (2 * speed))
    m = math.ceil(duration / config.period - 1e-9)
    s = (1 - np.cos(np.pi * np.arange(m) / m)) / 2
    return np.rint(start + s[:, None] * delta).astype(np.int64)
