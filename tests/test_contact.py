"""CoP (Eq. 1.1), multibody ZMP (App. A.2), support polygons and signed distances."""

from __future__ import annotations

import copy

import mujoco
import numpy as np
import pytest
import sim_gaits
from hypothesis import given, settings
from hypothesis import strategies as st

from tuner import darwin
from tuner.sim import contact
from tuner.sim.model import BODY_NAMES, ModelVariant, load_model
from tuner.sim.run import _initial_qpos, robot_for, simulate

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


def _sole(cx: float, cy: float, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return (SQUARE * (0.052, 0.033)) @ np.array([[c, s], [-s, c]]) + (cx, cy)


_FOOT = (st.floats(-0.05, 0.05), st.floats(-0.01, 0.01), st.floats(-0.3, 0.3))


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(*_FOOT, *_FOOT, st.sampled_from([(1, 1), (1, 0), (0, 1)])), min_size=1, max_size=6))
def test_support_polygons_match_scipy_convex_hulls(feet) -> None:
    # side by side, never overlapping; a corner on a hull edge (collinear) counts as a vertex too
    from scipy.spatial import ConvexHull

    corners = np.array(
        [[_sole(x1, 0.06 + y1, a1), _sole(x2, -0.06 + y2, a2)] for x1, y1, a1, x2, y2, a2, _ in feet]
    )
    in_contact = np.array([f[6] for f in feet], dtype=bool)
    poly, count = contact.support_polygons(corners, in_contact)
    for tick in range(len(feet)):
        pts = corners[tick][in_contact[tick]].reshape(-1, 2)
        hull = ConvexHull(pts)
        got = poly[tick, : count[tick]]
        for v in pts[hull.vertices]:
            assert np.linalg.norm(got - v, axis=1).min() < 1e-12
        on_boundary = (got @ hull.equations[:, :2].T + hull.equations[:, 2]).max(axis=1)
        np.testing.assert_allclose(on_boundary, 0.0, atol=1e-9)
        edges = np.roll(got, -1, axis=0) - got
        turn = edges[:, 0] * np.roll(edges, -1, axis=0)[:, 1] - edges[:, 1] * np.roll(edges, -1, axis=0)[:, 0]
        # counter-clockwise and convex; a kept collinear corner may turn by rounding (edges ~0.1 m)
        assert turn.min() > -1e-9
        np.testing.assert_array_equal(poly[tick, count[tick] :], np.repeat(got[:1], 8 - count[tick], axis=0))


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


def _readout_with_mj_contact_force(model, data, fcm) -> tuple[np.ndarray | None, np.ndarray]:
    """CoP and (left, right) foot loads of one state, contact by contact with MuJoCo's mj_contactForce."""
    f6 = np.zeros(6)
    load = np.zeros(2)
    moment = np.zeros(2)
    total = 0.0
    for i in range(data.ncon):
        con = data.contact[i]
        if fcm.floor_geom not in con.geom:
            continue
        mujoco.mj_contactForce(model, data, i, f6)
        fz = f6[0] * abs(con.frame[2])
        other = model.geom_bodyid[con.geom[1] if con.geom[0] == fcm.floor_geom else con.geom[0]]
        total += fz
        moment += fz * con.pos[:2]
        for side in (0, 1):
            load[side] += fz if other == fcm.foot_body[side] else 0.0
    return (moment / total if total > 0.01 * fcm.weight else None), load


@pytest.mark.parametrize("cone", ["pyramidal", "elliptic"])
def test_contact_log_reads_what_mj_contact_force_reads(cone, monkeypatch) -> None:
    # a slow sway moves the CoP across both feet; one contact per tick of room forces the buffers to grow
    monkeypatch.setattr(contact, "_CONTACTS_PER_TICK", 1)
    gait = sim_gaits.sway(0.6, amplitude=np.radians(6.0), period=0.6)
    robot = robot_for(ModelVariant())
    model = copy.copy(robot.model)
    if cone == "elliptic":
        model.opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    fcm = contact.foot_contact_model(model)
    assert (fcm.cone_rows == 0) == (cone == "elliptic")
    data = mujoco.MjData(model)
    data.qpos[:] = _initial_qpos(robot, gait)
    mujoco.mj_forward(model, data)
    log = contact.ContactLog(model, fcm, len(gait.t))
    expected_cop, expected_load = [], []
    for q in gait.q:
        data.ctrl[:] = q
        mujoco.mj_step(model, data, 4)
        log.record(data)
        cop, load = _readout_with_mj_contact_force(model, data, fcm)
        expected_cop.append(cop)
        expected_load.append(load)
    got = log.readings()
    valid = np.array([c is not None for c in expected_cop])
    assert valid.sum() > 0.9 * len(valid)
    np.testing.assert_array_equal(got.cop_valid, valid)
    np.testing.assert_allclose(
        got.cop[valid], np.array([c for c in expected_cop if c is not None]), atol=1e-12
    )
    np.testing.assert_allclose(got.foot_load, np.array(expected_load), rtol=1e-12, atol=1e-9)
    assert not got.foot_foot.any()
