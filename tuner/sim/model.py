"""The DARwIn-OP MuJoCo model: load it with a servo/contact variant, place it, describe its shapes.

``tuner/models/darwin_op/scene.xml`` is the one model (README.md there is its card). Its servo figures
(stiffness, torque clip, back-EMF damping, armature, friction, per joint) and the torso's centre of
mass come from a robot profile (:mod:`tuner.profile`, derived from each servo's P gain and the
MX-28's motor and firmware), and a gait's verdict depends on them (DESIGN.md §4), so
:func:`load_model` rewrites them from a :class:`ModelVariant` (a profile and its perturbations) after
compiling: the simulation can vary them per run without touching the XML. :func:`body_geometry`
hands the UI and the recording plain numpy shapes so they never touch an ``MjModel``.

Joint order: the actuators are in Dynamixel ID order 1..20 (``ctrl = q``), but ``qpos`` cannot be
— a kinematic tree lists each limb's joints together — so use :func:`joint_qpos_adr` /
:func:`joint_dof_adr` to read or write joint values in ID order.
"""

from __future__ import annotations

import copy
import functools
import math
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np

from tuner import darwin
from tuner.errors import ParameterError, TunerError
from tuner.profile import LATERAL_IDS, SAGITTAL_IDS, RobotProfile

MODEL_DIR = Path(__file__).resolve().parents[1] / "models" / "darwin_op"
"""Folder of the MJCF files and the model card."""
SCENE_XML = MODEL_DIR / "scene.xml"
"""The robot on a floor: what the simulation loads."""
ROBOT_XML = MODEL_DIR / "darwin_op.xml"
"""The robot alone (included by :data:`SCENE_XML`)."""

BODY_NAMES: tuple[str, ...] = (
    "torso",
    "r_shoulder_link",
    "r_upper_arm",
    "r_forearm",
    "l_shoulder_link",
    "l_upper_arm",
    "l_forearm",
    "r_hip_yaw_link",
    "r_hip_roll_link",
    "r_thigh",
    "r_shin",
    "r_ankle_link",
    "r_foot",
    "l_hip_yaw_link",
    "l_hip_roll_link",
    "l_thigh",
    "l_shin",
    "l_ankle_link",
    "l_foot",
    "neck",
    "head",
)
"""Every robot body in MuJoCo body-id order: ``BODY_NAMES[i]`` is body id ``i + 1`` (0 is the world),
so ``data.xpos[1:]`` / ``data.xquat[1:]`` are the body poses in this order."""


class ModelError(TunerError):
    """The MJCF model is missing, does not compile, or holds something this code cannot describe."""


@dataclass(frozen=True)
class Push:
    """A shove on the torso during the walk: a constant force for a short time (``xfrc_applied``)."""

    at: float
    """When it starts, as a fraction of the gait's duration (0.5 = mid-walk); dimensionless."""
    force: tuple[float, float, float]
    """Force at the torso's centre of mass, world frame (x forward, y left, z up); N."""
    duration: float
    """How long the force acts; s. The impulse is ``force × duration`` (N·s)."""

    def __post_init__(self) -> None:
        force = tuple(float(v) for v in self.force)
        if len(force) != 3 or not all(math.isfinite(v) for v in force):
            raise ParameterError("push.force", self.force, "3 finite values (N)")
        if not (math.isfinite(self.at) and 0.0 <= self.at <= 1.0):
            raise ParameterError("push.at", self.at, "a fraction of the gait's duration within [0, 1]")
        if not (math.isfinite(self.duration) and self.duration > 0):
            raise ParameterError("push.duration", self.duration, "a duration > 0 (s)")
        object.__setattr__(self, "force", force)


