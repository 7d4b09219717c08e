"""The per-tick walking controller: the planned goals, a compliance + lag feed-forward, IMU balance feedback.

One object, two places (DESIGN.md §1: deploy is one more consumer of a Gait, never a second
controller): the simulation (:func:`tuner.sim.run.simulate`) calls :meth:`Controller.step` every
8 ms with the simulated IMU, deploy (:mod:`tuner.robot.stream`) with the CM-730's readings. numpy
only — no scipy, no MuJoCo — so it runs on the robot's PC; what needs MuJoCo (the planned motion's
inverse dynamics and the IMU it implies) is computed on the simulation side once per gait and handed
over as a :class:`ControllerPlan` of plain arrays (saved in the gait file, :mod:`tuner.gaitfile`).

Three layers, each off by default (:class:`ControllerSettings`, from the GaitParams fields of the
Advanced group):

1. **Open loop** — the gait's planned angles, exactly (the replay of a saved gait; bit-identical).
2. **Compliance + lag feed-forward** — an MX-28 is a stiff spring to its goal, not a position source:
   under a load τ it stands τ/K off its goal, and it acts on a goal the bus delay d late. So goal k
   is the plan at k + d plus the deflection its planned load will cause, ``τ_plan[k + d] / K``
   (per joint, K from the robot profile). ``τ_plan`` is the planned motion's inverse dynamics with
   the planned support's contact forces (:func:`tuner.sim.run.planned_torque`); it includes the
   back-EMF damping D·q̇ and the armature's inertia, so the servo's own first-order lag (time
   constant D/K ≈ 35 ms) is led by the same term — the bus delay is the only lead left to add.
3. **IMU balance feedback** (thesis §4.3, future work: "the inputs from the gyroscope and
   accelerometer could be … used to … adjust"): per tick, the torso's pitch / roll rate (gyro) and
   its tilt, each against what the plan makes the IMU read (:attr:`ControllerPlan.imu`), low-passed;
   the error turns the support leg(s)' ankle pitch and roll (and, with ``hip_gain``, the stance hip)
   so as to rotate the torso back — the ankle strategy. The tilt error is a complementary filter
   (:data:`TILT_FUSION_TIME`): the gyro's rate error integrated, held to the accelerometer's tilt
   error only at low frequency — the accelerometer alone reads a torso rocking over its sole as
   tilt (its acceleration), the gyro alone drifts. Comparing with the *planned* specific force
   rather than with gravity keeps the planned sway's acceleration (≈ 0.04 g) out of the tilt. What
   the tilt term corrects is slow: soft pitch servos sag more than the feed-forward (the profile's
   nominal stiffness) expects, the torso settles leaning back and the CoM behind the plan; the rate
   term alone damps but never brings it back (measured: backward falls on the soft draws of the
   perturbation set, README). Corrections are clipped to ``limit`` and change by at most
   :data:`MAX_CORRECTION_STEP` per tick.

Joint signs come from the model (pinned by tests/test_controller.py): with the foot held, +1 rad on
the right ankle pitch servo pitches the torso forward by 1 rad, on the left one backward, etc.
(:data:`TORSO_PITCH_PER_JOINT`, :data:`TORSO_ROLL_PER_JOINT`). Frames: torso frame T, x forward,
y left, z up; pitch > 0 leans forward, roll > 0 leans right (rotation about +x).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from tuner.darwin import CONTROL_PERIOD, JOINT_INDEX, NO_LOAD_SPEED, NUM_JOINTS
from tuner.errors import ParameterError
from tuner.gaitfile import GaitFile
from tuner.profile import RobotProfile

_L, _R = 0, 1
ANKLE_PITCH = (JOINT_INDEX["l_ankle_pitch"], JOINT_INDEX["r_ankle_pitch"])
"""Columns of the (left, right) ankle pitch servos."""
ANKLE_ROLL = (JOINT_INDEX["l_ankle_roll"], JOINT_INDEX["r_ankle_roll"])
HIP_PITCH = (JOINT_INDEX["l_hip_pitch"], JOINT_INDEX["r_hip_pitch"])
HIP_ROLL = (JOINT_INDEX["l_hip_roll"], JOINT_INDEX["r_hip_roll"])

TORSO_PITCH_PER_JOINT = {
    ANKLE_PITCH[_L]: -1.0,
    ANKLE_PITCH[_R]: 1.0,
    HIP_PITCH[_L]: 1.0,
    HIP_PITCH[_R]: -1.0,
}
"""Torso pitch (forward +) per +1 rad of the joint with that leg's foot held flat; rad/rad."""
TORSO_ROLL_PER_JOINT = {
    ANKLE_ROLL[_L]: -1.0,
    ANKLE_ROLL[_R]: -1.0,
    HIP_ROLL[_L]: 1.0,
    HIP_ROLL[_R]: 1.0,
}
"""Torso roll (lean right +) per +1 rad of the joint with that leg's foot held flat; rad/rad."""
_CORRECTED = np.array([*ANKLE_PITCH, *ANKLE_ROLL, *HIP_PITCH, *HIP_ROLL])
"""Columns the balance feedback corrects (left, right of each: ankle pitch, ankle roll, hip pitch, roll)."""
_CORRECTED_SIDE = np.array([_L, _R] * 4)
"""The leg (0 left, 1 right) of each of :data:`_CORRECTED`: its correction acts while that foot supports."""
_CORRECTED_TORSO_PER_RAD = np.array(
    [TORSO_PITCH_PER_JOINT[j] for j in _CORRECTED[:2]]
    + [TORSO_ROLL_PER_JOINT[j] for j in _CORRECTED[2:4]]
    + [TORSO_PITCH_PER_JOINT[j] for j in _CORRECTED[4:6]]
    + [TORSO_ROLL_PER_JOINT[j] for j in _CORRECTED[6:]]
)
"""Torso rotation per +1 rad of each of :data:`_CORRECTED`, its foot held flat; rad/rad."""

