"""The step manager and controller (thesis §3.3–3.4): plan(), the endless Walker, reach reports."""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_ik import in_stance_frame, torso_pitch_roll_yaw

from tuner import darwin
from tuner.errors import ParameterError
from tuner.gait import GaitParams, Walker, ik, plan, swing


def thesis_params(**changes) -> GaitParams:
    """These tests pin the controller as printed: the thesis' best trial, with ``changes``."""
    return replace(GaitParams.thesis_best_trial(), **changes)


ANKLE_Z = darwin.ANKLE_TO_SOLE
MAX_STEP = 0.12
"""Largest servo move in one 8 ms tick of a sound plan (the thesis swing lifts a knee ~0.07 rad/tick); rad."""


@pytest.fixture(scope="module")
def gait():
    return plan(thesis_params())


def test_default_plan_is_complete_buildable_and_finite(gait):
    n = gait.t.shape[0]
    assert gait.num_steps == 20 and gait.duration == pytest.approx(0.8 + 0.8 + 18 * 0.536 + 0.536 + 1.0)
    assert gait.q.shape == (n, 20) and gait.com.shape == (n, 3) and gait.zmp_plan.shape == (n, 2)
    np.testing.assert_allclose(np.diff(gait.t), 0.008)
    for name in ("q", "com", "zmp_ref", "zmp_plan", "left_ankle", "right_ankle", "footprints"):
        assert np.all(np.isfinite(getattr(gait, name))), name
    assert gait.buildable and gait.violations == () and 0.005 < gait.reach_margin < 0.0115
    assert np.all(gait.q >= darwin.LOWER_LIMITS) and np.all(gait.q <= darwin.UPPER_LIMITS)
    assert set(np.unique(gait.stance)) == {-1, 0, 1} and gait.stance.dtype == np.int8
    assert np.all(gait.double_support[gait.stance == 0])
    assert np.all(gait.q[:, darwin.JOINT_INDEX["l_hip_yaw"]] == 0)  # thesis: hip yaw held at 0


@pytest.mark.parametrize(
    "kw",
    [
        dict(),  # the thesis trial
        dict(knee_gain=0.0, body_pitch_gain=0.0),  # the filters never forget: the longest start chain
        dict(swing_profile="servo", hip_yaw="level", timing="fixed"),
        dict(stride_length=-0.05, stride_width=0.02, step_period=0.3, init_period=2.5),
    ],
)
def test_plan_is_the_finite_walker(kw):
    """One controller: plan() batches the whole walk (one cart run, one IK call, the steps' start values
    as a fixed point) and gives the per-tick frames of the step-by-step Walker(endless=False)."""
    params = thesis_params(num_steps=8, **kw)
    gait = plan(params)
    frames = list(Walker(params, endless=False))
    assert len(frames) == gait.t.shape[0]
    np.testing.assert_allclose(np.array([f.q for f in frames]), gait.q, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.array([f.zmp_plan for f in frames]), gait.zmp_plan, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.array([f.com for f in frames]), gait.com, rtol=0, atol=1e-12)
    assert [f.stance for f in frames] == gait.stance.tolist()
    assert [f.double_support for f in frames] == gait.double_support.tolist()
    chunks = list(Walker(params, endless=False).chunks())
    assert [str(v) for c in chunks for v in c.violations] == [str(v) for v in gait.violations]


def test_feet_stay_planted_and_land_on_their_footprints(gait):
    ds = gait.double_support
    np.testing.assert_allclose(gait.left_ankle[ds, 2], ANKLE_Z)
    np.testing.assert_allclose(gait.right_ankle[ds, 2], ANKLE_Z)
    for ankle, side in ((gait.left_ankle, 1), (gait.right_ankle, -1)):
        planted = (gait.stance == side) | (gait.stance == 0)
        np.testing.assert_allclose(ankle[planted, 2], ANKLE_Z)
        assert ankle[:, 2].max() == pytest.approx(ANKLE_Z + gait.params.ground_clearance, abs=1e-9)
        for x, y, s, t_land in gait.footprints:
            if s == side:
                k = round(t_land / gait.params.sample_time)
                np.testing.assert_allclose(ankle[k : k + 3], np.tile([x, y, ANKLE_Z], (3, 1)), atol=1e-12)


