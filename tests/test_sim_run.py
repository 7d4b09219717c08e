"""simulate() and kinematic_playback(): placement, per-tick measurements, falls, unbuildable gaits."""

from __future__ import annotations

import dataclasses
import json
import math

import mujoco
import numpy as np
import pytest
import sim_gaits

from tuner import darwin
from tuner.gait import GaitParams, ReachViolation, plan
from tuner.gait.params import THESIS_BEST_TRIAL
from tuner.sim.contact import signed_distance_to_polygon
from tuner.sim.metrics import AFTER_FALL, FALL_TILT, NotAGaitError
from tuner.sim.model import BODY_NAMES
from tuner.sim.run import HOLD_TIME, SimResult, kinematic_playback, simulate

ARRAYS = (
    "t",
    "base_pos",
    "base_quat",
    "com",
    "cop",
    "cop_valid",
    "zmp_multibody",
    "support_polygon",
    "support_count",
    "foot_load",
    "q",
    "qd",
    "tau",
    "body_pos",
    "body_quat",
)


def _assert_finite_and_shaped(r: SimResult) -> None:
    k = len(r.t)
    nb = len(BODY_NAMES)
    shapes = {
        "t": (k,),
        "base_pos": (k, 3),
        "base_quat": (k, 4),
        "com": (k, 3),
        "cop": (k, 2),
        "cop_valid": (k,),
        "zmp_multibody": (k, 2),
        "support_polygon": (k, 8, 2),
        "support_count": (k,),
        "foot_load": (k, 2),
        "q": (k, 20),
        "qd": (k, 20),
        "tau": (k, 20),
        "body_pos": (k, nb, 3),
        "body_quat": (k, nb, 4),
    }
    for name in ARRAYS:
        a = np.asarray(getattr(r, name))
        assert a.shape == shapes[name], name
        assert np.all(np.isfinite(a)), f"{name} has NaN/inf"
    json.dumps(r.verdict.to_dict(), allow_nan=False)


@pytest.fixture(scope="module")
def stand() -> SimResult:
    return simulate(sim_gaits.standing(2.0))


def test_standing_still_does_not_fall_and_stands_at_the_end(stand) -> None:
    v = stand.verdict
    assert not v.fell and v.standing_at_end and v.walked
    assert abs(v.distance) < 0.005 and abs(v.yaw_drift) < math.radians(1.0)
    _assert_finite_and_shaped(stand)
    # recorded: the gait's ticks, then the hold
    assert len(stand.t) == 250 + round(HOLD_TIME / sim_gaits.TS)
    np.testing.assert_allclose(np.diff(stand.t), sim_gaits.TS)


def test_robot_is_placed_with_soles_on_the_floor(stand) -> None:
    for side in ("left", "right"):
        i = BODY_NAMES.index(darwin.FOOT_BODIES[side])
        ankle_z = stand.body_pos[:, i, 2]
        # ankle 0.0335 m above the sole, minus a fraction of a millimetre of contact penetration
        np.testing.assert_allclose(ankle_z, darwin.ANKLE_TO_SOLE, atol=1e-3)
    planned_mid = 0.5 * (stand.gait.left_ankle[0, :2] + stand.gait.right_ankle[0, :2])
    feet = [BODY_NAMES.index(darwin.FOOT_BODIES[s]) for s in ("left", "right")]
    np.testing.assert_allclose(stand.body_pos[0, feet, :2].mean(axis=0), planned_mid, atol=2e-3)


def test_torque_and_servo_readings_are_consistent(stand) -> None:
    # holding still: joint speeds ~0, and the knees carry the largest torque (bent knees, whole body weight)
    assert np.abs(stand.qd[-10:]).max() < 0.01
    knees = [darwin.JOINT_INDEX["r_knee"], darwin.JOINT_INDEX["l_knee"]]
    assert np.argsort(np.abs(stand.tau[-1]))[-2:].tolist() in (knees, knees[::-1])
    assert np.abs(stand.tau).max() <= 2.5 + 1e-9


def _tilt(r: SimResult) -> np.ndarray:
    x, y = r.base_quat[:, 1], r.base_quat[:, 2]
    return np.arccos(np.clip(1 - 2 * (x * x + y * y), -1.0, 1.0))


