"""Deploying a gait over a real pty to the emulator: what is streamed, what is refused, how it stops."""

import json
import math
import os
import re
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import tuner.robot.checks as checks
import tuner.robot.stream as stream
from tuner import gaitfile
from tuner.cli import DEPLOY_COMPLETED, DEPLOY_LOG_LOST, DEPLOY_MOVED, DEPLOY_NOT_MOVED, main
from tuner.darwin import JOINT_INDEX, NO_LOAD_SPEED, RAD_PER_TICK, WALK_POSE_UPPER_BODY, angle_to_ticks
from tuner.errors import FileFormatError
from tuner.profile import RobotProfile
from tuner.robot.checks import DeployConfig, DeployRefused, GaitFrames, check_gait, ramp
from tuner.robot.connect import connect, list_ports
from tuner.robot.devices import MX28, word, word_bytes
from tuner.robot.emulator import Emulator
from tuner.robot.log import LOG_FOLDER, DeployLog, Journal, journal_path
from tuner.robot.stream import Deployment, sync_write_packet

ROOT = Path(__file__).resolve().parents[1]
FAST = DeployConfig(
    ramp_min_duration=0.2, power_wait=0.0, usb_allowance=0.1, sensor_timeout=0.3, lock_memory=False
)
"""Short ramp, no power wait; patient timeouts (a loaded CI machine may deschedule the emulator);
no mlockall of the test process (the numpy-only CLI subprocess test locks, as deploy does)."""
EMULATOR_PRIORITY = 30
"""The in-process emulator thread answers under SCHED_RR where allowed, as hardware would."""
MAX_TICKS_PER_TICK = FAST.speed_fraction * NO_LOAD_SPEED * FAST.period / RAD_PER_TICK + 1
"""Largest goal change between two rows the checks allow (+1 for rounding); ticks."""
R_KNEE, L_KNEE = JOINT_INDEX["r_knee"], JOINT_INDEX["l_knee"]


def synthetic_gait(duration: float = 0.8, verdict: dict | None = None) -> GaitFrames:
    """Arms and head in the walking pose, knees flexing 0.6 ± 0.2 rad at 1.25 Hz: smooth and legal."""
    t = np.arange(0.0, duration, 0.008)
    q = np.zeros((len(t), 20))
    for name, angle in WALK_POSE_UPPER_BODY.items():
        q[:, JOINT_INDEX[name]] = angle
    q[:, R_KNEE] = 0.6 + 0.2 * np.sin(2 * np.pi * t / 0.8)
    q[:, L_KNEE] = -q[:, R_KNEE]
    return GaitFrames(t, q, {"walked": True} if verdict is None else verdict, "synthetic")


@pytest.fixture
def emulator() -> Iterator[Emulator]:
    with Emulator(realtime_priority=EMULATOR_PRIORITY) as emu:
        yield emu


def run(
    emulator: Emulator, frames: GaitFrames, offsets: np.ndarray | None = None, stop_after: float | None = None
):
    robot = connect(emulator.port, FAST)
    try:
        deployment = Deployment(robot, frames, offsets=offsets, config=FAST)
        deployment.start()
        if stop_after is not None:
            time.sleep(stop_after)
            deployment.stop()
        assert deployment.wait(20.0)
        return deployment, deployment.log
    finally:
        robot.close()


def emulator_goals(emulator: Emulator) -> np.ndarray:
    return np.array([goals for _, goals in emulator.goal_log])


def assert_no_jump(log, emulator: Emulator, unreachable: tuple[int, ...] = ()) -> None:
    """Consecutive streamed goals never differ by more than the speed check allows, and the
    servos hold exactly the last row that was logged (nothing was sent after the stop).
    ``unreachable`` columns (a muted servo) never received their goals and are not compared."""
    assert np.abs(np.diff(log.goal_ticks, axis=0)).max() <= MAX_TICKS_PER_TICK
    time.sleep(0.05)
    keep = [c for c in range(20) if c not in unreachable]
    received = emulator_goals(emulator)[:, keep]
    np.testing.assert_array_equal(received[-1], log.goal_ticks[-1, keep])
    np.testing.assert_array_equal(received, log.goal_ticks[: len(received), keep])


def test_streamed_goals_are_the_gait_in_ticks_plus_offsets(emulator: Emulator) -> None:
    frames = synthetic_gait()
    offsets = np.arange(20) * 3 - 30
    deployment, log = run(emulator, frames, offsets)
    assert log.outcome == "completed", log.reason
    assert deployment.progress == 1.0 and deployment.done
    expected = angle_to_ticks(frames.q) + offsets
    np.testing.assert_array_equal(log.goal_ticks[log.gait_start :], expected)
    # What the servos received, byte for byte, is what the log says was sent.
    np.testing.assert_array_equal(emulator_goals(emulator), log.goal_ticks)
    # Row 0 is the present pose (the emulator's servos start at 2048); the ramp ends at frame 0.
    np.testing.assert_array_equal(log.goal_ticks[0], np.full(20, 2048))
    assert log.gait_start >= round(FAST.ramp_min_duration / FAST.period)
    assert np.abs(log.goal_ticks[log.gait_start - 1] - expected[0]).max() <= MAX_TICKS_PER_TICK
    for i, servo in emulator.servos.items():
        assert servo.table[MX28.TORQUE_ENABLE] == 1
        assert servo.table[MX28.P_GAIN] == RobotProfile.default().gains(i).p  # soft arms: P 8
        assert word(servo.table, MX28.MOVING_SPEED) == 0
    np.testing.assert_allclose(np.nanmean(log.accel, axis=0), [0, 0, 1], atol=1e-9)
    assert np.nanmean(log.voltage) == 12.0
    assert np.median(np.diff(log.t[1:])) == pytest.approx(0.008, abs=5e-4)
    assert (log.present_ticks >= 0).sum(axis=1).max() == 1  # one servo's state read per row
    assert any("torque on" in text for _, text in log.events)
    # One line says what real-time treatment the stream got (granted or not, and why).
    assert re.fullmatch(
        r"streaming thread: (SCHED_RR priority 31|real-time .*); memory (locked|not locked .*)",
        log.events[0][1],
    )


