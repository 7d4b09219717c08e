"""The robot profile: the shipped default, derivations from the MX-28 firmware, round trip, bad files."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from tuner import darwin
from tuner.errors import TunerError
from tuner.profile import (
    DEFAULT_PROFILE,
    LATERAL_IDS,
    SAGITTAL_IDS,
    Figure,
    Gains,
    ProfileError,
    RobotProfile,
)


@pytest.fixture(scope="module")
def profile() -> RobotProfile:
    return RobotProfile.default()


def _text() -> str:
    return DEFAULT_PROFILE.read_text(encoding="utf-8")


# --- the shipped profile ------------------------------------------------------------------------


def test_default_gains_are_what_the_framework_runs(profile: RobotProfile) -> None:
    """Legs and head P = 32 (WB-J), arms P = 8 (the walking engine's soft arms), I = D = 0."""
    for servo_id in darwin.JOINT_IDS:
        expected = 8 if servo_id <= 6 else 32
        assert profile.gains(servo_id) == Gains(d=0, i=0, p=expected)


def test_stiffness_is_derived_from_the_p_gain(profile: RobotProfile) -> None:
    """K = kt·V·H·P/R: 12.6 N·m/rad at P = 32 (facts §4.1), a quarter at P = 8, range around it."""
    leg, arm = profile.stiffness(11), profile.stiffness(1)
    assert leg.value == pytest.approx(1.786 * 12.0 * 0.158 * 32 / 8.57)
    assert leg.value == pytest.approx(12.6, rel=0.01)
    assert arm.value == pytest.approx(leg.value / 4)
    assert leg.low < leg.value < leg.high
    # The range spans the servo's real uncertainty (issue 9: ±10 % was far too narrow).
    assert leg.low / leg.value < 0.7 and leg.high / leg.value > 1.4


def test_torque_limit_and_damping_give_the_datasheet_speed(profile: RobotProfile) -> None:
    """Full-duty stall torque ≈ the 12 V 2.5 N·m × the duty cap; (τ_max − friction)/damping ≈ 5.76 rad/s."""
    limit = profile.torque_limit().value
    assert limit == pytest.approx(darwin.STALL_TORQUE * 0.9625, rel=0.01)
    knee = 13
    speed = (limit - profile.coulomb_friction(knee).value) / profile.damping(knee).value
    assert speed == pytest.approx(darwin.NO_LOAD_SPEED, rel=0.1)


def test_group_stiffness_ranges(profile: RobotProfile) -> None:
    low, high = profile.stiffness_range(SAGITTAL_IDS)
    assert (low, high) == profile.stiffness_range(LATERAL_IDS)
    leg = profile.stiffness(11)
    assert low == pytest.approx(leg.low / leg.value) and high == pytest.approx(leg.high / leg.value)


def test_measured_joint_figures_override_the_derivation(profile: RobotProfile) -> None:
    measured = Figure(15.0, 14.0, 16.0, "fit")
    servos = list(profile.servos)
    servos[12] = replace(servos[12], stiffness=measured, damping=Figure(0.5, 0.45, 0.55, "fit"))
    fitted = replace(profile, servos=tuple(servos))
    assert fitted.stiffness(13) == measured and fitted.damping(13).value == 0.5
    assert fitted.stiffness(14) == profile.stiffness(14)
    assert fitted.stiffness_range((13, 14)) == (max(14 / 15, profile.stiffness_range((14,))[0]), 16 / 15)


def test_every_figure_has_a_range_and_a_source(profile: RobotProfile) -> None:
    for group in (profile.motor, profile.gear, profile.torso, profile.floor, profile.bus):
        for figure in vars(group).values():
            assert figure.low <= figure.value <= figure.high and figure.source


def test_the_module_needs_no_mujoco() -> None:
    """Deploy on the robot's PC reads the profile with numpy and the standard library only."""
    code = (
        "import sys, tuner.profile as p; p.RobotProfile.default(); "
        "print(sorted(m for m in sys.modules if m in ('mujoco', 'scipy', 'viser')))"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"


# --- round trip ------------------------------------------------------------------------------------


def test_the_shipped_file_is_what_the_writer_writes(profile: RobotProfile) -> None:
    assert profile.to_toml() == _text()


def test_round_trip_toml_profile_toml(profile: RobotProfile, tmp_path: Path) -> None:
    servos = list(profile.servos)
    fitted = Figure(1e-3, 0.0, 2.5e-3, 'a "fit"')
    servos[0] = replace(servos[0], p_gain=254, i_gain=1, d_gain=7, armature=fitted)
    other = replace(
        profile.with_gains(20, p=1),
        name='my robot "Ada" — Ω\\ 2',
        servos=tuple(servos),
        torso=replace(profile.torso, com_y=Figure(-0.0031, -0.004, 1e-9, "measured\nby hanging")),
    )
    path = tmp_path / "ada.toml"
    other.save(path)
    back = RobotProfile.load(path)
    assert back == other
    assert back.to_toml() == path.read_text(encoding="utf-8")


# --- bad profiles: one clear line each --------------------------------------------------------


def _edited(old: str, new: str) -> str:
    text = _text()
    assert old in text
    return text.replace(old, new, 1)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        (_edited("[servo.7]  # r_hip_yaw\np_gain = 32\ni_gain = 0\nd_gain = 0\n", ""), "servo ID\\(s\\) 7"),
        (
            _edited(
                "[servo.13]  # r_knee\np_gain = 32\n", "[servo.13]\np_gain = 32\nstiffness = -1.0\n"
            ).replace("[servo.14]", 'stiffness_range = [-2.0, 0.0]\nstiffness_source = "x"\n[servo.14]'),
            "servo.13.stiffness=-1.0",
        ),
        (_edited("resistance = 8.57\n", "resistance = -8.57\n"), "motor.resistance=-8.57"),
        (  # the stiffness divides by it: was a ZeroDivisionError traceback
            _edited("resistance_range = [7.0, 11.6]", "resistance_range = [0.0, 11.6]"),
            "motor.resistance=8.57 is not allowed: must be > 0",
        ),
        (  # no stiffness to feed forward: was refused by the controller, naming neither file nor figure
            _edited("voltage = 12.0\nvoltage_range = [11.1, ", "voltage = 0.0\nvoltage_range = [0.0, "),
            "motor.voltage=0.0 is not allowed: must be > 0",
        ),
        (  # was "friction=1.0 … must lie within its range [1.0, 0.5]"
            _edited("friction_range = [0.5, 1.0]\n", "friction_range = [1.0, 0.5]\n"),
            r"floor.friction_range=\[1.0, 0.5\] is not allowed: expected \[low, high\] with low <= high",
        ),
        (_edited("# r_hip_pitch\np_gain = 32", "\np_gain = 255"), "servo.11.p_gain=255"),
        (_edited("# r_shoulder_roll\np_gain = 8", "\np_gain = -1"), "servo.3.p_gain=-1"),
        (_edited("# r_shoulder_roll\np_gain = 8", "\np_gain = 8.5"), "servo.3.p_gain=8.5"),
        (  # was a stiffness=array([0. …]) error from the controller, naming neither file nor servo
            _edited("# r_shoulder_roll\np_gain = 8", "\np_gain = 0"),
            r"servo\.3\.p_gain=0 is not allowed: expected an integer 1\.\.254 \(P = 0 leaves the servo limp",
        ),
        (_edited("p_gain = 8\ni_gain = 0", "p_gain = 8\ni_gain = true"), "servo.1.i_gain=True"),
        (_edited("version = 1\n", "version = 1\ncolour = 3\n"), "unknown key colour"),
        (_edited("max_duty = 0.9625\n", "max_duty = 0.9625\nmin_duty = 0.1\n"), "unknown key motor.min_duty"),
        (_edited("# r_elbow\np_gain = 8\n", "\np_gain = 8\ntorque = 1\n"), "servo.5.torque"),
        (_edited("[servo.20]", "[servo.21]\np_gain = 1\ni_gain = 0\nd_gain = 0\n[servo.20]"), "servo.21"),
        (_edited("voltage = 12.0\n", "voltage = 13.0\n"), "within its range"),
        (_edited('armature_source = "', 'armature_sauce = "'), "armature_source is missing|armature_sauce"),
        (_edited("friction_range = [0.5, 1.0]\n", "friction_range = [0.5]\n"), "floor.friction_range"),
        (_edited('format = "darwin-op-robot-profile"', 'format = "urdf"'), "format='urdf'"),
        (_edited("version = 1", "version = 2"), "version=2"),
        (_edited("[bus]\ndelay_ticks = 1.0", "[bus]\ndelay_ticks = 1.5"), "whole tick"),
        (_edited("[motor]", "[motor"), "not valid TOML"),
        (_text().split("[torso]")[0], "\\[torso\\] is missing"),
    ],
)
def test_bad_profiles_are_refused_with_one_line(text: str, match: str) -> None:
    with pytest.raises(ProfileError, match=match) as err:
        RobotProfile.from_toml(text, origin="bad.toml")
    message = str(err.value)
    assert isinstance(err.value, TunerError)
    assert "\n" not in message and message.startswith("bad.toml")


