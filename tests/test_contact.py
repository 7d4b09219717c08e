"""CoP (Eq. 1.1), multibody ZMP (App. A.2), support polygons and signed distances."""

from __future__ import annotations

import numpy as np
import pytest
import sim_gaits
from hypothesis import given, settings
from hypothesis import strategies as st

from tuner import darwin
from tuner.sim import contact
from tuner.sim.model import BODY_NAMES, load_model
from tuner.sim.run import simulate

SQUARE = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=float)


def _feet(left_centre, right_centre, half=(0.052, 0.033)) -> np.ndarray:
    return np.stack([SQUARE * half + left_centre, SQUARE * half + right_centre])[None]


def test_support_polygon_of_two_offset_feet_is_their_hull() -> None:
    corners = _feet((0.0, 0.048), (0.02, -0.048))
    poly, count = contact.support_polygons(corners, np.array([[True, True]]))
    assert count[0] == 6
    expected = {
        (-0.032, -0.081),
        (0.072, -0.081),
        (0.072, -0.015),
        (0.052, 0.081),
        (-0.052, 0.081),
        (-0.052, 0.015),
    }
    got = {tuple(np.round(p, 6)) for p in poly[0, :6]}
    assert got == {tuple(np.round(p, 6)) for p in expected}
    # counter-clockwise (positive shoelace area) and padded with the first vertex
    x, y = poly[0, :6, 0], poly[0, :6, 1]
    assert 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) > 0
    np.testing.assert_array_equal(poly[0, 6:], poly[0, [0, 0]])


def test_support_polygon_of_one_foot_and_of_none() -> None:
    corners = np.concatenate([_feet((0.0, 0.048), (0.0, -0.048))] * 2)
    poly, count = contact.support_polygons(corners, np.array([[False, True], [False, False]]))
    assert count.tolist() == [4, 0]
    assert np.allclose(poly[0, :4].mean(axis=0), (0.0, -0.048))
    assert np.all(poly[1] == 0.0)


@settings(max_examples=200, deadline=None)
@given(
    cx=st.floats(-0.1, 0.1),
    cy=st.floats(-0.1, 0.1),
    hx=st.floats(0.01, 0.1),
    hy=st.floats(0.01, 0.1),
    px=st.floats(-0.3, 0.3),
    py=st.floats(-0.3, 0.3),
)
def test_signed_distance_matches_a_rectangle(cx, cy, hx, hy, px, py) -> None:
    corners = np.stack([SQUARE * (hx, hy) + (cx, cy)] * 2)[None]
    poly, count = contact.support_polygons(corners, np.array([[True, False]]))
    d = contact.signed_distance_to_polygon(np.array([[px, py]]), poly, count)[0]
    dx, dy = abs(px - cx) - hx, abs(py - cy) - hy
    expected = -max(dx, dy) if dx <= 0 and dy <= 0 else -np.hypot(max(dx, 0.0), max(dy, 0.0))
    assert d == pytest.approx(expected, abs=1e-9)


def test_signed_distance_is_nan_without_area() -> None:
    poly = np.zeros((1, 8, 2))
    assert np.isnan(contact.signed_distance_to_polygon(np.zeros((1, 2)), poly, np.array([0]))[0])


@pytest.fixture(scope="module")
def standing_result():
    return simulate(sim_gaits.standing(1.0))


def test_standing_normal_forces_sum_to_weight(standing_result) -> None:
    r = standing_result
    weight = contact.foot_contact_model(load_model()).weight
    total = r.foot_load.sum(axis=1)
    np.testing.assert_allclose(total[-50:], weight, rtol=2e-3)
    # both feet carry a fair share (the first pose is nearly symmetric: the pelvis starts 5 mm left)
    assert np.all(r.foot_load[-1] > 0.4 * weight)
    assert weight == pytest.approx(2.925 * 9.81, rel=1e-3)


def test_standing_cop_lies_between_the_feet(standing_result) -> None:
    r = standing_result
    assert r.cop_valid.all()
    left = r.body_pos[-1, BODY_NAMES.index(darwin.FOOT_BODIES["left"])]
    right = r.body_pos[-1, BODY_NAMES.index(darwin.FOOT_BODIES["right"])]
    assert right[1] < r.cop[-1, 1] < left[1]
    assert -darwin.FOOT_BACK < r.cop[-1, 0] - left[0] < darwin.FOOT_FRONT
    assert r.support_count[-1] >= 4
    assert r.verdict.zmp_margin_min > 0.02


def test_cop_and_multibody_zmp_agree_standing(standing_result) -> None:
    r = standing_result
    err = np.linalg.norm(r.cop - r.zmp_multibody, axis=1)[5:-5]
    assert err.max() < 1e-3


def test_cop_and_multibody_zmp_agree_in_a_slow_sway() -> None:
    r = simulate(sim_gaits.sway(3.0, amplitude=np.radians(6.0), period=1.5))
    assert not r.verdict.fell
    assert r.foot_load.min() > 0.1 * r.foot_load.sum(axis=1).mean()  # both feet stay loaded: flat
    # the sway really moves the CoP sideways ...
    assert np.ptp(r.cop[:, 1]) > 0.01
    # ... and the momentum-based ZMP follows it
    err = np.linalg.norm(r.cop - r.zmp_multibody, axis=1)[5:-5]
    assert np.sqrt(np.mean(err**2)) < 1e-3
    assert err.max() < 3e-3
