"""Step list and references (thesis §3.1, Eq. 3.1–3.5, 3.9) and the support-sole test (Eq. 3.46–3.47)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from tuner import darwin
from tuner.gait import GaitParams, plan
from tuner.gait.footsteps import LEFT, RIGHT, SETTLE_TIME, distance_outside_sole, walk_steps, zmp_in_sole


def thesis_params(**changes) -> GaitParams:
    """These tests pin the controller as printed: the thesis' best trial, with ``changes``."""
    return replace(GaitParams.thesis_best_trial(), **changes)


SW = darwin.STANCE_WIDTH


def test_hand_worked_four_step_walk():
    """S_x = 0.1, δ = 0.01, S1 = S/2, closing step: every f_ref, F origin and p_ref worked by hand."""
    p = thesis_params(stride_length=0.1, stride_width=0.0, zmp_offset=0.01, num_steps=4)
    steps = walk_steps(p)
    expected = [  # kind, stance, f_ref, S, F origin f_i (Eq. 3.9), p_ref (Eq. 3.5)
        ("start", LEFT, (0, -SW), (0, 0), (0, SW / 2), (0, 0)),
        ("first", LEFT, (0, -SW), (0.05, 0), (0, SW / 2), (0, SW / 2 + 0.01)),
        ("walk", RIGHT, (-0.05, SW), (0.1, 0), (0.05, -SW / 2), (0.05, -SW / 2 - 0.01)),
        ("walk", LEFT, (-0.05, -SW), (0.1, 0), (0.1, SW / 2), (0.1, SW / 2 + 0.01)),
        ("close", RIGHT, (-0.05, SW), (0.05, 0), (0.15, -SW / 2), (0.15, -SW / 2 - 0.01)),
        ("stand", RIGHT, (0, SW), (0, 0), (0.15, -SW / 2), (0.15, 0)),
    ]
    assert len(steps) == len(expected)
    for step, (kind, stance, f_ref, stride, origin, p_ref) in zip(steps, expected, strict=True):
        assert (step.kind, step.stance) == (kind, stance)
        np.testing.assert_allclose(step.foot_ref, f_ref, atol=1e-15)
        np.testing.assert_allclose(step.stride, stride, atol=1e-15)
        np.testing.assert_allclose(step.stance_ankle, origin, atol=1e-15)
        np.testing.assert_allclose(step.zmp_ref, p_ref, atol=1e-15)
    assert [s.period for s in steps] == pytest.approx([0.8, 0.8, 0.536, 0.536, 0.536, SETTLE_TIME])


def test_references_follow_the_printed_recursions():
    """Eq. 3.2 f_i = −(f_{i−1} + S_{i−1}), Eq. 3.3/3.9 f_i origin = p_0 − Σ f_j^ref, stance alternates."""
    p = thesis_params(stride_length=0.07, stride_width=0.012, num_steps=9)
    steps = walk_steps(p)
    p0 = np.array([0.0, -SW / 2])
    for i in range(2, len(steps) - 1):
        np.testing.assert_allclose(
            steps[i].foot_ref, -(steps[i - 1].foot_ref + steps[i - 1].stride), atol=1e-15
        )
        np.testing.assert_allclose(
            steps[i].stance_ankle, p0 - sum(s.foot_ref for s in steps[1 : i + 1]), atol=1e-15
        )
        assert steps[i].stance == -steps[i - 1].stance
    for s in steps[2:-2]:  # a steady walk: S_i = S
        np.testing.assert_allclose(s.stride, [0.07, 0.012], atol=1e-15)
    for s in steps[1:-1]:  # δ towards the outer edge of the stance foot
        assert s.stance * (s.zmp_ref[1] - s.stance_ankle[1]) == pytest.approx(p.zmp_offset)


