"""Session recordings: read back with rerun's own reader and compared with what was simulated."""

from __future__ import annotations

import os
import pickle
import re
import subprocess
import sys
import threading
from collections import defaultdict
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from rerun.chunk import RrdReader

from tuner import recording
from tuner.errors import FileFormatError, TunerError
from tuner.recording import Recording, RecordingError, RecordingNotFoundError, review, session_path

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def result():
    """A real short walk: plan 4 steps, simulate them."""
    from tuner.gait import GaitParams, plan
    from tuner.sim import simulate

    return simulate(plan(GaitParams(num_steps=4)))


@pytest.fixture(scope="module")
def geometry(result):
    from tuner.sim import body_geometry, load_model

    return body_geometry(load_model(result.variant))


def read(path: Path) -> dict[str, list]:
    """Chunks of a recording by entity path ('/world/...'), read by the project's reader."""
    store = recording.read_recording(path)
    chunks = defaultdict(list)
    for chunk in store.stream().to_chunks():
        chunks[chunk.entity_path].append(chunk)
    return chunks


def column(chunks: list, component: str, timeline: str = "sim_time") -> tuple[np.ndarray, list]:
    """Times (s for durations, ints for sequences) and values of one component's temporal rows, in order."""
    times, values = [], []
    for chunk in chunks:
        batch = chunk.to_record_batch()
        if chunk.is_static or component not in batch.schema.names:
            continue
        raw = batch.column(timeline).to_numpy()
        times.append(raw.astype("timedelta64[ns]").astype(np.int64) / 1e9 if raw.dtype.kind == "m" else raw)
        values += batch.column(component).to_pylist()
    t = np.concatenate(times)
    order = np.argsort(t, kind="stable")
    return t[order], [values[i] for i in order]


def lanes(chunks: dict) -> set[str]:
    """The trial lanes ``/world/trial_NNN`` in a recording."""
    return {e for e in chunks if re.fullmatch(r"/world/trial_\d{3}", e)}


