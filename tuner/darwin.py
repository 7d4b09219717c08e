"""DARwIn-OP constants: dimensions, joints (by Dynamixel ID), limits and angle <-> servo ticks.

Every figure is from ``shared/facts/darwin-op-model.md`` (§1–§4) or the thesis (§3.2). Joint angles
are **servo angles** (DESIGN.md §2): increasing angle = increasing servo value, 0 rad = tick 2048,
for every joint alike; the MuJoCo model's qpos uses the same coordinates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# --- Leg and foot geometry (thesis §3.2, facts §1.3, §3.1) -------------------------------------
THIGH_LENGTH = 0.093
"""Hip pitch axis to knee axis, thesis ``a``; m."""
SHIN_LENGTH = 0.093
"""Knee axis to ankle pitch axis, thesis ``a``; m."""
LEG_LINK = THIGH_LENGTH
"""The thesis' single leg-link length ``a`` (thigh = shin); m."""
HIP_HALF_WIDTH = 0.037
"""Half the hip spacing, thesis ``l``; m."""
STANCE_WIDTH = 2 * HIP_HALF_WIDTH
"""Feet apart under the hips, thesis ``s_w`` = 0.074; m."""
ANKLE_TO_SOLE = 0.0335
"""Ankle axes to the sole; m."""
FOOT_LENGTH = 0.104
"""Sole length along x, thesis ``f_l``; m."""
FOOT_WIDTH = 0.066
"""Sole width along y, thesis ``f_w``; m."""
FOOT_FRONT = 0.052
"""Ankle axis to the front edge of the sole; m."""
FOOT_BACK = FOOT_LENGTH - FOOT_FRONT
"""Ankle axis to the heel edge of the sole; m."""
FOOT_INNER = 0.022
"""Ankle axis to the inner (medial) edge of the sole; m."""
FOOT_OUTER = FOOT_WIDTH - FOOT_INNER
"""Ankle axis to the outer (lateral) edge of the sole; m."""
HIP_BELOW_TORSO = 0.1222
"""Hip joint centre below the torso origin T; m."""
HIP_BEHIND_TORSO = 0.005
"""Hip joint centre behind the torso origin T; m."""
MASS = 2.93
"""Whole-robot mass used by the controller (thesis §3.2; the model sums to 2.925); kg."""
GRAVITY = 9.81
"""Gravitational acceleration; m/s²."""

# --- Servo (MX-28 at 12 V, facts §4) -------------------------------------------------------------
TICKS_PER_TURN = 4096
TICK_CENTRE = 2048
TICK_MAX = 4095
RAD_PER_TICK = 2 * math.pi / TICKS_PER_TURN
STALL_TORQUE = 2.5
"""MX-28 stall torque at 12 V; N·m."""
NO_LOAD_SPEED = 5.76
"""MX-28 no-load speed at 12 V (55 rpm); rad/s."""
CONTROL_PERIOD = 0.008
"""The framework's motion tick (MotionModule::TIME_UNIT); s."""


@dataclass(frozen=True)
class Joint:
    """One servo: its Dynamixel ID, name, servo+ rotation axis (torso frame FLU) and limits."""

    id: int
    name: str
    axis: tuple[float, float, float]
    """Rotation axis for increasing servo value, in the aligned pose, x fwd / y left / z up."""
    lower: float
    """Lower servo-angle limit; rad."""
    upper: float
    """Upper servo-angle limit; rad."""


