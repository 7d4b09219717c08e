"""Play a :class:`~tuner.gait.Gait` on the MuJoCo DARwIn-OP as the robot would, and measure it.

The robot is placed on the floor in the gait's first pose (soles flat, torso turned and lifted by
forward kinematics so the soles touch z = 0, the ankles where the plan put them) and settles for
:data:`SETTLE_TIME` holding that pose. Then, every control tick (the gait's sample time, 8 ms as on
the CM-730): read the measurements, write the tick's joint targets to the position servos, and step
the physics ``nstep`` times (:data:`PHYSICS_STEP`, 8/3 ms, or the longest shorter step that divides the
sample time, :func:`physics_step`: the targets are a zero-order hold, DESIGN.md §5), so the simulated
time is the planned time for every sample time. A gait :func:`~tuner.sim.metrics.check_gait` refuses
is not simulated. After the gait, the last pose is held for :data:`HOLD_TIME` so "stops and stands"
can be judged; a run stops :data:`AFTER_FALL` after a fall.

Measured once per control tick, not per physics step: the servos only see a new target per tick.
The per-tick Python work is copies into preallocated arrays (the contacts too, read out after the
run by :class:`~tuner.sim.contact.ContactLog`) and, in closed loop, the controller and the simulated
IMU on Python floats; everything derived (CoP, support polygons, ZMP, the verdict) is computed
afterwards over all ticks at once. That Python is still about 45 % of a closed-loop run, the physics
the rest (``benchmarks/bench_sim.py``). Quantities derived from the state (body poses, CoM,
contacts, torques) are those MuJoCo computed at the last physics step of the tick, i.e. one physics step
(8/3 ms) before the tick's time stamp; ``q``/``qd`` are at the time stamp.
"""

from __future__ import annotations

import copy
import functools
import math
from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING

import mujoco
import numpy as np

from tuner import darwin, quaternion
from tuner.control import (
    Controller,
    ControllerPlan,
    ControllerSettings,
    ImuReading,
    build_controller,
    tilt_from_accel,
)
from tuner.profile import RobotProfile
from tuner.robot.devices import ACCEL_COUNTS_PER_G, GYRO_COUNTS_PER_DPS, SENSOR_CENTRE
from tuner.sim import contact
from tuner.sim.metrics import (
    AFTER_FALL,
    FALL_HEIGHT_FRACTION,
    FALL_TILT,
    Measurements,
    Verdict,
    check_gait,
    judge,
    unbuildable_verdict,
)
from tuner.sim.model import (
    BODY_NAMES,
    BodyGeometry,
    ModelVariant,
    body_geometry,
    joint_dof_adr,
    joint_qpos_adr,
    load_model,
    standing_qpos,
)

if TYPE_CHECKING:
    from tuner.gait import Gait

SETTLE_TIME = 0.5
"""Time the robot stands in the gait's first pose before the gait starts (not recorded); s."""
HOLD_TIME = 1.0
"""Time the gait's last pose is held after the gait (recorded: it shows whether it stands); s."""
SUPPORT_LOAD_FRACTION = 0.02
"""A foot is part of the support polygon when it carries more than this fraction of the weight."""
IMU_NOISE_COUNTS = 1.0
"""Standard deviation of the simulated CM-730 gyro / accelerometer noise, in the CM-730's own counts
(≈ 1 °/s, 0.008 g), on top of its 10-bit quantisation: the framework's gyro calibration accepts a
still robot only when the counts' standard deviation is below 2 (bus facts, MotionManager); counts."""
IMU_NOISE_SEED = 0
"""Seed of the IMU noise: every run of a gait on a variant is the same run."""
PHYSICS_STEP = 0.008 / 3
"""Longest physics step of a simulated walk (:func:`physics_step` picks the longest that divides the
control tick: three per 8 ms tick); s. A quarter fewer steps than at the model's own 2 ms, which the
physics emulator and identification keep. Verdict-neutral within the verdict's own noise
(``benchmarks/bench_physics_step.py``, the model card's "Speed"): over 23 gaits × the 18-run set it
changes about as many walked/fell verdicts against 2 ms as a 1 ms step does, all on two gaits at the
edge; 4 ms moves distances three times as far and leaves the contacts' 10 ms time constant only 2.5
steps."""


@dataclass(frozen=True, eq=False)
class BodyPoses:
    """Poses of every robot body (order :data:`~tuner.sim.model.BODY_NAMES`) over time."""

    t: np.ndarray
    """(n,) time; s."""
    pos: np.ndarray
    """(n, nbody, 3) body origins, world; m."""
    quat: np.ndarray
    """(n, nbody, 4) body orientations, world, wxyz; dimensionless."""


