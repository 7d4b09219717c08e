"""Identification: the hung excitation is a safe deploy, and a run + fit recovers a hidden robot.

THE test (issue 9, "Tests that must exist"): the physics emulator is built from a hidden profile
(stiffness +30 %, damping −20 %, Coulomb friction +40 %, armature +25 % on every servo, chosen
here), ``gait-tuner identify excite`` streams the excitation to it over the pty through the real
deploy path, ``gait-tuner identify fit`` fits the shipped profile to the log, and every identified
figure must be within 10 % of the hidden one. The emulator runs in ``--lockstep`` (one 8 ms tick per
goal SYNC_WRITE), so the run is what the bus commanded however loaded the machine: on the wall
clock a descheduled deploy thread would stretch ticks the log cannot see.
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
from conftest import PATIENT

import tuner.robot.checks as checks
from tuner import darwin
from tuner.cli import DEPLOY_COMPLETED, main
from tuner.identify import GROUPS, HANG_POSE, IdentifyError, plan_excitation
from tuner.profile import RobotProfile
from tuner.robot.checks import DeployConfig, check_gait
from tuner.robot.log import DeployLog
from tuner.sim.identify import FIGURES, figure_of, fit, scaled_profile
from tuner.sim.model import joint_qpos_adr, load_model

ROOT = Path(__file__).resolve().parents[1]
HIDDEN = {"stiffness": 1.3, "damping": 0.8, "coulomb_friction": 1.4, "armature": 1.25}
"""The hidden robot's figures as factors on the shipped profile's, every servo."""
PATIENT_CONFIG = DeployConfig(
    power_wait=0.0, usb_allowance=PATIENT, sensor_timeout=1.0, max_servo_read_failures=5, lock_memory=False
)
"""Deploy's defaults (2 s ramp, the profile's gains) but patient reads: the emulator is another
process on a loaded machine, and deploy's fault handling is test_deploy's subject."""


def hidden_profile() -> RobotProfile:
    return scaled_profile(RobotProfile.default(), HIDDEN, "hidden robot (test_identify)")


def test_the_hang_pose_is_near_the_walk_ready_keyframe() -> None:
    """Gravity loads the pitch joints as when walking: within 0.1 rad of the default gait's first pose
    (the excitation pose is fixed, knees 50°; the default's first pose moves with the default)."""
    model = load_model()
    key = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_KEY, darwin.WALK_READY_KEY)
    np.testing.assert_allclose(HANG_POSE, model.key_qpos[key][joint_qpos_adr(model)], atol=0.1)


def test_the_excitation_passes_every_deploy_check_and_moves_each_group_in_turn() -> None:
    exc = plan_excitation()
    checked = check_gait(exc.frames(), force=True)  # limits, per-tick step, ticks in range
    assert checked.goals.shape == exc.q.shape
    assert [g.name for g, *_ in exc.segments] == [g.name for g in GROUPS]
    for group, a, b in exc.segments:
        moving = np.flatnonzero(np.ptp(exc.q[a:b], axis=0) > 0)
        assert moving.tolist() == sorted(group.columns)
        assert (exc.watch[a:b] == np.array(group.columns)).all()
        # Left and right turn the same way in the torso frame: feet never approach each other.
        right, left = (
            np.array(darwin.JOINTS[c].axis) * (exc.q[a:b, c] - HANG_POSE[c])[:, None] for c in group.columns
        )
        if group.name != "head":
            np.testing.assert_allclose(right, left, atol=1e-12)
    peak_speed = np.abs(np.diff(exc.q, axis=0)).max() / checks.DEFAULT_CONFIG.period
    assert peak_speed <= 0.9 * darwin.NO_LOAD_SPEED


def test_a_log_that_is_not_the_excitation_is_refused(tmp_path: Path) -> None:
    exc = plan_excitation()
    k = 40
    goals = darwin.angle_to_ticks(exc.q[:k]) + 3
    goals[-1, 5] += 1  # one goal that is not the excitation's
    log = DeployLog(
        t=np.arange(k) * 0.008,
        goal_ticks=goals,
        accel=np.tile([0.0, 0.0, 1.0], (k, 1)),
        gyro=np.zeros((k, 3)),
        voltage=np.full(k, 12.0),
        present_ticks=np.full((k, 20), -1),
        gait_start=0,
        events=(),
        outcome="stopped",
        reason="test",
        port="",
        gait_name="identify",
    )
    with pytest.raises(IdentifyError, match="row 39 of the log is not the identification excitation"):
        fit(log, RobotProfile.default())
    log = replace(
        log,
        goal_ticks=goals[:-1],
        t=log.t[:-1],
        accel=log.accel[:-1],
        gyro=log.gyro[:-1],
        voltage=log.voltage[:-1],
        present_ticks=log.present_ticks[:-1],
        present_load=None,
    )
    with pytest.raises(IdentifyError, match="before any joint group's part was complete"):
        fit(log, RobotProfile.default())


