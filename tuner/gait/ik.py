"""Leg inverse kinematics of the walking controller (thesis §3.2, App. C), vectorised over samples.

The thesis' strategy, derived here geometrically (errata 7–9: the printed matrices disagree on
signs, so every sign is pinned by a forward-kinematics test instead):

* **Stance leg** (Eq. 3.6–3.21): a pendulum from the stance ankle of length h_p = 2a·cos(θ3/2)
  (the knee θ3 from the knee-flexion controller, Eq. 3.6) whose top is the stance hip; ankle roll
  then ankle pitch point it at the commanded hip position, the hip's height follows from h_p
  (Eq. 3.18). The ankle pitch carries half the knee bend (Eq. 3.7, 3.21).
* **Parallel body** (Eq. 3.22–3.24, 3.42): hip pitch and roll orient the torso so that it has roll 0
  and pitch θbp. With the hip yaw held at 0 (``hip_yaw="zero"``, the thesis, errata 11) a 5-joint leg
  cannot also hold the torso's yaw: it comes out as a by-product, ≈ sin θbp × the leg's roll (up to
  3° relative to the stance foot in the default walk). ``hip_yaw="level"`` uses the sixth joint to
  keep the torso at exactly Ry(θbp).
* **Swing leg** (Eq. 3.25–3.33): hip roll, hip pitch and knee put the swing ankle at p_swing, given the
  torso pose the stance leg made; the swing hip is 2l along the torso's y axis from the stance hip.
* **Parallel foot** (Eq. 3.34–3.41): the two swing ankle joints keep the sole flat (its normal
  vertical); with the hip yaw at 0 its yaw is a by-product (≈ 0 at touch-down in a straight walk),
  with ``"level"`` it is exactly parallel to the stance sole.

Angles are first solved in *canonical* joint coordinates (roll about +x, pitch about +y, yaw about
+z of the link frames, all aligned with the torso in the zero pose; knee flexion > 0, hip flexion < 0)
and then mapped to servo angles by each joint's servo+ axis (:data:`tuner.darwin.JOINTS`) — i.e. by
joint meaning, not by the thesis' local/global numbering (Table 2.1). The CoM trajectory drives the
**pelvis centre**, the midpoint of the two hip joint centres (thesis assumption 1: all mass on the
hip pitch axis); the stance hip is commanded at pelvis ± l·ĵ, so the pelvis itself deviates from its
target by at most l·(1 − cos ψ) and l·sin ψ for the torso yaw ψ.

Nothing here raises or returns NaN: out-of-reach targets are pulled onto the reachable set, joint
angles are clamped to the servo limits, and by how much is returned for the reach report.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tuner import darwin

A = darwin.LEG_LINK
"""Thigh = shin length a; m."""
L = darwin.HIP_HALF_WIDTH
"""Half the hip spacing l; m."""

LEG_JOINT_KEYS = ("hip_yaw", "hip_roll", "hip_pitch", "knee", "ankle_pitch", "ankle_roll")
"""Column order of the canonical leg angles (torso outward)."""
_CANONICAL_AXIS = {
    "hip_yaw": (0, 0, 1),
    "hip_roll": (1, 0, 0),
    "hip_pitch": (0, 1, 0),
    "knee": (0, 1, 0),
    "ankle_pitch": (0, 1, 0),
    "ankle_roll": (1, 0, 0),
}
YAW, ROLL, PITCH, KNEE, ANKLE_PITCH, ANKLE_ROLL = range(6)


def _leg_servo_map(side: int) -> tuple[np.ndarray, np.ndarray]:
    """Columns in ``q`` and servo signs (servo = sign · canonical) of one leg's five IK joints."""
    prefix = "l_" if side > 0 else "r_"
    cols, signs = [], []
    for key in LEG_JOINT_KEYS:
        joint = darwin.JOINTS[darwin.JOINT_INDEX[prefix + key]]
        cols.append(darwin.JOINT_INDEX[prefix + key])
        signs.append(float(np.dot(joint.axis, _CANONICAL_AXIS[key])))
    return np.array(cols), np.array(signs)