def test_the_legs_build_the_plan_in_forward_kinematics(gait):
    """Independent FK: pelvis = com, swing ankle as planned, torso pitch θbp and roll 0, sole flat."""
    for k in range(0, gait.t.shape[0], 7):
        stance = int(gait.stance[k]) or (
            1 if k < 200 else -1
        )  # S0 stands on the left, the stand on the right
        fk = in_stance_frame(gait.q[k], stance)
        stance_ankle, swing_ankle = (
            (gait.left_ankle[k], gait.right_ankle[k])
            if stance > 0
            else (gait.right_ankle[k], gait.left_ankle[k])
        )
        np.testing.assert_allclose(fk["pelvis"], gait.com[k] - stance_ankle, atol=1e-12)
        np.testing.assert_allclose(fk["swing_ankle"], swing_ankle - stance_ankle, atol=1e-12)
        pitch, roll, yaw = torso_pitch_roll_yaw(fk["torso"])
        assert pitch == pytest.approx(gait.params.body_pitch, abs=1e-12) and roll == pytest.approx(
            0, abs=1e-12
        )
        assert abs(yaw) < math.radians(3.5)
        np.testing.assert_allclose(fk["swing_sole"][:, 2], [0, 0, 1], atol=1e-12)


def test_com_is_the_preview_com_plus_the_offset(gait):
    """Eq. 3.45: the legs carry the cart's CoM shifted by ν; at rest it sits between the feet + ν."""
    end = gait.t.shape[0] - 1
    mid = 0.5 * (gait.left_ankle[end, :2] + gait.right_ankle[end, :2])
    np.testing.assert_allclose(gait.com[end, :2], mid + np.array([0.0, gait.params.com_offset]), atol=2e-3)
    np.testing.assert_allclose(gait.zmp_plan[end], mid, atol=1e-4)
    assert np.abs(np.diff(gait.com, axis=0)).max() < 0.004  # no jump at the support changes


def test_knee_flexion_controller_returns_each_stance_knee_to_its_goal(gait):
    """Eq. 3.44: the stance knee starts at its landing angle and decays towards θkf by K_kf per tick."""
    goal, gain = gait.params.knee_flexion, gait.params.knee_gain
    starts = np.flatnonzero(np.diff(gait.stance.astype(int)) != 0) + 1
    for s0, s1 in itertools.pairwise(starts[1:]):
        side = int(gait.stance[s0])
        knee = ik.leg_angles(gait.q[s0:s1], side)[:, ik.KNEE]
        landing = ik.leg_angles(gait.q[s0 - 1], side)[ik.KNEE]
        assert knee[0] == pytest.approx(landing, abs=1e-12)  # continuous at the support change
        np.testing.assert_allclose(
            knee, goal + (landing - goal) * (1 - gain) ** np.arange(s1 - s0), atol=1e-12
        )
    assert np.abs(np.diff(gait.q, axis=0)).max() < MAX_STEP  # no servo jumps anywhere