@dataclass(frozen=True, eq=False)
class SimResult:
    """One simulated walk: per-tick measurements (k ticks, starting at ``gait.t[0]``) and the verdict.

    A gait that cannot be built is not simulated: k = 1, the robot standing in the first pose as
    forward kinematics places it, and ``verdict.unbuildable`` says why.
    """

    gait: Gait
    """The planned gait that was played."""
    variant: ModelVariant
    """The model variant it was played on."""
    t: np.ndarray
    """(k,) gait time of each tick (the gait's ticks, then the hold); s."""
    base_pos: np.ndarray
    """(k, 3) torso origin, world; m."""
    base_quat: np.ndarray
    """(k, 4) torso orientation, world, wxyz; dimensionless."""
    com: np.ndarray
    """(k, 3) whole-body centre of mass, world; m."""
    cop: np.ndarray
    """(k, 2) centre of pressure of the floor contacts (thesis Eq. 1.1), world; m. Where not
    ``cop_valid`` (no load on the floor) it holds the CoM's ground projection."""
    cop_valid: np.ndarray
    """(k,) bool: the floor carries > 1 % of the weight."""
    zmp_multibody: np.ndarray
    """(k, 2) ZMP from the whole-body momentum (thesis App. A.2), world; m (the CoM's ground
    projection where the ground reaction vanishes)."""
    support_polygon: np.ndarray
    """(k, 8, 2) convex hull of the loaded soles' corners, counter-clockwise, padded with the first
    vertex; m."""
    support_count: np.ndarray
    """(k,) vertices of the support polygon (0 = no foot loaded); count."""
    foot_load: np.ndarray
    """(k, 2) vertical floor force on the (left, right) foot; N."""
    q: np.ndarray
    """(k, 20) joint angles, servo convention, ID order; rad."""
    qd: np.ndarray
    """(k, 20) joint speeds; rad/s."""
    tau: np.ndarray
    """(k, 20) actuator torques (the clipped P term); N·m."""
    body_pos: np.ndarray
    """(k, nbody, 3) body origins (order BODY_NAMES), world; m."""
    body_quat: np.ndarray
    """(k, nbody, 4) body orientations, world, wxyz; dimensionless."""
    bodies: tuple[BodyGeometry, ...]
    """The shapes of those bodies (the variant's model, shared, not copied): what a replay draws, so
    the recording and the UI need not load the model themselves (only sim/ touches MuJoCo)."""
    verdict: Verdict
    """Walked or not, and the metrics."""


@dataclass(frozen=True)
class LoadedRobot:
    """A model variant loaded, with everything the run loop indexes with, resolved once."""

    model: mujoco.MjModel
    """The compiled model with the variant applied (shared read-only; each run makes its MjData)."""
    open_loop_model: mujoco.MjModel
    """``model`` with its sensors disabled, for runs without feedback: nothing reads the IMU there,
    and the accelerometer alone costs ~4 % of a physics step (callgrind); the run is the same."""
    inverse_model: mujoco.MjModel
    """``model`` with constraints and sensors disabled, for the planned motion's inverse dynamics."""
    fcm: contact.FootContactModel
    """Contact index tables."""
    qpos_adr: np.ndarray
    """(20,) qpos addresses of the servos in ID order; index."""
    dof_adr: np.ndarray
    """(20,) qvel addresses of the servos in ID order; index."""
    torso: int
    """Body id of the torso; index."""
    foot_body: np.ndarray
    """(2,) body ids of the (left, right) feet; index."""
    bodies: tuple[BodyGeometry, ...]
    """Every body's shapes (:func:`~tuner.sim.model.body_geometry`), order BODY_NAMES."""


def physics_step(sample_time: float, model_step: float) -> float:
    """The longest physics step, at most ``model_step``, that divides ``sample_time`` exactly; s.

    Why: the targets are a zero-order hold of one control tick, as on the CM-730, so each tick must
    be a whole number of physics steps. Rounding the count instead (the model's 2 ms into a 3 ms tick)
    played a gait at another speed than planned (1 / 3 / 5 / 9 ms at 0.5 / 0.75 / 1.25 / 1.12×, issue
    14) and the verdict judged another gait. A shorter step only makes the integration more accurate.
    """
    return sample_time / math.ceil(sample_time / model_step - 1e-9)


