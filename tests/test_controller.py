"""tuner.control: the open loop is the plan exactly, the feedback's signs, the feed-forward and the push."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import mujoco
import numpy as np
import pytest
from conftest import PATIENT

from tuner import darwin, gaitfile
from tuner.control import (
    ANKLE_PITCH,
    ANKLE_ROLL,
    GOAL_SPEED_LIMIT,
    MAX_CORRECTION_STEP,
    TILT_FUSION_TIME,
    TORSO_PITCH_PER_JOINT,
    TORSO_ROLL_PER_JOINT,
    Controller,
    ControllerPlan,
    ControllerSettings,
    ImuReading,
    controller_from_file,
    tilt_from_accel,
)
from tuner.darwin import angle_to_ticks
from tuner.errors import FileFormatError, ParameterError
from tuner.gait import GaitParams, plan
from tuner.profile import RobotProfile
from tuner.robot import DeployConfig, Deployment, GaitFrames, connect
from tuner.robot.emulator import Emulator
from tuner.sim.model import ModelVariant, Push
from tuner.sim.physical_robot import LiveState, PhysicalRobot
from tuner.sim.run import _bodies_on_unmoved_torso, controller_arrays, controller_for, robot_for, simulate

N = 50
LEG = slice(6, 18)
OPEN_LOOP = {"feedforward": "off", "balance": "off"}
"""GaitParams fields that turn the default gait's controller off."""
SETTINGS = ControllerSettings(
    balance=True, tilt_gain=0.5, rate_gain=0.05, hip_gain=0.02, limit=0.2, cutoff=50.0
)


def _mirror(q: np.ndarray) -> np.ndarray:
    """The left/right mirror image of servo angles (20,): every leg joint's twin, negated (the twins'
    axes are mirrored or shared, DESIGN.md §2), hip yaw included."""
    out = q.copy()
    for i in range(6, 18, 2):  # (right, left) pairs in ID order: 7/8 hip yaw … 17/18 ankle roll
        out[i], out[i + 1] = -q[i + 1], -q[i]
    return out


def _controller(stance: int, settings: ControllerSettings = SETTINGS, n: int = N) -> Controller:
    q = np.zeros((n, darwin.NUM_JOINTS))
    plan_ = ControllerPlan(torque=np.zeros((n, darwin.NUM_JOINTS)), imu=np.zeros((n, 4)))
    return Controller(q, np.full(n, stance), np.zeros(n, dtype=bool), settings, plan=plan_)


def _leaning(
    pitch: float = 0.0, roll: float = 0.0, rate_pitch: float = 0.0, rate_roll: float = 0.0
) -> ImuReading:
    """What a still IMU reads on a torso leaning ``pitch`` forward and ``roll`` right."""
    accel = np.array([-math.sin(pitch) * math.cos(roll), math.sin(roll), math.cos(pitch) * math.cos(roll)])
    return ImuReading(np.array([rate_roll, rate_pitch, 0.0]), accel)


def test_tilt_from_accel_reads_forward_and_right_lean() -> None:
    pitch, roll = tilt_from_accel(_leaning(0.1, 0.05).accel)
    assert pitch == pytest.approx(0.1, abs=1e-3) and roll == pytest.approx(0.05, abs=1e-3)


@pytest.mark.parametrize("name", ["l_ankle_pitch", "r_ankle_pitch", "l_hip_pitch", "r_hip_pitch"])
def test_the_pitch_sign_tables_match_the_model(name: str) -> None:
    _check_sign(name, TORSO_PITCH_PER_JOINT, axis=1)


@pytest.mark.parametrize("name", ["l_ankle_roll", "r_ankle_roll", "l_hip_roll", "r_hip_roll"])
def test_the_roll_sign_tables_match_the_model(name: str) -> None:
    _check_sign(name, TORSO_ROLL_PER_JOINT, axis=0)


def _check_sign(name: str, table: dict[int, float], axis: int) -> None:
    """+0.05 rad on the joint, that leg's foot held: the torso turns by table[joint] × 0.05 (FK)."""
    robot = robot_for(ModelVariant())
    col = darwin.JOINT_INDEX[name]
    q = np.zeros((2, darwin.NUM_JOINTS))
    q[1, col] = 0.05
    _, quat = _bodies_on_unmoved_torso(robot, q)
    foot = robot.foot_body[0 if name.startswith("l_") else 1] - 1
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, quat[1, foot])
    torso_in_foot = mat.reshape(3, 3).T
    rotation = 0.5 * np.array(
        [
            torso_in_foot[2, 1] - torso_in_foot[1, 2],
            torso_in_foot[0, 2] - torso_in_foot[2, 0],
            torso_in_foot[1, 0] - torso_in_foot[0, 1],
        ]
    )
    assert rotation[axis] == pytest.approx(table[col] * 0.05, abs=1e-3)