@pytest.mark.parametrize(
    ("lean", "direction"), [(math.radians(25.0), "forward"), (-math.radians(25.0), "backward")]
)
def test_a_toppling_pose_is_reported_fallen_at_the_right_time(lean, direction) -> None:
    r = simulate(sim_gaits.topple(lean_start=0.3, duration=3.0, lean=lean))
    v = r.verdict
    assert v.fell and not v.walked and v.fall_direction == direction
    tilt = _tilt(r)
    crossed = int(np.flatnonzero(tilt > FALL_TILT)[0])
    assert v.fall_time == pytest.approx(r.t[crossed])
    assert tilt[crossed - 1] <= FALL_TILT
    assert 0.3 < v.fall_time < 1.5
    # the run stops ~AFTER_FALL after the fall, not at the end of the gait
    assert r.t[-1] - v.fall_time == pytest.approx(AFTER_FALL, abs=2 * sim_gaits.TS)
    _assert_finite_and_shaped(r)
    assert f"fell {direction}" in v.describe()
    # The CoP stops on the sole's edge (margin 0, not below); the multibody ZMP leaves the polygon
    # before the fall, and half the ticks have the CoP within 1 mm of an edge.
    assert v.zmp_margin_min > -1e-6
    assert v.zmp_margin_multibody_min < 0.0 and v.cop_edge_fraction > 0.4
    margin = signed_distance_to_polygon(r.zmp_multibody, r.support_polygon, r.support_count)
    before = (r.t > r.t[0]) & (r.t < v.fall_time) & (r.support_count >= 3)
    assert np.min(margin[before]) < 0.0


def test_standing_flat_keeps_both_zmp_margins_wide_and_never_on_an_edge(stand) -> None:
    v = stand.verdict
    # both soles flat (104 mm long): the CoP sits ~12 mm behind the ankles, ~40 mm from the heel edge
    assert v.zmp_margin_min > 0.03 and v.zmp_margin_p5 > 0.03
    assert v.zmp_margin_multibody_min > 0.03 and v.zmp_margin_multibody_p5 > 0.03
    assert v.cop_edge_fraction == 0.0


def test_the_thesis_trial_rolls_on_its_sole_edges_part_of_the_time() -> None:
    """Open loop the thesis' best trial rolls over a sole edge on ~12 % of its ticks (the default gait,
    with balance feedback, on none in the nominal run): a fraction strictly between 0 and 1."""
    params = GaitParams.from_dict({**GaitParams().to_dict(), **THESIS_BEST_TRIAL})
    v = simulate(plan(params)).verdict
    assert 0.0 < v.cop_edge_fraction < 1.0
    d = v.to_dict()
    json.dumps(d, allow_nan=False)
    for name in ("zmp_margin_multibody_min", "zmp_margin_multibody_p5", "cop_edge_fraction"):
        assert isinstance(d[name], float), name
    assert "-0.0" not in v.describe()


def test_an_unbuildable_gait_is_a_verdict_not_a_simulation() -> None:
    gait = dataclasses.replace(
        sim_gaits.standing(1.0),
        violations=(ReachViolation(t=0.5, target="stance hip", shortfall=0.012, unit="m", detail="step 3"),),
    )
    r = simulate(gait)
    v = r.verdict
    assert not v.walked and not v.fell
    assert "t = 0.500 s" in v.unbuildable and "stance hip" in v.unbuildable and "0.012" in v.unbuildable
    assert len(r.t) == 1
    _assert_finite_and_shaped(r)
    assert "NOT BUILDABLE" in v.describe()


def test_kinematic_playback_pins_the_stance_foot_flat_at_its_planned_ankle() -> None:
    gait = sim_gaits.default_gait()
    poses = kinematic_playback(gait)
    assert poses.pos.shape == (len(gait.t), len(BODY_NAMES), 3)
    assert np.all(np.isfinite(poses.pos)) and np.all(np.isfinite(poses.quat))
    np.testing.assert_allclose(np.linalg.norm(poses.quat, axis=2), 1.0, atol=1e-9)
    left = BODY_NAMES.index(darwin.FOOT_BODIES["left"])
    right = BODY_NAMES.index(darwin.FOOT_BODIES["right"])
    stance_left = np.asarray(gait.stance) > 0
    np.testing.assert_allclose(poses.pos[stance_left, left], gait.left_ankle[stance_left], atol=1e-9)
    np.testing.assert_allclose(
        poses.quat[stance_left, left], np.tile([1, 0, 0, 0], (stance_left.sum(), 1)), atol=1e-9
    )
    stance_right = np.asarray(gait.stance) < 0
    np.testing.assert_allclose(poses.pos[stance_right, right], gait.right_ankle[stance_right], atol=1e-9)
    # and the other foot lands where planned too (the IK is consistent with the model, item 5)
    np.testing.assert_allclose(poses.pos[:, left], gait.left_ankle, atol=1e-6)
    np.testing.assert_allclose(poses.pos[:, right], gait.right_ankle, atol=1e-6)