def test_deploy_writes_exactly_the_profiles_gains(emulator: Emulator) -> None:
    """Issue 9: the gains come from the robot profile, the only copy (no 32 / 8 in deploy)."""
    profile = RobotProfile.default()
    for servo_id in range(1, 21):  # every servo its own D, I, P, none of them the shipped ones
        profile = profile.with_gains(servo_id, p=40 + servo_id, i=servo_id % 3, d=2 * servo_id)
    config = replace(FAST, profile=profile)
    robot = connect(emulator.port, config)
    try:
        deployment = Deployment(robot, synthetic_gait(0.2), config=config)
        deployment.start()
        assert deployment.wait(20.0)
    finally:
        robot.close()
    assert deployment.log.outcome == "completed", deployment.log.reason
    for i, servo in emulator.servos.items():
        d, ig, p = profile.gains(i)
        assert (servo.table[MX28.D_GAIN], servo.table[MX28.I_GAIN], servo.table[MX28.P_GAIN]) == (d, ig, p)
    assert any("P 41 I 1 D 2 on ID 1" in text for _, text in deployment.log.events)
    packet = sync_write_packet(np.full(20, 2048), config)
    assert packet[7:14] == bytes((1, 2, 1, 41, 0, 0x00, 0x08))  # ID 1: D, I, P, 0, goal 2048


def test_real_planned_gait_is_checked_and_deployed(emulator: Emulator) -> None:
    gait_module = pytest.importorskip("tuner.gait")
    gait = gait_module.plan(gait_module.GaitParams(num_steps=2))
    frames = GaitFrames(gait.t, gait.q, {"walked": True}, "planned")
    fastest = np.abs(np.diff(gait.q, axis=0)).max() / FAST.period
    if fastest > FAST.speed_fraction * NO_LOAD_SPEED:  # the check must catch it, naming the joint
        with pytest.raises(DeployRefused, match=r"rad/s\); allowed"):
            check_gait(frames, config=FAST)
        return
    _, log = run(emulator, frames)
    assert log.outcome == "completed", log.reason
    np.testing.assert_array_equal(log.goal_ticks[log.gait_start :], angle_to_ticks(gait.q))


def test_default_ramp_takes_two_seconds_and_respects_its_speed() -> None:
    start, target = np.full(20, 2048), np.full(20, 2048)
    target[12] = 2048 + 1500  # a long move stretches the ramp beyond 2 s
    rows = ramp(start, target)
    assert len(rows) * 0.008 >= 2.0
    np.testing.assert_array_equal(rows[0], start)
    peak = np.abs(np.diff(np.vstack([rows, target]), axis=0)).max() * RAD_PER_TICK / 0.008
    rounding = RAD_PER_TICK / 0.008  # goals are whole ticks
    assert peak <= DeployConfig().ramp_speed_fraction * NO_LOAD_SPEED * 1.01 + rounding
    assert len(ramp(start, start + 3)) * 0.008 == pytest.approx(2.0)


@settings(max_examples=50, deadline=None)
@given(
    st.lists(st.integers(0, 4095), min_size=20, max_size=20),
    st.lists(st.integers(0, 4095), min_size=20, max_size=20),
)
def test_ramp_is_monotonic_and_lands_on_the_target(start: list[int], target: list[int]) -> None:
    rows = np.vstack([ramp(np.array(start), np.array(target), FAST), target])
    steps = np.diff(rows, axis=0) * np.sign(np.array(target) - np.array(start))
    assert (steps >= 0).all()
    assert np.abs(np.diff(rows, axis=0)).max() * RAD_PER_TICK / FAST.period <= (
        FAST.ramp_speed_fraction * NO_LOAD_SPEED * 1.05 + RAD_PER_TICK / FAST.period
    )


