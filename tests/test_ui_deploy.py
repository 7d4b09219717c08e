"""The Deploy panel's server side, against the in-process emulator on a real pty (no browser).

Connect through the panel, deploy a short accepted gait (planned, simulated and saved exactly as
"Accept" saves it), watch the progress advance, STOP mid-stream — the stream ends "stopped", the
goals never jump, nothing is sent after it — and find the deployment in the session's .rrd. Refusals
(a gait that fell, a robot with a silent servo, a port that is not there) are text in the panel.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import viser
from test_deploy import save_frames
from test_recording import read

from tuner.darwin import JOINT_INDEX, NO_LOAD_SPEED, RAD_PER_TICK, WALK_POSE_UPPER_BODY, angle_to_ticks
from tuner.gait import GaitParams, plan
from tuner.recording import Recording
from tuner.robot import emulator as emulator_registry
from tuner.robot.checks import DeployConfig, GaitFrames
from tuner.robot.emulator import Emulator
from tuner.sim import simulate
from tuner.ui import trials
from tuner.ui.deploy_panel import NO_GAITS, DeployPanel

FAST = DeployConfig(
    ramp_min_duration=0.3, power_wait=0.0, usb_allowance=0.1, sensor_timeout=0.3, lock_memory=False
)
"""Short ramp, no power wait; patient timeouts (a loaded CI machine may deschedule the emulator)."""
MAX_TICKS_PER_TICK = FAST.speed_fraction * NO_LOAD_SPEED * FAST.period / RAD_PER_TICK + 1
"""Largest goal change between two streamed rows the checks allow (+1 for rounding); ticks."""


@pytest.fixture(scope="module")
def two_steps() -> trials.Trial:
    """A real two-step walk, planned and simulated (walks), as the tuner's current trial."""
    params = GaitParams(num_steps=2)
    gait = plan(params)
    result = simulate(gait)
    assert result.verdict.walked
    return trials.Trial(index=1, params=params, gait=gait, result=result, verdict=result.verdict)


@pytest.fixture
def server() -> Iterator[viser.ViserServer]:
    srv = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield srv
    srv.stop()


@pytest.fixture
def emulator() -> Iterator[Emulator]:
    with Emulator(realtime_priority=30) as emu:
        yield emu


def make_panel(server, gaits: Path, recording=None) -> DeployPanel:
    return DeployPanel(server, gaits, recording, config=FAST)


def connect(panel: DeployPanel, port: str) -> None:
    panel.port.value = port
    thread = panel.connect()
    assert thread is not None
    with panel._lock:  # _redraw sets the controls under this lock: read a consistent snapshot
        assert not panel.connect_button.disabled or panel.connect_progress.visible  # busy while connecting
    thread.join(20)
    assert not thread.is_alive()


def fell_gait(folder: Path) -> None:
    """A smooth, legal gait file in the saved-gait format whose simulated verdict says it fell."""
    t = np.arange(0.0, 0.8, 0.008)
    q = np.zeros((len(t), 20))
    for name, angle in WALK_POSE_UPPER_BODY.items():
        q[:, JOINT_INDEX[name]] = angle
    verdict = {"walked": False, "fell": True, "fall_time": 1.25, "fall_direction": "forward"}
    folder.mkdir(parents=True, exist_ok=True)
    save_frames(folder / "tips-over.npz", GaitFrames(t, q), verdict)


