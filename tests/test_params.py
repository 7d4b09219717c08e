"""GaitParams: thesis defaults, units and ranges on every field, clear errors."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tuner.errors import FileFormatError, ParameterError, TunerError
from tuner.gait import GaitParams
from tuner.gait.params import THESIS_BEST_TRIAL, pendulum_height, read_toml

FIELDS = dataclasses.fields(GaitParams)
NUMERIC = [f for f in FIELDS if f.metadata["range"] is not None]


def test_thesis_best_trial_is_table_4_2_test_15():
    """Table 4.2 test 15 and DESIGN.md §3 (errata 2, 13)."""
    p = GaitParams.thesis_best_trial()
    assert (p.stride_length, p.step_period, p.zmp_offset, p.com_offset) == (0.104, 0.536, 0.011, 0.005)
    assert p.body_pitch == pytest.approx(math.radians(10)) and p.knee_flexion == pytest.approx(
        math.radians(40)
    )
    assert (p.knee_gain, p.body_pitch_gain, p.init_period) == (0.10, 0.05, 0.8)
    assert (p.first_step_fraction, p.first_step_period) == (0.5, 0.8)
    assert (p.sample_time, p.preview_time, p.qe, p.r) == (0.008, 1.6, 0.1, 1e-6)
    assert p.zc == 0.1748 == round(pendulum_height(p.knee_flexion), 4)
    assert 0.02 <= p.ground_clearance <= 0.025 and p.swing_fraction == 0.25
    assert (p.num_steps, p.timing, p.double_support_ratio, p.swing_profile) == (20, "zmp", 0.25, "thesis")
    assert p.hip_yaw == "zero"
    assert p.speed == pytest.approx(0.104 / (2 * 0.536))


def test_defaults_differ_from_the_thesis_only_where_documented():
    """The defaults are the gait that walks on our model (issue 3); THESIS_BEST_TRIAL lists the rest."""
    defaults, thesis = GaitParams().to_dict(), GaitParams.thesis_best_trial().to_dict()
    changed = {k for k in defaults if defaults[k] != thesis[k]}
    assert changed == set(THESIS_BEST_TRIAL)


@pytest.mark.parametrize("f", FIELDS, ids=[f.name for f in FIELDS])
def test_every_field_has_a_doc_a_unit_and_a_range_holding_its_default(f):
    doc = f.metadata["doc"]
    assert doc and doc.strip()
    if f.metadata["range"] is None:
        assert f.default in f.metadata["choices"]
        return
    lo, hi = f.metadata["range"]
    assert lo <= f.default <= hi
    assert f.metadata["unit"] and doc.endswith(f.metadata["unit"])


@pytest.mark.parametrize("f", NUMERIC, ids=[f.name for f in NUMERIC])
def test_out_of_range_values_name_the_field_value_and_range(f):
    lo, hi = f.metadata["range"]
    bad = hi + (1 if isinstance(f.default, int) else max(abs(hi), 1.0))
    with pytest.raises(ParameterError) as err:
        GaitParams(**{f.name: bad})
    assert err.value.field == f.name and err.value.value == bad
    assert f.name in str(err.value) and f"{hi:g}" in str(err.value) and f"{lo:g}" in str(err.value)
    assert isinstance(err.value, TunerError)


@pytest.mark.parametrize("value", [math.nan, math.inf, "0.1", True, None])
def test_non_numbers_are_refused(value):
    with pytest.raises(ParameterError, match="stride_length"):
        GaitParams(stride_length=value)


def test_choices_are_checked():
    with pytest.raises(ParameterError, match=r"timing='late'.*zmp, fixed"):
        GaitParams(timing="late")
    with pytest.raises(ParameterError, match="swing_profile"):
        GaitParams(swing_profile=3)


def test_from_dict_round_trips_coerces_and_refuses_unknown_keys():
    p = dataclasses.replace(GaitParams(), stride_length=0.08, timing="fixed", num_steps=8)
    assert GaitParams.from_dict(json.loads(json.dumps(p.to_dict()))) == p
    q = GaitParams.from_dict({"step_period": 1, "num_steps": 12.0})  # TOML ints, UI floats
    assert q.step_period == 1.0 and isinstance(q.step_period, float) and q.num_steps == 12
    with pytest.raises(ParameterError, match="num_steps"):
        GaitParams.from_dict({"num_steps": 12.5})
    with pytest.raises(ParameterError, match=r"strid_length.*unknown.*stride_length"):
        GaitParams.from_dict({"strid_length": 0.1})


def test_replace_validates_again():
    with pytest.raises(ParameterError, match="step_period"):
        dataclasses.replace(GaitParams(), step_period=0.01)


def test_params_are_frozen_and_hashable():
    p = GaitParams()
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.stride_length = 0.2  # type: ignore[misc]
    assert hash(p) == hash(GaitParams())


@settings(max_examples=50, deadline=None)
@given(st.data())
def test_any_in_range_value_is_accepted(data):
    kwargs = {}
    for f in NUMERIC:
        lo, hi = f.metadata["range"]
        kwargs[f.name] = data.draw(st.integers(lo, hi) if isinstance(f.default, int) else st.floats(lo, hi))
    for f in FIELDS:
        if f.metadata["range"] is None:
            kwargs[f.name] = data.draw(st.sampled_from(f.metadata["choices"]))
    assert GaitParams(**kwargs).to_dict() == kwargs


def test_numpy_and_integral_numbers_are_stored_as_plain_python_numbers():
    p = GaitParams(stride_length=np.float32(0.05), num_steps=np.int64(7), step_period=1)
    assert type(p.stride_length) is float and type(p.num_steps) is int and type(p.step_period) is float
    assert json.loads(json.dumps(p.to_dict()))["num_steps"] == 7


@settings(max_examples=50, deadline=None)
@given(st.data())
def test_toml_export_reads_back_to_equal_parameters(data):
    """plan --save-params: every float survives (repr is the shortest round-tripping form)."""
    kwargs = {}
    for f in NUMERIC:
        lo, hi = f.metadata["range"]
        kwargs[f.name] = data.draw(st.integers(lo, hi) if isinstance(f.default, int) else st.floats(lo, hi))
    for f in FIELDS:
        if f.metadata["range"] is None:
            kwargs[f.name] = data.draw(st.sampled_from(f.metadata["choices"]))
    p = GaitParams(**kwargs)
    text = p.to_toml()
    assert GaitParams.from_toml(text.encode()) == p
    assert GaitParams.from_toml(text.encode("utf-8-sig")) == p  # a byte-order mark is no error
    assert all(f"# {f.metadata['doc']}" in text for f in FIELDS)


@pytest.mark.parametrize("f", NUMERIC, ids=[f.name for f in NUMERIC])
@pytest.mark.parametrize("huge", [10**400, -(10**400), 10**5000], ids=["1e400", "-1e400", "1e5000"])
def test_integers_too_large_for_a_float_are_refused_by_size(f, huge):
    with pytest.raises(ParameterError, match=rf"{f.name}=-?<an integer of ~\d+ digits> is not allowed"):
        GaitParams(**{f.name: huge})


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (b"\xff\xfe\x00", "not UTF-8 text"),
        (b"x = " + b"{a = " * 3000, "nested too deeply"),
        (b"x = " + b"9" * 4301, "more than 4300 digits"),
        (b"x = = 1", "Invalid value"),
    ],
)
def test_read_toml_refuses_with_one_line_naming_the_source(data, message):
    with pytest.raises(FileFormatError, match=message) as err:
        read_toml(data, "p.toml")
    assert str(err.value).startswith("cannot read parameters from p.toml: ") and "\n" not in str(err.value)