def _with(frames: GaitFrames, col: int, row: int, value: float) -> GaitFrames:
    q = frames.q.copy()
    q[row, col] = value
    return replace(frames, q=q)


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (
            lambda f: _with(f, R_KNEE, 50, 2.5),
            r"r_knee \(ID 13\) at t=0\.400 s \(frame 50\) is 2\.5000 rad.*above",
        ),
        (lambda f: _with(f, L_KNEE, 10, -2.3), r"l_knee \(ID 14\) at t=0\.080 s.*below its limits -2\.269"),
        (lambda f: _with(f, 0, 7, math.nan), r"r_shoulder_pitch \(ID 1\) at t=0\.056 s \(frame 7\) is nan"),
        (lambda f: _with(f, 0, 7, math.inf), r"is inf; every angle must be finite"),
        (lambda f: _with(f, R_KNEE, 30, 1.2), r"r_knee \(ID 13\) moves .* rad/s\); allowed 5\.18 rad/s"),
        (
            lambda f: replace(f, verdict={"walked": False, "fall_time": 1.5, "fall_direction": "left"}),
            "fell left",
        ),
        (lambda f: replace(f, verdict=None), "no simulated verdict"),
        (lambda f: replace(f, q=f.q[:, :19]), r"expected \(n,\) and \(n, 20\)"),
    ],
)
def test_refusals_name_the_problem(change, match: str) -> None:
    with pytest.raises(DeployRefused, match=match):
        check_gait(change(synthetic_gait()))


def test_offsets_outside_the_tick_range_are_refused() -> None:
    frames = synthetic_gait()
    frames.q[:, 0] = math.radians(179.9)  # r_shoulder_pitch near tick 4094
    offsets = np.zeros(20, dtype=int)
    offsets[0] = 10
    with pytest.raises(DeployRefused, match=r"r_shoulder_pitch \(ID 1\).*offset \+10\); allowed 0\.\.4095"):
        check_gait(frames, offsets)


def test_force_waives_only_the_verdict() -> None:
    fell = replace(synthetic_gait(), verdict={"walked": False, "fall_time": 1.0})
    checked = check_gait(fell, force=True)
    assert checked.goals.shape == (100, 20) and "forced" in (checked.warning or "")
    with pytest.raises(DeployRefused, match="above its limits"):
        check_gait(_with(fell, R_KNEE, 3, 3.0), force=True)


def test_a_missing_servo_refuses_before_anything_moves() -> None:
    with Emulator(faults=["mute:13"], realtime_priority=EMULATOR_PRIORITY) as emu:
        robot = connect(emu.port, FAST)
        try:
            assert set(robot.missing) == {13}
            with pytest.raises(DeployRefused, match=r"1 of 20 servos missing.*ID 13 \(r_knee\)"):
                Deployment(robot, synthetic_gait(), config=FAST)
        finally:
            robot.close()
        assert emu.goal_log == []


def test_servo_angle_limits_are_respected(emulator: Emulator) -> None:
    emulator.servos[13].table[MX28.CW_ANGLE_LIMIT : MX28.CW_ANGLE_LIMIT + 4] = word_bytes(2048) + word_bytes(
        2400
    )
    robot = connect(emulator.port, FAST)
    try:
        with pytest.raises(
            DeployRefused, match=r"r_knee \(ID 13\) needs goals .* CW/CCW limits 2048\.\.2400"
        ):
            Deployment(robot, synthetic_gait(), config=FAST)
    finally:
        robot.close()


@pytest.mark.parametrize(
    ("fault", "reason"),
    [
        ("mute:13@0.4", r"ID 13 failed 2 reads in a row"),
        ("low-voltage:0.4", r"low voltage: supply 9\.\d\d V is below the 10\.0 V minimum"),
        ("fall:0.4", r"fall: tilted \d+° forward"),
        ("close:0.4", r"serial port lost"),
        ("drop:0.7@0.4", r"failed 2 reads in a row: no reply|no valid CM-730 reading for 0\.3"),
        ("corrupt:0.7@0.4", r"failed 2 reads in a row|no valid CM-730 reading for 0\.3"),
    ],
)
def test_each_fault_stops_the_stream_without_a_jump(fault: str, reason: str) -> None:
    with Emulator(faults=[fault], seed=3, realtime_priority=EMULATOR_PRIORITY) as emu:
        _, log = run(emu, synthetic_gait(1.5))
        assert log.outcome == "fault"
        assert re.search(reason, log.reason), log.reason
        # stopped at the fault (a port closed at 0.4 s fails the next write: the last row is before it)
        assert 0.35 < log.t[-1] - log.t[0] < 1.4
        assert "holding" not in log.reason and log.events[-1][1].startswith("fault")
        if not fault.startswith("close"):
            assert_no_jump(log, emu, unreachable=(12,) if fault.startswith("mute") else ())


def test_servo_error_bits_stop_the_stream(emulator: Emulator) -> None:
    robot = connect(emulator.port, FAST)
    try:
        deployment = Deployment(robot, synthetic_gait(1.5), config=FAST)
        deployment.start()
        time.sleep(0.4)
        emulator.servos[5].table[MX28.MAX_VOLTAGE] = 100  # 12 V is now "out of limits" for ID 5
        assert deployment.wait(10.0)
    finally:
        robot.close()
    log = deployment.log
    assert log.outcome == "fault"
    assert "servo error: ID 5 reported error 0x01: input voltage out of limits" in log.reason
    assert_no_jump(log, emulator)


def test_list_ports_returns_device_paths() -> None:
    assert all(isinstance(p, str) for p in list_ports())


