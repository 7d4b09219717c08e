"""Leg IK (thesis §3.2, App. C) pinned by an independent forward kinematics.

The FK below is built only from ``darwin.JOINTS`` (each servo's + axis) and the joint origins of
facts/darwin-op-model.md §1.2 (hip 0.037 lateral, thigh 0.093, shin 0.093), rotating each link by
Rodrigues' formula about the servo axis by the servo angle. Nothing is shared with ``tuner.gait.ik``,
so a sign slip anywhere (servo mapping, roll/pitch order, left/right) moves a point here.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from tuner import darwin
from tuner.gait import ik

HIP_IN_TORSO = (-0.005, 0.037, -0.1222)
_CHAIN = ("hip_yaw", "hip_roll", "hip_pitch", "knee", "ankle_pitch", "ankle_roll")
_OFFSET = {
    "hip_yaw": None,
    "hip_roll": (0, 0, 0),
    "hip_pitch": (0, 0, 0),
    "knee": (0, 0, -0.093),
    "ankle_pitch": (0, 0, -0.093),
    "ankle_roll": (0, 0, 0),
}


def _rodrigues(axis: tuple[float, float, float], angle: float) -> np.ndarray:
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]], dtype=float)
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def leg_fk(q: np.ndarray, side: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Hip centre, ankle centre and sole rotation of one leg in the torso frame, from servo angles (20,)."""
    prefix = "l_" if side > 0 else "r_"
    rot, pos = np.eye(3), np.zeros(3)
    hip = np.array([HIP_IN_TORSO[0], side * HIP_IN_TORSO[1], HIP_IN_TORSO[2]])
    for name in _CHAIN:
        joint = darwin.JOINTS[darwin.JOINT_INDEX[prefix + name]]
        pos = hip if _OFFSET[name] is None else pos + rot @ np.array(_OFFSET[name])
        rot = rot @ _rodrigues(joint.axis, q[darwin.JOINT_INDEX[prefix + name]])
    return hip, pos, rot


def in_stance_frame(q: np.ndarray, stance: int) -> dict[str, np.ndarray]:
    """Pin the stance sole flat at the origin: torso rotation, stance hip, pelvis, swing ankle and sole."""
    hip_s, ankle_s, sole_s = leg_fk(q, stance)
    hip_w, ankle_w, sole_w = leg_fk(q, -stance)
    torso = sole_s.T
    return {
        "torso": torso,
        "stance_hip": torso @ (hip_s - ankle_s),
        "pelvis": torso @ (0.5 * (hip_s + hip_w) - ankle_s),
        "swing_ankle": torso @ (ankle_w - ankle_s),
        "swing_sole": torso @ sole_w,
    }


def torso_pitch_roll_yaw(r: np.ndarray) -> tuple[float, float, float]:
    """Z-Y-X angles of a rotation: pitch (forward lean > 0), roll, yaw; rad."""
    return (
        float(np.arctan2(-r[2, 0], np.hypot(r[0, 0], r[1, 0]))),
        float(np.arctan2(r[2, 1], r[2, 2])),
        float(np.arctan2(r[1, 0], r[0, 0])),
    )


def _solve_one(stance, pelvis, swing, knee, pitch, hip_yaw="zero"):
    return ik.solve(
        stance, np.array([pelvis]), np.array([swing]), np.array([knee]), np.array([pitch]), hip_yaw
    )


targets = st.tuples(
    st.sampled_from([1, -1]),
    st.floats(-0.03, 0.03),
    st.floats(-0.025, 0.025),  # pelvis over the stance ankle (y toward the swing foot)
    st.floats(-0.07, 0.07),
    st.floats(0.055, 0.095),
    st.floats(0.0, 0.04),  # swing ankle
    st.floats(np.radians(30), np.radians(70)),
    st.floats(np.radians(-10), np.radians(20)),
    st.sampled_from(["zero", "level"]),
)