def test_trial_round_trips_through_the_file(tmp_path, result, geometry):
    from tuner.sim.model import BODY_NAMES

    path = tmp_path / "session.rrd"
    with Recording(path) as rec:
        assert (rec.log_trial(result), rec.log_trial(result, robustness={"walked": 7, "total": 8})) == (1, 2)
        rec.mark_accepted(2, "four_steps")
    chunks = read(path)

    reader = RrdReader(path)
    assert [r.application_id for r in reader.recordings()] == [recording.APPLICATION_ID]
    assert len(reader.blueprints()) == 1

    # The measured CoP, only where a foot carries load, on sim_time.
    valid = result.cop_valid
    assert valid.sum() > 0.5 * len(valid)
    for axis, label in enumerate("xy"):
        t, v = column(chunks[f"/plots/zmp_{label}/trial_002/cop"], "Scalars:scalars")
        np.testing.assert_allclose(t, result.t[valid], atol=1e-9)
        np.testing.assert_array_equal(np.array(v)[:, 0], result.cop[valid, axis])
        t, v = column(chunks[f"/plots/zmp_{label}/trial_001/zmp_plan"], "Scalars:scalars")
        np.testing.assert_allclose(t, result.gait.t, atol=1e-9)
        np.testing.assert_array_equal(np.array(v)[:, 0], result.gait.zmp_plan[:, axis])
    t, v = column(chunks["/plots/com/trial_001/z/com"], "Scalars:scalars")
    np.testing.assert_array_equal(np.array(v)[:, 0], result.com[:, 2])

    # Body poses (every REPLAY_EVERY ticks): float32 in the file, xyzw quaternions.
    b, ticks = BODY_NAMES.index("r_foot"), slice(None, None, recording.REPLAY_EVERY)
    foot = chunks["/world/trial_001/robot/r_foot"]
    t, v = column(foot, "Transform3D:translation")
    np.testing.assert_allclose(t, result.t[ticks], atol=1e-9)
    np.testing.assert_allclose(np.array(v)[:, 0], result.body_pos[ticks, b], atol=1e-6)
    t, v = column(foot, "Transform3D:quaternion")
    np.testing.assert_allclose(np.array(v)[:, 0], result.body_quat[ticks, b][:, [1, 2, 3, 0]], atol=1e-6)
    trial_index, _ = column(foot, "Transform3D:translation", timeline="trial")
    assert set(trial_index) == {1}

    # Support polygons per tick: closed rings of the vertices in contact, cleared in the air.
    t, v = column(chunks["/world/trial_001/support"], "LineStrips3D:strips")
    assert len(v) == len(result.t)
    i = int(np.argmax(result.support_count))
    ring = np.array(v[i][0])
    assert ring.shape == (9, 3)
    np.testing.assert_allclose(ring[:-1, :2], result.support_polygon[i], atol=1e-6)
    np.testing.assert_allclose(ring[-1], ring[0])
    assert all(len(v[j]) == (result.support_count[j] > 0) for j in range(len(v)))

    # Geometry: static on each body's entity, exactly once per lane; never temporal.
    fields = {
        "box": "Boxes3D:half_sizes",
        "capsule": "Capsules3D:lengths",
        "sphere": "Ellipsoids3D:half_sizes",
        "cylinder": "Cylinders3D:lengths",
    }
    for body in geometry:
        entity = chunks[f"/world/trial_002/robot/{body.name}"]
        static = [c for c in entity if c.is_static]
        assert sum(c.num_rows for c in static) == 1
        for kind in {g.kind for g in body.geoms}:
            assert len(column_values(static, fields[kind])) == sum(g.kind == kind for g in body.geoms)
            assert not any(
                fields[kind] in c.to_record_batch().schema.names for c in entity if not c.is_static
            )
    assert len(column_values(chunks["/world/trial_001/footprints"], "Boxes3D:centers")) == len(
        result.gait.footprints
    )

    # Two trials, each in its own lane, on the trial timeline; the accepted marker on trial 2.
    assert lanes(chunks) == {"/world/trial_001", "/world/trial_002"}
    t, v = column(chunks["/history/metrics/distance"], "Scalars:scalars", timeline="trial")
    assert list(t) == [1, 2] and v[0][0] == pytest.approx(result.verdict.distance)
    t, v = column(chunks["/history/params/stride_length"], "Scalars:scalars", timeline="trial")
    assert v[1][0] == result.gait.params.stride_length
    t, v = column(chunks["/history/robustness/walked"], "Scalars:scalars", timeline="trial")
    assert list(t) == [2] and v == [[7.0]]
    t, v = column(chunks["/session/log"], "TextLog:text", timeline="trial")
    assert list(t) == [1, 2] and v[0][0].startswith("trial 1: ")
    t, v = column(chunks["/session/accepted"], "TextLog:text", timeline="trial")
    assert list(t) == [2] and "four_steps" in v[0][0]
    t, notes = column(chunks["/notes"], "TextDocument:text", timeline="trial")
    assert list(t) == [1, 2, 2]  # trial 2's notes again, marked accepted
    assert "| `stride_length` |" in notes[0][0] and "Accepted" not in notes[0][0] + notes[1][0]
    assert notes[2][0].startswith("**Accepted** as `four_steps`") and notes[1][0] in notes[2][0]

    verify = subprocess.run(
        [sys.executable, "-m", "rerun", "rrd", "verify", path], capture_output=True, text=True
    )
    assert verify.returncode == 0, verify.stdout + verify.stderr


def column_values(chunks: list, component: str) -> list:
    """All instances of one static component (geometry, documents)."""
    out = []
    for chunk in chunks:
        batch = chunk.to_record_batch()
        if component in batch.schema.names:
            for row in batch.column(component).to_pylist():
                out += row
    return out


def rotate(quat_wxyz: np.ndarray, v: np.ndarray) -> np.ndarray:
    w, x, y, z = quat_wxyz
    u = np.array([x, y, z])
    return v + 2 * np.cross(u, np.cross(u, v) + w * v)


