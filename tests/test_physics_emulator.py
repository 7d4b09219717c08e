"""The physics-backed emulator: the MuJoCo robot behind the pty, driven by the real deploy path.

Walks and falls are compared with ``simulate`` of the same gait on the same variant. Those
comparisons run the physics in lockstep with the bus (one 8 ms tick per goal SYNC_WRITE): on the
wall clock, a loaded machine that deschedules the deploy thread stretches a tick, which changes the
walk a little from run to run; lockstep makes the run exactly what the bus commanded. The
real-time clock has its own tests (standing, keeping up, the CLI).
"""

import math
import os
import signal
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import mujoco
import numpy as np
import pytest
import sim_gaits
from conftest import PATIENT

from tuner import darwin
from tuner.errors import ParameterError, TunerError
from tuner.gait import Gait, GaitParams, plan
from tuner.robot import DeployConfig, DeployLog, Deployment, GaitFrames, connect
from tuner.robot.bus import Bus
from tuner.robot.devices import MX28, SERVO_IDS, ServoState, stream_entry, word_bytes
from tuner.robot.emulator import Emulator
from tuner.sim.physical_robot import HANG_LIFT, LiveState, PhysicalRobot
from tuner.sim.run import simulate

ROOT = Path(__file__).resolve().parents[1]
CONFIG = DeployConfig(
    ramp_min_duration=0.2,
    power_wait=0.0,
    usb_allowance=PATIENT,
    sensor_timeout=1.0,
    max_servo_read_failures=5,
)
"""Deploy's defaults (gains included: arms at P 8) but a short ramp and patient reads: a loaded
machine deschedules the emulator, and deploy's fault handling is test_deploy's subject, not this file's."""
PRIORITY = 30
"""SCHED_RR for the emulator's threads where allowed, as in test_deploy."""
PERIOD = darwin.CONTROL_PERIOD


def _deploy(
    physical: PhysicalRobot, gait: Gait, tmp_path: Path, force: bool = False, config: DeployConfig = CONFIG
) -> tuple[DeployLog, list[LiveState], np.ndarray]:
    """Save ``gait`` with its simulated verdict, deploy it to ``physical`` over a pty; the log, the
    live states the backend published, and the simulated time at which each row was sent."""
    path = tmp_path / "gait.npz"
    gait.save(path, verdict=simulate(gait).verdict.to_dict())
    states: list[LiveState] = []
    physical.subscribe(states.append)
    with Emulator(backend=physical, realtime_priority=PRIORITY) as emu:
        robot = connect(emu.port, config)
        try:
            deployment = Deployment(robot, GaitFrames.read(path), force=force, config=config)
            deployment.start()
            assert deployment.wait(60.0)
        finally:
            robot.close()
        if physical.lockstep:  # the clock starts at torque-on, between rows 0 and 1; a row = a period
            sent = np.arange(len(emu.goal_log)) * PERIOD
        else:
            assert physical.motion_start is not None
            sent = np.array([t for t, _ in emu.goal_log]) - physical.motion_start
    return deployment.log, states, sent


def _state_when(states: list[LiveState], t: float) -> LiveState:
    """The published state nearest simulated time ``t`` (lockstep: exactly at it)."""
    times = np.array([s.t for s in states])
    k = int(np.argmin(np.abs(times - t)))
    assert abs(times[k] - t) < 0.005, f"no state near t={t:.3f} s"
    return states[k]


def test_standing_robot_reports_its_pose_and_one_g_up() -> None:
    """Real time. Before motion starts it stands settled in the walk_ready pose and says so."""
    physical = PhysicalRobot.for_variant()
    with Emulator(backend=physical, realtime_priority=PRIORITY) as emu:
        robot = connect(emu.port, CONFIG)
        try:
            present = robot.present_ticks()
            reading = robot.sensors()
        finally:
            robot.close()
    expected = darwin.angle_to_ticks(sim_gaits.first_pose())
    assert np.abs(present - expected).max() <= 40  # the knees sag a little under the weight at P 32
    accel = np.array(reading.accel)
    assert np.linalg.norm(accel) == pytest.approx(1.0, abs=0.03)
    tilt = math.degrees(math.atan2(math.hypot(accel[0], accel[1]), accel[2]))
    pitch = math.degrees(2 * math.asin(physical.live.qpos[5]))  # the torso's forward pitch (19° planned)
    assert tilt == pytest.approx(pitch, abs=2.0) and accel[0] < 0  # leaning forward: gravity's x is -
    assert np.abs(reading.gyro).max() < 8.0
    assert physical.report().batches == 0  # no servo had torque on: nothing was stepped


