"""The DARwIn-OP model against its specification (DESIGN.md §2, §4; facts §1–§4) and tuner.darwin."""

from __future__ import annotations

import copy
import math
import subprocess
import sys

import mujoco
import numpy as np
import pytest

from tuner import darwin
from tuner.errors import ParameterError
from tuner.profile import LATERAL_IDS, SAGITTAL_IDS, RobotProfile
from tuner.sim import model as sim_model
from tuner.sim.model import ModelVariant, body_geometry, load_model

G = 9.81


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return load_model()


def _data_at(model: mujoco.MjModel, key: str) -> mujoco.MjData:
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key(key).id)
    mujoco.mj_forward(model, data)
    return data


def _aligned_joint_angles() -> np.ndarray:
    """Servo angles of the aligned pose (legs straight, arms hanging, head level): facts §1.2 offsets."""
    q = np.zeros(darwin.NUM_JOINTS)
    offsets = {
        "l_shoulder_roll": 45.0,
        "r_shoulder_roll": -45.0,
        "l_elbow": 90.0,
        "r_elbow": -90.0,
        "head_tilt": 45.0,
    }
    for name, deg in offsets.items():
        q[darwin.JOINT_INDEX[name]] = math.radians(deg)
    return q


def _posed(model: mujoco.MjModel, joint_angles: np.ndarray) -> mujoco.MjData:
    """Kinematics with the torso at the origin, upright."""
    data = mujoco.MjData(model)
    data.qpos[:7] = (0, 0, 0, 1, 0, 0, 0)
    data.qpos[sim_model.joint_qpos_adr(model)] = joint_angles
    mujoco.mj_kinematics(model, data)
    return data


def _contact_normal_forces(model: mujoco.MjModel, data: mujoco.MjData) -> tuple[float, np.ndarray]:
    """Sum of floor normal forces and the centre of pressure (thesis Eq. 1.1)."""
    floor = model.geom(darwin.FLOOR_GEOM).id
    f6 = np.zeros(6)
    total, moment = 0.0, np.zeros(3)
    for i in range(data.ncon):
        contact = data.contact[i]
        if floor not in (contact.geom1, contact.geom2):
            continue
        mujoco.mj_contactForce(model, data, i, f6)
        total += f6[0]
        moment += f6[0] * contact.pos
    return total, moment / total


# --- loading --------------------------------------------------------------------------------


def test_loads_without_compiler_output() -> None:
    """A fresh interpreter compiling the scene prints nothing (MuJoCo writes warnings to stderr)."""
    code = f"import mujoco; mujoco.MjModel.from_xml_path({str(sim_model.SCENE_XML)!r})"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout == "" and done.stderr == ""


@pytest.mark.parametrize("key", [darwin.HOME_KEY, darwin.WALK_READY_KEY])
def test_no_simulation_warnings_while_standing(model: mujoco.MjModel, key: str) -> None:
    data = _data_at(model, key)
    mujoco.mj_step(model, data, nstep=500)
    assert [w.number for w in data.warning] == [0] * len(data.warning)
    assert np.all(np.isfinite(data.qpos))


def test_robot_file_loads_alone() -> None:
    robot = mujoco.MjModel.from_xml_path(str(sim_model.ROBOT_XML))
    assert robot.nu == darwin.NUM_JOINTS


def test_xml_servo_figures_are_the_shipped_profile() -> None:
    """The viewer (raw XML) and the simulation (load_model of the default profile) see the same servos."""
    raw = mujoco.MjModel.from_xml_path(str(sim_model.SCENE_XML))
    servo = RobotProfile.default().servo_arrays()
    dofs = sim_model.joint_dof_adr(raw)
    close = {"rtol": 1e-3}
    np.testing.assert_allclose(raw.actuator_gainprm[:, 0], servo["kp"], **close)
    np.testing.assert_allclose(raw.actuator_biasprm[:, 1], -servo["kp"], **close)
    np.testing.assert_allclose(raw.actuator_forcerange[:, 1], servo["force_limit"], **close)
    np.testing.assert_allclose(raw.actuator_forcerange[:, 0], -servo["force_limit"], **close)
    np.testing.assert_allclose(raw.dof_damping[dofs], servo["damping"], **close)
    np.testing.assert_allclose(raw.dof_armature[dofs], servo["armature"], **close)
    np.testing.assert_allclose(raw.dof_frictionloss[dofs], servo["frictionloss"], **close)
    torso = raw.body(darwin.TORSO_BODY).id
    np.testing.assert_allclose(raw.body_ipos[torso], RobotProfile.default().torso_com(), atol=1e-9)