def test_shapes_and_footprints_land_where_mujoco_has_them(tmp_path, result, geometry):
    """rerun capsules start at their translation, MuJoCo's are centred on pos (midpoint check); the
    planned footprints (ankle x, y -> sole centre) cover the simulated soles at t = 0."""
    from tuner.sim.model import BODY_NAMES

    path = tmp_path / "shapes.rrd"
    with Recording(path) as rec:
        rec.log_trial(result)
    chunks = read(path)
    centres = np.array(column_values(chunks["/world/trial_001/footprints"], "Boxes3D:centers"))
    for foot, first in (("l_foot", 0), ("r_foot", 1)):
        assert result.gait.footprints[first, 2] == (1 if foot == "l_foot" else -1)
        sole = max((g for body in geometry if body.name == foot for g in body.geoms), key=lambda g: g.size[0])
        b = BODY_NAMES.index(foot)
        sole_in_world = result.body_pos[0, b] + rotate(result.body_quat[0, b], sole.pos)
        np.testing.assert_allclose(centres[first, :2], sole_in_world[:2], atol=0.002)
    capsules = [(b.name, g) for b in geometry for g in b.geoms if g.kind == "capsule"]
    assert capsules, "the model has capsules (forearms)"
    for name, geom in capsules:
        entity = chunks[f"/world/trial_001/robot/{name}"]
        start = np.array(column_values(entity, "Capsules3D:translations")[0])
        quat_xyzw = np.array(column_values(entity, "Capsules3D:quaternions")[0])
        length = column_values(entity, "Capsules3D:lengths")[0]
        x, y, z, w = quat_xyzw
        axis = np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])
        np.testing.assert_allclose(start + axis * length / 2, geom.pos, atol=1e-6)
        assert length == pytest.approx(2 * geom.size[1])


def test_several_recordings_and_threads_do_not_mix(tmp_path, result):
    """Explicit streams (not rerun's global one); concurrent log_trial calls get distinct indices."""
    a, b = Recording(tmp_path / "a.rrd"), Recording(tmp_path / "b.rrd")
    indices: list[int] = []
    threads = [threading.Thread(target=lambda: indices.append(a.log_trial(result))) for _ in range(3)]
    for thread in threads:
        thread.start()
    b.log_trial(result)
    for thread in threads:
        thread.join()
    a.close()
    b.close()
    assert sorted(indices) == [1, 2, 3]
    assert len(lanes(read(tmp_path / "a.rrd"))) == 3
    assert lanes(read(tmp_path / "b.rrd")) == {"/world/trial_001"}


def test_a_killed_session_keeps_the_trials_logged_before_the_kill(tmp_path, result):
    pickled, path = tmp_path / "result.pkl", tmp_path / "killed.rrd"
    pickled.write_bytes(pickle.dumps(result))
    child = (
        "import pickle, sys, time\n"
        "from pathlib import Path\n"
        "from tuner.recording import Recording\n"
        "result = pickle.loads(Path(sys.argv[1]).read_bytes())\n"
        "rec = Recording(Path(sys.argv[2]))\n"
        "rec.log_trial(result)\n"
        "rec.log_trial(result)\n"
        "rec.flush()\n"
        "print('logged', flush=True)\n"
        "time.sleep(60)\n"
    )
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(
        [sys.executable, "-c", child, pickled, path], stdout=subprocess.PIPE, text=True, env=env
    )
    try:
        assert proc.stdout.readline().strip() == "logged"
    finally:
        proc.kill()  # SIGKILL: no atexit, no flush, no footer
        proc.wait()
    assert proc.returncode == -9
    chunks = read(path)
    assert lanes(chunks) == {"/world/trial_001", "/world/trial_002"}
    _, v = column(chunks["/plots/zmp_y/trial_002/cop"], "Scalars:scalars")
    np.testing.assert_array_equal(np.array(v)[:, 0], result.cop[result.cop_valid, 1])


def test_disabled_recording_writes_nothing(tmp_path, result):
    rec = Recording(None)
    assert rec.path is None and not rec.enabled
    with rec:
        assert rec.log_trial(result) == 1
        rec.mark_accepted(1, "x")
    assert list(tmp_path.iterdir()) == []