@settings(max_examples=200, deadline=None)
@given(targets)
def test_fk_of_the_ik_returns_every_commanded_quantity(target):
    stance, px, py, sx, sy, sz, knee, pitch, hip_yaw = target
    pelvis = (px, -stance * py)
    swing = (sx, -stance * sy, sz)
    sol = _solve_one(stance, pelvis, swing, knee, pitch, hip_yaw)
    assume(not np.any(sol.limit_excess) and sol.swing_shortfall[0] == 0)  # a reachable target
    assert sol.stance_shortfall[0] == 0 and sol.leg_margin[0] >= 0
    fk = in_stance_frame(sol.q[0], stance)
    # Stance hip at the commanded pelvis ± l (Eq. 3.10), at the pendulum height h_p (Eq. 3.6).
    hip_cmd = np.array([pelvis[0], pelvis[1] + stance * darwin.HIP_HALF_WIDTH])
    np.testing.assert_allclose(fk["stance_hip"][:2], hip_cmd, atol=1e-12)
    np.testing.assert_allclose(
        np.linalg.norm(fk["stance_hip"]), 2 * darwin.LEG_LINK * np.cos(knee / 2), atol=1e-12
    )
    np.testing.assert_allclose(fk["stance_hip"], sol.stance_hip[0], atol=1e-12)
    np.testing.assert_allclose(fk["pelvis"], sol.pelvis[0], atol=1e-12)
    # Body: pitch θbp, roll 0 (Eq. 3.22–3.24, 3.42); yaw is small with the hip yaw at 0, none when levelled.
    p, r, y = torso_pitch_roll_yaw(fk["torso"])
    assert p == pytest.approx(pitch, abs=1e-12) and r == pytest.approx(0.0, abs=1e-12)
    assert abs(y) < np.radians(15.0) if hip_yaw == "zero" else abs(y) < 1e-12
    np.testing.assert_allclose(fk["torso"], sol.torso_rotation[0], atol=1e-12)
    # Swing ankle where commanded (Eq. 3.27) with the sole flat (Eq. 3.34).
    np.testing.assert_allclose(fk["swing_ankle"], swing, atol=1e-12)
    np.testing.assert_allclose(fk["swing_sole"][:, 2], [0, 0, 1], atol=1e-12)
    if hip_yaw == "level":
        np.testing.assert_allclose(fk["swing_sole"], np.eye(3), atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(targets)
def test_left_and_right_stance_are_mirror_images(target):
    """Mirroring in the xz plane swaps the legs; DARwIn's mirrored servo axes negate every leg servo."""
    _, px, py, sx, sy, sz, knee, pitch, hip_yaw = target
    left = _solve_one(1, (px, -py), (sx, -sy, sz), knee, pitch, hip_yaw).q[0]
    right = _solve_one(-1, (px, py), (sx, sy, sz), knee, pitch, hip_yaw).q[0]
    for key in ik.LEG_JOINT_KEYS:
        assert left[darwin.JOINT_INDEX["l_" + key]] == pytest.approx(
            -right[darwin.JOINT_INDEX["r_" + key]], abs=1e-12
        )
        assert left[darwin.JOINT_INDEX["r_" + key]] == pytest.approx(
            -right[darwin.JOINT_INDEX["l_" + key]], abs=1e-12
        )


def test_upright_straight_legs_are_the_servo_zero_pose():
    """Straight knees, upright body, feet under the hips: leg servos at 0, upper body at the walk pose."""
    sol = _solve_one(1, (0.0, -darwin.HIP_HALF_WIDTH), (0.0, -darwin.STANCE_WIDTH, 0.0), 0.0, 0.0)
    for side in ("l_", "r_"):
        for key in ik.LEG_JOINT_KEYS:
            assert sol.q[0, darwin.JOINT_INDEX[side + key]] == pytest.approx(0.0, abs=1e-7)
    for name, angle in darwin.WALK_POSE_UPPER_BODY.items():
        assert sol.q[0, darwin.JOINT_INDEX[name]] == angle


def test_servo_signs_follow_the_joint_meaning():
    """facts §1.2: knee flexion is +servo on the right, −servo on the left; a foot ahead flexes the hip."""
    sol = _solve_one(1, (0.0, -0.03), (0.05, -0.074, 0.02), np.radians(40), 0.0)
    q = sol.q[0]
    assert q[darwin.JOINT_INDEX["r_knee"]] > 0.3 and q[darwin.JOINT_INDEX["l_knee"]] < -0.3
    # Hip flexion is negative about +y: the right hip servo (+y) goes negative, the left (−y) positive.
    assert q[darwin.JOINT_INDEX["r_hip_pitch"]] < -0.3
    assert q[darwin.JOINT_INDEX["l_hip_pitch"]] > 0.2


def test_out_of_reach_targets_are_clamped_reported_and_never_nan():
    n = 4
    sol = ik.solve(
        1,
        np.array([[0.3, 0.0], [0.0, -0.35], [0.0, 0.0], [0.0, 0.0]]),
        np.array([[0.0, -0.074, 0.0], [0.0, -0.074, 0.0], [0.3, -0.074, 0.0], [0.0, -0.074, 0.25]]),
        np.full(n, np.radians(40)),
        np.zeros(n),
    )
    assert np.all(np.isfinite(sol.q)) and np.all(np.isfinite(sol.pelvis))
    assert sol.stance_shortfall[0] > 0.1 and sol.stance_shortfall[1] > 0.1
    assert sol.swing_shortfall[2] > 0.05
    assert np.all(sol.q >= darwin.LOWER_LIMITS) and np.all(sol.q <= darwin.UPPER_LIMITS)
    assert sol.leg_margin[2] < 0 and sol.limit_excess[:2].max() > 0  # a 90° ankle roll is past its limit


def test_body_pitch_re_derived_from_a_leg_is_the_commanded_pitch():
    """Eq. 3.42 rearranged on the leg that stands: it returns the θbp the leg was solved for."""
    for hip_yaw in ("zero", "level"):
        sol = _solve_one(-1, (0.01, 0.02), (0.03, 0.07, 0.0), np.radians(45), np.radians(12), hip_yaw)
        assert ik.body_pitch_of_leg(ik.leg_angles(sol.q[0], -1)) == pytest.approx(np.radians(12), abs=1e-12)
        # The swing leg, its sole flat on the floor, implies the same torso pitch.
        assert ik.body_pitch_of_leg(ik.leg_angles(sol.q[0], 1)) == pytest.approx(np.radians(12), abs=1e-12)


def test_pendulum_height_is_the_law_of_cosines():
    knee = np.radians(40)
    a = darwin.LEG_LINK
    assert ik.pendulum_height(knee) == pytest.approx(np.sqrt(2 * a * a * (1 - np.cos(np.pi - knee))))
    assert ik.pendulum_height(knee) == pytest.approx(0.1748, abs=5e-5)