def test_the_model_is_the_profile(model: mujoco.MjModel) -> None:
    """load_model writes every servo figure from the profile, per joint (arms at P = 8 included)."""
    profile = RobotProfile.default()
    dofs = sim_model.joint_dof_adr(model)
    for k, servo_id in enumerate(darwin.JOINT_IDS):
        assert model.actuator_gainprm[k, 0] == pytest.approx(profile.stiffness(servo_id).value)
        assert model.actuator_forcerange[k, 1] == pytest.approx(profile.torque_limit().value)
        assert model.dof_damping[dofs[k]] == pytest.approx(profile.damping(servo_id).value)
        assert model.dof_frictionloss[dofs[k]] == pytest.approx(profile.coulomb_friction(servo_id).value)
        assert model.dof_armature[dofs[k]] == pytest.approx(profile.armature(servo_id).value)
    arm, leg = profile.stiffness(1).value, profile.stiffness(11).value
    assert arm == pytest.approx(leg * 8 / 32)


# --- mass and dimensions --------------------------------------------------------------------


def test_total_mass(model: mujoco.MjModel) -> None:
    assert model.body_subtreemass[model.body(darwin.TORSO_BODY).id] == pytest.approx(2.925, abs=0.01)


def test_leg_dimensions(model: mujoco.MjModel) -> None:
    data = _posed(model, np.zeros(darwin.NUM_JOINTS))
    for side, sign in (("left", 1), ("right", -1)):
        s = side[0]
        hip = data.xpos[model.body(f"{s}_hip_yaw_link").id]
        np.testing.assert_allclose(
            hip, [-darwin.HIP_BEHIND_TORSO, sign * 0.037, -darwin.HIP_BELOW_TORSO], atol=1e-9
        )
        for body in ("hip_roll_link", "thigh"):  # yaw, roll and pitch axes meet at the hip centre
            np.testing.assert_allclose(data.xpos[model.body(f"{s}_{body}").id], hip, atol=1e-9)
        knee = data.xpos[model.body(f"{s}_shin").id]
        ankle = data.xpos[model.body(f"{s}_ankle_link").id]
        np.testing.assert_allclose(data.xpos[model.body(darwin.FOOT_BODIES[side]).id], ankle, atol=1e-9)
        assert np.linalg.norm(knee - hip) == pytest.approx(darwin.THIGH_LENGTH, abs=1e-9)
        assert np.linalg.norm(ankle - knee) == pytest.approx(darwin.SHIN_LENGTH, abs=1e-9)
        sole = data.site_xpos[model.site(darwin.SOLE_SITES[side]).id]
        assert ankle[2] - sole[2] == pytest.approx(darwin.ANKLE_TO_SOLE, abs=1e-9)
        assert hip[2] - sole[2] == pytest.approx(0.2195, abs=1e-9)  # WB-K LEG_LENGTH
    left = data.xpos[model.body("l_hip_yaw_link").id]
    right = data.xpos[model.body("r_hip_yaw_link").id]
    assert left[1] - right[1] == pytest.approx(darwin.STANCE_WIDTH, abs=1e-9)