@pytest.mark.parametrize("stance", [1, -1])
def test_a_torso_pitched_forward_gets_the_ankle_command_that_pitches_it_back(stance: int) -> None:
    ctrl = _controller(stance)
    side = 0 if stance > 0 else 1
    col = ANKLE_PITCH[side]
    correction = ctrl.correct(0, _leaning(pitch=0.1))
    assert TORSO_PITCH_PER_JOINT[col] * correction[col] < 0  # rotates the torso backward
    other = ANKLE_PITCH[1 - side]
    assert correction[other] == 0.0  # the swing leg is left alone
    back = _controller(stance).correct(0, _leaning(pitch=-0.1))
    assert back[col] == -correction[col]


@pytest.mark.parametrize("stance", [1, -1])
def test_a_torso_rolling_right_gets_the_ankle_command_that_rolls_it_left(stance: int) -> None:
    col = ANKLE_ROLL[0 if stance > 0 else 1]
    correction = _controller(stance).correct(0, _leaning(roll=0.05, rate_roll=0.5))
    assert TORSO_ROLL_PER_JOINT[col] * correction[col] < 0


@pytest.mark.parametrize("stance", [1, -1, 0])
def test_the_feedback_is_mirror_symmetric(stance: int) -> None:
    reading = _leaning(pitch=0.04, roll=0.03, rate_pitch=0.7, rate_roll=-0.4)
    mirrored = ImuReading(
        reading.gyro * np.array([-1.0, 1.0, -1.0]), reading.accel * np.array([1.0, -1.0, 1.0])
    )
    correction = _controller(stance).correct(0, reading)
    mirrored_correction = _controller(-stance).correct(0, mirrored)
    assert np.count_nonzero(correction[LEG]) >= 4
    np.testing.assert_allclose(mirrored_correction, _mirror(correction), atol=1e-12)


def _tilt_only(n: int = N) -> Controller:
    """A left-stance controller whose only term is the tilt (gain 1, no rate term, no low-pass)."""
    settings = ControllerSettings(balance=True, tilt_gain=1.0, limit=1.0, cutoff=1e6)
    return _controller(1, settings, n)


def _tilt_correction(ctrl: Controller, readings: list[ImuReading]) -> float:
    """The stance (left) ankle's pitch correction after the readings, as torso pitch (forward +)."""
    col = ANKLE_PITCH[0]
    return [TORSO_PITCH_PER_JOINT[col] * ctrl.correct(k, r)[col] for k, r in enumerate(readings)][-1]


def test_the_tilt_follows_the_gyro_at_once() -> None:
    """A torso pitching forward at 0.5 rad/s for 0.16 s with the accelerometer still reading upright
    (it lags): the tilt error is the integrated rate, ≈ 0.08 rad, and is corrected backward."""
    ticks = 20
    back = _tilt_correction(_tilt_only(), [_leaning(rate_pitch=0.5) for _ in range(ticks)])
    assert back == pytest.approx(-0.5 * ticks * darwin.CONTROL_PERIOD, rel=0.15)