def test_an_unreadable_file_is_one_line(tmp_path: Path) -> None:
    with pytest.raises(ProfileError, match="cannot read the robot profile"):
        RobotProfile.load(tmp_path / "missing.toml")


def test_with_gains_checks_the_range(profile: RobotProfile) -> None:
    with pytest.raises(ProfileError, match=r"servo\.1\.p_gain=300"):
        profile.with_gains(1, p=300)
    with pytest.raises(ProfileError, match=r"servo\.1\.p_gain=0"):
        profile.with_gains(1, p=0)
    assert profile.with_gains(1, p=1, i=0, d=0).gains(1).p == 1  # I and D may be 0
    with pytest.raises(ProfileError, match="servo_id=21"):
        profile.gains(21)


# --- --robot on the command line -----------------------------------------------------------------


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "tuner.cli", *args], capture_output=True, text=True, timeout=120
    )


@pytest.mark.slow
def test_simulate_uses_the_robot_profile(profile: RobotProfile, tmp_path: Path) -> None:
    """``simulate --robot`` simulates that robot: a profile that names itself is reported, a bad one is
    refused with one line and exit code 2."""
    path = tmp_path / "mine.toml"
    replace(profile, name="my robot").save(path)
    done = _cli("simulate", "--robot", str(path), "--num-steps", "2", "--json")
    assert done.returncode in (0, 1), done.stderr
    assert '"robot_profile": "my robot"' in done.stdout
    path.write_text(profile.to_toml().replace("p_gain = 32", "p_gain = 300", 1), encoding="utf-8")
    done = _cli("simulate", "--robot", str(path), "--num-steps", "2")
    assert done.returncode == 2
    assert done.stderr.strip().count("\n") == 0 and "p_gain=300" in done.stderr