def test_bad_paths_and_trials_are_clear_errors(tmp_path):
    with pytest.raises(RecordingError, match=r"\.rrd"):
        Recording(tmp_path / "session.txt")
    (tmp_path / "file").write_text("")
    with pytest.raises(RecordingError, match="cannot write"):
        Recording(tmp_path / "file" / "session.rrd")
    with Recording(tmp_path / "s.rrd") as rec, pytest.raises(RecordingError, match=r"1\.\.0"):
        rec.mark_accepted(1, "never logged")
    assert issubclass(RecordingError, TunerError)


def test_session_path_is_dated_and_never_reused(tmp_path):
    first = session_path(tmp_path)
    assert first.parent == tmp_path
    assert re.fullmatch(r"\d{4}-\d\d-\d\d_\d\d-\d\d-\d\d\.rrd", first.name)
    first.write_bytes(b"RRF2")
    second = session_path(tmp_path)
    assert second != first and second.suffix == ".rrd"


def test_review_finds_the_newest_recording_or_says_why_not(tmp_path, monkeypatch, capsys):
    with pytest.raises(RecordingNotFoundError, match="no recordings in"):
        review(None, tmp_path)
    with pytest.raises(RecordingNotFoundError, match="no recording at"):
        review(tmp_path / "missing.rrd", tmp_path)
    (tmp_path / "notes.rrd").write_text("not a recording")
    with pytest.raises(FileFormatError, match="not a rerun recording"):
        review(tmp_path / "notes.rrd", tmp_path)
    (tmp_path / "notes.rrd").unlink()

    old, new = tmp_path / "2026-01-01_00-00-00.rrd", tmp_path / "2026-01-02_00-00-00.rrd"
    for p in (old, new):
        Recording(p).close()
    os.utime(old, (1e9, 1e9))

    monkeypatch.setattr(recording.sys, "platform", "linux")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert review(None, tmp_path) == 0
    out = capsys.readouterr().out
    assert str(new) in out and "--web-viewer" in out and f"rerun {new.name}" in out

    spawned = []
    monkeypatch.setenv("DISPLAY", ":0")
    monkeypatch.setattr(recording.subprocess, "Popen", lambda argv, **kw: spawned.append((argv, kw)))
    assert review(old, tmp_path) == 0
    ((argv, kwargs),) = spawned
    assert argv == [sys.executable, "-m", "rerun", str(old)] and kwargs["start_new_session"]


def test_a_deployment_is_logged_on_deploy_time(tmp_path):
    from tuner.darwin import JOINT_INDEX
    from tuner.robot.log import DeployLog

    k = 60
    t = np.arange(k) * 0.008
    goals = np.tile(np.arange(2048, 2068), (k, 1)) + np.arange(k)[:, None]
    accel = np.tile([0.0, 0.02, 1.0], (k, 1))
    accel[10] = np.nan  # a failed read
    present = np.full((k, 20), -1)
    present[np.arange(k), np.arange(k) % 20] = 2000 + np.arange(k)  # one servo read per row
    log = DeployLog(
        t=t, goal_ticks=goals, accel=accel, gyro=np.zeros((k, 3)), voltage=np.full(k, 12.1),
        present_ticks=present, gait_start=5, events=((0.0, "torque on"), (0.47, "completed")),
        outcome="completed", reason="", port="/dev/pts/3", gait_name="four_steps",
    )  # fmt: skip
    path = tmp_path / "deploy.rrd"
    with Recording(path) as rec:
        assert rec.log_deployment(log) == 1
    chunks = read(path)
    root = "/deploy/deploy_001"
    times, v = column(chunks[f"{root}/goal_ticks"], "Scalars:scalars", "deploy_time")
    np.testing.assert_allclose(times, t, atol=1e-9)
    np.testing.assert_array_equal(np.array(v), goals)
    times, v = column(chunks[f"{root}/accel"], "Scalars:scalars", "deploy_time")
    assert len(v) == k - 1 and t[10] not in times
    knee = JOINT_INDEX["l_knee"]
    times, v = column(chunks[f"{root}/present_ticks/l_knee"], "Scalars:scalars", "deploy_time")
    rows = np.flatnonzero(np.arange(k) % 20 == knee)
    np.testing.assert_array_equal(np.array(v)[:, 0], 2000 + rows)
    _, texts = column(chunks[f"{root}/events"], "TextLog:text", "deploy_time")
    assert [row[0] for row in texts] == ["torque on", "gait 'four_steps' starts (row 5)", "completed"]
    _, line = column(chunks["/session/log"], "TextLog:text", "trial")
    assert line == [["deployment 1: 'four_steps' on /dev/pts/3: completed"]]
    assert "completed" in column_values(chunks[f"{root}/outcome"], "TextDocument:text")[0]


