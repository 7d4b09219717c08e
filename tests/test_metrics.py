"""The verdict from measurements: falls, dragging, slip, foot–foot contact, JSON safety (no MuJoCo run)."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest

from tuner.gait import Gait, GaitParams, ReachViolation
from tuner.sim import metrics

TS = 0.008
WEIGHT = 2.925 * 9.81


def _gait(n: int, stance: np.ndarray, double: np.ndarray, landings=(), violations=()) -> Gait:
    t = np.arange(n) * TS
    x = np.linspace(0.0, 0.2, n)
    com = np.column_stack([x, np.zeros(n), np.full(n, 0.2)])
    prints = [[0, 0.037, 1, 0], [0, -0.037, -1, 0]] + [[0.0, 0.0, 1, tl] for tl in landings]
    return Gait(
        params=GaitParams(),
        t=t,
        q=np.zeros((n, 20)),
        com=com,
        zmp_ref=com[:, :2].copy(),
        zmp_plan=com[:, :2].copy(),
        left_ankle=np.zeros((n, 3)),
        right_ankle=np.zeros((n, 3)),
        stance=np.asarray(stance, dtype=np.int8),
        double_support=np.asarray(double, dtype=bool),
        footprints=np.array(prints, dtype=float),
        violations=tuple(violations),
        reach_margin=0.01,
    )


def _measure(gait: Gait, hold: int = 50, **override) -> metrics.Measurements:
    """A perfect run of ``gait`` (follows the plan, upright, feet loaded as planned), then ``override``."""
    n = len(gait.t)
    k = n + hold
    t = np.arange(k) * TS
    idx = np.minimum(np.arange(k), n - 1)
    com = gait.com[idx].copy()
    stance = np.asarray(gait.stance)[idx]
    load = np.where(stance[:, None] == 0, WEIGHT / 2, np.zeros((k, 2)))
    load[stance > 0, 0] = WEIGHT
    load[stance < 0, 1] = WEIGHT
    square = np.array([[-0.05, -0.1], [0.05, -0.1], [0.05, 0.1], [-0.05, 0.1]])
    poly = np.zeros((k, 8, 2))
    poly[:, :4] = square + com[:, None, :2]
    poly[:, 4:] = poly[:, :1]
    fields = dict(
        t=t,
        n_gait=n,
        base_pos=com + np.array([0.0, 0.0, 0.1]),
        base_rot=np.tile(np.eye(3), (k, 1, 1)),
        com=com,
        cop=com[:, :2].copy(),
        cop_valid=np.ones(k, bool),
        zmp_multibody=com[:, :2].copy(),
        zmp_multibody_valid=np.ones(k, bool),
        polygon=poly,
        polygon_count=np.full(k, 4),
        foot_load=load,
        sole_centre=np.zeros((k, 2, 3)),
        ankle=np.zeros((k, 2, 3)),
        foot_foot=np.zeros(k, bool),
        qd=np.zeros((k, 20)),
        tau=np.zeros((k, 20)),
        weight=WEIGHT,
        settled_height=0.3,
        stopped_early=False,
        peak_torque_frac_planned=0.5,
    )
    fields.update(override)
    return metrics.Measurements(**fields)


def _walk_gait(n_steps: int = 4, ss: int = 50, ds: int = 10) -> Gait:
    stance, double, landings = [0] * 20, [True] * 20, []
    side = 1
    for _ in range(n_steps):
        stance += [side] * (ss + ds)
        double += [False] * ss + [True] * ds
        landings.append(len(stance) - ds)
        side = -side
    stance += [0] * 20
    double += [True] * 20
    return _gait(len(stance), np.array(stance), np.array(double), landings=np.array(landings) * TS)


def test_a_perfect_run_walks() -> None:
    g = _walk_gait()
    v = metrics.judge(g, _measure(g))
    assert v.walked, v.reasons
    assert v.distance == pytest.approx(0.2) and v.steps_completed == 4
    assert v.zmp_margin_min == pytest.approx(0.05) and v.cop_error_rms == pytest.approx(0.0)
    assert v.zmp_margin_multibody_min == pytest.approx(0.05) and v.cop_edge_fraction == 0.0
    assert len(v.torso_roll_per_step) == 4
    json.dumps(v.to_dict(), allow_nan=False)


def test_fall_time_and_direction_from_the_tilt_trace() -> None:
    g = _walk_gait()
    m = _measure(g)
    k = len(m.t)
    tilt = np.clip((np.arange(k) - 100) * 0.01, 0.0, 1.2)  # starts tilting at tick 100, 0.01 rad per tick
    rot = np.tile(np.eye(3), (k, 1, 1))
    # roll about x by +tilt: the up axis leans toward -y (right)
    rot[:, 1, 1] = np.cos(tilt)
    rot[:, 1, 2] = -np.sin(tilt)
    rot[:, 2, 1] = np.sin(tilt)
    rot[:, 2, 2] = np.cos(tilt)
    v = metrics.judge(g, _measure(g, base_rot=rot))
    first = int(np.flatnonzero(tilt > metrics.FALL_TILT)[0])
    assert v.fell and v.fall_time == pytest.approx(first * TS) and v.fall_direction == "right"
    assert not v.walked and v.reasons[0].startswith("fell right")


def test_sinking_below_half_height_is_a_fall() -> None:
    g = _walk_gait()
    m = _measure(g)
    base = m.base_pos.copy()
    base[150:, 2] = 0.14
    v = metrics.judge(g, _measure(g, base_pos=base))
    assert v.fell and v.fall_time == pytest.approx(150 * TS)


def test_a_scuffing_swing_foot_is_graded_not_failed() -> None:
    """Issue 9 / thesis §4.2: a scuffing swing foot that still reaches its footprint walks."""
    g = _walk_gait()
    m = _measure(g)
    load = m.foot_load.copy()
    single = (np.asarray(g.stance) != 0) & ~np.asarray(g.double_support)
    swing = np.where(np.asarray(g.stance) > 0, 1, 0)
    rows = np.flatnonzero(single)
    load[rows, swing[rows]] = 0.3 * WEIGHT  # the swing foot keeps 30 % of the weight all through the swing
    v = metrics.judge(g, _measure(g, foot_load=load))
    assert v.walked, v.reasons
    assert v.swing_load_max == pytest.approx(0.3) and v.swing_drag_fraction == pytest.approx(1.0)
    assert "scuff: swing foot loaded 100 % of a single support" in v.describe()
    assert v.footprint_error_max == pytest.approx(0.0) and v.footprints_missed == 0


def test_a_swing_foot_short_of_its_footprint_is_not_walking() -> None:
    """The swing foot stopped 40 mm short of where it should land (relative to the other foot)."""
    g = _walk_gait()
    m = _measure(g)
    ankle = m.ankle.copy()
    land = round(float(g.footprints[3, 3]) / TS)  # the second step (left foot, side +1)
    ankle[land:, 0, 0] = -0.04
    v = metrics.judge(g, _measure(g, ankle=ankle))
    assert not v.walked and v.footprints_missed >= 1
    assert v.footprint_error_max == pytest.approx(0.04)
    assert any("missed the footprint" in r for r in v.reasons)


def test_footprint_error_ignores_the_walks_own_drift() -> None:
    """Both feet 50 mm to the side (the whole walk drifted): every step still on its footprint."""
    g = _walk_gait()
    m = _measure(g)
    v = metrics.judge(g, _measure(g, ankle=m.ankle + np.array([0.0, 0.05, 0.0])))
    assert v.footprint_error_max == pytest.approx(0.0) and v.walked


def test_leaving_the_corridor_is_not_walking() -> None:
    g = _walk_gait()
    m = _measure(g)
    com = m.com.copy()
    com[:, 1] = np.linspace(0.0, 0.2, len(com))  # strays 0.2 m to the left by the end
    v = metrics.judge(g, _measure(g, com=com))
    assert not v.walked
    assert v.corridor_deviation_max == pytest.approx(0.2 * (len(g.t) - 1) / (len(com) - 1))
    assert any("left the corridor" in r for r in v.reasons)


def test_an_early_touchdown_is_tolerated() -> None:
    g = _walk_gait(ss=50)
    m = _measure(g)
    load = m.foot_load.copy()
    single = (np.asarray(g.stance) != 0) & ~np.asarray(g.double_support)
    swing = np.where(np.asarray(g.stance) > 0, 1, 0)
    for _, b in metrics._runs(single):
        load[b - 8 : b, swing[b - 1]] = 0.4 * WEIGHT  # lands 8 ticks (64 ms, 16 % of the swing) early
    v = metrics.judge(g, _measure(g, foot_load=load))
    assert v.walked, v.reasons
    assert v.swing_load_max == pytest.approx(0.4) and v.swing_drag_fraction == pytest.approx(8 / 50)


def test_repeated_foot_foot_contact_is_not_walking() -> None:
    g = _walk_gait()
    touch = np.zeros(len(g.t) + 50, bool)
    touch[[60, 61, 120, 180]] = True  # three separate collisions
    v = metrics.judge(g, _measure(g, foot_foot=touch))
    assert v.foot_foot_contact == 3 and not v.walked


def test_foot_slip_is_the_displacement_while_loaded() -> None:
    g = _walk_gait()
    m = _measure(g)
    sole = m.sole_centre.copy()
    loaded = np.flatnonzero(m.foot_load[:, 0] > 0.5 * WEIGHT)
    a, b = metrics._runs(m.foot_load[:, 0] > 0.5 * WEIGHT)[0]
    sole[a:b, 0, 0] = np.linspace(0.0, 0.004, b - a)  # the left sole slides 4 mm while loaded
    assert loaded.size
    v = metrics.judge(g, _measure(g, sole_centre=sole))
    assert v.foot_slip == pytest.approx(0.004)


def test_covering_too_little_ground_is_not_walking() -> None:
    g = _walk_gait()
    m = _measure(g)
    com = m.com.copy()
    com[:, 0] *= 0.5
    v = metrics.judge(g, _measure(g, com=com))
    assert not v.walked and any("less than 80%" in r for r in v.reasons)


def test_not_standing_on_both_feet_at_the_end() -> None:
    g = _walk_gait()
    m = _measure(g)
    load = m.foot_load.copy()
    load[-1] = (WEIGHT, 0.0)
    v = metrics.judge(g, _measure(g, foot_load=load))
    assert not v.standing_at_end and not v.walked


def test_unbuildable_verdict_is_json_safe_and_says_why() -> None:
    g = _gait(
        10,
        np.zeros(10),
        np.ones(10),
        violations=[
            ReachViolation(1.25, "swing foot", 0.0031, "m", "step 4"),
            ReachViolation(1.5, "l_knee", 0.2, "rad", ""),
        ],
    )
    v = metrics.unbuildable_verdict(g)
    assert not v.walked and "t = 1.250 s: swing foot short by 0.0031 m (step 4)" in v.unbuildable
    assert "l_knee" in v.unbuildable
    d = v.to_dict()
    json.dumps(d, allow_nan=False)
    assert d["zmp_margin_min"] is None and d["torso_roll_per_step"] == []
    assert d["zmp_margin_multibody_min"] is None and d["cop_edge_fraction"] is None


def test_to_dict_replaces_non_finite_numbers() -> None:
    g = _walk_gait()
    v = metrics.judge(g, _measure(g, peak_torque_frac_planned=math.nan))
    assert v.to_dict()["peak_torque_frac_planned"] is None


def test_unstable_physics_is_no_verdict() -> None:
    g = _walk_gait()
    v = metrics.judge(g, _measure(g, unstable_steps=2))
    assert not v.walked and any("unstable 2 times" in r for r in v.reasons)


def test_multibody_margin_is_signed_and_skips_the_one_sided_and_unloaded_ticks() -> None:
    g = _walk_gait()
    m = _measure(g, hold=0)  # no hold: the run's last tick is in the verdict window
    k = len(m.t)
    zmp = m.zmp_multibody.copy()
    valid = m.zmp_multibody_valid.copy()
    zmp[[0, k - 1], 0] += 1.0  # one-sided differences at the run's ends: far off, must not count
    zmp[100, 0] += 0.05 + 0.007  # 7 mm beyond the front edge (the polygon is the CoM ± 5 cm in x)
    zmp[150, 0] += 0.03  # 2 cm inside the front edge
    zmp[200, 0] += 1.0
    valid[200] = False  # the floor carries nothing: no multibody ZMP
    v = metrics.judge(g, _measure(g, hold=0, zmp_multibody=zmp, zmp_multibody_valid=valid))
    assert v.zmp_margin_multibody_min == pytest.approx(-0.007)
    assert v.zmp_margin_multibody_p5 == pytest.approx(0.05)  # one tick in ~300 is not the 5th percentile
    assert v.zmp_margin_min == pytest.approx(0.05)  # the CoP margin does not see it


def test_edge_fraction_counts_the_ticks_with_the_cop_within_1_mm_of_the_edge() -> None:
    g = _walk_gait()
    m = _measure(g)
    k = len(m.t)
    cop = m.cop.copy()
    cop[:40, 0] += 0.05 - 0.0005  # 0.5 mm from the front edge: rolling on the toes
    cop[40:60, 0] += 0.05 - 0.002  # 2 mm in: flat
    valid = m.cop_valid.copy()
    valid[-10:] = False  # no CoP there: not in the denominator
    count = m.polygon_count.copy()
    count[60:70] = 0  # no support polygon: not counted either
    v = metrics.judge(g, _measure(g, cop=cop, cop_valid=valid, polygon_count=count))
    end = len(g.t)  # the verdict window is the gait's ticks
    assert v.cop_edge_fraction == pytest.approx(40 / (end - 10))
    assert 0.0 <= v.cop_edge_fraction <= 1.0
    assert k > end


def test_no_support_at_all_gives_none_not_nan() -> None:
    g = _walk_gait()
    m = _measure(g)
    v = metrics.judge(g, _measure(g, polygon_count=np.zeros(len(m.t), dtype=np.int64)))
    d = v.to_dict()
    json.dumps(d, allow_nan=False)
    for name in ("zmp_margin_min", "zmp_margin_p5", "zmp_margin_multibody_min", "zmp_margin_multibody_p5"):
        assert d[name] is None, name
    assert d["cop_edge_fraction"] is None
    assert "n/a" in v.describe()


NEGATIVE_ZERO = re.compile(r"(?<![\d.])-0(\.0+)?(?![\d.])")


def test_describe_never_prints_negative_zero() -> None:
    g = _walk_gait()
    m = _measure(g)
    cop = m.cop.copy()
    cop[:, 0] += 0.05 + 1e-6  # a hair outside: the CoP margin is -0.001 mm
    com = m.com.copy()
    com[:, 1] -= 1e-6  # lateral drift -0.001 mm
    rot = np.tile(np.eye(3), (len(m.t), 1, 1))
    yaw = -1e-5  # -0.0006°
    rot[-1, :2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    v = metrics.judge(g, _measure(g, cop=cop, com=com, base_rot=rot, zmp_multibody=cop))
    assert v.zmp_margin_min < 0 and v.zmp_margin_multibody_min < 0 and v.lateral_drift < 0
    text = v.describe()
    assert NEGATIVE_ZERO.search(text) is None, text
    assert "ZMP margin (CoP): min 0.0 mm" in text and "ZMP margin (multibody): min 0.0 mm" in text
    assert "on an edge 100 % of the time" in text
    assert NEGATIVE_ZERO.search("min -0.0 mm, yaw -0°") and not NEGATIVE_ZERO.search("-0.5 -0.05 -10.0")