@functools.lru_cache(maxsize=64)
def robot_for(variant: ModelVariant, timestep: float | None = None) -> LoadedRobot:
    """The loaded model of ``variant`` (with its physics step set to ``timestep``, s, when given) and
    its index tables, cached per process (loading costs ~10 ms)."""
    model = load_model(variant)
    if timestep is not None:
        model.opt.timestep = timestep
    names = tuple(model.body(i).name for i in range(1, model.nbody))
    if names != BODY_NAMES:
        raise contact.ContactModelError(f"model bodies {names} differ from tuner.sim.model.BODY_NAMES")
    fcm = contact.foot_contact_model(model)
    open_loop_model = copy.copy(model)
    open_loop_model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_SENSOR
    inverse_model = copy.copy(model)
    # No contacts (the feet's wrench is solved for separately) and no sensors (unused; they cost time).
    inverse_model.opt.disableflags |= (
        mujoco.mjtDisableBit.mjDSBL_CONSTRAINT | mujoco.mjtDisableBit.mjDSBL_SENSOR
    )
    return LoadedRobot(
        model=model,
        open_loop_model=open_loop_model,
        inverse_model=inverse_model,
        fcm=fcm,
        qpos_adr=joint_qpos_adr(model),
        dof_adr=joint_dof_adr(model),
        torso=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, darwin.TORSO_BODY),
        foot_body=np.array(fcm.foot_body),
        bodies=body_geometry(model),
    )


def stepped_robot(variant: ModelVariant, sample_time: float) -> LoadedRobot:
    """The loaded model :func:`simulate` steps for ``variant`` at the control tick ``sample_time`` (s):
    its physics step :func:`physics_step` of :data:`PHYSICS_STEP` (cached like :func:`robot_for`)."""
    robot = robot_for(variant)
    step = physics_step(sample_time, PHYSICS_STEP)
    return robot if step == robot.model.opt.timestep else robot_for(variant, step)


def _initial_qpos(robot: LoadedRobot, gait: Gait) -> np.ndarray:
    """qpos of the first pose with both soles flat on z = 0 and the ankles' midpoint where planned."""
    qpos = standing_qpos(robot.model, gait.q[0])
    data = mujoco.MjData(robot.model)
    data.qpos[:] = qpos
    mujoco.mj_kinematics(robot.model, data)
    ankles = data.xpos[robot.foot_body, :2].mean(axis=0)
    planned = 0.5 * (np.asarray(gait.left_ankle[0, :2]) + np.asarray(gait.right_ankle[0, :2]))
    qpos[:2] += planned - ankles
    return qpos


def _unbuildable_result(gait: Gait, variant: ModelVariant, robot: LoadedRobot) -> SimResult:
    data = mujoco.MjData(robot.model)
    data.qpos[:] = _initial_qpos(robot, gait)
    mujoco.mj_kinematics(robot.model, data)
    mujoco.mj_comPos(robot.model, data)
    com = data.subtree_com[robot.torso][None].copy()
    poly, count = contact.support_polygons(
        contact.sole_corners_in_world(
            data.xpos[robot.foot_body][None], data.xmat[robot.foot_body].reshape(1, 2, 3, 3), robot.fcm
        )[..., :2],
        np.ones((1, 2), dtype=bool),
    )
    return SimResult(
        gait=gait,
        variant=variant,
        t=np.asarray(gait.t[:1], dtype=float),
        base_pos=data.xpos[robot.torso][None].copy(),
        base_quat=data.xquat[robot.torso][None].copy(),
        com=com,
        cop=com[:, :2].copy(),
        cop_valid=np.zeros(1, dtype=bool),
        zmp_multibody=com[:, :2].copy(),
        support_polygon=poly,
        support_count=count,
        foot_load=np.zeros((1, 2)),
        q=np.asarray(gait.q[:1], dtype=float),
        qd=np.zeros((1, darwin.NUM_JOINTS)),
        tau=np.zeros((1, darwin.NUM_JOINTS)),
        body_pos=data.xpos[1:][None].copy(),
        body_quat=data.xquat[1:][None].copy(),
        bodies=robot.bodies,
        verdict=unbuildable_verdict(gait),
    )