@pytest.mark.parametrize("ts", [0.001, 0.003, 0.005, 0.008, 0.009, 0.0125, 0.02])
def test_simulated_time_is_the_planned_time_for_every_sample_time(ts) -> None:
    """Issue 14: a sample time that is not a multiple of the 2 ms physics step was played at another
    speed (1 / 3 / 5 / 9 ms at 0.5 / 0.75 / 1.25 / 1.12×). Now every tick is a whole number of physics
    steps: the physics' own clock matches the plan tick for tick, and the servos follow the planned
    sway at its planned frequency."""
    period, amplitude = 0.45, 0.06
    gait = sim_gaits.sway(0.9, amplitude, period, ts)
    r = simulate(gait)
    n = len(gait.t)
    assert len(r.t) == n + round(HOLD_TIME / ts)
    np.testing.assert_allclose(r.t[:n], gait.t, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.diff(r.t), ts, rtol=0, atol=1e-9)
    # the measured hip roll is a sinusoid of the planned frequency (a mis-timed run is another one)
    j = darwin.JOINT_INDEX["r_hip_roll"]
    late = slice(n // 3, n)
    t, roll = r.t[late], r.q[late, j]
    basis = np.column_stack([np.sin(2 * np.pi * t / period), np.cos(2 * np.pi * t / period), np.ones_like(t)])
    coef, *_ = np.linalg.lstsq(basis, roll, rcond=None)
    residual = roll - basis @ coef
    assert np.hypot(coef[0], coef[1]) == pytest.approx(amplitude, rel=0.3)
    assert np.sqrt(np.mean(residual**2)) < 0.15 * amplitude


def _not_gaits():
    g = sim_gaits.standing(0.3)
    nan_t = g.t.copy()
    nan_t[5] = np.nan
    nan_q = g.q.copy()
    nan_q[3, 4] = np.inf
    return {
        "t with NaN": dataclasses.replace(g, t=nan_t),
        "one sample": sim_gaits.sliced(g, slice(0, 1)),
        "empty arrays": sim_gaits.sliced(g, slice(0, 0)),
        "2-D t": dataclasses.replace(g, t=np.column_stack([g.t, g.t])),
        "huge t": dataclasses.replace(g, t=g.t * 1e300),
        "t not from 0": dataclasses.replace(g, t=g.t + 1e6),
        "no footprints": dataclasses.replace(g, footprints=np.zeros((0, 4))),
        "q with inf": dataclasses.replace(g, q=nan_q),
        "short q": dataclasses.replace(g, q=g.q[:-1]),
        "q of 19 servos": dataclasses.replace(g, q=g.q[:, :19]),
        "stance 2": dataclasses.replace(g, stance=np.full(len(g.t), 2, dtype=np.int8)),
    }


@pytest.mark.parametrize("name", list(_not_gaits()))
def test_what_is_not_a_gait_is_refused_not_judged(name) -> None:
    """Issue 14: these were judged WALKED (rc 0) or raised deep in numpy."""
    with pytest.raises(NotAGaitError, match=r"^not a gait: "):
        simulate(_not_gaits()[name])


def test_an_open_loop_run_skips_the_sensors_and_is_the_same_run(monkeypatch) -> None:
    """Without feedback nothing reads the IMU, so the run steps a sensorless copy of the model (the
    accelerometer costs ~4 % of a step); every measurement must be what the full model gives, bit for
    bit: a push and a draw of the set, on a walk with foot contacts changing."""
    from tuner.gait import GaitParams, plan
    from tuner.sim import run
    from tuner.sim.robustness import perturbation_set

    gait = plan(dataclasses.replace(GaitParams(), num_steps=2, feedforward="off", balance="off"))
    variants = perturbation_set()[1], perturbation_set()[5]
    assert not run.controller_for(gait, variants[0]).feedback
    sensorless = [simulate(gait, v) for v in variants]
    assert run.robot_for(variants[0]).open_loop_model.opt.disableflags & int(
        mujoco.mjtDisableBit.mjDSBL_SENSOR
    )
    loaded = run.robot_for

    def with_sensors(variant, timestep=None):
        robot = loaded(variant, timestep)
        return dataclasses.replace(robot, open_loop_model=robot.model)

    monkeypatch.setattr(run, "robot_for", with_sensors)
    for variant, fast in zip(variants, sensorless, strict=True):
        full = simulate(gait, variant)
        assert fast.verdict == full.verdict
        for name in ARRAYS:
            np.testing.assert_array_equal(getattr(fast, name), getattr(full, name), err_msg=name)