def test_endless_walker_changes_parameters_at_the_next_step_and_stops_cleanly():
    p = thesis_params()
    walker = Walker(p)
    chunks = []
    for chunk in walker.chunks():
        chunks.append(chunk)
        if len(chunks) == 25:  # well past num_steps = 20: it does not stop by itself
            walker.set_params(replace(p, stride_length=0.06, step_period=0.6, body_pitch=math.radians(4)))
        if len(chunks) == 32:
            walker.stop()
        assert len(chunks) < 60
    kinds = [c.step.kind for c in chunks]
    assert kinds[-2:] == ["close", "stand"] and kinds.count("walk") == 30
    assert chunks[24].step.period == pytest.approx(0.536) and chunks[25].step.period == pytest.approx(0.6)
    ahead = [c.step.landing_in_stance[0] for c in chunks[26:32]]
    np.testing.assert_allclose(ahead, 0.03, atol=1e-12)  # symmetric again after one transition step
    # θbp follows the K_bp filter from its old value after the change (Eq. 3.43), as the FK sees it.
    c = chunks[25]
    pitch = [torso_pitch_roll_yaw(in_stance_frame(q, c.step.stance)["torso"])[0] for q in c.q]
    # At the support change θbp is re-derived from the landed leg (still 10°), then filtered.
    expected = math.radians(4) + (math.radians(10) - math.radians(4)) * 0.95 ** np.arange(len(pitch))
    np.testing.assert_allclose(pitch, expected, atol=1e-9)
    t = np.concatenate([c.t for c in chunks])
    np.testing.assert_allclose(np.diff(t), 0.008)


def test_walker_refuses_a_new_sample_time():
    with pytest.raises(ParameterError, match="sample_time"):
        Walker(thesis_params()).set_params(thesis_params(sample_time=0.01))


def test_stop_before_the_first_step_still_walks_a_clean_two_step_stop():
    walker = Walker(thesis_params())
    walker.stop()
    kinds = [c.step.kind for c in walker.chunks()]
    assert kinds == ["start", "first", "close", "stand"]


def test_unreachable_gait_is_reported_not_nan():
    gait = plan(thesis_params(knee_flexion=math.radians(5), num_steps=6))
    assert not gait.buildable and np.all(np.isfinite(gait.q))
    targets = {v.target for v in gait.violations}
    assert "swing foot" in targets
    for v in gait.violations:
        assert 0 <= v.t <= gait.duration and v.shortfall > 0 and v.unit in ("m", "rad") and "step" in v.detail
    assert gait.reach_margin < 0
    limits = plan(thesis_params(ground_clearance=0.08, knee_flexion=math.radians(80), num_steps=4))
    assert any(v.target in darwin.JOINT_NAMES and v.unit == "rad" for v in limits.violations)
    assert np.all(limits.q >= darwin.LOWER_LIMITS) and np.all(limits.q <= darwin.UPPER_LIMITS)


def test_zmp_that_never_reaches_the_sole_falls_back_to_fixed_timing():
    """A very lazy preview (huge R) never brings the planned ZMP onto the sole: say so, split by ratio."""
    params = thesis_params(r=0.1, num_steps=4)
    chunks = list(Walker(params, endless=False).chunks())
    missed = [c for c in chunks if any(v.target == "support foot" for v in c.violations)]
    assert len(missed) >= 2
    for c in missed:
        (v,) = (v for v in c.violations if v.target == "support foot")
        assert v.unit == "m" and v.shortfall > 0 and c.t[0] <= v.t <= c.t[-1]
        n = c.step.num_samples
        assert (c.lift, c.land) == (
            round(0.125 * n),
            n - 1 - round(0.125 * n),
        )  # half the 0.25 before, half after
        assert np.all(np.isfinite(c.q))
    assert not plan(params).buildable


@pytest.mark.parametrize(
    "kw",
    [
        dict(stride_length=0.0),
        dict(stride_length=-0.06),
        dict(stride_width=0.03),
        dict(swing_profile="smooth", hip_yaw="level"),
        dict(timing="fixed"),
        dict(stride_length=0.13, step_period=0.6),
    ],
)
def test_other_gaits_plan_cleanly(kw):
    gait = plan(thesis_params(num_steps=6, **kw))
    assert gait.buildable and np.all(np.isfinite(gait.q))
    assert np.abs(np.diff(gait.q, axis=0)).max() < MAX_STEP