def simulate(
    gait: Gait, variant: ModelVariant | None = None, *, planned_torque_peak: float | None = None
) -> SimResult:
    """Play ``gait`` on the model ``variant`` (nominal by default) and judge it (never NaN).

    ``planned_torque_peak`` (peak |τ| of :func:`planned_torque` / stall torque) is computed when not
    given; the robustness runner passes the nominal run's, since it hardly depends on the variant.
    """
    variant = ModelVariant() if variant is None else variant
    check_gait(gait)
    robot = robot_for(variant)
    if not gait.buildable:
        return _unbuildable_result(gait, variant, robot)
    ts = float(gait.params.sample_time)
    robot = stepped_robot(variant, ts)
    step = robot.model.opt.timestep
    t_gait = np.asarray(gait.t, dtype=float)
    nstep = round(ts / step)
    n_gait = len(t_gait)
    n_hold = round(HOLD_TIME / ts)
    k_max = n_gait + n_hold
    controller = controller_for(gait, variant)
    # Without feedback the goals are known before the run: one vectorised quantise-and-delay.
    commands = servo_commands(controller.goals, k_max, variant.delay_ticks)
    closed_loop = controller.feedback
    model, fcm = (robot.model if closed_loop else robot.open_loop_model), robot.fcm
    if closed_loop:
        imu = _ImuSensor(model, variant.delay_ticks, k_max + 1)

    data = mujoco.MjData(model)
    data.qpos[:] = _initial_qpos(robot, gait)
    data.ctrl[:] = commands[0]
    mujoco.mj_forward(model, data)
    mujoco.mj_step(model, data, nstep=max(1, round(SETTLE_TIME / step)))
    if closed_loop:
        imu.read(data)  # the first goal's reading: the settled robot's, not a level one

    nb = model.nbody - 1
    clock = np.zeros(k_max)
    body_pos = np.zeros((k_max, nb, 3))
    body_quat = np.zeros((k_max, nb, 4))
    com = np.zeros((k_max, 3))
    linvel = np.zeros((k_max, 3))
    angmom = np.zeros((k_max, 3))
    qpos_log = np.zeros((k_max, model.nq))
    qvel_log = np.zeros((k_max, model.nv))
    tau = np.zeros((k_max, darwin.NUM_JOINTS))
    contacts = contact.ContactLog(model, fcm, k_max)
    torso = robot.torso
    settled_height = float(data.xpos[torso, 2])
    low = settled_height * FALL_HEIGHT_FRACTION
    cos_tilt = math.cos(FALL_TILT)
    # Views into MjData (they follow the simulation) and bound functions, looked up once: the loop
    # below runs ~2500 times per walk and its Python overhead adds directly to the run time.
    xpos, xmat, xpos_bodies, xquat_bodies = data.xpos, data.xmat, data.xpos[1:], data.xquat[1:]
    subtree_com, subtree_linvel = data.subtree_com[torso], data.subtree_linvel[torso]
    subtree_angmom = data.subtree_angmom[torso]
    qpos, qvel, actuator_force, ctrl = data.qpos, data.qvel, data.actuator_force, data.ctrl
    step, subtree_vel, record_contacts = mujoco.mj_step, mujoco.mj_subtreeVel, contacts.record
    push_from, push_to, push_force = _push_ticks(variant, n_gait, ts)
    xfrc_torso = data.xfrc_applied[torso, :3]
    stop_at = k_max
    fell_at = None
    k = 0
    while k < stop_at:
        clock[k] = data.time
        body_pos[k] = xpos_bodies
        body_quat[k] = xquat_bodies
        com[k] = subtree_com
        subtree_vel(model, data)
        linvel[k] = subtree_linvel
        angmom[k] = subtree_angmom
        record_contacts(data)
        qpos_log[k] = qpos
        qvel_log[k] = qvel
        tau[k] = actuator_force
        if fell_at is None and (xpos[torso, 2] < low or xmat[torso, 8] < cos_tilt):
            fell_at = k
            stop_at = min(k_max, k + 1 + round(AFTER_FALL / ts))
        if closed_loop:
            # The goal of tick k from the reading of tick k - 1, reaching the motor delay ticks later.
            ctrl[:] = imu.command(controller.step(k, imu.reading), data)
        else:
            ctrl[:] = commands[k]
        if k == push_from:
            xfrc_torso[:] = push_force
        elif k == push_to:
            xfrc_torso[:] = 0.0
        step(model, data, nstep)
        k += 1

    t = t_gait[0] + (clock[:k] - clock[0])  # the physics' own time: the planned time, tick for tick
    body_pos, body_quat, com = body_pos[:k], body_quat[:k], com[:k]
    readings = contacts.readings()
    cop, cop_valid, foot_load = readings.cop, readings.cop_valid, readings.foot_load
    cop[~cop_valid] = com[~cop_valid, :2]
    q, qd = qpos_log[:k, robot.qpos_adr], qvel_log[:k, robot.dof_adr]
    feet = robot.foot_body - 1
    foot_rot = quaternion.to_matrix(body_quat[:, feet])
    corners = contact.sole_corners_in_world(body_pos[:, feet], foot_rot, fcm)
    poly, count = contact.support_polygons(corners[..., :2], foot_load > SUPPORT_LOAD_FRACTION * fcm.weight)
    zmp_mb, zmp_mb_valid = contact.multibody_zmp(t, com, linvel[:k], angmom[:k], fcm.mass, fcm.gravity)
    base_pos = body_pos[:, torso - 1]
    base_quat = body_quat[:, torso - 1]
    measurements = Measurements(
        t=t,
        n_gait=n_gait,
        base_pos=base_pos,
        base_rot=quaternion.to_matrix(base_quat),
        com=com,
        cop=cop,
        cop_valid=cop_valid,
        zmp_multibody=zmp_mb,
        zmp_multibody_valid=zmp_mb_valid,
        polygon=poly,
        polygon_count=count,
        foot_load=foot_load,
        sole_centre=corners.mean(axis=2),
        ankle=body_pos[:, feet],
        foot_foot=readings.foot_foot,
        qd=qd,
        tau=tau[:k],
        weight=fcm.weight,
        settled_height=settled_height,
        stopped_early=k < k_max,
        unstable_steps=int(data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number),
        peak_torque_frac_planned=(
            float(np.abs(planned_torque(gait, variant)).max() / darwin.STALL_TORQUE)
            if planned_torque_peak is None
            else planned_torque_peak
        ),
        q=q,
    )
    return SimResult(
        gait=gait,
        variant=variant,
        t=t,
        base_pos=base_pos.copy(),
        base_quat=base_quat.copy(),
        com=com,
        cop=cop,
        cop_valid=cop_valid,
        zmp_multibody=zmp_mb,
        support_polygon=poly,
        support_count=count,
        foot_load=foot_load,
        q=q,
        qd=qd,
        tau=tau[:k],
        body_pos=body_pos,
        body_quat=body_quat,
        bodies=robot.bodies,
        verdict=judge(gait, measurements),
    )