@dataclass(frozen=True)
class ModelVariant:
    """One plausible robot (a profile, scaled within its ranges) and what happens to it during a run.

    The servo figures come from ``profile`` (:class:`~tuner.profile.RobotProfile`: per joint, derived
    from the P gain the robot runs at); the scales and offsets here are the perturbations a
    robustness check draws from the profile's ranges (:func:`tuner.sim.robustness.perturbation_set`).
    """

    profile: RobotProfile = field(default_factory=RobotProfile.default)
    """The robot: gains and servo, mass and bus figures."""
    stiffness_scale: float = 1.0
    """Multiplies every joint's stiffness; dimensionless."""
    sagittal_stiffness_scale: float = 1.0
    """Further multiplies the leg pitch joints' stiffness (hip pitch, knee, ankle pitch); dimensionless."""
    lateral_stiffness_scale: float = 1.0
    """Further multiplies the leg roll joints' stiffness (hip roll, ankle roll); dimensionless."""
    floor_friction: float | None = None
    """Sliding friction coefficient of every contact; None = the profile's nominal; dimensionless."""
    torso_com_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Shift of the torso's centre of mass from the profile's, torso frame (x fwd, y left, z up); m."""
    extra_delay_ticks: int = 0
    """Control ticks of bus delay on top of the profile's; count."""
    push: Push | None = None
    """A shove on the torso during the walk, if any."""
    name: str = "nominal"
    """Label for reports."""

    def __post_init__(self) -> None:
        for name in ("stiffness_scale", "sagittal_stiffness_scale", "lateral_stiffness_scale"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ParameterError(name, value, "a finite value > 0")
        if self.floor_friction is not None and not (
            math.isfinite(self.floor_friction) and self.floor_friction > 0
        ):
            raise ParameterError("floor_friction", self.floor_friction, "a finite value > 0, or None")
        offset = tuple(float(v) for v in self.torso_com_offset)
        if len(offset) != 3 or not all(math.isfinite(v) and abs(v) <= 0.05 for v in offset):
            raise ParameterError("torso_com_offset", self.torso_com_offset, "3 finite values within ±0.05 m")
        object.__setattr__(self, "torso_com_offset", offset)
        if not (isinstance(self.extra_delay_ticks, int) and 0 <= self.extra_delay_ticks <= 10):
            raise ParameterError("extra_delay_ticks", self.extra_delay_ticks, "an int within 0..10")

    @property
    def friction(self) -> float:
        """The floor friction this run uses; dimensionless."""
        return self.profile.floor.friction.value if self.floor_friction is None else self.floor_friction

    @property
    def delay_ticks(self) -> int:
        """Control ticks between a goal and the servo acting on it (profile + extra); count."""
        return round(self.profile.bus.delay_ticks.value) + self.extra_delay_ticks

    @property
    def kp(self) -> np.ndarray:
        """(20,) stiffness of each joint's P term in ID order, with the scales applied; N·m/rad."""
        kp = self.profile.servo_arrays()["kp"] * self.stiffness_scale
        kp[_indices(SAGITTAL_IDS)] *= self.sagittal_stiffness_scale
        kp[_indices(LATERAL_IDS)] *= self.lateral_stiffness_scale
        return kp


def _indices(servo_ids: tuple[int, ...]) -> list[int]:
    return [i - 1 for i in servo_ids]


@dataclass(frozen=True)
class GeomPrimitive:
    """One shape of a body, in the body's frame, in MuJoCo's size convention."""

    kind: str
    """"box" | "capsule" | "sphere" | "cylinder"."""
    size: np.ndarray
    """(3,) box: half-sizes; capsule/cylinder: (radius, half-length of the axis along local z, 0);
    sphere: (radius, 0, 0); m."""
    pos: np.ndarray
    """(3,) centre in the body frame; m."""
    quat: np.ndarray
    """(4,) orientation in the body frame, wxyz; dimensionless."""
    rgba: np.ndarray
    """(4,) colour, each 0..1; dimensionless."""


@dataclass(frozen=True)
class BodyGeometry:
    """A body's shapes (its visual geoms, or its collision geoms if it has no visual ones)."""

    name: str
    """Body name (see :data:`BODY_NAMES`)."""
    geoms: tuple[GeomPrimitive, ...]
    """Its shapes in its own frame."""


_GEOM_KINDS = {
    mujoco.mjtGeom.mjGEOM_BOX: "box",
    mujoco.mjtGeom.mjGEOM_CAPSULE: "capsule",
    mujoco.mjtGeom.mjGEOM_SPHERE: "sphere",
    mujoco.mjtGeom.mjGEOM_CYLINDER: "cylinder",
}
VISUAL_GROUP = 2
"""Geom group of the visual shapes (Menagerie convention; collision shapes are group 3)."""


@functools.cache
def _compiled(path: Path) -> mujoco.MjModel:
    """The compiled model, parsed once per process (a copy is ~10× cheaper than a compile)."""
    try:
        return mujoco.MjModel.from_xml_path(str(path))
    except ValueError as exc:
        raise ModelError(f"cannot load the MuJoCo model {path}: {exc}") from exc


def load_model(variant: ModelVariant | None = None, path: Path = SCENE_XML) -> mujoco.MjModel:
    """A fresh ``MjModel`` of the scene with ``variant`` applied to the servo and contact figures.

    The XML's own figures are the shipped profile's nominal ones (a test keeps them equal); the variant
    is written into the compiled arrays, so each call costs a model copy (~3 ms), not a compile.
    """
    variant = ModelVariant() if variant is None else variant
    model = copy.copy(_compiled(Path(path)))
    servo = variant.profile.servo_arrays()
    kp = variant.kp
    actuators = joint_actuator_ids(model)
    model.actuator_gainprm[actuators, 0] = kp
    model.actuator_biasprm[actuators, :3] = np.stack([np.zeros_like(kp), -kp, np.zeros_like(kp)], axis=1)
    model.actuator_forcelimited[actuators] = 1
    model.actuator_forcerange[actuators] = np.stack([-servo["force_limit"], servo["force_limit"]], axis=1)
    dofs = joint_dof_adr(model)
    model.dof_damping[dofs] = servo["damping"]
    model.dof_armature[dofs] = servo["armature"]
    model.dof_frictionloss[dofs] = servo["frictionloss"]
    colliding = (model.geom_contype != 0) | (model.geom_conaffinity != 0)
    model.geom_friction[colliding, 0] = variant.friction
    torso = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, darwin.TORSO_BODY)
    model.body_ipos[torso] = variant.profile.torso_com() + np.asarray(variant.torso_com_offset)
    # Armature and inertia feed the constraint scaling (dof_invweight0, ...): recompute those.
    mujoco.mj_setConst(model, mujoco.MjData(model))
    return model