def test_an_unbuildable_gait_is_recorded_with_its_reason(tmp_path):
    """No physics ran (k = 1): the trial is still logged, its verdict says why."""
    from tuner.gait import GaitParams, plan
    from tuner.sim import simulate

    unbuildable = simulate(plan(GaitParams(num_steps=4, knee_flexion=0.2, stride_length=0.18)))
    assert unbuildable.verdict.unbuildable and len(unbuildable.t) == 1
    path = tmp_path / "unbuildable.rrd"
    with Recording(path) as rec:
        assert rec.log_trial(unbuildable) == 1
    chunks = read(path)
    _, line = column(chunks["/session/log"], "TextLog:text", "trial")
    assert line[0][0].startswith("trial 1: NOT BUILDABLE: t = ")
    _, notes = column(chunks["/notes"], "TextDocument:text", "trial")
    assert "NOT BUILDABLE" in notes[0][0]
    _, pose = column(chunks["/world/trial_001/robot/torso"], "Transform3D:translation")
    assert len(pose) == 1


def test_nothing_is_logged_after_close(tmp_path, result):
    rec = Recording(tmp_path / "closed.rrd")
    rec.close()
    with pytest.raises(RecordingError, match="is closed"):
        rec.log_trial(result)


def test_a_failed_write_is_reported_by_the_next_call(tmp_path, result):
    """The writer thread cannot raise into the caller; the next call (or flush/close) does."""
    rec = Recording(tmp_path / "broken.rrd")
    rec.log_trial(object())  # not a SimResult: the writer fails on it
    with pytest.raises(RecordingError, match=r"writing the recording .* failed"):
        rec.flush()
    with pytest.raises(RecordingError, match="failed"):
        rec.log_trial(result)
    with pytest.raises(RecordingError, match="failed"):
        rec.close()


def test_ready_arrow_columns_match_what_the_archetypes_build():
    """The writer bypasses ``Archetype.columns()`` for speed; its columns must be the same arrow data."""
    import rerun as rr

    rng = np.random.default_rng(5)
    vec, quat, scalars = rng.normal(size=(7, 3)), rng.normal(size=(7, 4)), rng.normal(size=7)
    rings = rng.normal(size=(3, 9, 3))
    present = np.array([1, 0, 1, 1, 0, 0, 1], dtype=bool)
    in_contact = np.array([1, 0, 1, 1], dtype=bool)  # one ring per row in contact, none in the air
    pairs = [
        (
            recording._column(recording._TRANSLATION, recording._vectors(vec, recording._VEC3)),
            rr.Transform3D.columns(translation=vec),
        ),
        (
            recording._column(recording._QUATERNION, recording._vectors(quat, recording._QUAT)),
            rr.Transform3D.columns(quaternion=quat),
        ),
        (
            recording._column(
                recording._POSITIONS,
                recording._vectors(vec[present], recording._VEC3),
                recording._offsets(present),
            ),
            rr.Points3D.columns(positions=vec[present]).partition(present.astype(int)),
        ),
        (
            recording._column(recording._STRIPS, recording._strips(rings), recording._offsets(in_contact)),
            rr.LineStrips3D.columns(strips=rings).partition(in_contact.astype(int)),
        ),
        (recording._column(recording._SCALARS, pa.array(scalars)), rr.Scalars.columns(scalars=scalars)),
    ]
    for ours, theirs in pairs:
        (expected,) = list(theirs)
        assert ours.component_descriptor() == expected.component_descriptor()
        assert ours.as_arrow_array().equals(expected.as_arrow_array())