MAX_CORRECTION_STEP = 0.01
"""Largest change of a balance correction from one tick to the next (1.25 rad/s at 8 ms: a fifth
of the MX-28's no-load speed, so a corrected goal stays within deploy's per-tick step); rad."""
FEEDFORWARD_SMOOTHING = 0.1
"""Width of the centred moving average over the planned load deflection τ/K. The plan hands the
weight from one foot to the other in a tick at each support change (the torques jump: 0.2 rad of knee
deflection at once), the robot over its double support (~0.1 s); the average spreads the jump over
that time, so the fed-forward goals stay within deploy's per-tick step; s."""
GOAL_SPEED_LIMIT = 0.9 * NO_LOAD_SPEED
"""The fed-forward goals move no faster than this (deploy's default per-tick limit, 90 % of the
MX-28's no-load speed): the added deflection must not make a deployable plan undeployable; rad/s."""
TILT_FUSION_TIME = 1.0
"""Time constant of the complementary filter that estimates the torso's tilt error: the gyro's rate
error integrated, pulled towards the accelerometer's tilt error with this time constant. Alone the
accelerometer reads the torso's acceleration as tilt (a robot rocking over its sole, the sway of a
step: ~1 Hz), so its tilt is trusted only below ~1/(2π·1 s) = 0.16 Hz, where a sag or a CoM error
shows; the gyro carries the rest without lag (its bias, ~1 count, is what the pull removes); s."""
IMU_COLUMNS = ("tilt pitch", "tilt roll", "rate pitch", "rate roll")
"""Columns of :attr:`ControllerPlan.imu`."""


def _moving_average(x: np.ndarray, width: int) -> np.ndarray:
    """Centred moving average of ``width`` rows over axis 0, the ends padded with the end rows."""
    if width <= 1:
        return x
    before = width // 2
    padded = np.concatenate(
        [np.repeat(x[:1], before, axis=0), x, np.repeat(x[-1:], width - 1 - before, axis=0)]
    )
    sums = np.cumsum(np.concatenate([np.zeros((1, *x.shape[1:])), padded]), axis=0)
    return (sums[width:] - sums[:-width]) / width


def _slew_limited(goals: np.ndarray, max_step: float) -> np.ndarray:
    """``goals`` (n, 20) with each row at most ``max_step`` from the previous output row."""
    out = goals.copy()
    for i in range(1, len(out)):
        np.clip(out[i], out[i - 1] - max_step, out[i - 1] + max_step, out=out[i])
    return out


Vector3 = tuple[float, float, float] | np.ndarray
"""Three floats: a tuple (the simulated IMU builds one every tick of every run, cheaper than an
array) or a (3,) array (deploy's readings)."""