@pytest.mark.parametrize("side", ["left", "right"])
def test_foot_box_size_and_placement(model: mujoco.MjModel, side: str) -> None:
    """0.104 × 0.066 m sole, 0.0335 m below the ankle, inner edge 0.022 m, front edge 0.052 m (facts §3.1)."""
    sole = model.geom(darwin.SOLE_GEOMS[side])
    assert sole.bodyid[0] == model.body(darwin.FOOT_BODIES[side]).id
    assert sole.type[0] == mujoco.mjtGeom.mjGEOM_BOX
    np.testing.assert_allclose(sole.quat, [1, 0, 0, 0])
    half, centre = sole.size, sole.pos
    assert 2 * half[0] == pytest.approx(darwin.FOOT_LENGTH)
    assert 2 * half[1] == pytest.approx(darwin.FOOT_WIDTH)
    outward = 1.0 if side == "left" else -1.0
    assert centre[0] + half[0] == pytest.approx(darwin.FOOT_FRONT)
    assert centre[0] - half[0] == pytest.approx(-darwin.FOOT_BACK)
    assert outward * centre[1] - half[1] == pytest.approx(-darwin.FOOT_INNER)  # inner edge, inboard
    assert outward * centre[1] + half[1] == pytest.approx(darwin.FOOT_OUTER)
    assert centre[2] - half[2] == pytest.approx(-darwin.ANKLE_TO_SOLE)
    site = model.site(darwin.SOLE_SITES[side])
    np.testing.assert_allclose(site.pos, [centre[0], centre[1], -darwin.ANKLE_TO_SOLE])
    assert sole.contype[0] and sole.conaffinity[0]


# --- names, joints, actuators ---------------------------------------------------------------


def test_joints_match_the_constants_module(model: mujoco.MjModel) -> None:
    assert model.njnt == 1 + darwin.NUM_JOINTS
    assert model.jnt_type[model.joint(darwin.ROOT_JOINT).id] == mujoco.mjtJoint.mjJNT_FREE
    for joint in darwin.JOINTS:
        j = model.joint(joint.name)
        assert j.type[0] == mujoco.mjtJoint.mjJNT_HINGE
        assert j.limited[0]
        np.testing.assert_allclose(j.range, [joint.lower, joint.upper])


def test_joint_axes_are_servo_axes_in_the_aligned_pose(model: mujoco.MjModel) -> None:
    """qpos = servo angle: at the facts' zero offsets every axis is darwin.JOINTS' servo+ axis."""
    data = _posed(model, _aligned_joint_angles())
    for joint in darwin.JOINTS:
        np.testing.assert_allclose(data.xaxis[model.joint(joint.name).id], joint.axis, atol=1e-8)
    for body in [*sim_model.BODY_NAMES]:  # aligned pose: every link frame is the torso frame
        np.testing.assert_allclose(data.xmat[model.body(body).id].reshape(3, 3), np.eye(3), atol=1e-8)


def test_servo_zero_offsets(model: mujoco.MjModel) -> None:
    """At servo 2048: upper arm abducted 45°, forearm bent 90° forward, head pitched 45° down."""
    data = _posed(model, np.zeros(darwin.NUM_JOINTS))
    for s, out in (("l", 1.0), ("r", -1.0)):
        arm_down = -data.xmat[model.body(f"{s}_upper_arm").id].reshape(3, 3)[:, 2]
        assert math.degrees(math.atan2(out * arm_down[1], -arm_down[2])) == pytest.approx(45.0)
        forearm_down = -data.xmat[model.body(f"{s}_forearm").id].reshape(3, 3)[:, 2]
        assert forearm_down[0] == pytest.approx(1.0)  # points forward
    nose = data.xmat[model.body("head").id].reshape(3, 3)[:, 0]
    assert math.degrees(math.atan2(-nose[2], nose[0])) == pytest.approx(45.0)


def test_actuators_in_id_order(model: mujoco.MjModel) -> None:
    assert model.nu == darwin.NUM_JOINTS
    for i, joint in enumerate(darwin.JOINTS):
        assert model.actuator(i).name == joint.name
        assert model.joint(model.actuator_trnid[i, 0]).name == joint.name
        np.testing.assert_allclose(model.actuator_ctrlrange[i], [joint.lower, joint.upper])
        assert model.actuator_ctrllimited[i] and model.actuator_forcelimited[i]
    np.testing.assert_array_equal(sim_model.joint_actuator_ids(model), np.arange(darwin.NUM_JOINTS))


def test_qpos_addresses_follow_the_tree(model: mujoco.MjModel) -> None:
    adr = sim_model.joint_qpos_adr(model)
    assert sorted(adr) == list(range(7, 27))
    np.testing.assert_array_equal(sim_model.joint_dof_adr(model), adr - 1)
    for i, joint in enumerate(darwin.JOINTS):
        assert model.jnt_qposadr[model.joint(joint.name).id] == adr[i]