@pytest.mark.slow
def test_identification_recovers_a_hidden_robot_over_the_pty(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    hidden = hidden_profile()
    hidden_path = tmp_path / "hidden.toml"
    hidden.save(hidden_path)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [
        sys.executable,
        "-m",
        "tuner.cli",
        "emulate",
        "--physics",
        "--hang",
        "--lockstep",
        "--robot",
        str(hidden_path),
    ]
    emulator = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env=env)
    try:
        port = emulator.stdout.readline().rsplit(" on ", 1)[1].strip()
        assert "(hidden robot (test_identify)), hung by the torso, in lockstep" in emulator.stdout.readline()
        monkeypatch.setattr(checks, "DEFAULT_CONFIG", PATIENT_CONFIG)
        run = tmp_path / "run.npz"
        assert main(["identify", "excite", "--port", port, "--yes", "-o", str(run)]) == DEPLOY_COMPLETED
    finally:
        emulator.send_signal(signal.SIGINT)
        emulator.communicate(timeout=20)
    out = capsys.readouterr().out
    assert "knee            positions read" in out and "gait-tuner identify fit" in out
    log = DeployLog.load(run)
    assert log.outcome == "completed"
    # The excited joints were read (position and load) nearly every row of their part.
    for group, a, b in plan_excitation().segments:
        rows = slice(log.gait_start + a, log.gait_start + b)
        for c in group.columns:
            assert (log.present_ticks[rows, c] >= 0).mean() > 0.5, group.name
            assert np.isfinite(log.present_load[rows, c]).mean() > 0.5, group.name

    fitted_path = tmp_path / "my_robot.toml"
    assert main(["identify", "fit", str(run), "-o", str(fitted_path)]) == 0
    table = capsys.readouterr().out
    print(table)
    fitted = RobotProfile.load(fitted_path)
    base = RobotProfile.default()
    identified = 0
    for servo_id in darwin.JOINT_IDS:
        servo = fitted.servo(servo_id)
        for name in FIGURES:
            figure = getattr(servo, name)
            if figure is None:  # not identified: the base value was kept
                continue
            identified += 1
            truth = figure_of(hidden, name, servo_id).value
            assert figure.value == pytest.approx(truth, rel=0.10), (servo_id, name)
            assert figure.low <= figure.value <= figure.high
            was = figure_of(base, name, servo_id)
            assert figure.high - figure.low < was.high - was.low  # the range narrowed to the fit's
    assert identified >= 3 * 20  # stiffness, damping and friction of every servo at least
    assert math.isfinite(float(table.rsplit("fit took ", 1)[1].split(" s")[0]))


def test_an_unobservable_figure_is_reported_unidentified_not_an_overflow() -> None:
    """A run of the plain emulator (no load, no inertia) gave σ ≈ 400 in log space for a friction:
    `identify fit` ended in "error: math range error"."""
    from types import SimpleNamespace

    from tuner.sim.identify import _summarise

    n = len(FIGURES)
    jac = np.random.default_rng(1).normal(size=(40, n)) * [10.0, 10.0, 1e-150, 1e-9]  # friction: no info
    solution = SimpleNamespace(fun=np.full(40, 0.1), jac=jac, cost=0.2, x=np.zeros(n))
    problem = SimpleNamespace(
        replay=SimpleNamespace(group_in_model=np.array([0, 1]), measured_q=np.zeros((20, 2))),
        base={name: np.array([2.0, 2.0]) for name in FIGURES},
        evaluations=1,
    )
    fitted = {f.figure: f for f in _summarise(GROUPS[0], problem, solution).figures}  # type: ignore[arg-type]
    assert fitted["stiffness"].identified and fitted["stiffness"].value == 2.0
    assert not fitted["coulomb_friction"].identified and fitted["coulomb_friction"].high == math.inf
    assert not fitted["armature"].identified


def test_the_excitation_side_needs_only_numpy_and_pyserial() -> None:
    """``identify excite`` runs on the robot's PC: no MuJoCo, scipy, viser or rerun on its path."""
    from test_deploy import BLOCK

    script = BLOCK + "import tuner.identify, tuner.cli\nprint(len(tuner.identify.plan_excitation().q))\n"
    out = subprocess.run(
        [sys.executable, "-c", script],
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    assert int(out.stdout) == len(plan_excitation().q)


def test_a_bad_robot_profile_is_one_line_before_anything_moves(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(RobotProfile.default().to_toml().replace("p_gain = 32", "p_gain = 300", 1))
    assert main(["identify", "excite", "--port", "/dev/null", "--robot", str(bad), "--yes"]) == 2
    assert main(["emulate", "--robot", str(bad)]) == 2  # --robot needs --physics
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "servo.7.p_gain=300" in err[0] and "only with --physics" in err[1]