def _stream(bus: Bus, goals: np.ndarray, p_gain: np.ndarray) -> None:
    bus.sync_write(
        MX28.STREAM_START,
        MX28.STREAM_LENGTH,
        [(i, stream_entry(0, 0, int(p), int(g))) for i, p, g in zip(SERVO_IDS, p_gain, goals, strict=True)],
    )


def _step_response(p_gain: int, latency: float = 0.0, ticks: int = 40) -> tuple[int, list[ServoState]]:
    """Hung, lockstep: head pan (vertical axis, no gravity torque) commanded +0.3 rad at P ``p_gain``;
    the step in ticks and the servo's state after each of ``ticks`` 8 ms ticks."""
    physical = PhysicalRobot.for_variant(hang=True, lockstep=True, latency=latency)
    pan = darwin.JOINT_INDEX["head_pan"]
    with (
        Emulator(backend=physical, realtime_priority=PRIORITY) as emu,
        Bus(emu.port, usb_allowance=PATIENT) as bus,
    ):
        bus.write(200, 24, b"\x01")
        start = np.array(
            [
                ServoState.from_bytes(bus.read(i, MX28.STATE_START, MX28.STATE_LENGTH)).position
                for i in SERVO_IDS
            ]
        )
        gains = np.full(20, 32)
        gains[pan] = p_gain
        _stream(bus, start, gains)
        bus.sync_write(MX28.MOVING_SPEED, 2, [(i, word_bytes(0)) for i in SERVO_IDS])
        for i in SERVO_IDS:
            bus.write(i, MX28.TORQUE_ENABLE, b"\x01")
        goal = start.copy()
        goal[pan] += round(0.3 / darwin.RAD_PER_TICK)
        states = []
        for _ in range(ticks):
            _stream(bus, goal, gains)
            states.append(
                ServoState.from_bytes(bus.read(SERVO_IDS[pan], MX28.STATE_START, MX28.STATE_LENGTH))
            )
    # Still hanging where it was put, HANG_LIFT above its standing pose, feet in the air.
    assert np.linalg.norm(physical.live.qpos[:3] - physical.data.mocap_pos[0]) < 0.005
    feet = [mujoco.mj_name2id(physical.model, mujoco.mjtObj.mjOBJ_BODY, f"{side}_foot") for side in "lr"]
    assert physical.data.xpos[feet, 2].min() > 0.5 * HANG_LIFT
    return goal[pan] - start[pan], states


def test_present_position_tracks_the_goal_with_the_servo_lag_and_p_gain() -> None:
    step, stiff = _step_response(32)
    positions = np.array([s.position for s in stiff])
    fraction = (positions - positions[0]) / step
    assert 0.0 < fraction[1] < 0.6  # one tick later it has started, not arrived: the servo lags
    assert np.all(np.diff(positions[:10]) >= 0)
    assert fraction[-1] == pytest.approx(1.0, abs=0.02)  # and settles on the goal (12-bit ticks)
    assert stiff[2].speed > 0 and stiff[2].load > 0  # moving CCW (+), pushing CCW (+)
    assert abs(stiff[-1].speed) < 20
    _, soft = _step_response(8)
    soft_fraction = (np.array([s.position for s in soft]) - soft[0].position) / step
    # A quarter of the stiffness: slower to the goal.
    t_stiff, t_soft = (int(np.argmax(f > 0.63 * f[-1])) for f in (fraction, soft_fraction))
    assert t_soft >= 1.5 * t_stiff
    # A latency of two ticks: the same response, two ticks later.
    _, late = _step_response(32, latency=2 * PERIOD)
    late_positions = np.array([s.position for s in late])
    np.testing.assert_array_equal(late_positions[:3], positions[0])
    assert np.abs(late_positions[2:-2] - positions[:-4]).max() <= 2


def _lean(direction: float, duration: float = 2.5) -> Gait:
    """Stand, then from 0.3 s pitch both ankles 30° over 0.25 s (``direction`` +1 forward, -1 back):
    a gait deploy's speed check lets through, that topples the robot."""
    n = round(duration / sim_gaits.TS)
    t = np.arange(n) * sim_gaits.TS
    lean = direction * math.radians(30.0) * np.clip((t - 0.3) / 0.25, 0.0, 1.0)
    q = np.tile(sim_gaits.first_pose(), (n, 1))
    for name in ("r_ankle_pitch", "l_ankle_pitch"):
        j = darwin.JOINT_INDEX[name]
        q[:, j] -= lean * darwin.JOINTS[j].axis[1]
    return sim_gaits.held_gait(q)