class ImuReading(NamedTuple):
    """One tick's IMU sample, as the CM-730 gives it (converted to SI)."""

    gyro: Vector3
    """Angular rate about the torso's x, y, z; rad/s."""
    accel: Vector3
    """Specific force along the torso's x, y, z (+1 on z standing upright); g."""

    @classmethod
    def upright(cls) -> ImuReading:
        """The reading of a robot standing still and level."""
        return cls((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))

    @classmethod
    def lost(cls) -> ImuReading:
        """No reading (NaN): the balance feedback corrects nothing from it."""
        return cls((math.nan,) * 3, (math.nan,) * 3)


def tilt_from_accel(accel: np.ndarray) -> np.ndarray:
    """(..., 2) pitch (forward +) and roll (right +) of the torso from the specific force (..., 3).

    Standing still the accelerometer reads gravity's reaction, ``Rᵀ e_z``: leaning forward by θ
    it reads x = −sin θ, z = cos θ; leaning right by φ, y = sin φ (``stream._judge`` names falls
    the same way); rad.
    """
    a = np.asarray(accel, dtype=float)
    return np.stack([np.arctan2(-a[..., 0], a[..., 2]), np.arctan2(a[..., 1], a[..., 2])], axis=-1)


@dataclass(frozen=True)
class ControllerSettings:
    """Which layers run and their gains (GaitParams' controller fields; module docstring)."""

    feedforward: bool = False
    feedforward_gain: float = 1.0
    """Share of τ_plan / K added; 1."""
    balance: bool = False
    tilt_gain: float = 0.0
    """Ankle correction per rad of tilt error; rad/rad."""
    rate_gain: float = 0.0
    """Ankle correction per rad/s of rate error; s."""
    hip_gain: float = 0.0
    """Stance hip correction per rad/s of rate error; s."""
    limit: float = 0.0
    """Largest correction of any joint; rad."""
    cutoff: float = 8.0
    """Low-pass cut-off on tilt and rate; Hz."""

    @classmethod
    def from_params(cls, params: Mapping[str, Any]) -> ControllerSettings:
        """The settings of a GaitParams mapping (``GaitParams.to_dict()`` or a gait file's ``params``);
        a mapping without the controller fields (a gait saved before them) is the open loop."""
        balance = params.get("balance", "off") == "on"
        feedforward = params.get("feedforward", "off") == "on"
        return cls(
            feedforward=feedforward,
            feedforward_gain=float(params["feedforward_gain"]) if feedforward else 1.0,
            balance=balance,
            tilt_gain=float(params["balance_tilt_gain"]) if balance else 0.0,
            rate_gain=float(params["balance_rate_gain"]) if balance else 0.0,
            hip_gain=float(params["balance_hip_gain"]) if balance else 0.0,
            limit=float(params["balance_limit"]) if balance else 0.0,
            cutoff=float(params["balance_cutoff"]) if balance else 8.0,
        )


@dataclass(frozen=True, eq=False)
class ControllerPlan:
    """What the controller needs of a gait beyond its angles; computed where MuJoCo is, once per gait."""

    torque: np.ndarray
    """(n, 20) joint torques of the planned motion with the planned support's contact forces; N·m."""
    imu: np.ndarray
    """(n, 4) what the plan makes the IMU read (:data:`IMU_COLUMNS`): the tilt of the planned specific
    force (rad) and the planned torso pitch / roll rate (rad/s)."""

    def arrays(self) -> dict[str, np.ndarray]:
        """The gait file's members (:data:`tuner.gaitfile.CONTROLLER_ARRAYS`)."""
        return {"planned_torque": self.torque, "imu_plan": self.imu}

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray]) -> ControllerPlan | None:
        """The plan saved in a gait file's arrays, or None if it holds none."""
        if "planned_torque" not in arrays or "imu_plan" not in arrays:
            return None
        return cls(torque=np.asarray(arrays["planned_torque"]), imu=np.asarray(arrays["imu_plan"]))