_D = math.radians
# ROBOTIS limits (facts §1.2, WB-K); the shoulder pitch has none there, Webots' are used.
JOINTS: tuple[Joint, ...] = (
    Joint(1, "r_shoulder_pitch", (0, -1, 0), -3.14, 3.14),
    Joint(2, "l_shoulder_pitch", (0, 1, 0), -3.14, 2.85),
    Joint(3, "r_shoulder_roll", (-1, 0, 0), -1.309, 2.356),
    Joint(4, "l_shoulder_roll", (-1, 0, 0), -2.356, 1.309),
    Joint(5, "r_elbow", (0, -1, 0), -1.658, 1.222),
    Joint(6, "l_elbow", (0, 1, 0), -1.222, 1.658),
    Joint(7, "r_hip_yaw", (0, 0, -1), -2.147, 0.925),
    Joint(8, "l_hip_yaw", (0, 0, -1), -0.925, 2.147),
    Joint(9, "r_hip_roll", (-1, 0, 0), -0.785, 1.030),
    Joint(10, "l_hip_roll", (-1, 0, 0), -1.030, 0.785),
    Joint(11, "r_hip_pitch", (0, 1, 0), -1.745, 0.506),
    Joint(12, "l_hip_pitch", (0, -1, 0), -0.506, 1.745),
    Joint(13, "r_knee", (0, 1, 0), -0.105, 2.269),
    Joint(14, "l_knee", (0, -1, 0), -2.269, 0.105),
    Joint(15, "r_ankle_pitch", (0, -1, 0), -1.257, 1.396),
    Joint(16, "l_ankle_pitch", (0, 1, 0), -1.396, 1.257),
    Joint(17, "r_ankle_roll", (1, 0, 0), -0.768, 1.100),
    Joint(18, "l_ankle_roll", (1, 0, 0), -1.100, 0.768),
    Joint(19, "head_pan", (0, 0, 1), -1.571, 1.571),
    Joint(20, "head_tilt", (0, -1, 0), -0.436, 0.960),
)
NUM_JOINTS = len(JOINTS)
JOINT_NAMES: tuple[str, ...] = tuple(j.name for j in JOINTS)
JOINT_IDS: tuple[int, ...] = tuple(j.id for j in JOINTS)
JOINT_INDEX: dict[str, int] = {j.name: i for i, j in enumerate(JOINTS)}
"""Column of each joint in a ``q`` array (servo order, ID 1..20)."""
LOWER_LIMITS = np.array([j.lower for j in JOINTS])
UPPER_LIMITS = np.array([j.upper for j in JOINTS])

_LEG_JOINT_KINDS = ("hip_yaw", "hip_roll", "hip_pitch", "knee", "ankle_pitch", "ankle_roll")
LEG_JOINTS = {side: tuple(f"{side[0]}_{kind}" for kind in _LEG_JOINT_KINDS) for side in ("right", "left")}
"""Each leg's joints from the torso outward."""

# Arms and head while walking (ROBOTIS Walking init pose, facts §3.3 / bus §4), servo angles.
WALK_POSE_UPPER_BODY: dict[str, float] = {
    "r_shoulder_pitch": _D(-48.345),
    "l_shoulder_pitch": _D(41.313),
    "r_shoulder_roll": _D(-17.873),
    "l_shoulder_roll": _D(17.580),
    "r_elbow": _D(29.300),
    "l_elbow": _D(-29.593),
    "head_pan": 0.0,
    "head_tilt": _D(40.0),
}


def angle_to_ticks(angle_rad: np.ndarray | float) -> np.ndarray:
    """Servo angle (rad) -> goal ticks, 2048 at 0 rad, 4096 per turn (DESIGN.md §2); no offset."""
    return np.rint(TICK_CENTRE + np.asarray(angle_rad) / RAD_PER_TICK).astype(np.int64)


def ticks_to_angle(ticks: np.ndarray | int) -> np.ndarray:
    """Servo ticks -> servo angle (rad); the inverse of :func:`angle_to_ticks` up to rounding."""
    return (np.asarray(ticks, dtype=float) - TICK_CENTRE) * RAD_PER_TICK


# --- MJCF names (tuner/models/darwin_op/; tested against the loaded model in tests/test_model.py) ------
# Joints and actuators are named as JOINT_NAMES (actuators in ID order 1..20).
ROOT_JOINT = "root"
"""The torso's free joint."""
TORSO_BODY = "torso"
"""The free-floating base body; its origin is T (mid-plane, shoulder-axis height)."""
FOOT_BODIES = {"left": "l_foot", "right": "r_foot"}
"""Foot bodies (moved by the ankle roll); origin at the ankle point."""
SOLE_GEOMS = {"left": "l_sole", "right": "r_sole"}
"""The sole collision boxes (FOOT_LENGTH × FOOT_WIDTH)."""
SOLE_SITES = {"left": "l_sole_centre", "right": "r_sole_centre"}
"""Sites at the centre of each sole's bottom face."""
FLOOR_GEOM = "floor"
"""The floor plane (scene.xml)."""
IMU_SITE = "imu"
"""Site of the torso IMU (the CM-730's gyro and accelerometer)."""
GYRO_SENSOR = "gyro"
ACCEL_SENSOR = "accelerometer"
ORIENTATION_SENSOR = "orientation"
"""framequat of the IMU site, wxyz."""
HOME_KEY = "home"
"""Keyframe: every servo at 2048, soles on the floor."""
WALK_READY_KEY = "walk_ready"
"""Keyframe: the default gait's first pose, soles on the floor."""