def test_a_report_logged_after_the_trial_joins_its_notes_and_history(tmp_path, result):
    """The browser logs a trial when it shows it and its perturbation-set report seconds later."""
    path = tmp_path / "session.rrd"
    with Recording(path) as rec:
        assert rec.log_trial(result) == 1
        rec.log_robustness(1, {"walked": 8, "total": 9, "worst": "kp×0.9"})
        with pytest.raises(RecordingError, match=r"1\.\.1"):
            rec.log_robustness(2, {"walked": 1, "total": 1})
    chunks = read(path)
    t, notes = column(chunks["/notes"], "TextDocument:text", timeline="trial")
    assert list(t) == [1, 1] and "Robustness" not in notes[0][0]
    later = notes[1][0]
    assert later.index("### Verdict") < later.index("### Robustness") < later.index("### Parameters")
    assert '"worst": "kp×0.9"' in later
    _, walked = column(chunks["/history/robustness/walked"], "Scalars:scalars", timeline="trial")
    assert walked == [[8.0]]


def _session_of_two_trials(path: Path, result) -> int:
    """Record two trials; the file's size once the first was flushed."""
    with Recording(path) as rec:
        rec.log_trial(result)
        rec.flush()
        first = path.stat().st_size
        rec.log_trial(result)
    return first


def test_a_torn_session_is_read_up_to_the_tear(tmp_path, result):
    """Issue 14: a session torn mid-write (kill -9 at a bad moment) must read up to the tear."""
    path = tmp_path / "whole.rrd"
    first = _session_of_two_trials(path, result)
    data = path.read_bytes()
    torn = tmp_path / "torn.rrd"
    cuts = np.linspace(first, len(data) - 1, 27).astype(int)
    for cut in cuts:
        torn.write_bytes(data[:cut])
        chunks = read(torn)  # never raises
        assert "/world/trial_001" in lanes(chunks), cut
        _, v = column(chunks["/plots/zmp_y/trial_001/cop"], "Scalars:scalars")
        np.testing.assert_array_equal(np.array(v)[:, 0], result.cop[result.cop_valid, 1])


def test_an_atomic_recording_is_written_whole_at_close_or_not_at_all(tmp_path, result, monkeypatch):
    path = tmp_path / "one.rrd"
    with Recording(path, atomic=True) as rec:
        rec.log_trial(result)
        rec.flush()
        assert not path.exists(), "an atomic recording is written at close"
    assert lanes(read(path)) == {"/world/trial_001"}

    def full_disk(_path, _write):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(recording, "write_atomically", full_disk)
    rec = Recording(tmp_path / "full.rrd", atomic=True)
    rec.log_trial(result)
    with pytest.raises(RecordingError, match=r"nothing was written\): No space left on device$"):
        rec.close()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["one.rrd"]


def test_simulate_record_on_a_full_disk_is_one_clear_error_and_no_file(tmp_path):
    """Issue 14: a RuntimeError traceback and a partial, unreadable .rrd. A real short disk: the
    file-size limit (RLIMIT_FSIZE) makes every write past 64 kB fail with EFBIG."""
    out = tmp_path / "out" / "sim.rrd"
    child = (
        "import resource, signal, sys\n"
        "signal.signal(signal.SIGXFSZ, signal.SIG_IGN)\n"
        "resource.setrlimit(resource.RLIMIT_FSIZE, (65536, 65536))\n"
        "from tuner.cli import main\n"
        "sys.exit(main(['simulate', '--num-steps', '2', '--record', sys.argv[1]]))\n"
    )
    env = {**os.environ, "PYTHONPATH": str(REPO), "PYTHONDONTWRITEBYTECODE": "1"}
    run = subprocess.run(
        [sys.executable, "-c", child, str(out)], capture_output=True, text=True, env=env, timeout=120
    )
    assert run.returncode == 2, run.stderr
    assert run.stderr.strip().splitlines() == [
        f"error: writing the recording {out} failed (nothing was written): File too large"
    ]
    assert list(out.parent.iterdir()) == []