class Controller:
    """Goals for every 8 ms tick of one walk: the plan, its feed-forward, and the balance feedback.

    ``q``, ``stance`` (+1 left / −1 right / 0 both), ``double_support``: the gait's arrays (n rows).
    ``plan`` is needed by the feed-forward and the feedback; ``stiffness`` (20,) N·m/rad and
    ``delay_ticks`` are the robot profile's (its nominal servo stiffness and bus delay).
    """

    def __init__(
        self,
        q: np.ndarray,
        stance: np.ndarray,
        double_support: np.ndarray,
        settings: ControllerSettings,
        *,
        plan: ControllerPlan | None = None,
        stiffness: np.ndarray | None = None,
        delay_ticks: int = 0,
        dt: float = CONTROL_PERIOD,
    ) -> None:
        q = np.asarray(q, dtype=float)
        n = len(q)
        if q.ndim != 2 or q.shape[1] != NUM_JOINTS or n < 1:
            raise ParameterError("q", q.shape, f"(n >= 1, {NUM_JOINTS}) planned servo angles (rad)")
        if (settings.feedforward or settings.balance) and plan is None:
            raise ParameterError("plan", None, "a ControllerPlan: feed-forward and balance need one")
        if plan is not None and (plan.torque.shape != (n, NUM_JOINTS) or plan.imu.shape != (n, 4)):
            raise ParameterError(
                "plan", (plan.torque.shape, plan.imu.shape), f"torque ({n}, {NUM_JOINTS}) and imu ({n}, 4)"
            )
        if not (isinstance(delay_ticks, int) and delay_ticks >= 0):
            raise ParameterError("delay_ticks", delay_ticks, "an int >= 0")
        self.settings = settings
        self.plan = plan
        self.n = n
        self.dt = dt
        self.goals = self._open_loop(q, settings, plan, stiffness, delay_ticks, dt)
        """(n, 20) the goals without feedback (the plan, with the feed-forward when on); rad."""
        stance = np.asarray(stance)
        both = np.asarray(double_support, dtype=bool) | (stance == 0)
        support = np.stack([both | (stance > 0), both | (stance < 0)], axis=1).astype(float)
        # Per tick, the torso rotation per rad of each corrected joint (:data:`_CORRECTED`), zero for a
        # swing leg's; and the plan's IMU row: Python floats, since :meth:`correct` runs every tick of
        # every simulated run and numpy's per-call overhead on 4-vectors would dominate it.
        self._gains = (support[:, _CORRECTED_SIDE] * _CORRECTED_TORSO_PER_RAD).tolist()
        self._plan_imu = None if plan is None else np.asarray(plan.imu, dtype=float).tolist()
        self._alpha = 1.0 - math.exp(-2.0 * math.pi * settings.cutoff * dt)
        self.reset()

    @staticmethod
    def _open_loop(
        q: np.ndarray,
        settings: ControllerSettings,
        plan: ControllerPlan | None,
        stiffness: np.ndarray | None,
        delay_ticks: int,
        dt: float,
    ) -> np.ndarray:
        if not settings.feedforward or plan is None:
            return q
        if stiffness is None:
            raise ParameterError(
                "stiffness", None, f"({NUM_JOINTS},) servo stiffness (N·m/rad) for the feed-forward"
            )
        k = np.asarray(stiffness, dtype=float)
        if k.shape != (NUM_JOINTS,) or not np.all(np.isfinite(k) & (k > 0)):
            raise ParameterError("stiffness", k, f"({NUM_JOINTS},) finite values > 0 (N·m/rad)")
        ahead = np.minimum(np.arange(len(q)) + delay_ticks, len(q) - 1)
        deflection = _moving_average(plan.torque / k, max(1, round(FEEDFORWARD_SMOOTHING / dt)))
        return _slew_limited(q[ahead] + settings.feedforward_gain * deflection[ahead], GOAL_SPEED_LIMIT * dt)

    @property
    def feedback(self) -> bool:
        """True when :meth:`step` reads the IMU (balance on); otherwise the goals are :attr:`goals`."""
        return self.settings.balance

    def reset(self) -> None:
        """Forget the filter state and corrections (before a new walk)."""
        self._filtered: tuple[float, float, float, float] | None = None
        self._tilt: tuple[float, float] | None = None
        self._correction = [0.0] * len(_CORRECTED)

    def step(self, k: int, reading: ImuReading) -> np.ndarray:
        """(20,) goals of tick ``k`` (clipped to the walk's last row) from the latest IMU reading; rad."""
        k = min(max(int(k), 0), self.n - 1)
        if not self.feedback:
            return self.goals[k]
        return self.goals[k] + self.correct(k, reading)

    def correct(self, k: int, reading: ImuReading) -> np.ndarray:
        """(20,) the balance correction of tick ``k`` (updates the filter); rad."""
        s, plan_imu = self.settings, self._plan_imu
        assert plan_imu is not None  # checked in __init__ when balance is on
        plan_tilt_p, plan_tilt_r, plan_rate_p, plan_rate_r = plan_imu[k]
        ax, ay, az = reading.accel  # floats (or an array's float64s: the same arithmetic)
        rate_roll, rate_pitch, _yaw = reading.gyro
        measured_p, measured_r = math.atan2(-ax, az), math.atan2(ay, az)  # as tilt_from_accel
        if math.isfinite(measured_p + measured_r + rate_pitch + rate_roll):  # no NaN, no infinity
            e_tilt_p, e_tilt_r = measured_p - plan_tilt_p, measured_r - plan_tilt_r
            e_rate_p, e_rate_r = rate_pitch - plan_rate_p, rate_roll - plan_rate_r
        else:  # a lost reading corrects nothing (deploy stops on silence)
            e_tilt_p = e_tilt_r = e_rate_p = e_rate_r = 0.0
        # The tilt error: the gyro's rate error integrated, pulled towards the accelerometer's.
        if self._tilt is None:
            tilt_p, tilt_r = e_tilt_p, e_tilt_r
        else:
            dt, pull = self.dt, self.dt / TILT_FUSION_TIME
            tilt_p, tilt_r = self._tilt
            tilt_p, tilt_r = tilt_p + dt * e_rate_p, tilt_r + dt * e_rate_r
            tilt_p, tilt_r = tilt_p + pull * (e_tilt_p - tilt_p), tilt_r + pull * (e_tilt_r - tilt_r)
        self._tilt = (tilt_p, tilt_r)
        error = (tilt_p, tilt_r, e_rate_p, e_rate_r)
        if self._filtered is None:
            self._filtered = error
        else:
            alpha = self._alpha
            f0, f1, f2, f3 = self._filtered
            self._filtered = (
                f0 + alpha * (tilt_p - f0),
                f1 + alpha * (tilt_r - f1),
                f2 + alpha * (e_rate_p - f2),
                f3 + alpha * (e_rate_r - f3),
            )
        e_pitch, e_roll, w_pitch, w_roll = self._filtered
        # The torso rotation that undoes the error (the ankle strategy) and the hip's rate damping,
        # in the order of _CORRECTED: ankle pitch, ankle roll, hip pitch, hip roll (left, right each).
        ankle_pitch = -(s.tilt_gain * e_pitch + s.rate_gain * w_pitch)
        ankle_roll = -(s.tilt_gain * e_roll + s.rate_gain * w_roll)
        hip_pitch, hip_roll = -s.hip_gain * w_pitch, -s.hip_gain * w_roll
        rotation = (
            ankle_pitch,
            ankle_pitch,
            ankle_roll,
            ankle_roll,
            hip_pitch,
            hip_pitch,
            hip_roll,
            hip_roll,
        )
        limit, step_limit, correction = s.limit, MAX_CORRECTION_STEP, []
        for gain, wanted, previous in zip(self._gains[k], rotation, self._correction, strict=True):
            target = gain * wanted  # clipped to ±limit, then approached by at most ±step_limit
            target = limit if target > limit else -limit if target < -limit else target
            step = target - previous
            step = step_limit if step > step_limit else -step_limit if step < -step_limit else step
            correction.append(previous + step)
        self._correction = correction
        out = np.zeros(NUM_JOINTS)
        out[_CORRECTED] = correction
        return out