def test_the_walk_stops_with_the_feet_together_and_the_zmp_between_them():
    p = thesis_params(stride_length=0.09, stride_width=-0.02, num_steps=7)
    steps = walk_steps(p)
    stand = steps[-1]
    np.testing.assert_allclose(stand.foot_ref, [0.0, -stand.stance * SW], atol=1e-15)
    np.testing.assert_allclose(stand.zmp_ref, stand.stance_ankle + 0.5 * stand.foot_ref, atol=1e-15)
    assert not stand.swings and stand.both_feet and stand.period == pytest.approx(SETTLE_TIME)


def test_an_uneven_first_step_becomes_symmetric_after_one_transition():
    p = thesis_params(first_step_fraction=0.3, num_steps=8)
    steps = walk_steps(p)
    ahead = [s.landing_in_stance[0] for s in steps[1:-2]]
    assert ahead[0] == pytest.approx(0.3 * 0.104)
    np.testing.assert_allclose(ahead[1:], 0.052, atol=1e-15)  # half a stride ahead from S2 on


def test_speed_is_half_a_stride_per_step():
    """speed = S_x/(2T): measured from the CoM over the steady strides."""
    gait = plan(thesis_params())
    assert gait.speed == pytest.approx(0.104 / (2 * 0.536))
    t_land = gait.footprints[2:, 3]
    i0, i1 = (np.searchsorted(gait.t, t) for t in (t_land[4], t_land[14]))
    measured = (gait.com[i1, 0] - gait.com[i0, 0]) / (gait.t[i1] - gait.t[i0])
    assert measured == pytest.approx(gait.speed, rel=0.01)
    # ... and each footprint lies S_x/2 ahead of the one before it.
    np.testing.assert_allclose(np.diff(gait.footprints[2:-1, 0]), 0.052, atol=1e-12)


def test_sideways_walking_moves_both_feet_by_the_stride_width():
    p = thesis_params(stride_length=0.0, stride_width=0.03, num_steps=10)
    steps = walk_steps(p)
    left = [s.stance_ankle[1] for s in steps[2:-1] if s.stance == LEFT]
    np.testing.assert_allclose(np.diff(left), 0.03, atol=1e-15)  # one S_y per two steps = S_y/(2T)


@pytest.mark.parametrize("stance", [LEFT, RIGHT])
def test_sole_test_uses_each_edge_of_the_foot(stance):
    """Errata 12: inner edge 0.022 m, outer 0.044 m, front/back 0.052 m from the ankle axis."""
    step = walk_steps(thesis_params(num_steps=3))[2 if stance == RIGHT else 3]
    assert step.stance == stance
    out = np.array([0.0, stance])  # outward unit vector
    points = step.stance_ankle + np.array(
        [
            0.030 * out,  # past the thesis' symmetric 0.022 bound, still on the sole
            -0.021 * out,
            -0.023 * out,
            0.043 * out,
            0.045 * out,
            [0.051, 0.0],
            [0.053, 0.0],
            [-0.051, 0.0],
            [-0.053, 0.0],
        ]
    )
    np.testing.assert_array_equal(zmp_in_sole(step, points), [1, 1, 0, 1, 0, 1, 0, 1, 0])
    miss = distance_outside_sole(step, points)
    np.testing.assert_allclose(miss, [0, 0, 0.001, 0, 0.001, 0, 0.001, 0, 0.001], atol=1e-12)


def test_zmp_timing_gives_the_short_double_support_of_errata_12():
    """With the thesis' gains the ZMP rule leaves about 6–8 % of each full step in double support."""
    gait = plan(thesis_params(num_steps=8))
    walking = gait.stance != 0
    full = np.asarray(gait.t) > gait.footprints[2, 3] + 0.05  # after the first step
    ds = gait.double_support[walking & full].mean()
    assert 0.04 < ds < 0.10
    fixed = plan(replace(gait.params, timing="fixed", double_support_ratio=0.3))
    walking = fixed.stance != 0
    assert fixed.double_support[walking].mean() == pytest.approx(0.3, abs=0.02)