_SERVO_MAP = {side: _leg_servo_map(side) for side in (1, -1)}
_UPPER_BODY = np.zeros(darwin.NUM_JOINTS)
for _name, _angle in darwin.WALK_POSE_UPPER_BODY.items():
    _UPPER_BODY[darwin.JOINT_INDEX[_name]] = _angle


def _rotation(angle: np.ndarray, axis: int) -> np.ndarray:
    """Rotations about the coordinate axis ``axis`` (0 = x, 1 = y, 2 = z), (n, 3, 3)."""
    angle = np.asarray(angle, dtype=float)
    c, s = np.cos(angle), np.sin(angle)
    out = np.zeros((*angle.shape, 3, 3))
    i, j = (axis + 1) % 3, (axis + 2) % 3
    out[..., axis, axis] = 1.0
    out[..., i, i] = c
    out[..., j, j] = c
    out[..., i, j] = -s
    out[..., j, i] = s
    return out


def rot_x(angle: np.ndarray) -> np.ndarray:
    """Rotations about x, (n, 3, 3)."""
    return _rotation(angle, 0)


def rot_y(angle: np.ndarray) -> np.ndarray:
    """Rotations about y, (n, 3, 3)."""
    return _rotation(angle, 1)


def rot_z(angle: np.ndarray) -> np.ndarray:
    """Rotations about z, (n, 3, 3)."""
    return _rotation(angle, 2)


def pendulum_height(knee: np.ndarray) -> np.ndarray:
    """Ankle-to-hip distance h_p = sqrt(2a²(1 − cos(π − θ3))) = 2a·cos(θ3/2) (Eq. 3.6); m."""
    return 2.0 * A * np.cos(0.5 * np.asarray(knee))


@dataclass(frozen=True, eq=False)
class LegSolution:
    """Both legs over n samples, in the stance foot frame F (stance ankle at the origin, world axes)."""

    q: np.ndarray
    """Servo angles in ID order, clamped to the limits, (n, 20); rad."""
    torso_rotation: np.ndarray
    """Torso orientation in F, (n, 3, 3) (columns: torso x, y, z axes)."""
    stance_hip: np.ndarray
    """Stance hip joint centre, (n, 3); m."""
    pelvis: np.ndarray
    """Midpoint of the hip joint centres (the point the CoM trajectory drives), (n, 3); m."""
    swing_hip: np.ndarray
    """Swing hip joint centre, (n, 3); m."""
    stance_shortfall: np.ndarray
    """How far the stance hip target lies beyond the pendulum length h_p, (n,) ≥ 0; m."""
    swing_shortfall: np.ndarray
    """How far the swing ankle target lies beyond the stretched leg 2a, (n,) ≥ 0; m."""
    leg_margin: np.ndarray
    """2a minus the longer hip-to-ankle distance of the two legs, (n,); m."""
    limit_excess: np.ndarray
    """How far each servo angle was beyond its limit before clamping, (n, 20) ≥ 0; rad."""