def test_mjcf_names_exist(model: mujoco.MjModel) -> None:
    assert [model.body(i).name for i in range(1, model.nbody)] == list(sim_model.BODY_NAMES)
    for name in (darwin.TORSO_BODY, *darwin.FOOT_BODIES.values()):
        model.body(name)
    for name in (*darwin.SOLE_GEOMS.values(), darwin.FLOOR_GEOM):
        model.geom(name)
    for name in (darwin.IMU_SITE, *darwin.SOLE_SITES.values()):
        model.site(name)
    for name in (darwin.HOME_KEY, darwin.WALK_READY_KEY):
        model.key(name)
    assert model.sensor(darwin.GYRO_SENSOR).type[0] == mujoco.mjtSensor.mjSENS_GYRO
    assert model.sensor(darwin.ACCEL_SENSOR).type[0] == mujoco.mjtSensor.mjSENS_ACCELEROMETER
    assert model.sensor(darwin.ORIENTATION_SENSOR).type[0] == mujoco.mjtSensor.mjSENS_FRAMEQUAT
    imu = model.site(darwin.IMU_SITE).id
    for name in (darwin.GYRO_SENSOR, darwin.ACCEL_SENSOR, darwin.ORIENTATION_SENSOR):
        assert model.sensor(name).objid[0] == imu


def test_inertias_are_physical(model: mujoco.MjModel) -> None:
    robot = slice(1, model.nbody)
    assert np.all(model.body_mass[robot] > 0)
    a, b, c = model.body_inertia[robot].T
    assert np.all(a > 0) and np.all(a + b >= c) and np.all(b + c >= a) and np.all(a + c >= b)


# --- keyframes ------------------------------------------------------------------------------


def test_home_is_servo_zero(model: mujoco.MjModel) -> None:
    key = model.key(darwin.HOME_KEY)
    np.testing.assert_array_equal(key.qpos[sim_model.joint_qpos_adr(model)], 0.0)
    np.testing.assert_array_equal(key.ctrl, 0.0)


@pytest.mark.parametrize("key", [darwin.HOME_KEY, darwin.WALK_READY_KEY])
def test_keyframe_stands_on_both_soles(model: mujoco.MjModel, key: str) -> None:
    k = model.key(key)
    np.testing.assert_allclose(k.qpos[sim_model.joint_qpos_adr(model)], k.ctrl, atol=1e-6)
    np.testing.assert_allclose(k.qpos, sim_model.standing_qpos(model, k.ctrl), atol=2e-6)
    data = _data_at(model, key)
    for side in ("left", "right"):
        site = model.site(darwin.SOLE_SITES[side]).id
        assert data.site_xpos[site][2] == pytest.approx(0.0, abs=2e-6)
        assert data.site_xmat[site][8] == pytest.approx(1.0, abs=1e-6)  # sole level (6-digit keyframe)
    centres = data.site_xpos[[model.site(s).id for s in darwin.SOLE_SITES.values()]]
    np.testing.assert_allclose(centres[:, :2].mean(axis=0), 0.0, atol=2e-6)


@pytest.mark.parametrize("key", [darwin.HOME_KEY, darwin.WALK_READY_KEY])
def test_no_self_collision_in_keyframes(model: mujoco.MjModel, key: str) -> None:
    data = _data_at(model, key)
    raised = mujoco.MjData(model)
    raised.qpos[:] = data.qpos
    raised.qpos[2] += 0.05  # off the floor: any remaining contact is robot against robot
    mujoco.mj_forward(model, raised)
    pairs = [(model.geom(c.geom1).name, model.geom(c.geom2).name) for c in raised.contact[: raised.ncon]]
    assert raised.ncon == 0, pairs


def test_feet_collide_with_each_other(model: mujoco.MjModel) -> None:
    """Foot–foot contact is a gait metric: swing the left leg inward (off the floor) until the soles meet."""
    q = np.zeros(darwin.NUM_JOINTS)
    q[darwin.JOINT_INDEX["l_hip_roll"]] = 0.3  # servo+ about -x: the left foot moves to -y
    data = mujoco.MjData(model)
    data.qpos[:] = sim_model.standing_qpos(model, np.zeros(darwin.NUM_JOINTS))
    data.qpos[2] += 0.05
    data.qpos[sim_model.joint_qpos_adr(model)] = q
    mujoco.mj_forward(model, data)
    soles = {model.geom(name).id for name in darwin.SOLE_GEOMS.values()}
    assert any({int(c.geom1), int(c.geom2)} == soles for c in data.contact[: data.ncon])