def controller_for(gait: Gait, variant: ModelVariant) -> Controller:
    """The per-tick controller of ``gait``'s settings (its GaitParams) for the robot of ``variant``.

    It knows only what the robot's owner knows: the profile's nominal stiffness and bus delay, and
    the plan computed on the nominal robot (:func:`controller_plan`), not the variant's perturbation.
    So it is the same for every variant of a profile: built once per gait (its fed-forward goals cost
    ~10 ms) and handed out as a fresh copy (:meth:`~tuner.control.Controller.reset`).
    """
    controller = copy.copy(_controller(gait, variant.profile))
    controller.reset()
    return controller


@functools.lru_cache(maxsize=8)
def _controller(gait: Gait, profile: RobotProfile) -> Controller:
    params = gait.params.to_dict()
    settings = ControllerSettings.from_params(params)
    needs_plan = settings.feedforward or settings.balance
    arrays = {"q": gait.q, "stance": gait.stance, "double_support": gait.double_support}
    plan = controller_plan(gait, profile) if needs_plan else None
    return build_controller(arrays, params, profile, plan)


def controller_arrays(gait: Gait, profile: RobotProfile | None = None) -> dict[str, np.ndarray] | None:
    """The gait file's controller members (:data:`tuner.gaitfile.CONTROLLER_ARRAYS`) when ``gait``'s
    settings use them (feed-forward or balance on), else None: what ``Gait.save`` is handed."""
    settings = ControllerSettings.from_params(gait.params.to_dict())
    if not (settings.feedforward or settings.balance):
        return None
    return controller_plan(gait, profile).arrays()


@functools.lru_cache(maxsize=8)
def controller_plan(gait: Gait, profile: RobotProfile | None = None) -> ControllerPlan:
    """The arrays the controller needs of ``gait`` (:class:`~tuner.control.ControllerPlan`), on the
    nominal robot of ``profile``: :func:`planned_torque`, and what the planned motion makes the IMU read.

    Cached per gait object (a Gait compares by identity), so the perturbed runs of a robustness check
    — forked after the nominal one — reuse the nominal run's.
    """
    variant = ModelVariant() if profile is None else ModelVariant(profile=profile)
    robot = robot_for(variant)
    model = robot.model
    pos, quat = _bodies_on_unmoved_torso(robot, np.asarray(gait.q, dtype=float))
    base_pos, base_quat = _pinned_base(robot, gait, pos, quat)
    rot = quaternion.to_matrix(base_quat)  # (n, 3, 3) torso in world
    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, darwin.IMU_SITE)
    site_world = base_pos + rot @ model.site_pos[site]
    dt = float(gait.params.sample_time)
    n = len(gait.t)
    if n >= 3:
        accel_world = np.gradient(np.gradient(site_world, dt, axis=0), dt, axis=0)
        drot = np.gradient(rot, dt, axis=0)
        omega_skew = np.einsum("nji,njk->nik", rot, drot)  # Rᵀ Ṙ = [ω]× in the torso frame
        rate = 0.5 * np.stack(
            [omega_skew[:, 2, 1] - omega_skew[:, 1, 2], omega_skew[:, 0, 2] - omega_skew[:, 2, 0]], axis=1
        )
    else:
        accel_world, rate = np.zeros((n, 3)), np.zeros((n, 2))
    specific_force = np.einsum("nji,nj->ni", rot, accel_world + np.array([0.0, 0.0, darwin.GRAVITY]))
    tilt = tilt_from_accel(specific_force)
    imu = np.column_stack([tilt, rate[:, 1], rate[:, 0]])  # tilt pitch, roll; rate pitch (about y), roll (x)
    return ControllerPlan(torque=planned_torque(gait, variant), imu=imu)


