"""Fit a robot profile's servo figures to an identification run: ``gait-tuner identify fit``.

The run (:mod:`tuner.identify`: the robot hung by its handle, each joint group stepped and chirped,
every goal and the excited joints' present position and load logged at 8 ms) is replayed through the
MuJoCo model in the same support condition, and per joint group the figures are those that make the
replay match the readings, by ``scipy.optimize.least_squares``:

- **figures** per group (left and right share them): stiffness of the P term (as a factor on the
  profile's, i.e. the P-scale at the gains the run was streamed with), damping (back-EMF + viscous),
  Coulomb friction and armature; fitted in log space (positive, scale-free).
- **residuals** at every tick a group's joint was read: present position (weight 1 / tick) and
  present load (weight 1 / 1 % of the maximum torque), load modelled as the model's P-term torque
  over the profile's torque limit (the register's "fraction of maximum torque",
  :class:`~tuner.sim.physical_robot.PhysicalRobot` reports the same).
- **confidence** from the Jacobian at the optimum: covariance = s² (JᵀJ)⁻¹ with s² = residual sum of
  squares / (m − n); the 95 % range is exp(±1.96 σ) around the value (log space). It assumes white
  residuals, so it is a lower bound on a real robot's uncertainty (model error is correlated in time).
  A figure whose range is wider than ±:data:`IDENTIFIABLE` is reported but not written (the data
  cannot tell it apart, e.g. armature where the limb's own inertia dominates).

**The replay** (why it is fast enough: ≤ 60 s a run on a 2-core machine). The torso is held by the
handle (the hang scene's weld, ``hang.xml``, holds it within a fraction of a millimetre), so a limb's
motion does not reach the others: each group is replayed on a model of *its own limbs only* (both
legs, both arms or the head), with the torso fixed where the accelerometer says it hangs (gravity's
direction in the torso frame), the other limbs rigid in their measured pose, and contacts off (the
excitation keeps the limbs apart). Each group's part starts with every joint at rest
(:data:`~tuner.identify.SETTLE`), so its replay starts from the measured positions at zero speed and
needs nothing from the rest of the run; the goals act :attr:`~tuner.profile.Bus.delay_ticks` ticks
after the reading that precedes them, as in ``simulate``. The Jacobian's columns are simulated in one
``mujoco.rollout`` batch on every core.
"""

from __future__ import annotations

import copy
import math
import os
import time
from dataclasses import dataclass, replace
from typing import Any

import mujoco
import numpy as np
from mujoco import rollout
from scipy.optimize import OptimizeResult, least_squares

from tuner import darwin
from tuner.identify import Excitation, IdentifyError, JointGroup, plan_excitation
from tuner.profile import Figure, RobotProfile
from tuner.robot.log import DeployLog
from tuner.sim.model import SCENE_XML

FIGURES = ("stiffness", "damping", "coulomb_friction", "armature")
"""The servo figures fitted per group (:class:`~tuner.profile.Servo` fields)."""
POSITION_SIGMA = darwin.RAD_PER_TICK
"""Weight of a position residual: one tick (the 12-bit reading's resolution); rad."""
LOAD_SIGMA = 0.01
"""Weight of a load residual: 1 % of the maximum torque (the register counts 0.1 %); 1."""
IDENTIFIABLE = 0.3
"""A figure is written only when its 95 % range lies within ×(1 ± this) of its value; 1."""
CONFIDENCE_Z = 1.96
"""Standard deviations of the reported range (95 %)."""
FD_STEP = 0.02
"""Forward-difference step of the Jacobian, in log units (2 %)."""
HUBER_SCALE = 3.0
"""Residuals (in weights) beyond this count linearly, not squared: a reply that arrived one cycle late
is read as the next tick's (a pty or USB link under load), several ticks off during a fast move."""
MAX_ITERATIONS = 12
"""Most residual evaluations per group (each with a Jacobian: 5 replays); from the base profile the fit
converges in 3-6."""
LIMBS = {
    "legs": darwin.LEG_JOINTS["right"] + darwin.LEG_JOINTS["left"],
    "arms": tuple(n for n in darwin.JOINT_NAMES if "shoulder" in n or "elbow" in n),
    "head": ("head_pan", "head_tilt"),
}
"""The limbs a group is replayed with (every joint of them free, the rest rigid)."""