def _ids(model: mujoco.MjModel, kind: mujoco.mjtObj, names: tuple[str, ...]) -> np.ndarray:
    ids = np.array([mujoco.mj_name2id(model, kind, n) for n in names], dtype=np.int64)
    missing = [n for n, i in zip(names, ids, strict=True) if i < 0]
    if missing:
        raise ModelError(f"the model has no {kind.name[6:].lower()} named {missing}; expected {names}")
    return ids


def joint_actuator_ids(model: mujoco.MjModel) -> np.ndarray:
    """(20,) actuator ids in Dynamixel ID order (``0..19`` for our model); dimensionless."""
    return _ids(model, mujoco.mjtObj.mjOBJ_ACTUATOR, darwin.JOINT_NAMES)


def joint_qpos_adr(model: mujoco.MjModel) -> np.ndarray:
    """(20,) ``qpos`` addresses of the servo joints in Dynamixel ID order; dimensionless."""
    return model.jnt_qposadr[_ids(model, mujoco.mjtObj.mjOBJ_JOINT, darwin.JOINT_NAMES)].astype(np.int64)


def joint_dof_adr(model: mujoco.MjModel) -> np.ndarray:
    """(20,) ``qvel``/``qfrc`` addresses of the servo joints in Dynamixel ID order; dimensionless."""
    return model.jnt_dofadr[_ids(model, mujoco.mjtObj.mjOBJ_JOINT, darwin.JOINT_NAMES)].astype(np.int64)


def standing_qpos(model: mujoco.MjModel, joint_angles: np.ndarray) -> np.ndarray:
    """Full ``qpos`` for servo angles ``joint_angles`` (ID order) with both soles flat on the floor.

    The torso is turned so that the mean sole orientation is level and aligned with the world axes,
    and moved so that the sole centres' midpoint is at the world origin (DESIGN.md §2, frame N) and
    the lower sole touches z = 0. A gait's first pose has both feet flat and level, so both touch.
    """
    q = np.asarray(joint_angles, dtype=float)
    if q.shape != (darwin.NUM_JOINTS,) or not np.all(np.isfinite(q)):
        raise ParameterError("joint_angles", q.shape, f"{darwin.NUM_JOINTS} finite servo angles (rad)")
    data = mujoco.MjData(model)
    qpos = model.qpos0.copy()
    qpos[joint_qpos_adr(model)] = q
    qpos[:7] = (0, 0, 0, 1, 0, 0, 0)
    sites = _ids(model, mujoco.mjtObj.mjOBJ_SITE, tuple(darwin.SOLE_SITES.values()))
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    # Torso-from-sole rotation, averaged over both feet and re-orthonormalised.
    u, _, vt = np.linalg.svd(data.site_xmat[sites].reshape(-1, 3, 3).sum(axis=0))
    sole_in_torso = u @ vt
    torso_quat = np.zeros(4)
    mujoco.mju_mat2Quat(torso_quat, sole_in_torso.T.ravel())
    data.qpos[3:7] = torso_quat
    mujoco.mj_kinematics(model, data)
    soles = data.site_xpos[sites]
    data.qpos[:3] = (-soles[:, 0].mean(), -soles[:, 1].mean(), -soles[:, 2].min())
    return data.qpos.copy()


def body_geometry(model: mujoco.MjModel) -> tuple[BodyGeometry, ...]:
    """Every robot body's shapes (visual geoms preferred), in :data:`BODY_NAMES` order, as numpy data."""
    bodies = []
    for body in range(1, model.nbody):
        geoms = np.flatnonzero(model.geom_bodyid == body)
        visual = geoms[model.geom_group[geoms] == VISUAL_GROUP]
        primitives = []
        for g in visual if visual.size else geoms:
            kind = _GEOM_KINDS.get(int(model.geom_type[g]))
            if kind is None:
                raise ModelError(
                    f"geom {g} of body {model.body(body).name!r} has type {model.geom_type[g]}; "
                    f"only {sorted(_GEOM_KINDS.values())} can be described"
                )
            mat = int(model.geom_matid[g])
            rgba = model.mat_rgba[mat] if mat >= 0 else model.geom_rgba[g]
            primitives.append(
                GeomPrimitive(
                    kind=kind,
                    size=model.geom_size[g].copy(),
                    pos=model.geom_pos[g].copy(),
                    quat=model.geom_quat[g].copy(),
                    rgba=np.array(rgba, dtype=float),
                )
            )
        bodies.append(BodyGeometry(name=model.body(body).name, geoms=tuple(primitives)))
    return tuple(bodies)