class _ImuSensor:
    """The CM-730 as the closed loop sees it in simulation: the IMU site's gyro and accelerometer in
    the CM-730's 10-bit counts with noise (:data:`IMU_NOISE_COUNTS`), read one tick before the goal it
    feeds is sent, and the goals quantised and delayed by the bus as :func:`servo_commands` does.

    ``ticks``: how many readings a run takes at most (the noise of all of them is drawn at once, the
    same numbers as one draw per reading). A reading is converted with Python floats, the arithmetic
    of :mod:`tuner.robot.devices`' converters, element for element: it runs every tick of every run.
    """

    def __init__(self, model: mujoco.MjModel, delay_ticks: int, ticks: int) -> None:
        gyro, accel = _sensor_slice(model, darwin.GYRO_SENSOR), _sensor_slice(model, darwin.ACCEL_SENSOR)
        self._sensors = np.r_[gyro, accel]  # sensordata indices: gyro x y z (rad/s), accel x y z (m/s²)
        noise = np.random.default_rng(IMU_NOISE_SEED).normal(0.0, IMU_NOISE_COUNTS, (ticks, 6))
        self._noise = np.column_stack([noise[:, :3] / GYRO_COUNTS_PER_DPS, noise[:, 3:] / ACCEL_COUNTS_PER_G])
        self._noise = self._noise.tolist()  # counts, as °/s and g
        self._reads = 0
        self.reading = ImuReading.upright()
        """The reading the next goal is computed from (the previous tick's; :meth:`read` it from the
        settled robot before the first goal, as deploy reads the CM-730 before it sends one)."""
        self._pending: deque[np.ndarray] = deque()
        self._delay = delay_ticks

    def command(self, goal: np.ndarray, data: mujoco.MjData) -> np.ndarray:
        """What the servos act on this tick, given this tick's ``goal``; then read the IMU for the next."""
        pending = self._pending
        # darwin.ticks_to_angle(darwin.angle_to_ticks(goal)) without the integer round trip: the same
        # float operations in the same order, in one buffer (this runs every tick).
        ticks = np.divide(goal, darwin.RAD_PER_TICK)
        np.add(ticks, darwin.TICK_CENTRE, out=ticks)
        np.rint(ticks, out=ticks)
        np.subtract(ticks, darwin.TICK_CENTRE, out=ticks)
        pending.append(np.multiply(ticks, darwin.RAD_PER_TICK, out=ticks))
        # The first goal is held until the bus delivers the next (as servo_commands does).
        acting = pending.popleft() if len(pending) > self._delay else pending[0]
        self.read(data)
        return acting

    def read(self, data: mujoco.MjData) -> None:
        """Take the IMU's present reading (counts, noise) as the one the next goal is computed from."""
        gx, gy, gz, ax, ay, az = data.sensordata[self._sensors].tolist()
        nx, ny, nz, mx, my, mz = self._noise[self._reads]
        self._reads += 1
        if not math.isfinite(gx + gy + gz + ax + ay + az):  # a NaN or an infinity anywhere
            self.reading = ImuReading.lost()  # a reading the controller ignores, as deploy's lost one
            return
        # The counts of devices.gyro_dps_to_counts / accel_g_to_counts (round half to even, 10 bits)
        # and back to SI as devices' converters do, written out: it runs every tick of every run.
        g, a, c = GYRO_COUNTS_PER_DPS, ACCEL_COUNTS_PER_G, SENSOR_CENTRE
        grav, deg, rad = darwin.GRAVITY, math.degrees, math.radians
        counts = (
            round(c + (deg(gx) + nx) * g),
            round(c + (deg(gy) + ny) * g),
            round(c + (deg(gz) + nz) * g),
            round(c + (ax / grav + mx) * a),
            round(c + (ay / grav + my) * a),
            round(c + (az / grav + mz) * a),
        )
        kx, ky, kz, lx, ly, lz = (0 if n < 0 else 1023 if n > 1023 else n for n in counts)
        self.reading = ImuReading(
            (rad((kx - c) / g), rad((ky - c) / g), rad((kz - c) / g)),
            ((lx - c) / a, (ly - c) / a, (lz - c) / a),
        )