@dataclass(frozen=True)
class FittedFigure:
    """One figure of one group: the fit, its 95 % range, and the profile's value before."""

    group: str
    figure: str
    """One of :data:`FIGURES`."""
    value: float
    """Fitted; in the figure's unit (N·m/rad, N·m·s/rad, N·m, kg·m²)."""
    low: float
    high: float
    base: float
    """The base profile's value (mean of the group's servos)."""

    @property
    def identified(self) -> bool:
        """The range is narrow enough to write (:data:`IDENTIFIABLE`)."""
        return math.isfinite(self.high) and (
            self.low >= self.value * (1 - IDENTIFIABLE) and self.high <= self.value * (1 + IDENTIFIABLE)
        )


@dataclass(frozen=True)
class GroupFit:
    """The fit of one joint group."""

    group: JointGroup
    figures: tuple[FittedFigure, ...]
    position_rms: float
    """RMS position residual at the optimum; ticks."""
    load_rms: float
    """RMS load residual; fraction of the maximum torque."""
    samples: int
    """Residuals (positions + loads); count."""
    evaluations: int
    """Replays of the group's part (the Jacobian's included); count."""


@dataclass(frozen=True)
class FitResult:
    """Every group's fit and the profile they make."""

    groups: tuple[GroupFit, ...]
    profile: RobotProfile
    """The base profile with each identified figure written per servo, its range the fit's."""
    wall_time: float
    """How long the fit took; s."""

    def table(self) -> str:
        """The fitted figures, one a line, for a person."""
        lines = [f"{'group':<15} {'figure':<17} {'base':>9} {'fitted':>9}   95 % range", "-" * 70]
        for g in self.groups:
            for f in g.figures:
                note = "" if f.identified else "  (not identified: kept the base value)"
                lines.append(
                    f"{g.group.name:<15} {f.figure:<17} {f.base:>9.4g} {f.value:>9.4g}   "
                    f"[{f.low:.4g}, {f.high:.4g}]{note}"
                )
            lines.append(
                f"{'':<15} residual: {g.position_rms:.2f} ticks RMS, load {g.load_rms:.2%} RMS "
                f"({g.samples} residuals, {g.evaluations} replays)"
            )
        lines.append(f"fit took {self.wall_time:.1f} s")
        return "\n".join(lines)


def _torso_quat(log: DeployLog) -> np.ndarray:
    """The hung torso's orientation (wxyz, yaw 0) from the mean accelerometer reading: the rotation
    that takes the measured "up" (torso frame; the IMU site is not rotated in it) to world +z."""
    accel = log.accel[np.isfinite(log.accel).all(axis=1)]
    if not len(accel):
        raise IdentifyError("the run has no accelerometer reading: the torso's tilt is unknown")
    up = accel.mean(axis=0)
    up /= np.linalg.norm(up)
    axis = np.cross(up, [0.0, 0.0, 1.0])
    s, c = np.linalg.norm(axis), float(up[2])
    quat = np.array([1.0, 0.0, 0.0, 0.0])
    if s > 1e-9:
        mujoco.mju_axisAngle2Quat(quat, axis / s, math.atan2(s, c))
    return quat


def _limb_of(group: JointGroup) -> tuple[str, ...]:
    names = {darwin.JOINT_NAMES[c] for c in group.columns}
    return next(joints for joints in LIMBS.values() if names <= set(joints))


@dataclass
class _Replay:
    """One group's part of the run, ready to be replayed on its limbs' model."""

    model: mujoco.MjModel
    free: np.ndarray
    """Columns (ID order) of the model's joints, in the model's joint order."""
    group_in_model: np.ndarray
    """Indices into ``free`` of the group's servos."""
    state0: np.ndarray
    """Initial full physics state."""
    ctrl: np.ndarray
    """(steps, nu) goals per physics step; rad."""
    reading_step: np.ndarray
    """(r,) physics steps from the start to each reading (its state is rollout's output ``step − 1``)."""
    measured_q: np.ndarray
    """(r, g) measured positions of the group's servos (NaN: not read); rad."""
    measured_load: np.ndarray
    """(r, g) measured loads (NaN: not read); fraction of maximum torque."""
    qpos_at: np.ndarray
    """Index of each model joint's qpos in the state vector."""