def test_connect_deploy_stop_mid_stream_and_the_deployment_is_recorded(server, emulator, two_steps, tmp_path):
    gaits = tmp_path / "gaits"
    trials.save_gait(gaits, "two-steps", two_steps)
    rrd = tmp_path / "session.rrd"
    with Recording(rrd) as rec:
        panel = make_panel(server, gaits, rec)
        try:
            assert panel.gait.value == "two-steps"
            assert panel.deploy_button.disabled and not panel.stop_button.visible, (
                "nothing to do before connecting"
            )
            connect(panel, emulator.port)
            assert panel.robot is not None
            assert "20 of 20 servos" in panel.connection.content and "12.0 V" in panel.connection.content
            assert not panel.deploy_button.disabled
            assert panel.stop_button.visible and panel.stop_button.disabled, "STOP shown, nothing streaming"
            assert panel.disconnect_button.visible and panel.port.disabled

            deployment = panel.prepare()
            assert deployment is not None and not emulator.goal_log, "checks send nothing"
            assert panel.deploy(deployment)
            assert not panel.stop_button.disabled and panel.deploy_button.disabled
            assert panel.disconnect_button.disabled, "no disconnecting mid-stream"
            seen = []
            deadline = time.monotonic() + 10
            while deployment.progress < 0.3 and time.monotonic() < deadline:
                seen.append(panel.stream_progress.value)
                time.sleep(0.05)
            assert deployment.progress >= 0.3 and not deployment.done
            assert max(seen) > min(seen), "the progress bar advances"
            assert panel.prepare() is None and "already running" in panel.message.content

            panel.stop()
            panel.stop()  # idempotent
            assert deployment.wait(5.0)
            assert panel.wait_idle(5.0)
            log = deployment.log
            assert log.outcome == "stopped", log.reason
            assert "STOPPED" in panel.message.content and "stop requested" in panel.message.content
            assert "deploy/deploy_001" in panel.message.content
            assert panel.stop_button.visible and panel.stop_button.disabled
            assert not panel.deploy_button.disabled and not panel.disconnect_button.disabled

            # No goal jump, and nothing was sent after the stop: the servos hold the last logged row.
            assert np.abs(np.diff(log.goal_ticks, axis=0)).max() <= MAX_TICKS_PER_TICK
            time.sleep(0.05)
            received = np.array([goals for _, goals in emulator.goal_log])
            np.testing.assert_array_equal(received, log.goal_ticks)
            rows = log.gait_start + len(deployment.goals)  # ramp + gait
            assert 0.3 * rows <= len(log.t) < rows, "stopped mid-stream"

            panel.disconnect()
            assert panel.robot is None and not panel.stop_button.visible and panel.deploy_button.disabled
        finally:
            panel.close()
    chunks = read(rrd)
    assert "/deploy/deploy_001/goal_ticks" in chunks
    (outcome,) = [c for c in chunks["/deploy/deploy_001/outcome"] if c.is_static]
    text = outcome.to_record_batch().column("TextDocument:text").to_pylist()
    assert "two-steps" in str(text) and "stopped" in str(text)


def test_a_gait_that_fell_is_refused_with_its_reason(server, emulator, tmp_path):
    gaits = tmp_path / "gaits"
    fell_gait(gaits)
    panel = make_panel(server, gaits)
    try:
        connect(panel, emulator.port)
        assert panel.prepare() is None
        text = panel.message.content
        assert panel.message.visible and "Refused" in text and "nothing moved" in text
        assert "fell forward at t=1.25 s" in text and "Traceback" not in text
        assert panel.deployment is None and not emulator.goal_log
        assert panel.stop_button.visible and panel.stop_button.disabled
    finally:
        panel.close()


def test_a_silent_servo_shows_as_missing_and_deploy_refuses(server, two_steps, tmp_path):
    gaits = tmp_path / "gaits"
    trials.save_gait(gaits, "two-steps", two_steps)
    with Emulator(faults=["mute:13"]) as emu:
        panel = make_panel(server, gaits)
        try:
            connect(panel, emu.port)
            assert "19 of 20 servos" in panel.connection.content
            assert (
                "missing ID 13" in panel.connection.content
                and "deploy will refuse" in panel.connection.content
            )
            assert panel.prepare() is None
            assert "1 of 20 servos missing" in panel.message.content and "ID 13 (" in panel.message.content
            assert not emu.goal_log
        finally:
            panel.close()