def _sensor_slice(model: mujoco.MjModel, name: str) -> slice:
    sensor = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, name)
    adr = int(model.sensor_adr[sensor])
    return slice(adr, adr + int(model.sensor_dim[sensor]))


def servo_commands(targets: np.ndarray, n_ticks: int, delay_ticks: int) -> np.ndarray:
    """(n_ticks, 20) what the servos act on at each tick: the goals (the last one held after the gait)
    quantised to the MX-28's 12-bit ticks and delayed by the bus (model card, "Servo model").

    The goal sent at tick k reaches the motor ``delay_ticks`` ticks later (the first goal is held
    until then, as the robot stands in it before the walk); the goal register holds whole ticks.
    """
    targets = np.asarray(targets, dtype=float)
    rows = np.clip(np.arange(n_ticks) - delay_ticks, 0, len(targets) - 1)
    return darwin.ticks_to_angle(darwin.angle_to_ticks(targets))[rows]


def _push_ticks(variant: ModelVariant, n_gait: int, ts: float) -> tuple[int, int, np.ndarray]:
    """(first tick, tick after the last, force (3,)) of the variant's push; (-1, -1, 0) if none."""
    push = variant.push
    if push is None:
        return -1, -1, np.zeros(3)
    start = round(push.at * (n_gait - 1))
    return start, start + max(1, round(push.duration / ts)), np.asarray(push.force)


def kinematic_playback(gait: Gait, variant: ModelVariant | None = None) -> BodyPoses:
    """The planned walk's body poses: joints at ``gait.q``, the stance foot flat at its planned ankle.

    In double support (stance 0) the foot of the nearest single-support phase is pinned. This is what
    the controller intends, with no dynamics: the UI's "planned" playback, and the IK's check against
    the model's own forward kinematics.
    """
    robot = robot_for(ModelVariant() if variant is None else variant)
    pos, quat = _bodies_on_unmoved_torso(robot, np.asarray(gait.q, dtype=float))
    base_pos, base_quat = _pinned_base(robot, gait, pos, quat)
    world_pos, world_quat = _in_world(base_pos, base_quat, pos, quat)
    return BodyPoses(t=np.asarray(gait.t, dtype=float), pos=world_pos, quat=world_quat)