def _limb_model(free: tuple[str, ...], pose: np.ndarray, torso_quat: np.ndarray) -> mujoco.MjModel:
    """The robot with only ``free`` joints, the torso fixed at ``torso_quat``, every other joint rigid at
    ``pose`` (20,) rad, contacts off."""
    spec = mujoco.MjSpec.from_file(str(SCENE_XML))
    for key in list(spec.keys):
        spec.delete(key)
    for sensor in list(spec.sensors):
        spec.delete(sensor)
    torso = spec.body(darwin.TORSO_BODY)
    for joint in list(torso.joints):
        spec.delete(joint)
    torso.pos = [0.0, 0.0, 0.5]
    torso.quat = torso_quat
    for col, name in enumerate(darwin.JOINT_NAMES):
        if name in free:
            continue
        joint = spec.joint(name)
        turn = np.zeros(4)
        mujoco.mju_axisAngle2Quat(turn, np.asarray(joint.axis, dtype=float), float(pose[col]))
        body = joint.parent
        quat = np.zeros(4)
        mujoco.mju_mulQuat(quat, np.asarray(body.quat, dtype=float), turn)
        body.quat = quat
        spec.delete(spec.actuator(name))
        spec.delete(joint)
    model = spec.compile()
    model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    return model


def _latest_reading(log: DeployLog, row: int) -> np.ndarray:
    """(20,) each servo's last position reading at or before ``row``; rad."""
    ticks = log.present_ticks[: row + 1]
    out = np.full(darwin.NUM_JOINTS, np.nan)
    for c in range(darwin.NUM_JOINTS):
        seen = np.flatnonzero(ticks[:, c] >= 0)
        if seen.size:
            out[c] = ticks[seen[-1], c]
    if np.isnan(out).any():
        missing = [darwin.JOINT_NAMES[c] for c in np.flatnonzero(np.isnan(out))]
        raise IdentifyError(f"no position reading of {', '.join(missing)} before row {row}")
    return out


def _prepare(log: DeployLog, group: JointGroup, a: int, b: int, offsets: np.ndarray, delay: int) -> _Replay:
    """The replay of excitation rows [a, b) (the group's part) from the log."""
    g0 = log.gait_start
    start, end = g0 + a, g0 + b
    # Every joint at rest at the part's start: its latest reading (the 20 in turn, every 160 ms).
    pose = (_latest_reading(log, start) - offsets - darwin.TICK_CENTRE) * darwin.RAD_PER_TICK
    free_names = _limb_of(group)
    model = _limb_model(free_names, pose, _torso_quat(log))
    free = np.array([darwin.JOINT_INDEX[model.joint(j).name] for j in range(model.njnt)])
    data = mujoco.MjData(model)
    data.qpos[model.jnt_qposadr] = pose[free]
    mujoco.mj_forward(model, data)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state0 = np.zeros(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, data, state0, spec)
    actuators = [darwin.JOINT_INDEX[model.actuator(i).name] for i in range(model.nu)]
    steps_per_tick = round(darwin.CONTROL_PERIOD / model.opt.timestep)
    goals = (log.goal_ticks[:, actuators] - offsets[actuators] - darwin.TICK_CENTRE) * darwin.RAD_PER_TICK
    # Tick k (time k·T after row ``start``'s reading) plays the goal of row start + k - delay.
    rows = np.clip(np.arange(start, end) - delay, 0, len(goals) - 1)
    ctrl = np.repeat(goals[rows], steps_per_tick, axis=0)
    readings = np.arange(start + 1, end)  # the reading after row r is the state at (r - start)·T
    cols = list(group.columns)
    measured_q = np.where(
        log.present_ticks[readings][:, cols] >= 0,
        (log.present_ticks[readings][:, cols] - offsets[cols] - darwin.TICK_CENTRE) * darwin.RAD_PER_TICK,
        np.nan,
    )
    qpos_at = 1 + model.jnt_qposadr  # the state vector is time, qpos, qvel, ...
    return _Replay(
        model=model,
        free=free,
        group_in_model=np.array([int(np.flatnonzero(free == c)[0]) for c in cols]),
        state0=state0,
        ctrl=ctrl,
        reading_step=(readings - start) * steps_per_tick,
        measured_q=measured_q,
        measured_load=np.asarray(log.present_load)[readings][:, cols],
        qpos_at=qpos_at,
    )


def figure_of(profile: RobotProfile, name: str, servo_id: int) -> Figure:
    """Figure ``name`` (one of :data:`FIGURES`) of ``servo_id``: measured, or derived / shared."""
    if name not in FIGURES:
        raise ValueError(f"{name!r} is not a fitted figure; expected one of {FIGURES}")
    return getattr(profile, name)(servo_id)


def scaled_profile(base: RobotProfile, factors: dict[str, float], name: str) -> RobotProfile:
    """``base`` with every servo's figures (:data:`FIGURES` named in ``factors``) times the factor,
    written per servo: a robot other than the profile's, e.g. the hidden one an identification is
    tested against (``emulate --physics --robot``)."""
    servos = []
    for i, servo in enumerate(base.servos, start=1):
        scaled: dict[str, Any] = {
            k: figure_of(base, k, i).scaled(f, f"{name}: ×{f:g}") for k, f in factors.items()
        }
        servos.append(replace(servo, **scaled))
    return replace(base, name=name, servos=tuple(servos))


