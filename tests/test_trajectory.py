"""Gait files (.npz with params inside) and the summary a person reads."""

from __future__ import annotations

import dataclasses
import json
import threading
import time
import tracemalloc
import zipfile

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tuner import gaitfile
from tuner.errors import FileFormatError
from tuner.gait import Gait, GaitParams, ReachViolation, plan
from tuner.gait.trajectory import FORMAT, ROBUSTNESS_KEY, VERDICT_KEY, VERSION


@pytest.fixture(scope="module")
def gait():
    return plan(GaitParams(num_steps=4, stride_length=0.08, swing_profile="smooth"))


def _arrays(path):
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


def test_save_load_round_trip(gait, tmp_path):
    bad = dataclasses.replace(
        gait, violations=(ReachViolation(1.5, "swing foot", 0.002, "m", "step 3 (walk)"),)
    )
    path = tmp_path / "walk.npz"
    bad.save(path)
    back = Gait.load(path)
    assert back.params == gait.params and back.violations == bad.violations
    assert str(back.violations[0]).startswith("t=1.500 s swing foot: beyond reach by 0.002 m (step 3")
    assert back.reach_margin == gait.reach_margin and back.duration == gait.duration
    assert {f.name for f in dataclasses.fields(Gait)} >= {spec.name for spec in gaitfile.ARRAYS}
    for spec in gaitfile.ARRAYS:  # the schema is declared once, in tuner.gaitfile
        np.testing.assert_array_equal(getattr(back, spec.name), getattr(gait, spec.name))
        assert getattr(back, spec.name).dtype == spec.dtype
    assert back.stance.dtype == np.int8 and back.double_support.dtype == bool
    data = _arrays(path)
    assert str(data["format"]) == FORMAT and int(data["version"]) == VERSION
    assert json.loads(str(data["params"]))["swing_profile"] == "smooth"


def test_corrupt_and_foreign_files_are_refused(gait, tmp_path):
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(FileFormatError, match=r"junk\.npz"):
        Gait.load(junk)
    with pytest.raises(FileFormatError, match="cannot read"):
        Gait.load(tmp_path / "missing.npz")
    foreign = tmp_path / "foreign.npz"
    np.savez(foreign, weights=np.zeros(3))
    with pytest.raises(FileFormatError, match="not a gait file"):
        Gait.load(foreign)

    good = tmp_path / "good.npz"
    gait.save(good)
    data = _arrays(good)
    for change, message in (
        (dict(version=np.array(VERSION + 1)), "version"),
        (dict(q=data["q"][:, :19]), "q has shape"),
        (dict(com=np.full_like(data["com"], np.nan)), "finite"),
        (dict(params=np.array('{"stride_length": 9.0}')), "stride_length"),
        (dict(params=np.array("{not json")), "params is not JSON"),
    ):
        broken = tmp_path / "broken.npz"
        np.savez(broken, **{**data, **change})
        with pytest.raises(FileFormatError, match=message):
            Gait.load(broken)


def test_summary_names_steps_duration_speed_margin_and_violations(gait):
    text = gait.summary()
    assert "4 steps" in text and f"{gait.duration:.2f} s" in text and f"{gait.speed:.3f} m/s" in text
    assert "reach margin" in text and "0 violation(s) (buildable)" in text
    bad = dataclasses.replace(
        gait, violations=tuple(ReachViolation(0.1 * i, "l_knee", 0.01, "rad", "step 2") for i in range(7))
    )
    text = bad.summary()
    assert "7 violation(s)" in text and "l_knee" in text and "2 more" in text and not bad.buildable


def test_verdict_and_robustness_ride_along_and_loading_ignores_them(gait, tmp_path):
    path = tmp_path / "accepted.npz"
    gait.save(path, verdict={"walked": True, "distance": 0.9}, robustness={"walked": 9, "total": 9})
    with np.load(path) as data:
        assert json.loads(str(data[VERDICT_KEY])) == {"walked": True, "distance": 0.9}
        assert json.loads(str(data[ROBUSTNESS_KEY]))["walked"] == 9
    np.testing.assert_array_equal(Gait.load(path).q, gait.q)
    gait.save(path)
    with np.load(path) as data:
        assert VERDICT_KEY not in data.files, "a bare save carries no stale verdict"


def test_a_failed_save_keeps_the_previous_file_and_leaves_no_temporary(gait, tmp_path, monkeypatch):
    path = tmp_path / "walk.npz"
    gait.save(path)
    original = path.read_bytes()

    def disk_full(fh, **arrays):
        fh.write(b"half a gait")
        raise OSError("disk full (injected)")

    monkeypatch.setattr(np, "savez_compressed", disk_full)
    with pytest.raises(OSError, match="disk full"):
        gait.save(path)
    assert path.read_bytes() == original
    assert [p.name for p in tmp_path.iterdir()] == ["walk.npz"]


