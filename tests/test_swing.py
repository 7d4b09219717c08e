"""Swing ankle path (thesis §2.3, errata 4–6): end points, clearance, continuity, any stride direction."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tuner.gait.swing import (
    MAX_BOOST,
    RAMP,
    path,
    phase,
    progress,
    servo_progress,
    servo_progresses,
    trapezoid,
)


def swing_path(n, lift, land, foot_ref, stride, clearance, alpha, profile):
    """p_swing of one step laid out in time (what the walker does for each swinging step)."""
    return path(progress(n, lift, land), foot_ref, stride, clearance, alpha, profile)


PROFILES = ("thesis", "smooth", "servo")
F_REF = np.array([-0.052, 0.074])


@pytest.mark.parametrize("profile", PROFILES)
@pytest.mark.parametrize("stride", [(0.104, 0.01), (0.0, 0.0), (0.0, 0.02), (-0.06, -0.01)])
def test_end_points_and_double_support(profile, stride):
    """On the ground at f_ref until lift-off, at f_ref + S from touch-down (Eq. 2.30–2.32)."""
    stride = np.array(stride)
    path = swing_path(67, 3, 63, F_REF, stride, 0.025, 0.25, profile)
    np.testing.assert_allclose(path[:4], np.tile([*F_REF, 0.0], (4, 1)), atol=1e-15)
    np.testing.assert_allclose(path[63:], np.tile([*(F_REF + stride), 0.0], (4, 1)), atol=1e-15)
    assert np.all(path[4:63, 2] > 0)


@pytest.mark.parametrize("profile", PROFILES)
def test_peak_height_is_the_ground_clearance_and_held_in_midswing(profile):
    u = np.linspace(0, 1, 2001)
    _, h = phase(u, 0.25, profile)
    assert h.max() == pytest.approx(1.0)
    mid = (u >= 0.25) & (u <= 0.75)
    np.testing.assert_allclose(h[mid], 1.0)
    path = swing_path(101, 0, 100, F_REF, np.array([0.1, 0.0]), 0.025, 0.25, profile)
    assert path[:, 2].max() == pytest.approx(0.025)


@pytest.mark.parametrize("profile", PROFILES)
@pytest.mark.parametrize("alpha", [0.1, 0.25, 0.5])
def test_path_is_position_continuous_at_every_join(profile, alpha):
    for join in (alpha, 1 - alpha):
        eps = 1e-9
        before = np.array(phase(np.array([join - eps]), alpha, profile))
        after = np.array(phase(np.array([join + eps]), alpha, profile))
        np.testing.assert_allclose(before, after, atol=1e-6)


def test_thesis_profile_speed_jumps_by_pi_over_two_at_the_joins():
    """Errata 4: the printed shape is only position continuous (speed ×π/2 at the joins)."""
    alpha, eps = 0.25, 1e-7
    sigma = lambda u: phase(np.array([u]), alpha, "thesis")[0][0]  # noqa: E731
    left = (sigma(alpha) - sigma(alpha - eps)) / eps
    right = (sigma(alpha + eps) - sigma(alpha)) / eps
    assert left / right == pytest.approx(np.pi / 2, rel=1e-4)
    height = lambda u: phase(np.array([u]), alpha, "thesis")[1][0]  # noqa: E731
    assert height(eps) / eps == pytest.approx(np.pi / (2 * alpha), rel=1e-4)  # lifts off at speed


def test_smooth_profile_starts_and_ends_at_rest_with_continuous_speed():
    alpha = 0.25
    u = np.linspace(0, 1, 100001)
    sigma, h = phase(u, alpha, "smooth")
    du = u[1] - u[0]
    for signal in (sigma, h):
        speed = np.gradient(signal, du)
        assert abs(speed[0]) < 1e-3 and abs(speed[-1]) < 1e-3
        assert np.abs(np.diff(speed)).max() < 1e-3  # no jump anywhere


@settings(max_examples=100, deadline=None)
@given(st.floats(-0.12, 0.2), st.floats(-0.04, 0.04), st.floats(0.05, 0.5), st.sampled_from(PROFILES))
def test_x_and_y_follow_the_same_phase_for_any_stride(sx, sy, alpha, profile):
    """Errata 6: y is interpolated by the phase of x, so S_x = 0 and S_x < 0 work."""
    stride = np.array([sx, sy])
    path = swing_path(80, 5, 70, F_REF, stride, 0.02, alpha, profile)
    sigma, h = phase((np.arange(80) - 5) / 65, alpha, profile)
    np.testing.assert_allclose(path[:, :2], F_REF + sigma[:, None] * stride, atol=1e-15)
    assert np.all(np.diff(sigma) >= -1e-15) and sigma[0] == 0 and sigma[-1] == 1
    assert np.all((h >= 0) & (h <= 1))
    # The foot never overshoots its start or end along the stride.
    progress = (path[:, :2] - F_REF) @ stride
    assert np.all(progress >= -1e-15) and np.all(progress <= stride @ stride + 1e-15)


def test_unknown_profile_is_refused():
    with pytest.raises(ValueError, match="swing profile"):
        phase(np.array([0.5]), 0.25, "spline")


def test_servo_profile_walks_the_thesis_path():
    """The "servo" profile changes when the foot is where (servo_progress), not the curve in space."""
    u = np.linspace(0, 1, 501)
    np.testing.assert_array_equal(np.array(phase(u, 0.3, "servo")), np.array(phase(u, 0.3, "thesis")))


@pytest.mark.parametrize("ramp", [0.1, RAMP, 0.5])
def test_trapezoid_starts_and_ends_at_rest_and_holds_its_top_speed(ramp):
    tau = np.linspace(0, 1, 200001)
    x = trapezoid(tau, ramp)
    speed = np.gradient(x, tau[1] - tau[0])
    assert x[0] == 0 and x[-1] == pytest.approx(1.0, abs=1e-15) and np.all(np.diff(x) >= 0)
    assert abs(speed[0]) < 1e-3 and abs(speed[-1]) < 1e-3
    assert speed.max() == pytest.approx(1 / (1 - ramp), rel=1e-6)
    assert np.abs(np.diff(speed)).max() < 1e-3  # continuous speed: no jump at the joins
    np.testing.assert_allclose(speed[(tau > ramp) & (tau < 1 - ramp)], 1 / (1 - ramp), rtol=1e-6)


def test_servo_progress_spreads_the_joint_motion_evenly_in_time():
    """A joint that moves fast near u = 0 (like the knee at lift-off) is given the time it needs: its
    speed through the swing follows the trapezoid, and its peak is the least the swing time allows
    for that path (joint path length / ((1 − ramp) · T_SS))."""
    num = 120

    def angles(u, k):
        assert k.min() >= 0 and k.max() <= num
        return np.stack([1 - (1 - u) ** 4, 0.3 * u], axis=1)  # dq/du = 4 at u = 0, 0 at u = 1

    fine = np.linspace(0, 1, 100001)
    length = np.trapezoid(np.maximum(4 * (1 - fine) ** 3, 0.3), fine)  # max-norm joint path length
    u = servo_progress(num, angles)
    assert u[0] == 0 and u[-1] == 1 and np.all(np.diff(u) >= 0)
    rate = np.abs(np.diff(angles(u, np.arange(num + 1)), axis=0)).max(axis=1) * num  # per unit time
    assert rate.max() < 1.05 * length / (1 - RAMP)
    timed = np.abs(np.diff(angles(np.linspace(0, 1, num + 1), np.arange(num + 1)), axis=0)).max() * num
    assert timed > 3 * rate.max()  # linear timing: the same path peaks far higher


def test_servo_progress_of_a_path_that_does_not_move_the_joints():
    u = servo_progress(50, lambda u, k: np.zeros((u.shape[0], 3)))
    assert u[0] == 0 and u[-1] == 1 and np.all(np.diff(u) >= 0)
    np.testing.assert_array_equal(servo_progress(1, lambda u, k: u[:, None]), [0.0, 1.0])


def test_servo_progress_lifts_off_faster_when_the_swing_has_time_to_spare():
    """With a speed budget to spare, the first and last α of the path (lift-off, touch-down) are
    walked faster than midswing, at most MAX_BOOST × and never above the budget's speed."""
    num, alpha = 100, 0.25

    def angles(u, k):
        return u[:, None] * np.ones((1, 2))  # one unit of joint path, evenly along the path

    even = servo_progress(num, angles)
    spare = servo_progress(num, angles, budget=10.0, alpha=alpha)
    tight = servo_progress(num, angles, budget=1.0 / (1 - RAMP), alpha=alpha)  # exactly the even speed
    np.testing.assert_allclose(tight, even, atol=1e-12)
    lifted = lambda u: np.searchsorted(u, alpha)  # noqa: E731  sample where the lift-off part ends
    assert lifted(spare) < 0.75 * lifted(even)
    rate = np.diff(spare) * num
    assert 2.5 < rate.max() / rate[num // 2] <= MAX_BOOST * 1.01  # the ramp hides part of the boost
    assert rate.max() <= 10.0


def test_servo_progresses_times_each_step_as_it_would_alone():
    """The batched timing of a walk's steps (one joint_angles call for all) gives each step the same
    timing, bit for bit, as timing it alone: no point, sum or interpolation crosses a step boundary.
    The steps differ in length, budget, and in a hip that moves with the sample k (so a point solved
    with another step's k or id would show); one does not move the joints, one is a single sample."""
    nums = [40, 1, 57, 30, 64]
    budgets = [None, 2.0, 10.0, None, 0.5]
    scale = [1.0, 0.5, 2.0, 0.0, 1.3]  # step 3 does not move the joints

    def one(i):
        def angles(u, k):
            return scale[i] * np.stack([1 - (1 - u) ** 3 + 0.002 * k, np.sin(2 * u) - 0.001 * k], axis=1)

        return angles

    def batched(u, step, k):
        out = np.empty((u.shape[0], 2))
        for i in np.unique(step):
            mask = step == i
            out[mask] = one(i)(u[mask], k[mask])
        return out

    together = servo_progresses(nums, batched, budgets, alpha=0.3)
    assert len(together) == len(nums)
    for i, num in enumerate(nums):
        alone = servo_progress(num, one(i), budgets[i], alpha=0.3)
        assert together[i].shape == (num + 1,)
        np.testing.assert_array_equal(together[i], alone)
    np.testing.assert_array_equal(together[1], [0.0, 1.0])