def _figures(profile: RobotProfile, columns: np.ndarray) -> dict[str, np.ndarray]:
    """Each of :data:`FIGURES` of the servos in ``columns`` (ID order columns)."""
    return {name: np.array([figure_of(profile, name, int(c) + 1).value for c in columns]) for name in FIGURES}


def _configure(replay: _Replay, figures: dict[str, np.ndarray], torque_limit: float) -> mujoco.MjModel:
    """A copy of the limb model with per-joint ``figures`` (model joint order)."""
    model = copy.copy(replay.model)
    kp = figures["stiffness"]
    actuator_joint = model.actuator_trnid[:, 0]
    model.actuator_gainprm[:, 0] = kp[actuator_joint]
    model.actuator_biasprm[:, :3] = np.stack(
        [np.zeros(model.nu), -kp[actuator_joint], np.zeros(model.nu)], axis=1
    )
    model.actuator_forcelimited[:] = 1
    model.actuator_forcerange[:] = (-torque_limit, torque_limit)
    dofs = model.jnt_dofadr
    model.dof_damping[dofs] = figures["damping"]
    model.dof_frictionloss[dofs] = figures["coulomb_friction"]
    model.dof_armature[dofs] = figures["armature"]
    mujoco.mj_setConst(model, mujoco.MjData(model))
    return model


class _GroupProblem:
    """The least-squares problem of one group: x = log(figure / base) for each of :data:`FIGURES`."""

    def __init__(self, replay: _Replay, profile: RobotProfile, threads: list[mujoco.MjData]) -> None:
        self.replay = replay
        self.base = _figures(profile, replay.free)
        self.torque_limit = profile.torque_limit().value
        self.threads = threads
        self.evaluations = 0
        self._cache: tuple[bytes, np.ndarray] | None = None

    def figures(self, x: np.ndarray) -> dict[str, np.ndarray]:
        out = {k: v.copy() for k, v in self.base.items()}
        for name, value in zip(FIGURES, x, strict=True):
            out[name][self.replay.group_in_model] *= math.exp(value)
        return out

    def _simulate(self, xs: list[np.ndarray]) -> list[np.ndarray]:
        r = self.replay
        models = [_configure(r, self.figures(x), self.torque_limit) for x in xs]
        nbatch = len(models)
        state, _ = rollout.rollout(
            models,
            self.threads[: max(1, min(len(self.threads), nbatch))],
            np.tile(r.state0, (nbatch, 1)),
            np.tile(r.ctrl[None], (nbatch, 1, 1)),
        )
        self.evaluations += nbatch
        out = []
        for k, model in enumerate(models):
            out.append(self._residuals(state[k], model))
        return out

    def _residuals(self, state: np.ndarray, model: mujoco.MjModel) -> np.ndarray:
        r = self.replay
        cols = r.group_in_model
        q_at = state[r.reading_step - 1][:, r.qpos_at[cols]]
        # The load a reading reports is the actuator force of the physics step before it.
        before = state[r.reading_step - 2][:, r.qpos_at[cols]]
        acts = [int(np.flatnonzero(model.actuator_trnid[:, 0] == j)[0]) for j in cols]
        ctrl = r.ctrl[r.reading_step - 1][:, acts]
        kp = model.actuator_gainprm[acts, 0]
        force = np.clip(kp * (ctrl - before), -self.torque_limit, self.torque_limit)
        dq = (r.measured_q - q_at) / POSITION_SIGMA
        dl = (r.measured_load - force / self.torque_limit) / LOAD_SIGMA
        res = np.concatenate([dq[np.isfinite(dq)], dl[np.isfinite(dl)]])
        return res

    def fun(self, x: np.ndarray) -> np.ndarray:
        res = self._simulate([x])[0]
        self._cache = (x.tobytes(), res)
        return res

    def jac(self, x: np.ndarray) -> np.ndarray:
        at = self._cache[1] if self._cache and self._cache[0] == x.tobytes() else self.fun(x)
        shifted = [x + FD_STEP * np.eye(len(x))[j] for j in range(len(x))]
        cols = self._simulate(shifted)
        return np.stack([(c - at) / FD_STEP for c in cols], axis=1)