def test_two_threads_saving_one_name_never_interleave(gait, tmp_path, monkeypatch):
    """Two browser tabs accepting the same name: both writers are mid-file at once (a barrier holds
    them there); the result is one of the two gaits whole, and no temporary is left."""
    path = tmp_path / "walk.npz"
    other = dataclasses.replace(gait, q=gait.q + 0.01)
    both_writing = threading.Barrier(2, timeout=10)
    real = np.savez_compressed

    def meet_then_write(fh, **arrays):
        fh.write(b"partial")  # what each writer has in its file when the other starts
        both_writing.wait()
        fh.seek(0)
        fh.truncate()
        real(fh, **arrays)

    monkeypatch.setattr(np, "savez_compressed", meet_then_write)
    errors: list[BaseException] = []

    def save(g, who):
        try:
            g.save(path, verdict={"walked": True, "who": who})
        except BaseException as exc:  # reported by the assertion below
            errors.append(exc)

    threads = [threading.Thread(target=save, args=args) for args in ((gait, 0), (other, 1))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    who = json.loads(str(_arrays(path)[VERDICT_KEY]))["who"]
    np.testing.assert_array_equal(Gait.load(path).q, (gait, other)[who].q)
    assert [p.name for p in tmp_path.iterdir()] == ["walk.npz"]


def test_a_text_file_is_reported_as_not_an_npz_archive(tmp_path):
    text = tmp_path / "walk.npz"
    text.write_text("stride_length = 0.05\n")
    with pytest.raises(FileFormatError, match=r"walk\.npz is not a gait file \(not an \.npz archive\)"):
        Gait.load(text)


def test_version_must_be_the_integer_1(gait, tmp_path):
    good = tmp_path / "good.npz"
    gait.save(good)
    data = _arrays(good)
    for version, message in (
        (np.array("1"), r"version has shape \(\) \(<U1\); expected an integer"),
        (np.array(1.0), "expected an integer"),
        (np.array(2), "version 2"),
    ):
        np.savez(tmp_path / "v.npz", **{**data, "version": version})
        with pytest.raises(FileFormatError, match=message):
            gaitfile.read(tmp_path / "v.npz")


def test_a_zip_bomb_is_refused_from_the_directory_in_milliseconds(gait, tmp_path):
    """A q member claiming 64 MB (deflated to ~60 kB) for a gait of a few hundred samples: refused
    from the zip directory's declared size before a byte is decompressed."""
    good = tmp_path / "good.npz"
    gait.save(good)
    bomb = tmp_path / "bomb.npz"
    with zipfile.ZipFile(good) as src, zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED) as out:
        for info in src.infolist():
            if info.filename != "q.npy":
                out.writestr(info.filename, src.read(info))
        with out.open("q.npy", "w") as fh:
            rows = 2**23 // 20
            np.lib.format.write_array_header_1_0(
                fh, {"descr": "<f8", "fortran_order": False, "shape": (rows, 20)}
            )
            for _ in range(64):
                fh.write(bytes(2**20))
    tracemalloc.start()
    start = time.perf_counter()
    with pytest.raises(
        FileFormatError, match=r"q declares \d+ bytes; float64 \(n, 20\) with n = \d+ is at most"
    ):
        gaitfile.read(bomb)
    elapsed = time.perf_counter() - start
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert elapsed < 0.5 and peak < 4 << 20, (elapsed, peak)


def _mutations(data: dict) -> dict:
    n = len(data["t"])
    return {
        "missing": None,
        "text": np.array("1.0"),
        "object-free bytes": np.frombuffer(b"abcdefgh", dtype="S1"),
        "scalar": np.array(0.5),
        "2-D": np.zeros((n, 1, 1)),
        "empty": np.zeros((0,)),
        "NaN": np.full((n, 20), np.nan),
        "inf": np.full((n,), np.inf),
        "huge": np.full((n,), 1e308),
        "int": np.zeros((n, 3), dtype=np.int64),
        "bool": np.ones((n,), dtype=bool),
        "wrong length": np.zeros((n + 1, 3)),
        "complex": np.zeros((n,), dtype=complex),
        "json list": np.array("[1, 2]"),
        "json nested": np.array("[" * 100000 + "]" * 100000),
    }


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_any_malformed_member_is_one_clear_file_format_error(gait, tmp_path, data):
    """Fuzz: replace one or two members by something malformed; the reader either accepts a
    valid gait or raises FileFormatError — never another exception, never NaN in what it returns."""
    path = tmp_path / "g.npz"
    if not path.exists():
        gait.save(path, verdict={"walked": True})
    arrays = _arrays(path)
    mutations = _mutations(arrays)
    changed = dict(arrays)
    for _ in range(data.draw(st.integers(1, 2))):
        key = data.draw(st.sampled_from([*sorted(arrays), "verdict_json"]))
        value = mutations[data.draw(st.sampled_from(sorted(mutations)))]
        if value is None:
            changed.pop(key, None)
        else:
            changed[key] = value
    broken = tmp_path / "broken.npz"
    np.savez(broken, **changed)
    try:
        saved = gaitfile.read(broken)
    except FileFormatError as exc:
        assert "broken.npz" in str(exc)
        return
    for spec in gaitfile.ARRAYS:
        assert np.isfinite(saved.arrays[spec.name].astype(float)).all()
        assert saved.arrays[spec.name].dtype == spec.dtype


def test_a_violation_says_what_it_is_by_its_unit():
    """Out of reach (m), past a joint limit (rad), too fast (rad/s): a speed read "beyond reach by
    1.338 rad/s"."""
    words = {unit: str(ReachViolation(1.0, "l_knee", 0.5, unit, "step 2")) for unit in ("m", "rad", "rad/s")}
    assert "beyond reach by 0.5 m" in words["m"]
    assert "past its limit by 0.5 rad" in words["rad"]
    assert "too fast by 0.5 rad/s" in words["rad/s"]