def test_stop_mid_stream_holds_the_last_pose(emulator: Emulator) -> None:
    deployment, log = run(emulator, synthetic_gait(2.0), stop_after=0.6)
    assert log.outcome == "stopped" and "stop requested" in log.reason
    assert 0.0 < deployment.progress < 0.8
    assert "holding the last commanded pose" in deployment.status
    assert_no_jump(log, emulator)
    rows = len(emulator.goal_log)
    time.sleep(0.1)
    assert len(emulator.goal_log) == rows  # nothing more is sent


def test_sync_write_packet_is_the_framework_cycle() -> None:
    packet = sync_write_packet(np.full(20, 2048) + np.arange(20))
    assert len(packet) == 148 and packet[5:7] == bytes((26, 6))
    d, i, p = RobotProfile.default().gains(1)
    assert packet[7:14] == bytes((1, d, i, p, 0, 0x00, 0x08))  # ID 1: D, I, P (arm), 0, goal 2048


WALKED = {"walked": True}


def save_frames(path: Path, frames: GaitFrames, verdict: dict | None = None) -> Path:
    """``frames`` as a complete saved gait (tuner.gaitfile), the planner's other arrays zero."""
    n = len(frames.t)
    arrays = {
        spec.name: np.zeros((n,) if spec.width is None else (n, spec.width), spec.dtype)
        for spec in gaitfile.SAMPLE_ARRAYS
    }
    arrays.update(t=frames.t, q=frames.q, footprints=np.zeros((0, 4)))
    gaitfile.write(path, gaitfile.GaitFile(arrays, params={}, verdict=verdict))
    return path