def _offsets(log: DeployLog, exc: Excitation) -> np.ndarray:
    """The calibration offsets the run was streamed with: its goals minus the excitation's ticks."""
    rows = log.goal_ticks[log.gait_start :]
    n = min(len(rows), len(exc.q))
    if n == 0:
        raise IdentifyError("the log holds no excitation row (the run stopped during the ramp)")
    diff = rows[:n] - darwin.angle_to_ticks(exc.q[:n])
    if np.any(diff != diff[0]):
        k = int(np.flatnonzero(np.any(diff != diff[0], axis=1))[0])
        raise IdentifyError(
            f"row {log.gait_start + k} of the log is not the identification excitation "
            "(record it with `gait-tuner identify excite`)"
        )
    return diff[0].astype(float)


def fit(log: DeployLog, base: RobotProfile, *, source: str = "identification run") -> FitResult:
    """Fit ``base``'s servo figures to the run in ``log`` (module docstring); groups whose part the run
    did not complete are left as they were. ``source`` names the run in the figures' sources."""
    started = time.perf_counter()
    exc = plan_excitation()
    offsets = _offsets(log, exc)
    delay = round(base.bus.delay_ticks.value)
    fits, profile = [], base
    rows = len(log.t)
    for group, a, b in exc.segments:
        if log.gait_start + b > rows:
            continue
        replay = _prepare(log, group, a, b, offsets, delay)
        threads = [mujoco.MjData(replay.model) for _ in range(_cores())]
        problem = _GroupProblem(replay, profile, threads)
        x0 = np.zeros(len(FIGURES))
        solution = least_squares(
            problem.fun,
            x0,
            jac=problem.jac,
            method="trf",
            loss="huber",
            f_scale=HUBER_SCALE,
            xtol=1e-4,
            ftol=1e-6,
            max_nfev=MAX_ITERATIONS,
        )
        fits.append(_summarise(group, problem, solution))
        profile = _write(profile, fits[-1], source)
    if not fits:
        raise IdentifyError("the run ended before any joint group's part was complete")
    return FitResult(tuple(fits), profile, time.perf_counter() - started)


def _cores() -> int:
    return max(1, len(os.sched_getaffinity(0)))


def _summarise(group: JointGroup, problem: _GroupProblem, solution: OptimizeResult) -> GroupFit:
    """The figures with their ranges: covariance s² (JᵀJ)⁻¹ from the robust loss's Jacobian and cost."""
    residual, jac = solution.fun, solution.jac
    m, n = jac.shape
    s2 = 2 * float(solution.cost) / max(m - n, 1)
    try:
        cov = s2 * np.linalg.inv(jac.T @ jac)
        sigma = np.sqrt(np.clip(np.diag(cov), 0, None))
    except np.linalg.LinAlgError:
        sigma = np.full(n, np.inf)
    base = {k: float(v[problem.replay.group_in_model].mean()) for k, v in problem.base.items()}

    def scaled(name: str, log_factor: float) -> float:  # an unobservable figure's σ overflows: inf
        with np.errstate(over="ignore"):
            return base[name] * float(np.exp(log_factor))

    figures = tuple(
        FittedFigure(
            group.name,
            name,
            scaled(name, x),
            scaled(name, x - CONFIDENCE_Z * s),
            scaled(name, x + CONFIDENCE_Z * s),
            base[name],
        )
        for name, x, s in zip(FIGURES, solution.x, sigma, strict=True)
    )
    n_q = int(np.isfinite(problem.replay.measured_q).sum())
    dq, dl = residual[:n_q], residual[n_q:]
    return GroupFit(
        group,
        figures,
        position_rms=float(np.sqrt(np.mean(dq**2))) if n_q else math.nan,  # weight 1 tick: in ticks
        load_rms=float(np.sqrt(np.mean(dl**2))) * LOAD_SIGMA if dl.size else math.nan,
        samples=m,
        evaluations=problem.evaluations,
    )


def _write(profile: RobotProfile, fitted: GroupFit, source: str) -> RobotProfile:
    """``profile`` with the group's identified figures on each of its servos (ranges: the fit's)."""
    servos = list(profile.servos)
    for servo_id in fitted.group.ids:
        servo = servos[servo_id - 1]
        changes: dict[str, Any] = {}
        for f in fitted.figures:
            if not f.identified:
                continue
            own = figure_of(profile, f.figure, servo_id).value
            scale = f.value / f.base  # the group's factor, applied to this servo's own base value
            changes[f.figure] = Figure(
                own * scale,
                own * scale * f.low / f.value,
                own * scale * f.high / f.value,
                f"{source}: fitted to the hung robot's {fitted.group.name} steps and chirp "
                f"(95 % range, P = {servo.p_gain})",
            )
        servos[servo_id - 1] = replace(servo, **changes)
    return replace(profile, servos=tuple(servos))