def _bodies_on_unmoved_torso(robot: LoadedRobot, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(n, nbody, 3) positions and (n, nbody, 4) wxyz orientations of every body for joint angles
    ``q`` (n, 20), the torso where ``qpos0`` puts it and unrotated (forward kinematics per tick)."""
    model = robot.model
    data = mujoco.MjData(model)
    n = len(q)
    rows = np.tile(model.qpos0, (n, 1))
    rows[:, 3:7] = (1.0, 0.0, 0.0, 0.0)
    rows[:, robot.qpos_adr] = q
    nb = model.nbody - 1
    pos = np.zeros((n, nb, 3))
    quat = np.zeros((n, nb, 4))
    qpos, xpos, xquat, kinematics = data.qpos, data.xpos[1:], data.xquat[1:], mujoco.mj_kinematics
    for i in range(n):
        qpos[:] = rows[i]
        kinematics(model, data)
        pos[i] = xpos
        quat[i] = xquat
    return pos, quat


def _pinned_base(
    robot: LoadedRobot, gait: Gait, pos: np.ndarray, quat: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) position and (n, 4) wxyz orientation of the torso frame (world) that puts the pinned
    stance foot flat at its planned ankle, from the bodies' poses on the unmoved torso."""
    n = len(gait.t)
    stance = _pinned_foot(np.asarray(gait.stance))
    ankle_planned = np.where(
        (stance > 0)[:, None], np.asarray(gait.left_ankle, float), np.asarray(gait.right_ankle, float)
    )
    foot_idx = np.where(stance > 0, robot.foot_body[0], robot.foot_body[1]) - 1
    rows = np.arange(n)
    base_quat = quat[rows, foot_idx] * np.array([1.0, -1.0, -1.0, -1.0])  # inverse of the foot's rotation
    base_rot = quaternion.to_matrix(base_quat)
    base_pos = ankle_planned - np.einsum("nij,nj->ni", base_rot, pos[rows, foot_idx])
    return base_pos, base_quat


def _in_world(
    base_pos: np.ndarray, base_quat: np.ndarray, pos: np.ndarray, quat: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Body poses (n, b, 3) / (n, b, 4) given in the torso frame moved to (n, 3) / (n, 4) in the world."""
    world_pos = base_pos[:, None, :] + np.einsum("nij,nbj->nbi", quaternion.to_matrix(base_quat), pos)
    return world_pos, quaternion.multiply(base_quat[:, None, :], quat)


def planned_torque(gait: Gait, variant: ModelVariant | None = None) -> np.ndarray:
    """(n, 20) joint torques the planned motion needs (inverse dynamics of :func:`kinematic_playback`); N·m.

    Velocities and accelerations by finite differences of the pinned-foot motion; ``mj_inverse`` with
    constraints off gives the generalised forces, and the six the free base would need are supplied
    by the ground through the supporting foot (both feet in double support, least-norm split):
    solve ``J_baseᵀ λ = f_base`` for the feet's wrench λ, then ``τ = f_joints − J_jointsᵀ λ``.
    Back-EMF damping is included (the servo must overcome it); friction is not.
    """
    variant = ModelVariant() if variant is None else variant
    robot = robot_for(variant)
    model = robot.model
    n = len(gait.t)
    if n < 3:
        return np.zeros((n, darwin.NUM_JOINTS))
    pos, quat = _bodies_on_unmoved_torso(robot, np.asarray(gait.q, dtype=float))
    base_pos, base_quat = _pinned_base(robot, gait, pos, quat)
    torso = slice(robot.torso - 1, robot.torso)  # only the torso's pose: the free joint's qpos
    torso_pos, torso_quat = _in_world(base_pos, base_quat, pos[:, torso], quat[:, torso])
    qpos = np.zeros((n, model.nq))
    qpos[:, :3] = torso_pos[:, 0]
    qpos[:, 3:7] = torso_quat[:, 0]
    qpos[:, robot.qpos_adr] = gait.q
    dt = float(gait.t[1] - gait.t[0])
    qvel = np.zeros((n, model.nv))
    differentiate = mujoco.mj_differentiatePos
    for i in range(1, n):
        differentiate(model, qvel[i], dt, qpos[i - 1], qpos[i])
    qvel[0] = qvel[1]
    qacc = np.gradient(qvel, dt, axis=0)
    inverse_model = robot.inverse_model
    data = mujoco.MjData(inverse_model)
    stance = np.asarray(gait.stance)
    double = np.asarray(gait.double_support, dtype=bool) | (stance == 0)
    dof = robot.dof_adr
    forces = np.zeros((n, model.nv))
    jac = np.zeros((n, 12, model.nv))  # rows: left foot (force, torque), right foot; zero if unloaded
    left_loaded = (double | (stance > 0)).tolist()
    right_loaded = (double | (stance < 0)).tolist()
    left, right = (int(b) for b in robot.foot_body)
    data_qpos, data_qvel, data_qacc, qfrc_inverse = data.qpos, data.qvel, data.qacc, data.qfrc_inverse
    inverse, jac_body = mujoco.mj_inverse, mujoco.mj_jacBody
    for i in range(n):
        data_qpos[:] = qpos[i]
        data_qvel[:] = qvel[i]
        data_qacc[:] = qacc[i]
        inverse(inverse_model, data)
        forces[i] = qfrc_inverse
        jac_i = jac[i]  # mj_jacBody writes straight into this tick's rows
        if left_loaded[i]:
            jac_body(inverse_model, data, jac_i[0:3], jac_i[3:6], left)
        if right_loaded[i]:
            jac_body(inverse_model, data, jac_i[6:9], jac_i[9:12], right)
    f_base = forces[:, :6]
    f_joint = forces[:, dof]
    # Least-norm wrench: λ = A (Aᵀ A)⁻¹ f with A = J_base (12 × 6), zero rows for an unloaded foot.
    a = jac[:, :, :6]
    gram = np.einsum("nki,nkj->nij", a, a)
    wrench = np.einsum("nki,ni->nk", a, np.linalg.solve(gram, f_base[..., None])[..., 0])
    tau = f_joint - np.einsum("nkj,nk->nj", jac[:, :, dof], wrench)
    return tau


def _pinned_foot(stance: np.ndarray) -> np.ndarray:
    """Stance side per tick with double support (0) filled from the nearest single-support tick."""
    idx = np.flatnonzero(stance != 0)
    if idx.size == 0:
        return np.ones_like(stance)
    nearest = idx[np.clip(np.searchsorted(idx, np.arange(len(stance))), 0, idx.size - 1)]
    before = idx[np.clip(np.searchsorted(idx, np.arange(len(stance))) - 1, 0, idx.size - 1)]
    pick = np.where(
        np.abs(before - np.arange(len(stance))) < np.abs(nearest - np.arange(len(stance))), before, nearest
    )
    return stance[pick]