def test_walk_ready_is_the_default_gait_first_pose(model: mujoco.MjModel) -> None:
    gait = pytest.importorskip("tuner.gait")
    first = gait.plan(gait.GaitParams()).q[0]
    np.testing.assert_allclose(
        model.key(darwin.WALK_READY_KEY).ctrl,
        first,
        atol=1e-5,
        err_msg="stale keyframe: run `PYTHONPATH=. python tuner/models/darwin_op/update_walk_ready.py`",
    )


# --- standing physics -----------------------------------------------------------------------


@pytest.fixture(scope="module")
def stood(model: mujoco.MjModel) -> tuple[mujoco.MjData, np.ndarray]:
    """The robot after 2 s in walk_ready holding its keyframe targets, and its initial qpos."""
    data = _data_at(model, darwin.WALK_READY_KEY)
    start = data.qpos.copy()
    mujoco.mj_step(model, data, nstep=round(2.0 / model.opt.timestep))
    mujoco.mj_forward(model, data)
    return data, start


def _tilt_deg(quat: np.ndarray) -> float:
    """Angle between the body's z axis and the world's; deg."""
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, quat)
    return math.degrees(math.acos(np.clip(mat[8], -1.0, 1.0)))


def test_stands_two_seconds_in_walk_ready(stood: tuple[mujoco.MjData, np.ndarray]) -> None:
    data, start = stood
    assert data.qpos[2] > start[2] - 0.01  # no collapse (servo sag only)
    assert np.linalg.norm(data.qpos[:2] - start[:2]) < 0.03
    assert abs(_tilt_deg(data.qpos[3:7]) - _tilt_deg(start[3:7])) < 6.0  # 13° lean minus sag
    assert np.abs(data.qvel).max() < 0.01  # settled


def test_standing_contact_forces_carry_the_weight(model: mujoco.MjModel, stood) -> None:
    data, _ = stood
    weight = model.body_subtreemass[model.body(darwin.TORSO_BODY).id] * G
    total, cop = _contact_normal_forces(model, data)
    assert total == pytest.approx(weight, rel=0.01)
    left = data.site_xpos[model.site(darwin.SOLE_SITES["left"]).id]
    right = data.site_xpos[model.site(darwin.SOLE_SITES["right"]).id]
    assert right[1] < cop[1] < left[1]
    assert max(left[0], right[0]) - darwin.FOOT_BACK < cop[0] < min(left[0], right[0]) + darwin.FOOT_FRONT
    com = data.subtree_com[model.body(darwin.TORSO_BODY).id]
    assert cop[:2] == pytest.approx(com[:2], abs=1e-3)  # static: CoP under the CoM


def test_imu_reads_gravity_at_rest(model: mujoco.MjModel, stood) -> None:
    data, _ = stood
    accel = data.sensor(darwin.ACCEL_SENSOR).data
    assert np.linalg.norm(accel) == pytest.approx(G, rel=0.01)
    assert np.abs(data.sensor(darwin.GYRO_SENSOR).data).max() < 0.01


def test_no_load_speed_of_a_saturated_knee() -> None:
    """A 2 rad step on a knee, robot held, no gravity: speed levels off at (clip − friction)/damping."""
    model = load_model()
    servo = RobotProfile.default()
    knee_id = darwin.JOINTS[darwin.JOINT_INDEX["r_knee"]].id
    force_limit = servo.torque_limit().value
    model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_GRAVITY
    data = _data_at(model, darwin.HOME_KEY)
    held = data.qpos[:7].copy()
    knee = darwin.JOINT_INDEX["r_knee"]
    dof = sim_model.joint_dof_adr(model)[knee]
    data.ctrl[knee] = 2.0
    data.qpos[2] += 0.1  # off the floor
    held[2] += 0.1
    speeds = []
    for _ in range(150):  # 0.3 s
        mujoco.mj_step(model, data)
        data.qpos[:7], data.qvel[:6] = held, 0.0
        speeds.append(data.qvel[dof])
    peak = max(speeds)
    assert 5.0 < peak < 7.0
    friction, damping = servo.coulomb_friction(knee_id).value, servo.damping(knee_id).value
    assert peak == pytest.approx((force_limit - friction) / damping, rel=0.03)
    assert peak == pytest.approx(darwin.NO_LOAD_SPEED, rel=0.1)  # the datasheet's 5.76 rad/s at 12 V
    assert data.actuator_force[knee] == pytest.approx(force_limit)  # still saturated