def test_gait_frames_read_t_q_and_verdict_through_the_gait_file_module(tmp_path: Path) -> None:
    frames = synthetic_gait()
    loaded = GaitFrames.read(save_frames(tmp_path / "walk.npz", frames, {"walked": True, "speed": 0.1}))
    np.testing.assert_array_equal(loaded.q, frames.q)
    assert loaded.verdict == {"walked": True, "speed": 0.1} and loaded.name == "walk"
    assert GaitFrames.read(save_frames(tmp_path / "plain.npz", frames)).verdict is None
    np.savez(tmp_path / "foreign.npz", t=frames.t, q=frames.q)
    with pytest.raises(FileFormatError, match="not a gait file"):
        GaitFrames.read(tmp_path / "foreign.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(FileFormatError, match=r"junk\.npz is not a gait file \(not an \.npz archive\)"):
        GaitFrames.read(tmp_path / "junk.npz")
    with pytest.raises(FileFormatError, match="cannot read"):
        GaitFrames.read(tmp_path / "missing.npz")


def test_cli_refuses_before_connecting_and_without_a_terminal(tmp_path: Path, capsys) -> None:
    fell = save_frames(tmp_path / "fell.npz", synthetic_gait(), {"walked": False})
    assert main(["deploy", str(fell), "--port", "/dev/no-such-port", "--yes"]) == DEPLOY_NOT_MOVED
    assert "fell" in capsys.readouterr().err  # refused on the gait: no port is ever opened
    ok = save_frames(tmp_path / "ok.npz", synthetic_gait(0.2), WALKED)
    with Emulator() as emu:
        assert main(["deploy", str(ok), "--port", emu.port, "--no-log"]) == DEPLOY_NOT_MOVED
        assert emu.goal_log == []
    assert "stdin is not a terminal" in capsys.readouterr().err


BLOCK = """
import sys
class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in {"mujoco", "viser", "rerun", "scipy"}:
            raise ImportError(f"{name} must not be imported on the deploy path")
sys.meta_path.insert(0, Block())
"""
BLOCKER = (
    BLOCK
    + """
import numpy as np
import tuner.robot.checks as checks
from tuner.cli import main
from tuner.robot import Emulator
from tuner.robot.checks import DeployConfig
# Defaults except patience: the emulator shares this process (and its GIL) on a loaded CI machine.
checks.DEFAULT_CONFIG = DeployConfig(ramp_min_duration=0.5, sensor_timeout=0.5, usb_allowance=0.1)
with Emulator(realtime_priority=30) as emu:
    code = main(["deploy", sys.argv[1], "--port", emu.port, "--offsets", sys.argv[2], "--yes", "--no-log"])
print("exit", code)
"""
)


def test_deploy_cli_runs_with_numpy_and_pyserial_only(tmp_path: Path) -> None:
    gait = save_frames(tmp_path / "walk.npz", synthetic_gait(0.3), WALKED)
    ini = tmp_path / "config.ini"
    ini.write_text("[Offset]\nID_13=5\n")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run(
        [sys.executable, "-c", BLOCKER, str(gait), str(ini)],
        capture_output=True,
        text=True,
        env=env,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    assert "exit 0" in out.stdout and "completed" in out.stdout, out.stdout
    locked = "memory locked" if os.geteuid() == 0 else "memory not locked"
    assert re.search(rf"^streaming thread: .*; {locked}", out.stdout, re.MULTILINE), out.stdout


def assert_logs_equal(saved: DeployLog, kept: DeployLog) -> None:
    for f in fields(DeployLog):
        a, b = getattr(saved, f.name), getattr(kept, f.name)
        if isinstance(b, np.ndarray):
            assert a.dtype == b.dtype, f.name
            np.testing.assert_array_equal(a, b, err_msg=f.name)  # NaN (a failed read) equals NaN
        else:
            assert a == b, f.name


@pytest.mark.parametrize(
    ("faults", "outcome", "code"),
    [((), "completed", 0), (("fall:0.4",), "fault", 1)],
    ids=["completed", "fault"],
)
def test_cli_deploy_keeps_its_log_next_to_the_gait(
    faults: tuple[str, ...], outcome: str, code: int, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    """Issue 6: every command sent and every reading is kept, also when the stream ends in a fault."""
    gait = save_frames(tmp_path / "walk.npz", synthetic_gait(1.2), WALKED)
    kept: list[Deployment] = []

    class Kept(Deployment):
        def __init__(self, *args, **kwargs) -> None:
            super().__init__(*args, **kwargs)
            kept.append(self)

    monkeypatch.setattr(checks, "DEFAULT_CONFIG", FAST)
    monkeypatch.setattr(stream, "Deployment", Kept)
    with Emulator(faults=list(faults), seed=3, realtime_priority=EMULATOR_PRIORITY) as emu:
        assert main(["deploy", str(gait), "--port", emu.port, "--yes"]) == code
        received = emulator_goals(emu)
    (path,) = (tmp_path / LOG_FOLDER).iterdir()
    assert re.fullmatch(r"walk-\d{8}-\d{6}\.npz", path.name)
    assert f"deployment log: {path}" in capsys.readouterr().out
    saved = DeployLog.load(path)
    assert_logs_equal(saved, kept[0].log)
    assert saved.outcome == outcome and saved.gait_name == "walk" and saved.port == emu.port
    np.testing.assert_array_equal(saved.goal_ticks, received)  # what the servos got, row for row
    assert saved.events[-1][1].startswith(outcome)
    if outcome == "fault":
        assert "fall" in saved.reason and len(saved.t) < saved.gait_start + 150
    else:
        np.testing.assert_array_equal(
            saved.goal_ticks[saved.gait_start :], angle_to_ticks(synthetic_gait(1.2).q)
        )


def test_cli_deploy_json_prints_one_summary_and_nothing_else(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    """Issue 13: ``deploy --json`` reports like every other command: one JSON object on stdout."""
    gait = save_frames(tmp_path / "walk.npz", synthetic_gait(0.4), WALKED)
    monkeypatch.setattr(checks, "DEFAULT_CONFIG", FAST)
    with Emulator(realtime_priority=EMULATOR_PRIORITY) as emu:
        assert main(["deploy", str(gait), "--port", emu.port, "--yes", "--json"]) == DEPLOY_COMPLETED
    summary = json.loads(capsys.readouterr().out)
    assert summary["outcome"] == "completed" and summary["moved"] and summary["exit_code"] == 0
    assert summary["gait_rows_sent"] == len(synthetic_gait(0.4).t)
    assert DeployLog.load(summary["log"]).outcome == "completed"


INTERRUPTED = (
    BLOCK
    + """
import os, signal, threading
import tuner.robot.checks as checks
import tuner.robot.stream as stream
from tuner.cli import main
from tuner.robot import Emulator
from tuner.robot.checks import DeployConfig
checks.DEFAULT_CONFIG = DeployConfig(ramp_min_duration=0.5, sensor_timeout=0.5, usb_allowance=0.1)
started = stream.Deployment.start
def start_then_ctrl_c(self):
    started(self)
    threading.Timer(0.8, os.kill, (os.getpid(), signal.SIGINT)).start()
stream.Deployment.start = start_then_ctrl_c
with Emulator(realtime_priority=30) as emu:
    code = main(["deploy", sys.argv[1], "--port", emu.port, "--yes", "--log", sys.argv[2]])
print("exit", code)
"""
)


def test_ctrl_c_stops_the_stream_and_the_log_is_still_written(tmp_path: Path) -> None:
    gait = save_frames(tmp_path / "walk.npz", synthetic_gait(3.0), WALKED)
    log = tmp_path / "elsewhere.npz"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run(
        [sys.executable, "-c", INTERRUPTED, str(gait), str(log)],
        capture_output=True,
        text=True,
        env=env,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    assert "exit 1" in out.stdout, out.stdout
    saved = DeployLog.load(log)
    assert saved.outcome == "stopped" and "stop requested" in saved.reason
    assert 0 < len(saved.t) < saved.gait_start + 375  # stopped well before the end of the 3 s gait
    assert {p.name for p in tmp_path.iterdir()} == {"walk.npz", "elsewhere.npz"}  # no temporary left


def test_no_log_keeps_nothing_and_an_unwritable_log_refuses_before_connecting(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    gait = save_frames(tmp_path / "walk.npz", synthetic_gait(0.2), WALKED)
    monkeypatch.setattr(checks, "DEFAULT_CONFIG", FAST)
    with Emulator(realtime_priority=EMULATOR_PRIORITY) as emu:
        assert main(["deploy", str(gait), "--port", emu.port, "--yes", "--no-log"]) == 0
    assert [p.name for p in tmp_path.iterdir()] == ["walk.npz"]
    (tmp_path / "a-file").write_text("")
    capsys.readouterr()
    assert (
        main(
            ["deploy", str(gait), "--port", "/dev/no-such-port", "--log", str(tmp_path / "a-file" / "x.npz")]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert "cannot keep the deployment log" in err and "no-such-port" not in err
    # A folder: the robot walked, then its journal was kept beside it (`--log /tmp`: /tmp.journal).
    assert main(["deploy", str(gait), "--port", "/dev/no-such-port", "--log", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "cannot keep the deployment log" in err and "it is a folder" in err and "no-such-port" not in err


def test_answering_no_moves_nothing_and_keeps_json_stdout_clean(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    """`deploy --json` answered "n" printed "not moved" on stdout, where only JSON goes."""
    gait = save_frames(tmp_path / "walk.npz", synthetic_gait(0.2), WALKED)
    monkeypatch.setattr(checks, "DEFAULT_CONFIG", FAST)
    monkeypatch.setattr(sys.stdin, "isatty", lambda: True)
    monkeypatch.setattr("builtins.input", lambda _question: "n")
    with Emulator(realtime_priority=EMULATOR_PRIORITY) as emu:
        assert main(["deploy", str(gait), "--port", emu.port, "--no-log", "--json"]) == DEPLOY_NOT_MOVED
    out, err = capsys.readouterr()
    assert out == "" and "not moved" in err


def test_deploy_log_round_trip_and_refusals(emulator: Emulator, tmp_path: Path) -> None:
    _, log = run(emulator, synthetic_gait(0.3))
    log = replace(log, events=(*log.events, (9.5, "unicode survives: 45° ✓")), reason="")
    path = tmp_path / "log.npz"
    log.save(path)
    assert_logs_equal(DeployLog.load(path), log)
    assert [p.name for p in tmp_path.iterdir()] == ["log.npz"]  # no temporary left behind
    empty = replace(
        log,
        t=log.t[:0],
        goal_ticks=log.goal_ticks[:0],
        accel=log.accel[:0],
        gyro=log.gyro[:0],
        voltage=log.voltage[:0],
        present_ticks=log.present_ticks[:0],
        present_load=log.present_load[:0],
        events=(),
    )
    empty.save(path)
    assert_logs_equal(DeployLog.load(path), empty)
    gait = save_frames(tmp_path / "walk.npz", synthetic_gait(0.1))
    with pytest.raises(FileFormatError, match="is not a deployment log"):
        DeployLog.load(gait)
    (tmp_path / "notes.txt").write_text("a deployment, honest")
    with pytest.raises(FileFormatError, match=r"not a deployment log \(\.npz\) nor its journal"):
        DeployLog.load(tmp_path / "notes.txt")
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    np.savez(tmp_path / "short.npz", **{**arrays, "accel": np.zeros((1, 3))})
    with pytest.raises(FileFormatError, match=r"accel has shape \(1, 3\), expected \(0, 3\)"):
        DeployLog.load(tmp_path / "short.npz")


# -- issue 14: nothing unchecked reaches a servo -------------------------------------------------


def lie_about(emulator: Emulator, servo_id: int, ticks: int) -> None:
    """Servo ``servo_id``'s position sensor reports ``ticks`` whatever the servo does."""
    servo = emulator.servos[servo_id]
    real = servo.refresh

    def lying(now: float) -> None:
        real(now)
        servo.table[MX28.PRESENT_POSITION : MX28.PRESENT_POSITION + 2] = word_bytes(ticks)

    servo.refresh = lying  # type: ignore[method-assign]


def test_a_lying_position_sensor_refuses_before_any_goal_is_sent(emulator: Emulator) -> None:
    """The issue's reproduction: r_hip_yaw reads 3900 while it sits at 2048; the first SYNC_WRITE
    used to send ID 7 to 3900 (a 163° step at full speed) and the deploy said "completed"."""
    lie_about(emulator, 7, 3900)
    deployment, log = run(emulator, synthetic_gait())
    assert log.outcome == "refused" and not deployment.moved
    assert re.search(r"r_hip_yaw \(ID 7\) is at 3900 ticks .*outside its allowed goals", log.reason)
    assert emulator.goal_log == [] and all(s.table[MX28.TORQUE_ENABLE] == 0 for s in emulator.servos.values())
    assert "nothing was moved" in deployment.status


def test_two_reads_that_disagree_refuse(emulator: Emulator) -> None:
    """A sensor that flickers between two readings (every refresh alternates) is not trusted."""
    servo = emulator.servos[13]
    real, flips = servo.refresh, iter(range(10**9))

    def flicker(now: float) -> None:
        real(now)
        value = 2100 if next(flips) % 2 else 2048
        servo.table[MX28.PRESENT_POSITION : MX28.PRESENT_POSITION + 2] = word_bytes(value)

    servo.refresh = flicker  # type: ignore[method-assign]
    _, log = run(emulator, synthetic_gait())
    assert log.outcome == "refused", log.reason
    assert re.search(r"r_knee \(ID 13\) read (2048 then 2100|2100 then 2048) ticks", log.reason)
    assert emulator.goal_log == []


def test_offsets_that_put_the_present_pose_outside_the_limits_refuse(emulator: Emulator) -> None:
    offsets = np.zeros(20, dtype=np.int64)
    offsets[8] = 900  # r_hip_roll: its allowed goals become 2436..3619; it sits at 2048
    _, log = run(emulator, synthetic_gait(), offsets)
    assert log.outcome == "refused" and "r_hip_roll (ID 9) is at 2048 ticks" in log.reason
    assert emulator.goal_log == []


@pytest.mark.slow
@settings(max_examples=25, deadline=None)
@given(
    offsets=st.lists(st.integers(-1023, 1023) | st.just(0), min_size=20, max_size=20),
    start=st.lists(st.floats(-0.2, 1.2), min_size=20, max_size=20),
)
def test_no_goal_packet_ever_leaves_the_limits_or_steps_too_far(
    offsets: list[int], start: list[float]
) -> None:
    """For any offsets file and start pose the emulator accepts: every goal packet the servos
    receive is inside the joint limits + offset (and 0..4095), and no step exceeds the per-period
    limit. ``start`` is a fraction of each servo's allowed range (outside 0..1: outside the limits)."""
    text = "[Offset]\n" + "".join(f"ID_{i + 1:02d}={o}\n" for i, o in enumerate(offsets))
    calibration = checks_offsets(text)
    lo, hi = checks.goal_limits(calibration)
    pose = np.clip(np.rint(lo + np.array(start) * (hi - lo)), 0, 4095)
    config = replace(FAST, ramp_min_duration=0.05, ramp_speed_fraction=0.9)
    with Emulator(realtime_priority=EMULATOR_PRIORITY) as emu:
        for servo, ticks in zip(emu.servos.values(), pose, strict=True):
            servo.position = float(ticks)
            servo.refresh(time.perf_counter())
        robot = connect(emu.port, config)
        try:
            try:
                deployment = Deployment(robot, synthetic_gait(0.1), offsets=calibration, config=config)
            except DeployRefused:
                return  # the gait + offsets leave 0..4095: refused before anything is sent
            deployment.start()
            assert deployment.wait(20.0)
        finally:
            robot.close()
        received = emulator_goals(emu)
    inside = ((pose >= lo) & (pose <= hi)).all()
    # (a loaded machine may end a stream in a timing fault, even while reading the present pose:
    # the property is about the packets, which still count)
    if not inside:
        assert deployment.log.outcome in ("refused", "fault") and len(received) == 0, deployment.log.reason
        return
    assert deployment.log.outcome != "refused", deployment.log.reason
    assert ((received >= lo) & (received <= hi)).all()
    assert np.abs(np.diff(received, axis=0)).max() <= config.max_step_ticks


def checks_offsets(text: str) -> np.ndarray:
    from tuner.robot.calibration import parse_offsets

    return parse_offsets(text, "config.ini")


def test_low_supply_and_a_wrong_cm730_refuse_before_torque_on(emulator: Emulator) -> None:
    emulator._supply[0] = 9.5
    robot = connect(emulator.port, FAST)
    try:
        with pytest.raises(DeployRefused, match=r"^supply 9\.5 V is below the 10\.5 V minimum"):
            Deployment(robot, synthetic_gait(), config=FAST)
    finally:
        robot.close()
    assert emulator.goal_log == [] and all(s.table[MX28.TORQUE_ENABLE] == 0 for s in emulator.servos.values())
    with Emulator(realtime_priority=EMULATOR_PRIORITY) as other:
        other.cm730.table[0:2] = word_bytes(0x1234)
        with pytest.raises(DeployRefused, match=r"ID 200 .* reports model 0x1234, not a CM-730 \(0x7300\)"):
            connect(other.port, FAST)
        assert not other.cm730.bus_powered  # refused before the Dynamixel bus was powered


@pytest.mark.parametrize("sample_time", [0.001, 0.003, 0.005, 0.008, 0.009, 0.016, 0.02])
def test_resampling_plays_the_gait_at_its_planned_speed(sample_time: float) -> None:
    """Streamed duration == planned duration (n·Ts, to within half a period) for every allowed
    sample time, and row k is the gait at t = k·8 ms."""
    t = np.arange(0.0, 1.0, sample_time)
    frames = synthetic_gait()
    q = np.stack([np.interp(t, frames.t, frames.q[:, i]) for i in range(20)], axis=1)
    goals = check_gait(GaitFrames(t, q, WALKED), config=FAST).goals
    planned = len(t) * sample_time
    assert abs(len(goals) * FAST.period - planned) <= FAST.period / 2
    at = np.arange(len(goals)) * FAST.period
    expected = np.stack([np.interp(at, t, q[:, i]) for i in range(20)], axis=1)
    np.testing.assert_array_equal(goals, angle_to_ticks(expected))


# -- the log survives a crash and a full disk ---------------------------------------------------


def test_a_torn_journal_reads_up_to_the_tear(emulator: Emulator, tmp_path: Path) -> None:
    path = tmp_path / "log.npz.journal"
    journal = Journal(path, emulator.port, "synthetic")
    robot = connect(emulator.port, FAST)
    try:
        deployment = Deployment(robot, synthetic_gait(0.4), config=FAST, journal=journal)
        deployment.start()
        assert deployment.wait(20.0)
    finally:
        robot.close()
    whole = DeployLog.load(path)
    assert_logs_equal(whole, deployment.log)
    data = path.read_bytes()
    for cut in (len(data) // 3, len(data) // 2 + 7, len(data) - 5):
        path.write_bytes(data[:cut])
        torn = DeployLog.load(path)
        k = len(torn.t)
        assert 0 < k <= len(whole.t) and torn.outcome == "running"
        np.testing.assert_array_equal(torn.goal_ticks, whole.goal_ticks[:k])
        np.testing.assert_array_equal(torn.voltage, whole.voltage[:k])


KILLED = (
    BLOCK
    + """
import os, signal, threading
import tuner.robot.checks as checks
import tuner.robot.stream as stream
from tuner.cli import main
from tuner.robot import Emulator
from tuner.robot.checks import DeployConfig
checks.DEFAULT_CONFIG = DeployConfig(ramp_min_duration=0.5, sensor_timeout=0.5, usb_allowance=0.1)
started = stream.Deployment.start
def start_then_kill(self):
    started(self)
    threading.Timer(1.0, os.kill, (os.getpid(), signal.SIGKILL)).start()
stream.Deployment.start = start_then_kill
with Emulator(realtime_priority=30) as emu:
    main(["deploy", sys.argv[1], "--port", emu.port, "--yes", "--log", sys.argv[2]])
"""
)


def test_kill_9_mid_stream_keeps_what_was_streamed(tmp_path: Path) -> None:
    gait = save_frames(tmp_path / "walk.npz", synthetic_gait(3.0), WALKED)
    log = tmp_path / "log.npz"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, "-c", KILLED, str(gait), str(log)], env=env, timeout=60)
    assert out.returncode == -9
    assert not log.exists()
    kept = DeployLog.load(journal_path(log))
    assert kept.outcome == "running" and 50 < len(kept.t) < 375  # ~1 s of 8 ms rows, then the kill
    assert np.abs(np.diff(kept.goal_ticks, axis=0)).max() <= MAX_TICKS_PER_TICK


@pytest.fixture
def tiny_disk(tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[Path]:
    """A tmpfs of ``request.param`` kB: room for a journal's first chunks, not for a long stream (root)."""
    mount = tmp_path / "disk"
    mount.mkdir()
    size = f"size={request.param}k"
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", size, "tmpfs", str(mount)], capture_output=True)
    if done.returncode:
        pytest.skip(f"cannot mount a small tmpfs here: {done.stderr.decode().strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=True)


@pytest.mark.parametrize(
    ("tiny_disk", "seconds", "code", "kept"),
    [(24, 1.2, DEPLOY_COMPLETED, "log.npz"), (12, 4.0, DEPLOY_LOG_LOST, "log.npz.journal")],
    indirect=["tiny_disk"],
    ids=["npz-replaces-the-torn-journal", "nothing-fits"],
)
def test_a_full_disk_after_motion_never_reads_as_a_refusal(
    tiny_disk: Path, seconds: float, code: int, kept: str, tmp_path: Path, monkeypatch, capsys
) -> None:
    """The journal fills the disk mid-stream (the stream goes on). If the compressed .npz fits in
    the journal's room it replaces it (exit 0, the log whole); if not, the torn journal stays,
    readable up to the tear, and the exit code is 3 — the robot moved — never 2."""
    gait = save_frames(tmp_path / "walk.npz", synthetic_gait(seconds), WALKED)
    log = tiny_disk / "log.npz"
    monkeypatch.setattr(checks, "DEFAULT_CONFIG", FAST)
    with Emulator(realtime_priority=EMULATOR_PRIORITY) as emu:
        assert main(["deploy", str(gait), "--port", emu.port, "--yes", "--log", str(log)]) == code
        received = emulator_goals(emu)
    out = capsys.readouterr()
    assert "completed" in out.out and [p.name for p in tiny_disk.iterdir()] == [kept]
    saved = DeployLog.load(tiny_disk / kept)
    if code == DEPLOY_COMPLETED:
        assert saved.outcome == "completed" and len(saved.t) == len(received)
        assert any("journal" in text and "stopped" in text for _, text in saved.events)
    else:
        assert "cannot keep the whole deployment log" in out.err and "stopped early" in out.err
        assert 0 < len(saved.t) < len(received) and saved.outcome == "running"
    np.testing.assert_array_equal(saved.goal_ticks, received[: len(saved.t)])


def test_exit_codes_say_whether_the_robot_moved(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    gait = save_frames(tmp_path / "walk.npz", synthetic_gait(0.3), WALKED)
    monkeypatch.setattr(checks, "DEFAULT_CONFIG", FAST)
    with Emulator(realtime_priority=EMULATOR_PRIORITY) as emu:
        lie_about(emu, 7, 3900)
        assert main(["deploy", str(gait), "--port", emu.port, "--yes", "--no-log"]) == DEPLOY_NOT_MOVED
    with Emulator(realtime_priority=EMULATOR_PRIORITY) as emu:
        assert main(["deploy", str(gait), "--port", emu.port, "--yes", "--no-log"]) == DEPLOY_COMPLETED
    with Emulator(faults=["fall:0.2"], realtime_priority=EMULATOR_PRIORITY) as emu:
        assert main(["deploy", str(gait), "--port", emu.port, "--yes", "--no-log"]) == DEPLOY_MOVED