def test_smooth_profile_starts_the_swing_leg_from_rest():
    """The thesis path lifts off at c_g·π/(2αT_SS) (errata 4); the smooth one starts from rest."""
    lift_speed = {}
    for profile in ("thesis", "smooth"):
        moves = []
        for c in Walker(thesis_params(swing_profile=profile, num_steps=6), endless=False).chunks():
            if c.step.kind == "walk":
                knee = ik.leg_angles(c.q[c.lift : c.lift + 2], -c.step.stance)[:, ik.KNEE]
                moves.append(abs(knee[1] - knee[0]) / 0.008)
        lift_speed[profile] = max(moves)
    assert lift_speed["thesis"] > 2.0 and lift_speed["smooth"] < 0.2 * lift_speed["thesis"]


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.floats(-0.12, 0.2),
    st.floats(-0.04, 0.04),
    st.floats(0.25, 1.2),
    st.floats(-0.02, 0.03),
    st.floats(math.radians(-20), math.radians(30)),
    st.floats(math.radians(5), math.radians(80)),
    st.floats(0.0, 0.08),
    st.sampled_from(["zmp", "fixed"]),
    st.sampled_from(["thesis", "smooth", "servo"]),
    st.sampled_from(["zero", "level"]),
)
def test_any_valid_parameters_plan_without_nan(
    sx, sy, period, delta, pitch, knee, clearance, timing, profile, yaw
):
    """Never NaN, never past a joint limit, one footprint per swing step, and every problem reported."""
    p = thesis_params(
        stride_length=sx,
        stride_width=sy,
        step_period=period,
        zmp_offset=delta,
        body_pitch=pitch,
        knee_flexion=knee,
        ground_clearance=clearance,
        timing=timing,
        swing_profile=profile,
        hip_yaw=yaw,
        num_steps=4,
    )
    gait = plan(p)
    for name in ("q", "com", "zmp_plan", "left_ankle", "right_ankle"):
        assert np.all(np.isfinite(getattr(gait, name))), name
    assert np.all(gait.q >= darwin.LOWER_LIMITS) and np.all(gait.q <= darwin.UPPER_LIMITS)
    assert gait.footprints.shape == (6, 4) and np.all(np.diff(gait.footprints[2:, 3]) > 0)
    assert gait.buildable == (gait.violations == ())
    if gait.reach_margin < -1e-9:
        assert any(v.target in ("stance hip", "swing foot") for v in gait.violations)


def test_default_plan_stays_within_the_servo_speed_limit():
    """The deploy path refuses a plan that moves any servo faster than 0.9 × the MX-28 no-load speed in
    a tick (tuner.robot.checks); the defaults obey it on every joint over the whole plan (start, first
    half step, strides, closing step, stand). The thesis trial does not: its swing knee lifts off at
    ~9 rad/s, so the check can fail."""
    limit = 0.9 * darwin.NO_LOAD_SPEED

    def peak(params: GaitParams) -> np.ndarray:
        return np.abs(np.diff(plan(params).q, axis=0)).max(axis=0) / params.sample_time

    speeds = peak(GaitParams())
    assert speeds.max() <= limit, dict(zip(darwin.JOINT_NAMES, speeds.round(2), strict=True))
    # The fastest joint is a swing leg's sagittal one, which the default's "servo" swing times near the limit.
    sagittal = {f"{s}_{j}" for s in "lr" for j in ("hip_pitch", "knee", "ankle_pitch")}
    assert darwin.JOINT_NAMES[speeds.argmax()] in sagittal and speeds.max() > 0.8 * limit
    assert peak(thesis_params()).max() > limit


def _peak_speeds(gait) -> np.ndarray:
    """Planned peak speed of every joint over the whole plan, (20,); rad/s."""
    return np.abs(np.diff(gait.q, axis=0)).max(axis=0) / gait.params.sample_time