# --- variants -------------------------------------------------------------------------------


def test_variant_changes_the_servos_and_contacts(model: mujoco.MjModel) -> None:
    variant = ModelVariant(
        stiffness_scale=1.1,
        sagittal_stiffness_scale=0.8,
        lateral_stiffness_scale=1.5,
        floor_friction=0.7,
        torso_com_offset=(0.005, 0, -0.002),
    )
    changed = load_model(variant)
    nominal = RobotProfile.default().servo_arrays()["kp"]
    scale = np.full(20, 1.1)
    scale[[i - 1 for i in SAGITTAL_IDS]] *= 0.8
    scale[[i - 1 for i in LATERAL_IDS]] *= 1.5
    np.testing.assert_allclose(changed.actuator_gainprm[:, 0], nominal * scale)
    np.testing.assert_allclose(changed.actuator_biasprm[:, 1], -nominal * scale)
    dofs = sim_model.joint_dof_adr(changed)
    np.testing.assert_allclose(changed.dof_damping[dofs], model.dof_damping[dofs])
    assert np.all(changed.dof_damping[:6] == 0) and np.all(changed.dof_armature[:6] == 0)
    for name in (darwin.FLOOR_GEOM, *darwin.SOLE_GEOMS.values()):
        assert changed.geom(name).friction[0] == pytest.approx(0.7)
    torso = model.body(darwin.TORSO_BODY).id
    np.testing.assert_allclose(changed.body_ipos[torso] - model.body_ipos[torso], [0.005, 0, -0.002])
    # The cached compiled model is untouched.
    np.testing.assert_allclose(load_model().actuator_gainprm[:, 0], nominal)


def test_a_profile_with_other_gains_changes_the_stiffness() -> None:
    """The stiffness follows the P gain the profile sets: P = 64 on a knee doubles it."""
    profile = RobotProfile.default().with_gains(13, p=64)
    knee = darwin.JOINT_INDEX["r_knee"]
    stiff = load_model(ModelVariant(profile=profile))
    assert stiff.actuator_gainprm[knee, 0] == pytest.approx(2 * load_model().actuator_gainprm[knee, 0])


def _effective_stiffness(model: mujoco.MjModel, joint: str, torque: float) -> float:
    """Held robot, no gravity, a small torque on one joint: torque / settled deflection; N·m/rad."""
    model = copy.copy(model)
    model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_GRAVITY
    model.dof_frictionloss[:] = 0.0  # friction only hides the P term at small deflections
    data = _data_at(model, darwin.HOME_KEY)
    data.qpos[2] += 0.1  # off the floor
    held = data.qpos[:7].copy()
    k = darwin.JOINT_INDEX[joint]
    dof = sim_model.joint_dof_adr(model)[k]
    data.qfrc_applied[dof] = torque
    for _ in range(1500):  # 3 s: settles
        mujoco.mj_step(model, data)
        data.qpos[:7], data.qvel[:6] = held, 0.0
    return torque / float(data.qpos[sim_model.joint_qpos_adr(model)[k]] - data.ctrl[k])


def test_the_arm_joints_effective_stiffness_follows_their_p_gain(model: mujoco.MjModel) -> None:
    """Issue 9: arms at P = 8, legs at P = 32 -> measured stiffness a quarter of the legs'."""
    profile = RobotProfile.default()
    assert profile.gains(3).p == 8 and profile.gains(11).p == 32
    arm = _effective_stiffness(model, "r_shoulder_roll", 0.3)
    leg = _effective_stiffness(model, "r_hip_pitch", 0.3)
    assert arm == pytest.approx(profile.stiffness(3).value, rel=0.02)
    assert leg == pytest.approx(profile.stiffness(11).value, rel=0.02)
    assert arm / leg == pytest.approx(8 / 32, rel=0.03)