def test_the_tilt_settles_on_the_accelerometer_and_ignores_its_sway() -> None:
    """A still lean the gyro never saw (it started before) is taken from the accelerometer within a few
    fusion times; an accelerometer swinging at 1 Hz with a still gyro (a torso rocked by its
    acceleration, not tilted) moves the tilt error by a fifth of its swing at most."""
    dt = darwin.CONTROL_PERIOD
    ticks = round(4 * TILT_FUSION_TIME / dt)
    ctrl = _tilt_only(ticks + 1)
    ctrl.correct(0, _leaning())
    settled = _tilt_correction(ctrl, [_leaning(pitch=0.05) for _ in range(ticks)])
    assert settled == pytest.approx(-0.05, rel=0.05)
    swing = [_leaning(pitch=0.05 * math.sin(2 * math.pi * k * dt)) for k in range(ticks)]
    ctrl = _tilt_only(ticks)
    col = ANKLE_PITCH[0]
    response = [ctrl.correct(k, r)[col] for k, r in enumerate(swing)]
    assert np.abs(response[len(response) // 2 :]).max() < 0.2 * 0.05


def test_corrections_are_clipped_and_rate_limited() -> None:
    settings = dataclasses.replace(SETTINGS, tilt_gain=3.0, limit=0.05)
    ctrl = _controller(1, settings)
    steps = [ctrl.correct(k, _leaning(pitch=0.5)) for k in range(20)]
    assert np.abs(np.diff([s[ANKLE_PITCH[0]] for s in steps])).max() <= MAX_CORRECTION_STEP + 1e-12
    assert abs(steps[0][ANKLE_PITCH[0]]) == pytest.approx(MAX_CORRECTION_STEP)
    assert abs(steps[-1][ANKLE_PITCH[0]]) == pytest.approx(0.05)


def test_a_lost_reading_corrects_nothing() -> None:
    ctrl = _controller(1)
    lost = ImuReading(np.full(3, np.nan), np.full(3, np.nan))
    assert np.all(ctrl.step(3, lost) == 0.0)


def test_feedback_needs_a_plan_and_feedforward_a_stiffness() -> None:
    q = np.zeros((N, darwin.NUM_JOINTS))
    with pytest.raises(ParameterError, match="plan"):
        Controller(q, np.ones(N), np.zeros(N, dtype=bool), SETTINGS)
    plan_ = ControllerPlan(torque=np.zeros((N, darwin.NUM_JOINTS)), imu=np.zeros((N, 4)))
    with pytest.raises(ParameterError, match="stiffness"):
        Controller(q, np.ones(N), np.zeros(N, dtype=bool), ControllerSettings(feedforward=True), plan=plan_)


def test_settings_from_params_off_or_missing_are_the_open_loop() -> None:
    """A gait saved before the controller fields, or with them off, is replayed as planned; the
    default gait runs both layers with its own gains."""
    assert ControllerSettings.from_params(GaitParams(**OPEN_LOOP).to_dict()) == ControllerSettings()
    assert ControllerSettings.from_params({}) == ControllerSettings()
    on = ControllerSettings.from_params(GaitParams().to_dict())
    assert on.feedforward and on.balance and on.rate_gain == GaitParams().balance_rate_gain
    assert on.tilt_gain == GaitParams().balance_tilt_gain


def test_the_open_loop_is_the_saved_gait_exactly() -> None:
    gait = plan(GaitParams(num_steps=4, **OPEN_LOOP))
    ctrl = controller_for(gait, ModelVariant())
    assert not ctrl.feedback and ctrl.plan is None
    assert ctrl.goals is gait.q or np.array_equal(ctrl.goals, gait.q)
    assert all(np.array_equal(ctrl.step(k, ImuReading.upright()), gait.q[k]) for k in (0, 7, len(gait.q) - 1))


def test_feedforward_leads_by_the_bus_delay_and_adds_the_load_deflection() -> None:
    q = np.cumsum(np.full((N, darwin.NUM_JOINTS), 0.001), axis=0)
    torque = np.full((N, darwin.NUM_JOINTS), 0.5)
    ctrl = Controller(
        q,
        np.ones(N),
        np.zeros(N, dtype=bool),
        ControllerSettings(feedforward=True, feedforward_gain=0.8),
        plan=ControllerPlan(torque=torque, imu=np.zeros((N, 4))),
        stiffness=np.full(darwin.NUM_JOINTS, 10.0),
        delay_ticks=2,
    )
    np.testing.assert_allclose(ctrl.goals[5], q[7] + 0.8 * 0.05)
    np.testing.assert_allclose(ctrl.goals[-1], q[-1] + 0.8 * 0.05)


def test_feedforward_shrinks_the_tracking_error_on_the_same_servo_model() -> None:
    params = GaitParams(num_steps=6, **OPEN_LOOP)
    open_loop = simulate(plan(params)).verdict
    fed = simulate(plan(dataclasses.replace(params, feedforward="on"))).verdict
    assert open_loop.walked and fed.walked
    assert open_loop.tracking_error_rms is not None and fed.tracking_error_rms is not None
    assert fed.tracking_error_rms < 0.3 * open_loop.tracking_error_rms
    assert fed.tracking_error_max is not None and open_loop.tracking_error_max is not None
    assert fed.tracking_error_max < open_loop.tracking_error_max


def test_balance_feedback_survives_a_forward_push_the_open_loop_does_not() -> None:
    """0.8 N·s forward mid-walk: the default gait with the feed-forward alone falls (it does from 0.6 N·s
    on), with the IMU feedback it walks (it does from 0.5 to 1.0 N·s)."""
    params = GaitParams(num_steps=8, balance="off")
    push = ModelVariant(push=Push(0.5, (8.0, 0.0, 0.0), 0.1), name="push forward 0.8 N·s")
    open_loop = simulate(plan(params), push).verdict
    closed = simulate(plan(dataclasses.replace(params, balance="on")), push).verdict
    assert open_loop.fell
    assert closed.walked, closed.reasons


@pytest.mark.slow
def test_a_closed_loop_deploy_to_the_physics_emulator_keeps_the_cadence_and_walks(tmp_path: Path) -> None:
    """The same controller, fed by the CM-730's gyro/accelerometer over a real pty (the MuJoCo robot
    behind it, lockstep): it completes, corrects (rows differ from the open-loop goals), keeps the
    8 ms cadence and walks as far as the simulation of the same controller."""
    gait = plan(GaitParams(num_steps=4, feedforward="on", balance="on"))
    verdict = simulate(gait).verdict
    assert verdict.walked
    gait.save(tmp_path / "gait.npz", verdict=verdict.to_dict())
    controller = controller_for(gait, ModelVariant())
    physical = PhysicalRobot.for_variant(lockstep=True)
    states: list[LiveState] = []
    physical.subscribe(states.append)
    config = DeployConfig(
        ramp_min_duration=2.0,
        power_wait=0.0,
        usb_allowance=PATIENT,
        sensor_timeout=1.0,
        max_servo_read_failures=5,
    )  # patient reads, as test_physics_emulator's: a loaded machine deschedules the emulator
    with Emulator(backend=physical, realtime_priority=30) as emu:
        robot = connect(emu.port, config)
        try:
            deployment = Deployment(
                robot, GaitFrames.read(tmp_path / "gait.npz"), config=config, controller=controller
            )
            deployment.start()
            assert deployment.wait(60.0)
        finally:
            robot.close()
    log = deployment.log
    assert log.outcome == "completed", log.reason
    walk = log.goal_ticks[log.gait_start :]
    open_loop = angle_to_ticks(controller.goals)
    assert walk.shape == open_loop.shape and np.any(walk != open_loop)  # the feedback acted
    # It read the IMU nearly every cycle (a loaded machine loses some reads; deploy tolerates them).
    assert np.isfinite(log.gyro[log.gait_start :]).mean() > 0.75
    period = np.diff(log.t[log.gait_start :])
    assert np.median(period) == pytest.approx(darwin.CONTROL_PERIOD, abs=5e-4)
    assert not [e for _, e in log.events if e.startswith("late by")]
    # Lockstep: the physics clock starts at torque-on (row 0) and advances a period per row; the
    # CoM's x from the gait's first row to its last, as simulate measures it.
    times = np.array([s.t for s in states])
    first, last = (
        states[int(np.argmin(np.abs(times - row * darwin.CONTROL_PERIOD)))]
        for row in (log.gait_start, log.gait_start + len(gait.t) - 1)
    )
    assert last.com[0] - first.com[0] == pytest.approx(verdict.distance, rel=0.15)
    upright = [1 - 2 * (s.qpos[4] ** 2 + s.qpos[5] ** 2) for s in states]
    assert min(upright) > math.cos(math.radians(45))


def test_the_controller_arrays_round_trip_through_the_gait_file(tmp_path: Path) -> None:
    gait = plan(GaitParams(num_steps=3, feedforward="on", balance="on"))
    assert controller_arrays(plan(GaitParams(num_steps=3, **OPEN_LOOP))) is None  # nothing to save
    arrays = controller_arrays(gait)
    assert arrays is not None
    gait.save(tmp_path / "closed.npz", controller_arrays=arrays)
    from_file = controller_from_file(gaitfile.read(tmp_path / "closed.npz"), RobotProfile.default())
    np.testing.assert_array_equal(from_file.goals, controller_for(gait, ModelVariant()).goals)
    assert from_file.feedback
    gait.save(tmp_path / "bare.npz")
    with pytest.raises(ParameterError, match="controller arrays"):
        controller_from_file(gaitfile.read(tmp_path / "bare.npz"), RobotProfile.default())
    gait.save(tmp_path / "half.npz", controller_arrays={"planned_torque": arrays["planned_torque"]})
    with pytest.raises(FileFormatError, match="all together"):
        gaitfile.read(tmp_path / "half.npz")


def test_feedforward_goals_stay_within_deploys_step() -> None:
    gait = plan(GaitParams(feedforward="on"))
    goals = controller_for(gait, ModelVariant()).goals
    assert np.abs(np.diff(gait.q, axis=0)).max() <= GOAL_SPEED_LIMIT * darwin.CONTROL_PERIOD  # the plan
    assert np.abs(np.diff(goals, axis=0)).max() <= GOAL_SPEED_LIMIT * darwin.CONTROL_PERIOD + 1e-12
    assert np.abs(goals - gait.q).max() > 0.05  # the deflection is there (the stance knee: ~0.2 rad)