@pytest.mark.parametrize("base", ["default", "thesis"])
def test_servo_swing_brings_the_default_and_the_thesis_trial_within_the_servo(base):
    """Issue 10: the thesis swing plans the knee at ~9 rad/s in the thesis trial; the "servo" swing walks
    the same path re-timed and keeps every joint ≤ 0.9 × no-load, with no violation to report."""
    params = GaitParams() if base == "default" else thesis_params()
    servo = plan(replace(params, swing_profile="servo"))
    assert servo.buildable, servo.summary()
    assert _peak_speeds(servo).max() <= swing.MAX_JOINT_SPEED
    if base == "thesis":
        assert _peak_speeds(servo).max() < 0.6 * _peak_speeds(plan(params)).max()
    # Same footprints: only the timing of the swing changed, not where the feet go.
    np.testing.assert_allclose(servo.footprints, plan(params).footprints, atol=1e-12)


def test_servo_swing_reports_the_joints_it_cannot_keep_within_the_servo():
    """T = 0.3 s leaves too little single support for the thesis stride: the plan says which joint
    and by how much (not a silent clip), and those violations make it unbuildable."""
    gait = plan(thesis_params(swing_profile="servo", step_period=0.3, num_steps=6))
    fast = [v for v in gait.violations if v.unit == "rad/s"]
    peaks = _peak_speeds(gait)
    names = {v.target for v in fast}
    assert {"l_knee", "r_knee"} <= names and not gait.buildable
    for name in names:
        worst = max(v.shortfall for v in fast if v.target == name)
        assert worst == pytest.approx(peaks[darwin.JOINT_INDEX[name]] - swing.MAX_JOINT_SPEED, abs=1e-9)
    assert all("rad/s" in v.detail and "step period" in v.detail for v in fast)
    assert "l_knee" in gait.summary()


def _slider(name: str) -> st.SearchStrategy:
    """Any value a GaitParams slider allows (its metadata range)."""
    lo, hi = {f.name: f for f in dataclasses.fields(GaitParams)}[name].metadata["range"]
    return st.floats(lo, hi)


@pytest.mark.slow
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    sx=_slider("stride_length"),
    sy=_slider("stride_width"),
    period=_slider("step_period"),
    clearance=_slider("ground_clearance"),
    alpha=_slider("swing_fraction"),
    knee=_slider("knee_flexion"),
    pitch=_slider("body_pitch"),
    knee_gain=_slider("knee_gain"),
    ds=_slider("double_support_ratio"),
    timing=st.sampled_from(["zmp", "fixed"]),
    yaw=st.sampled_from(["zero", "level"]),
)
def test_servo_swing_speed_bound_holds_or_is_reported_over_the_slider_ranges(
    sx, sy, period, clearance, alpha, knee, pitch, knee_gain, ds, timing, yaw
):
    """Property (issue 10): with the "servo" swing every planned joint speed is ≤ 0.9 × the MX-28
    no-load speed, or the plan lists that joint with the excess as a violation."""
    p = replace(
        GaitParams(),
        stride_length=sx,
        stride_width=sy,
        step_period=period,
        ground_clearance=clearance,
        swing_fraction=alpha,
        knee_flexion=knee,
        body_pitch=pitch,
        knee_gain=knee_gain,
        double_support_ratio=ds,
        timing=timing,
        hip_yaw=yaw,
        swing_profile="servo",
        num_steps=4,
    )
    gait = plan(p)
    peaks = _peak_speeds(gait)
    reported: dict[str, float] = {}
    for v in gait.violations:
        if v.unit == "rad/s":
            reported[v.target] = max(reported.get(v.target, 0.0), v.shortfall)
    for j, name in enumerate(darwin.JOINT_NAMES):
        excess = peaks[j] - swing.MAX_JOINT_SPEED
        if excess > 1e-9:
            assert reported.get(name) == pytest.approx(excess, abs=1e-9), (name, peaks[j])
        else:
            assert name not in reported
