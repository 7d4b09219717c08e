"""The controller's IK meets the MuJoCo model (issue 3, item 5).

For every tick of a default plan the planned servo angles are set on the model, forward kinematics
runs from the torso, and everything is expressed in the stance foot's frame (the stance foot pinned,
flat, at its planned ankle). Then the model must put the pelvis, the torso orientation and the
swing foot where the controller intended. This is what pins every sign of the thesis' IK equations
to the real joint axes: a flipped hip-roll or ankle-pitch sign moves a foot by centimetres here.
"""

from __future__ import annotations

import functools

import mujoco
import numpy as np
import pytest

from tuner import darwin
from tuner.gait import Gait, GaitParams, plan
from tuner.sim.model import joint_qpos_adr, load_model

POSITION_TOL = 1e-6
"""Ankle and pelvis positions must match to a micrometre (same kinematics, no approximation); m."""
ANGLE_TOL = 1e-6
"""Pitch, roll and foot orientation to a micro-radian; rad."""


@functools.cache
def _fk(params: GaitParams) -> tuple[Gait, dict[str, np.ndarray]]:
    """Plan, then FK of every tick with the torso at the origin: poses of the torso, hips and feet."""
    gait = plan(params)
    model = load_model()
    data = mujoco.MjData(model)
    adr = joint_qpos_adr(model)
    bodies = {
        "left": darwin.FOOT_BODIES["left"],
        "right": darwin.FOOT_BODIES["right"],
        "l_hip": "l_hip_yaw_link",
        "r_hip": "r_hip_yaw_link",
    }
    ids = {k: model.body(v).id for k, v in bodies.items()}
    out = {f"{k}_pos": np.zeros((len(gait.t), 3)) for k in ids} | {
        f"{k}_rot": np.zeros((len(gait.t), 3, 3)) for k in ids
    }
    data.qpos[:] = model.qpos0
    for i, q in enumerate(gait.q):
        data.qpos[adr] = q
        mujoco.mj_kinematics(model, data)
        for k, b in ids.items():
            out[f"{k}_pos"][i] = data.xpos[b]
            out[f"{k}_rot"][i] = data.xmat[b].reshape(3, 3)
    return gait, out


def _in_stance_frame(params: GaitParams) -> dict[str, np.ndarray]:
    """Per tick: stance side, and pelvis / swing ankle / torso / swing-foot rotation in the stance frame."""
    gait, fk = _fk(params)
    stance = np.where(np.asarray(gait.stance) < 0, -1, 1)  # double support: the left foot is the reference
    st = np.where(stance > 0, "left", "right")
    sw = np.where(stance > 0, "right", "left")

    def pick(name: str, side: np.ndarray) -> np.ndarray:
        left = fk[f"left_{name}"]
        mask = (side == "left").reshape(-1, *([1] * (left.ndim - 1)))
        return np.where(mask, left, fk[f"right_{name}"])

    r_st = pick("rot", st)
    p_st = pick("pos", st)
    p_sw = pick("pos", sw)
    r_sw = pick("rot", sw)
    r_t = np.transpose(r_st, (0, 2, 1))  # torso orientation in the stance-foot frame
    pelvis = 0.5 * (fk["l_hip_pos"] + fk["r_hip_pos"])
    planned_stance = np.where((stance > 0)[:, None], gait.left_ankle, gait.right_ankle)
    planned_swing = np.where((stance > 0)[:, None], gait.right_ankle, gait.left_ankle)
    return {
        "gait": gait,
        "stance": stance,
        "torso": r_t,
        "pelvis": np.einsum("nij,nj->ni", r_t, pelvis - p_st),
        "swing": np.einsum("nij,nj->ni", r_t, p_sw - p_st),
        "swing_rot": np.einsum("nij,njk->nik", r_t, r_sw),
        "planned_pelvis": np.asarray(gait.com) - planned_stance,
        "planned_swing": planned_swing - planned_stance,
    }