def _ankle_joints(hip_in_foot: np.ndarray, knee: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ankle pitch and roll that point a leg of knee ``knee`` from its sole frame at the hip (Eq. 3.16–3.21).

    With the hip at h = Rx(−θroll)·h_p·(sin φ, 0, cos φ) from the ankle, the roll is atan2(h_y, h_z),
    the lean φ = asin(h_x/h_p) and the ankle pitch −φ − θ3/2 (the ankle takes half the knee bend).
    """
    h_p = np.linalg.norm(hip_in_foot, axis=-1)
    lean = np.arcsin(np.clip(hip_in_foot[:, 0] / np.maximum(h_p, 1e-12), -1.0, 1.0))
    return -lean - 0.5 * knee, np.arctan2(hip_in_foot[:, 1], hip_in_foot[:, 2])


def _hip_joints_zxy(
    m01: np.ndarray, m11: np.ndarray, m21: np.ndarray, m20: np.ndarray, m22: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Hip yaw, hip roll and the summed pitch β of M = Rz(yaw)·Rx(roll)·Ry(β), from the entries of M
    they depend on, (n,) each. The callers write those entries out rather than forming the (n, 3, 3)
    products: on the thousands of points the servo timing solves per plan, the products cost more
    than the rest of the IK (the same arithmetic: the terms they drop are exact zeros)."""
    roll = np.arcsin(np.clip(m21, -1.0, 1.0))
    return np.arctan2(-m01, m11), roll, np.arctan2(-m20, m22)


def stance_leg(
    hip_xy: np.ndarray, knee: np.ndarray, body_pitch: np.ndarray, hip_yaw: str = "zero"
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Canonical stance angles (n, 6), hip position (n, 3), torso rotation (n, 3, 3), shortfall (n,).

    ``hip_xy`` is the commanded stance hip relative to the stance ankle (Eq. 3.10 with the l offset),
    ``knee`` the stance knee flexion θ3 and ``body_pitch`` θbp (Eq. 3.42). ``hip_yaw`` "zero" holds the
    hip yaw at 0 (the torso's yaw is then a by-product); "level" uses it to keep the torso square.
    """
    h_p = pendulum_height(knee)
    rho = np.hypot(hip_xy[:, 0], hip_xy[:, 1])
    shortfall = np.maximum(rho - h_p, 0.0)
    scale = np.where(rho > h_p, h_p / np.maximum(rho, 1e-12), 1.0)
    hx, hy = hip_xy[:, 0] * scale, hip_xy[:, 1] * scale
    hz = np.sqrt(np.maximum(h_p * h_p - hx * hx - hy * hy, 0.0))  # Eq. 3.18 for the hip
    hip = np.stack([hx, hy, hz], axis=-1)
    ankle_pitch, ankle_roll = _ankle_joints(hip, knee)
    if hip_yaw == "level":
        # Torso = Ry(θbp); hip joints from Rz·Rx·Ry(β) = Ry(−θbp)·Rx(−θroll) (foot flat, yaw 0).
        torso = rot_y(body_pitch)
        cb, sb, ca, sa = np.cos(-body_pitch), np.sin(-body_pitch), np.cos(-ankle_roll), np.sin(-ankle_roll)
        yaw, hip_roll, beta = _hip_joints_zxy(sb * sa, ca, cb * sa, -sb, cb * ca)  # M = Ry(−θbp)·Rx(−roll)
    else:
        # Torso = Rx(−ankle roll)·Ry(−β)·Rx(−hip roll): choose β, hip roll for roll 0, pitch θbp.
        b = np.arcsin(np.clip(np.sin(body_pitch) / np.cos(ankle_roll), -1.0, 1.0))
        hip_roll = -np.arctan2(np.sin(ankle_roll), np.cos(ankle_roll) * np.cos(b))  # Eq. 3.24 generalised
        beta, yaw = -b, np.zeros_like(b)
        torso = rot_x(-ankle_roll) @ rot_y(b) @ rot_x(-hip_roll)
    hip_pitch = beta - ankle_pitch - knee  # Eq. 3.42 in canonical angles
    angles = np.stack([yaw, hip_roll, hip_pitch, knee, ankle_pitch, ankle_roll], axis=-1)
    return angles, hip, torso, shortfall


def swing_leg(
    ankle_from_hip: np.ndarray, torso: np.ndarray, hip_yaw: str = "zero"
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Canonical swing angles (n, 6), hip-to-ankle distance (n,) and shortfall beyond 2a (n,).

    ``ankle_from_hip`` is the swing ankle target minus the swing hip, in the F (world) axes. With
    ``hip_yaw`` "zero", hip roll, hip pitch and knee reach the ankle (Eq. 3.27–3.33) and the ankle
    joints make the sole's normal vertical (Eq. 3.34–3.41), its yaw a by-product; "level" also
    uses the hip yaw so the sole is exactly parallel to the stance sole.
    """
    dist = np.linalg.norm(ankle_from_hip, axis=-1)
    shortfall = np.maximum(dist - 2.0 * A, 0.0)
    knee = np.arccos(np.clip(dist * dist / (2.0 * A * A) - 1.0, -1.0, 1.0))
    if hip_yaw == "level":
        reach = np.where(dist > 2.0 * A, 2.0 * A / np.maximum(dist, 1e-12), 1.0)[:, None]
        ankle_pitch, ankle_roll = _ankle_joints(-ankle_from_hip * reach, knee)
        c, s = np.cos(-ankle_roll), np.sin(-ankle_roll)  # M = Tᵀ·Rx(−ankle roll)
        ty, tz = torso[:, 1], torso[:, 2]  # rows of T
        yaw, hip_roll, beta = _hip_joints_zxy(
            ty[:, 0] * c + tz[:, 0] * s,
            ty[:, 1] * c + tz[:, 1] * s,
            ty[:, 2] * c + tz[:, 2] * s,
            torso[:, 0, 2],
            tz[:, 2] * c - ty[:, 2] * s,
        )
        hip_pitch = beta - knee - ankle_pitch
    else:
        d = np.einsum("nji,nj->ni", torso, ankle_from_hip)  # in the torso frame
        hip_roll = np.arctan2(d[:, 1], -d[:, 2])
        along = -np.hypot(d[:, 1], d[:, 2])  # the leg-plane z of the ankle, below the hip
        hip_pitch = np.arctan2(-d[:, 0], -along) - 0.5 * knee
        shin = torso @ rot_x(hip_roll) @ rot_y(hip_pitch + knee)
        up = shin[:, 2, :]  # world z expressed in the shin frame
        ankle_roll = -np.arcsin(np.clip(up[:, 1], -1.0, 1.0))
        ankle_pitch = np.arctan2(up[:, 0], up[:, 2])
        yaw = np.zeros_like(knee)
    angles = np.stack([yaw, hip_roll, hip_pitch, knee, ankle_pitch, ankle_roll], axis=-1)
    return angles, dist, shortfall


def torso_in_foot(angles: np.ndarray) -> np.ndarray:
    """Torso orientation seen from a leg's sole frame, for canonical leg angles (n, 6), (n, 3, 3)."""
    beta = angles[:, PITCH] + angles[:, KNEE] + angles[:, ANKLE_PITCH]
    foot_in_torso = (
        rot_z(angles[:, YAW]) @ rot_x(angles[:, ROLL]) @ rot_y(beta) @ rot_x(angles[:, ANKLE_ROLL])
    )
    return np.transpose(foot_in_torso, (0, 2, 1))


def body_pitch_of_leg(angles: np.ndarray) -> float:
    """Torso pitch implied by one leg's canonical angles (6,) with its sole flat: Eq. 3.42 rearranged."""
    return float(body_pitch_of_legs(angles[None])[0])


def body_pitch_of_legs(angles: np.ndarray) -> np.ndarray:
    """:func:`body_pitch_of_leg` of many legs at once, (m, 6) → (m,); rad."""
    r = torso_in_foot(angles)
    return np.arctan2(-r[:, 2, 0], np.hypot(r[:, 0, 0], r[:, 1, 0]))


def leg_angles(q: np.ndarray, side: int | np.ndarray) -> np.ndarray:
    """Canonical angles (…, 6) of one leg (+1 left, −1 right, or a side per row) from servo angles (…, 20)."""
    if np.ndim(side) == 0:
        cols, signs = _SERVO_MAP[int(side)]
        return q[..., cols] * signs
    left = np.asarray(side)[..., None] > 0
    return np.where(left, leg_angles(q, 1), leg_angles(q, -1))


@dataclass(frozen=True, eq=False)
class StancePose:
    """The stance leg and torso over n samples, solved before the swing leg (it does not depend on it)."""

    stance: np.ndarray
    """The stance side of each sample, +1 left, −1 right, (n,)."""
    hip_yaw: str
    """"zero" or "level" (see :func:`stance_leg`)."""
    knee: np.ndarray
    """Stance knee flexion θ3, (n,); rad."""
    angles: np.ndarray
    """Canonical stance leg angles, (n, 6); rad."""
    stance_hip: np.ndarray
    """Stance hip joint centre in F, (n, 3); m."""
    torso: np.ndarray
    """Torso orientation in F, (n, 3, 3)."""
    swing_hip: np.ndarray
    """Swing hip joint centre in F, (n, 3); m."""
    pelvis: np.ndarray
    """Midpoint of the hip joint centres in F, (n, 3); m."""
    shortfall: np.ndarray
    """How far the stance hip target lies beyond h_p, (n,) ≥ 0; m."""


def stance_pose(
    stance: int | np.ndarray,
    pelvis_xy: np.ndarray,
    knee: np.ndarray,
    body_pitch: np.ndarray,
    hip_yaw: str = "zero",
) -> StancePose:
    """The stance half of :func:`solve`: the stance leg, the torso and where that puts the swing hip.

    ``stance`` is one side for all samples or one per sample (n,), so that several steps of a walk
    are solved in one call.
    """
    side = np.broadcast_to(np.asarray(stance), (pelvis_xy.shape[0],))
    offset = side[:, None] * L  # the stance hip is l from the pelvis along the torso's y axis
    hip_xy = pelvis_xy.copy()
    hip_xy[:, 1] += offset[:, 0]
    angles, stance_hip, torso, shortfall = stance_leg(hip_xy, knee, body_pitch, hip_yaw)
    return StancePose(
        stance=side,
        hip_yaw=hip_yaw,
        knee=np.asarray(knee),
        angles=angles,
        stance_hip=stance_hip,
        torso=torso,
        swing_hip=stance_hip - torso[:, :, 1] * (2.0 * offset),
        pelvis=stance_hip - torso[:, :, 1] * offset,
        shortfall=shortfall,
    )


def solve(
    stance: int,
    pelvis_xy: np.ndarray,
    swing_ankle: np.ndarray,
    knee: np.ndarray,
    body_pitch: np.ndarray,
    hip_yaw: str = "zero",
) -> LegSolution:
    """Servo angles for all samples of one support phase.

    ``stance`` is +1 (left) or −1 (right); ``pelvis_xy`` (n, 2) the CoM target and ``swing_ankle``
    (n, 3) the swing ankle target, both relative to the stance ankle (F frame, Eq. 3.10);
    ``knee`` (n,) the stance knee flexion, ``body_pitch`` (n,) θbp, ``hip_yaw`` "zero" or "level".
    """
    return solve_legs(stance_pose(stance, pelvis_xy, knee, body_pitch, hip_yaw), swing_ankle)


def solve_legs(pose: StancePose, swing_ankle: np.ndarray) -> LegSolution:
    """Both legs from a solved stance pose and the swing ankle target (n, 3) in F."""
    swing_angles, swing_dist, swing_short = swing_leg(swing_ankle - pose.swing_hip, pose.torso, pose.hip_yaw)
    n = swing_ankle.shape[0]
    q = np.empty((n, darwin.NUM_JOINTS))
    q[:] = _UPPER_BODY
    left_stance = pose.stance > 0
    for side, is_stance in ((1, left_stance), (-1, ~left_stance)):
        cols, signs = _SERVO_MAP[side]
        if is_stance.all() or not is_stance.any():
            q[:, cols] = (pose.angles if is_stance.all() else swing_angles) * signs
        else:
            q[:, cols] = np.where(is_stance[:, None], pose.angles, swing_angles) * signs
    excess = np.maximum(np.maximum(q - darwin.UPPER_LIMITS, darwin.LOWER_LIMITS - q), 0.0)
    np.clip(q, darwin.LOWER_LIMITS, darwin.UPPER_LIMITS, out=q)
    margin = 2.0 * A - np.maximum(pendulum_height(pose.knee), swing_dist)
    return LegSolution(
        q=q,
        torso_rotation=pose.torso,
        stance_hip=pose.stance_hip,
        pelvis=pose.pelvis,
        swing_hip=pose.swing_hip,
        stance_shortfall=pose.shortfall,
        swing_shortfall=swing_short,
        leg_margin=margin,
        limit_excess=excess,
    )