def build_controller(
    arrays: Mapping[str, np.ndarray],
    params: Mapping[str, Any],
    profile: RobotProfile,
    plan: ControllerPlan | None = None,
) -> Controller:
    """The controller of a gait (its ``q``, ``stance``, ``double_support`` arrays and its GaitParams
    mapping) for the robot of ``profile``: its nominal stiffness and bus delay. Feed-forward or
    balance without a ``plan`` raises :class:`ParameterError`."""
    settings = ControllerSettings.from_params(params)
    if (settings.feedforward or settings.balance) and plan is None:
        raise ParameterError(
            "plan",
            None,
            "the controller arrays of the gait (feed-forward / balance are on): save the gait from "
            "`gait-tuner simulate -o` or the browser's Accept, which add them",
        )
    return Controller(
        arrays["q"],
        arrays["stance"],
        arrays["double_support"],
        settings,
        plan=plan,
        stiffness=profile.servo_arrays()["kp"],
        delay_ticks=round(profile.bus.delay_ticks.value),
        dt=float(params.get("sample_time", CONTROL_PERIOD)),
    )


def controller_from_file(saved: GaitFile, profile: RobotProfile) -> Controller:
    """The controller of a saved gait (:func:`tuner.gaitfile.read`), as deploy runs it."""
    return build_controller(saved.arrays, saved.params, profile, ControllerPlan.from_arrays(saved.arrays))