@pytest.mark.parametrize(("direction", "way"), [(1.0, "forward"), (-1.0, "backward")])
def test_a_fall_of_the_simulated_robot_trips_deploys_fall_check(
    direction: float, way: str, tmp_path: Path
) -> None:
    gait = _lean(direction)
    verdict = simulate(gait).verdict
    assert verdict.fell and verdict.fall_direction == way
    log, _, _ = _deploy(PhysicalRobot.for_variant(lockstep=True), gait, tmp_path, force=True)
    # Deploy's direction word is not checked: it comes from the accelerometer, which reads ~0 g while
    # the robot tumbles (free fall), so a backward fall can be named "forward".
    assert log.outcome == "fault" and "fall: tilted" in log.reason, log.reason
    # The fall shows on the gyro as a pitch rate about y (+y = nose down, x forward / z up).
    pitch_rate = log.gyro[log.gait_start :, 1]
    peak = pitch_rate[np.nanargmax(np.abs(pitch_rate))]
    assert abs(peak) > 60.0 and np.sign(peak) == direction
    # Deploy trips within a sensor window (0.1 s) + the tilt from 45° on of simulate's fall time.
    tripped = (len(log.t) - 1 - log.gait_start) * PERIOD
    assert verdict.fall_time < tripped < verdict.fall_time + 0.4


@pytest.mark.slow
@pytest.mark.parametrize("lockstep", [True, False], ids=["lockstep", "real-time"])
def test_same_gait_same_variant_simulate_and_the_physics_emulator_agree(
    lockstep: bool, tmp_path: Path
) -> None:
    """Walked/fell agree, and the distance walked is within 10 % (measured as simulate does: the
    whole-body CoM's x from the gait's first tick to its last). Deploy's own 2 s ramp: torque-on
    holds the present (sagged) pose as the goal, the robot sags further and needs about a second to
    settle again, as simulate lets it (a 0.2 s ramp walks 4 % further). Lockstep is exact; on the
    wall clock a late deploy row holds the previous goal longer, which has moved the result by up
    to 3 % at load average 16 on the 2-core VM."""
    gait = plan(GaitParams(num_steps=4))
    verdict = simulate(gait).verdict
    assert verdict.walked and verdict.distance > 0.1  # a gait worth comparing
    physical = PhysicalRobot.for_variant(lockstep=lockstep, realtime_priority=PRIORITY)
    log, states, sent = _deploy(physical, gait, tmp_path, config=replace(CONFIG, ramp_min_duration=2.0))
    assert log.outcome == "completed", log.reason
    first = _state_when(states, sent[log.gait_start])
    last = _state_when(states, sent[log.gait_start + len(gait.t) - 1])
    distance = last.com[0] - first.com[0]
    assert distance == pytest.approx(verdict.distance, rel=0.10)
    assert abs(last.com[1] - first.com[1]) < 0.05  # and walked straight ahead
    quat = np.array([s.qpos[3:7] for s in states])
    upright = 1 - 2 * (quat[:, 1] ** 2 + quat[:, 2] ** 2)  # cosine of the torso's tilt
    assert np.all(upright > math.cos(math.radians(45)))  # never fell


def test_realtime_physics_keeps_up_with_the_wall_clock(tmp_path: Path) -> None:
    """Real time: a 1 s stand streamed through deploy; the physics clock matches the wall clock."""
    physical = PhysicalRobot.for_variant(realtime_priority=PRIORITY)
    log, states, _ = _deploy(physical, sim_gaits.standing(1.0), tmp_path)
    assert log.outcome == "completed", log.reason
    report = physical.report()
    # Loose bounds: this is a loaded 2-core machine; the figures themselves are in docs/robot.md.
    assert report.simulated > 1.0 and report.realtime_factor > 0.9 and report.max_lag < 0.5
    assert report.headroom > 1
    assert np.nanmean(log.accel[log.gait_start :, 2]) > 0.9  # still standing
    assert states and all(s.lag >= 0 for s in states)


def test_no_fall_fault_and_no_hang_without_physics() -> None:
    with pytest.raises(ParameterError, match="falls by itself"):
        Emulator(faults=["fall:1.0"], backend=PhysicalRobot.for_variant(lockstep=True))
    from tuner.robot.emulator import emulate_cli

    with pytest.raises(TunerError, match=r"^--hang: only with --physics"):  # was "--hang/--lockstep/--ro…"
        emulate_cli(False, [], hang=True)


def test_emulate_physics_cli_serves_and_reports(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "tuner.cli", "emulate", "--physics", "--hang", "--lockstep"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env=env)
    try:
        port = proc.stdout.readline().rsplit(" on ", 1)[1].strip()
        assert "hung by the torso, in lockstep" in proc.stdout.readline()
        with Bus(port, usb_allowance=PATIENT) as bus:
            bus.ping(200)
    finally:
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=10)
    assert proc.returncode == 0
    assert "physics: never started" in out