def test_torso_com_offset_moves_the_whole_body_com(model: mujoco.MjModel) -> None:
    def com_x(m: mujoco.MjModel) -> float:
        return float(_data_at(m, darwin.HOME_KEY).subtree_com[1][0])

    shifted = load_model(ModelVariant(torso_com_offset=(0.005, 0.0, 0.0)))
    expected = 0.005 * model.body_mass[1] / model.body_subtreemass[1]
    assert com_x(shifted) - com_x(model) == pytest.approx(expected, rel=1e-6)


def test_stiffer_servos_sag_less(model: mujoco.MjModel) -> None:
    def sag(m: mujoco.MjModel) -> float:
        data = _data_at(m, darwin.WALK_READY_KEY)
        mujoco.mj_step(m, data, nstep=300)
        q = data.qpos[sim_model.joint_qpos_adr(m)]
        return float(np.abs(q - data.ctrl).max())

    assert sag(load_model(ModelVariant(stiffness_scale=1.5))) < 0.8 * sag(model)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"stiffness_scale": 0.0}, "stiffness_scale"),
        ({"floor_friction": -1.0}, "floor_friction"),
        ({"torso_com_offset": (0.0, 0.0)}, "torso_com_offset"),
        ({"torso_com_offset": (0.1, 0.0, 0.0)}, "torso_com_offset"),
        ({"stiffness_scale": math.nan}, "stiffness_scale"),
        ({"lateral_stiffness_scale": -1.0}, "lateral_stiffness_scale"),
        ({"extra_delay_ticks": -1}, "extra_delay_ticks"),
    ],
)
def test_variant_rejects_bad_values(kwargs: dict, field: str) -> None:
    with pytest.raises(ParameterError, match=field):
        ModelVariant(**kwargs)


# --- geometry for the UI --------------------------------------------------------------------


def test_body_geometry_mirrors_the_visual_geoms(model: mujoco.MjModel) -> None:
    bodies = body_geometry(model)
    assert tuple(b.name for b in bodies) == sim_model.BODY_NAMES
    for body in bodies:
        assert body.geoms, body.name
        bid = model.body(body.name).id
        visual = [g for g in range(model.ngeom) if model.geom_bodyid[g] == bid and model.geom_group[g] == 2]
        assert len(body.geoms) == len(visual), body.name
        for prim, g in zip(body.geoms, visual, strict=True):
            assert prim.kind in ("box", "capsule", "sphere", "cylinder")
            np.testing.assert_allclose(prim.pos, model.geom_pos[g])
            np.testing.assert_allclose(prim.size, model.geom_size[g])
            assert np.linalg.norm(prim.quat) == pytest.approx(1.0)
            assert prim.rgba.shape == (4,) and np.all((prim.rgba >= 0) & (prim.rgba <= 1))
    foot = next(b for b in bodies if b.name == darwin.FOOT_BODIES["left"])
    sole = model.geom(darwin.SOLE_GEOMS["left"])
    assert any(
        p.kind == "box" and np.allclose(p.size, sole.size) and np.allclose(p.pos, sole.pos)
        for p in foot.geoms
    )


# --- what the servos act on (tuner.sim.run.servo_commands) ---------------------------------------


def test_servo_commands_are_whole_ticks_delayed_by_the_bus() -> None:
    """12-bit goals (EM-2) reaching the motor one 8 ms tick late (bus facts §4), the last one held."""
    from tuner.sim.run import servo_commands

    rng = np.random.default_rng(1)
    goals = rng.uniform(-1.0, 1.0, (5, darwin.NUM_JOINTS))
    commands = servo_commands(goals, 8, delay_ticks=1)
    ticks = commands / darwin.RAD_PER_TICK
    np.testing.assert_allclose(ticks, np.round(ticks), atol=1e-9)
    assert np.abs(commands[1:6] - goals).max() <= darwin.RAD_PER_TICK / 2 + 1e-12
    np.testing.assert_array_equal(commands[0], commands[1])  # the first goal until the bus delivers
    np.testing.assert_array_equal(commands[6:], commands[5][None].repeat(2, axis=0))  # last goal held
    assert ModelVariant().delay_ticks == 1 and ModelVariant(extra_delay_ticks=1).delay_ticks == 2