PLANS = {
    "default": GaitParams(),
    "default, hip yaw level": GaitParams(hip_yaw="level"),
    "sideways and short": GaitParams(stride_length=0.04, stride_width=0.015, num_steps=6, hip_yaw="level"),
    "backward": GaitParams(stride_length=-0.05, num_steps=6, hip_yaw="level"),
    "backward, hip yaw zero": GaitParams(stride_length=-0.05, num_steps=6),
}


@pytest.fixture(scope="module", params=list(PLANS), ids=list(PLANS))
def frames(request):
    return _in_stance_frame(PLANS[request.param])


def test_plan_uses_both_stance_legs(frames) -> None:
    stance = np.asarray(frames["gait"].stance)
    assert (stance > 0).sum() > 50 and (stance < 0).sum() > 50


def test_swing_ankle_lands_where_planned(frames) -> None:
    err = np.linalg.norm(frames["swing"] - frames["planned_swing"], axis=1)
    worst = int(np.argmax(err))
    assert err.max() < POSITION_TOL, (
        f"swing ankle off by {err.max():.4f} m at t={frames['gait'].t[worst]:.3f} s (stance "
        f"{frames['stance'][worst]:+d}): model {frames['swing'][worst]}, "
        f"planned {frames['planned_swing'][worst]}"
    )


def test_pelvis_is_where_planned(frames) -> None:
    err = np.linalg.norm(frames["pelvis"] - frames["planned_pelvis"], axis=1)
    worst = int(np.argmax(err))
    assert err.max() < POSITION_TOL, (
        f"pelvis off by {err.max():.4f} m at t={frames['gait'].t[worst]:.3f} s: "
        f"model {frames['pelvis'][worst]}, "
        f"planned {frames['planned_pelvis'][worst]}"
    )


def test_torso_pitch_is_the_body_pitch_and_roll_is_zero(frames) -> None:
    r = frames["torso"]
    pitch = np.arctan2(-r[:, 2, 0], np.hypot(r[:, 0, 0], r[:, 1, 0]))
    roll = np.arctan2(r[:, 2, 1], r[:, 2, 2])
    gait = frames["gait"]
    # The body pitch controller (Eq. 3.43-3.44) starts at θbp and only changes through K_bp; with the
    # defaults the commanded path is constant, so the model's torso pitch must equal θbp throughout.
    np.testing.assert_allclose(pitch, gait.params.body_pitch, atol=ANGLE_TOL)
    np.testing.assert_allclose(roll, 0.0, atol=ANGLE_TOL)


def test_swing_foot_stays_parallel_to_the_stance_foot_in_tilt(frames) -> None:
    r = frames["swing_rot"]
    tilt = np.arccos(np.clip(r[:, 2, 2], -1.0, 1.0))
    assert tilt.max() < ANGLE_TOL


def test_torso_and_swing_foot_yaw_relative_to_stance_foot(frames) -> None:
    """hip_yaw="level" keeps torso and swing sole square to the stance foot; "zero" (the thesis) cannot.

    With hip yaw held at 0, the torso pitched θbp and the stance hip rolled φ, the leg chain turns
    the torso by about θbp·sin φ in yaw (≈ 3° at θbp = 10°, φ ≈ 17°): pinned here as a known by-product.
    """
    r = frames["torso"]
    yaw = np.arctan2(r[:, 1, 0], r[:, 0, 0])
    swing = frames["swing_rot"]
    swing_yaw = np.arctan2(swing[:, 1, 0], swing[:, 0, 0])
    worst = int(np.argmax(np.abs(yaw)))
    where = f"worst torso yaw {np.degrees(yaw[worst]):.3f}° at t={frames['gait'].t[worst]:.3f} s"
    if frames["gait"].params.hip_yaw == "level":
        assert np.abs(yaw).max() < ANGLE_TOL, where
        assert np.abs(swing_yaw).max() < ANGLE_TOL
    else:
        assert np.radians(1.0) < np.abs(yaw).max() < np.radians(3.5), where
