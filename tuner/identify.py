"""Identification of a robot's servo figures, robot side: the excitation ``gait-tuner identify excite``
streams (numpy only, so it runs on the robot's PC), and what a recorded run holds.

Why an excitation at all: the servo figures the simulation rests on (stiffness, damping, Coulomb
friction, armature; model card, "Servo model") are published estimates, and the verdict hangs on
them (issue 9). They are measured on the user's own robot instead: **hung by its handle**, so the
legs are unloaded and swing free — the servo dynamics are seen without foot contact (no floor
reaction, no slipping, no support changes to model), and the only loads are each limb's own
gravity and inertia, which the MuJoCo model knows (``models/darwin_op/hang.xml`` is the same
support condition in simulation). Each joint group (left and right together) in turn gets small
steps and a chirp around :data:`HANG_POSE` while the rest holds:

- the **steps** (±:data:`STEP_AMPLITUDE`, taken at :data:`STEP_SPEED_FRACTION` of the no-load
  speed, then held) show the static sag under gravity (stiffness), the transient (damping,
  armature) and where the joint stops short of its equilibrium coming from either side (Coulomb
  friction);
- the **chirp** (:data:`CHIRP_AMPLITUDE`, :data:`CHIRP_BAND` Hz, tapered at both ends) shows the
  frequency response (damping vs armature).

Left and right move together and *parallel* (the same rotation in the torso frame, so the feet
never approach each other), and both are read every 8 ms tick (``Deployment(watch=...)``) besides
the one servo read in turn, so each servo's error bits are still seen every 160 ms. It is just a
"gait" of goal rows: the normal deploy checks apply (joint limits, per-tick step, the ramp in, STOP,
fault → hold), and the run is kept in the deployment-log format
(:class:`~tuner.robot.log.DeployLog`: goals, present position and load, voltage, IMU).

The fit (MuJoCo, scipy) is :mod:`tuner.sim.identify`; it re-plans this excitation to know which
rows belong to which group, so the excitation has no knobs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from tuner import darwin
from tuner.errors import TunerError
from tuner.robot.checks import DEFAULT_CONFIG, DeployConfig, GaitFrames, check_gait
from tuner.robot.connect import Robot
from tuner.robot.log import DeployLog, Journal
from tuner.robot.stream import Deployment


class IdentifyError(TunerError):
    """An identification run is not what the fit needs (the wrong log, too short, no readings)."""


@dataclass(frozen=True)
class JointGroup:
    """Servos identified together (one figure each): the left and right joint of a kind, or the head."""

    name: str
    ids: tuple[int, ...]
    """Dynamixel IDs, right first."""

    @property
    def columns(self) -> tuple[int, ...]:
        """Columns of these servos in a (…, 20) array."""
        return tuple(i - 1 for i in self.ids)


GROUPS: tuple[JointGroup, ...] = (
    JointGroup("hip_yaw", (7, 8)),
    JointGroup("hip_roll", (9, 10)),
    JointGroup("hip_pitch", (11, 12)),
    JointGroup("knee", (13, 14)),
    JointGroup("ankle_pitch", (15, 16)),
    JointGroup("ankle_roll", (17, 18)),
    JointGroup("shoulder_pitch", (1, 2)),
    JointGroup("shoulder_roll", (3, 4)),
    JointGroup("elbow", (5, 6)),
    JointGroup("head", (19, 20)),
)
"""The joint groups, in the order they are excited and fitted."""

_LEGS = {
    "r_hip_pitch": -0.768,
    "l_hip_pitch": 0.768,
    "r_knee": 0.873,
    "l_knee": -0.873,
    "r_ankle_pitch": 0.436,
    "l_ankle_pitch": -0.436,
}
HANG_POSE = np.array([{**darwin.WALK_POSE_UPPER_BODY, **_LEGS}.get(n, 0.0) for n in darwin.JOINT_NAMES])
"""(20,) the pose the hung robot is excited around, servo angles; rad. Knees bent 50°, feet level,
arms and head as the framework walks: within 0.1 rad of the ``walk_ready`` keyframe (the default
gait's first pose), so gravity loads the pitch joints as when walking and the limbs stay well apart;
fixed, so an identification run does not change with the default gait."""

STEP_AMPLITUDE = 0.1
"""Size of each step from :data:`HANG_POSE` (under the P term's saturation: 0.1 rad × 12.6 N·m/rad
is half the stall torque); rad."""
STEP_SPEED_FRACTION = 0.8
"""Speed of a step's edge, as a fraction of the no-load speed (inside deploy's 0.9); 1."""
STEP_HOLD = 0.3
"""How long each step is held (the transient is over in ~0.1 s; the rest shows the sag and where
friction stopped it); s."""
CHIRP_AMPLITUDE = 0.05
"""Peak of the chirp; rad."""
CHIRP_BAND = (0.5, 5.0)
"""Start and end frequency of the linear chirp (the joints' resonances lie in 4-10 Hz); Hz."""
CHIRP_DURATION = 2.0
"""Length of the chirp (with a 0.25 s cosine taper at each end); s."""
SETTLE = 0.4
"""Hold before each group's motion (every joint at rest: the fit starts each group from there); s."""
LEAD_IN = 1.0
"""Extra hold at the start, after deploy's ramp has brought the robot to :data:`HANG_POSE`; s."""


def _parallel_sign(group: JointGroup) -> np.ndarray:
    """+1 / -1 per servo so that a common delta turns every joint of the group the same way in the
    torso frame (axes from tuner.darwin): pitch axes are mirrored left/right, roll and yaw are not."""
    first = np.array(darwin.JOINTS[group.columns[0]].axis, dtype=float)
    signs = [float(np.sign(np.dot(first, darwin.JOINTS[c].axis)) or 1.0) for c in group.columns]
    return np.array(signs)


def _step_profile(period: float) -> np.ndarray:
    """The steps' delta (rad) at each tick: 0 → +A → 0 → −A → 0, each edge a linear ramp."""
    speed = STEP_SPEED_FRACTION * darwin.NO_LOAD_SPEED
    edge = max(1, math.ceil(STEP_AMPLITUDE / (speed * period)))
    hold = round(STEP_HOLD / period)
    levels = (STEP_AMPLITUDE, 0.0, -STEP_AMPLITUDE, 0.0)
    out, at = [], 0.0
    for level in levels:
        out.append(np.linspace(at, level, edge + 1)[1:])
        out.append(np.full(hold, level))
        at = level
    return np.concatenate(out)


def _chirp(period: float) -> np.ndarray:
    """A linear chirp over :data:`CHIRP_BAND` with cosine tapers at both ends (starts and ends at 0)."""
    t = np.arange(round(CHIRP_DURATION / period)) * period
    f0, f1 = CHIRP_BAND
    phase = 2 * math.pi * (f0 * t + (f1 - f0) * t**2 / (2 * CHIRP_DURATION))
    taper = np.clip(np.minimum(t, CHIRP_DURATION - t) / 0.25, 0.0, 1.0)
    return CHIRP_AMPLITUDE * np.sin(phase) * (1 - np.cos(math.pi * taper)) / 2


@dataclass(frozen=True, eq=False)
class Excitation:
    """The goal rows of an identification run (after deploy's ramp) and which group each excites."""

    t: np.ndarray
    """(n,) row times from the first row; s."""
    q: np.ndarray
    """(n, 20) goal angles, ID order; rad."""
    segments: tuple[tuple[JointGroup, int, int], ...]
    """(group, first row, end row) of each group's part: its :data:`SETTLE` hold, steps, chirp."""
    watch: np.ndarray
    """(n, 2) columns read every row besides the one read in turn (-1: none)."""

    def frames(self) -> GaitFrames:
        """As a deployable "gait" (no verdict: identify deploys it with its own warning line)."""
        return GaitFrames(self.t, self.q, None, "identify")


def plan_excitation(period: float = DEFAULT_CONFIG.period) -> Excitation:
    """The excitation (module docstring); raises :class:`IdentifyError` if a row left a joint's limits."""
    steps, chirp = _step_profile(period), _chirp(period)
    settle = np.zeros(round(SETTLE / period))
    delta = np.concatenate([settle, steps, chirp, settle])
    rows = [np.tile(HANG_POSE, (round(LEAD_IN / period), 1))]
    watch = [np.full((len(rows[0]), 2), -1)]
    segments, start = [], len(rows[0])
    for group in GROUPS:
        q = np.tile(HANG_POSE, (len(delta), 1))
        q[:, group.columns] += delta[:, None] * _parallel_sign(group)
        rows.append(q)
        watch.append(np.tile(np.array(group.columns[:2]), (len(delta), 1)))
        segments.append((group, start, start + len(delta)))
        start += len(delta)
    q = np.vstack(rows)
    outside = (q < darwin.LOWER_LIMITS) | (q > darwin.UPPER_LIMITS)
    if outside.any():
        k, c = np.argwhere(outside)[0]
        raise IdentifyError(
            f"the excitation takes {darwin.JOINT_NAMES[c]} to {q[k, c]:.3f} rad, outside its limits"
        )
    return Excitation(np.arange(len(q)) * period, q, tuple(segments), np.vstack(watch))


def describe_run(log: DeployLog) -> str:
    """What an identification run's log holds, for a person (``identify excite`` prints it)."""
    k = len(log.t)
    gait_rows = max(k - log.gait_start, 0)
    lines = [
        f"{k} rows ({gait_rows} of excitation after a {log.gait_start}-row ramp), outcome {log.outcome}: "
        f"{log.reason}"
    ]
    exc = plan_excitation()
    for group, a, b in exc.segments:
        rows = slice(log.gait_start + a, min(log.gait_start + b, k))
        n = b - a
        seen = [int((log.present_ticks[rows, c] >= 0).sum()) for c in group.columns]
        loads = log.present_load[rows][:, list(group.columns)]  # type: ignore[index]
        peak = float(np.nanmax(np.abs(loads))) if np.isfinite(loads).any() else math.nan
        lines.append(
            f"  {group.name:<15} positions read {'/'.join(map(str, seen))} of {n} rows, "
            f"peak load {peak:.0%} of max torque"
        )
    volts = log.voltage[np.isfinite(log.voltage)]
    accel = log.accel[np.isfinite(log.accel).all(axis=1)]
    if volts.size:
        lines.append(f"  supply {volts.min():.2f}..{volts.max():.2f} V")
    if accel.size:
        a = accel.mean(axis=0)
        lines.append(f"  accelerometer mean ({a[0]:+.3f}, {a[1]:+.3f}, {a[2]:+.3f}) g: the hung torso's tilt")
    return "\n".join(lines)


def excitation_deployment(
    robot: Robot, config: DeployConfig, offsets: np.ndarray | None = None, journal: Journal | None = None
) -> Deployment:
    """The checked deployment of :func:`plan_excitation` to a connected robot (nothing moves before
    ``start()``): every deploy check, with the excited joints read every row. The excitation has no
    simulated verdict — it is not a walk, and the robot hangs — so instead of the verdict check a
    warning line says what it is."""
    exc = plan_excitation(config.period)
    checked = check_gait(exc.frames(), offsets, force=True, config=config)
    warning = "identification excitation (no walk to judge): the robot must hang by its handle, feet free"
    checked = replace(checked, warning=warning)
    return Deployment(robot, checked, config=config, journal=journal, watch=exc.watch)