def test_connect_failures_and_missing_inputs_are_text_in_the_panel(server, tmp_path):
    panel = make_panel(server, tmp_path / "no-gaits")
    try:
        assert panel.gait.value == NO_GAITS and panel.gait.disabled
        assert panel.connect(" ") is None and "port first" in panel.message.content
        connect(panel, str(tmp_path / "ttyNONE"))
        assert panel.robot is None
        assert (
            "Not connected" in panel.connection.content
            and "cannot open serial port" in panel.connection.content
        )
        assert panel.connect_button.visible and not panel.connect_button.disabled, "the user can try again"
        assert panel.prepare() is None and "Connect to the robot first" in panel.message.content
    finally:
        panel.close()


def test_offsets_file_errors_refuse_before_anything_moves(server, emulator, two_steps, tmp_path):
    gaits = tmp_path / "gaits"
    trials.save_gait(gaits, "two-steps", two_steps)
    bad = tmp_path / "config.ini"
    bad.write_text("[Offset]\nID_01 = lots\n")
    panel = make_panel(server, gaits)
    try:
        connect(panel, emulator.port)
        panel.offsets.value = str(bad)
        assert panel.prepare() is None
        assert "Refused" in panel.message.content and "config.ini" in panel.message.content
        bad.write_text("[Offset]\nID_01 = 5\nID_20 = -7\n")
        deployment = panel.prepare()
        assert deployment is not None and "nothing moved" not in panel.message.content
        expected = np.zeros(20, dtype=np.int64)
        expected[[0, 19]] = 5, -7
        np.testing.assert_array_equal(
            deployment.goals - angle_to_ticks(deployment.frames.q),
            np.tile(expected, (len(deployment.goals), 1)),
        )
    finally:
        panel.close()


def test_a_pulled_cable_ends_the_stream_as_a_fault_and_disconnects(server, two_steps, tmp_path):
    gaits = tmp_path / "gaits"
    trials.save_gait(gaits, "two-steps", two_steps)
    with Emulator(faults=["close:0.4"]) as emu:
        panel = make_panel(server, gaits)
        try:
            connect(panel, emu.port)
            deployment = panel.prepare()
            assert deployment is not None and panel.deploy(deployment)
            assert deployment.wait(10.0) and panel.wait_idle(5.0)
            assert deployment.log.outcome == "fault" and "FAULT" in panel.message.content
            assert panel.robot is None and "Disconnected" in panel.connection.content
            assert panel.connect_button.visible and not panel.stop_button.visible
        finally:
            panel.close()


def test_a_running_emulator_is_offered_first_and_fills_the_port_field(server, tmp_path, monkeypatch):
    """``gait-tuner emulate`` (a real process) names its pty in the registry: the Deploy folder lists
    it first and fills the empty Port field with it (not /dev/ttyS0); after Ctrl-C it is gone."""
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    cmd = [sys.executable, "-m", "tuner.cli", "emulate"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env=env)
    try:
        port = proc.stdout.readline().rsplit(" on ", 1)[1].strip()
        assert emulator_registry.running_ports() == [port]
        panel = make_panel(server, tmp_path / "gaits")
        try:
            assert panel.ports.options[0] == port and panel.port.value == port
        finally:
            panel.close()
    finally:
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=10)
    assert proc.returncode == 0
    assert emulator_registry.running_ports() == [] and not any(emulator_registry.registry_dir().iterdir())
    panel = make_panel(server, tmp_path / "gaits")
    try:
        assert port not in panel.ports.options
        assert not panel.port.value.startswith("/dev/ttyS"), "a built-in serial port is no robot's bus"
    finally:
        panel.close()


def test_an_entry_left_by_a_killed_emulator_is_dropped(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    folder = emulator_registry.registry_dir()
    folder.mkdir()
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (folder / str(dead.pid)).write_text("/dev/pts/999\n")
    (folder / str(os.getpid())).write_text("/dev/pts/no-such-pty\n")
    assert emulator_registry.running_ports() == [] and not any(folder.iterdir())
