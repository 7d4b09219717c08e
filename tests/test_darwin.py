"""Robot constants: servo conversion and the joint table (DESIGN.md §2, facts §1)."""

import numpy as np
import pytest

from tuner import darwin


def test_joint_table_is_in_dynamixel_id_order_with_unique_names():
    assert darwin.JOINT_IDS == tuple(range(1, 21))
    assert len(set(darwin.JOINT_NAMES)) == 20
    assert all(darwin.JOINT_INDEX[j.name] == j.id - 1 for j in darwin.JOINTS)


def test_odd_ids_are_right_even_ids_are_left_for_limbs():
    for j in darwin.JOINTS[:18]:
        assert j.name.startswith("r_" if j.id % 2 else "l_")


@pytest.mark.parametrize("joint", darwin.JOINTS, ids=darwin.JOINT_NAMES)
def test_limits_are_ordered_contain_zero_and_fit_the_encoder(joint):
    assert joint.lower < 0 < joint.upper
    ticks = darwin.angle_to_ticks([joint.lower, joint.upper])
    assert 0 <= ticks[0] < ticks[1] <= darwin.TICK_MAX
    assert np.isclose(np.linalg.norm(joint.axis), 1.0)


def test_mirror_joints_have_mirrored_limits_and_axes():
    """Left = right mirrored in the xz plane: roll/yaw axes keep x/z sign, limits swap and negate
    when the servo+ axes agree, and stay equal when they are opposite (facts §1.2)."""
    for right, left in zip(darwin.JOINTS[0:18:2], darwin.JOINTS[1:18:2], strict=True):
        assert right.name[2:] == left.name[2:]
        mirrored_axis = np.array(right.axis) * [-1, 1, -1]  # a mirror flips axial vectors' x and z
        if np.allclose(mirrored_axis, left.axis):
            assert (left.lower, left.upper) == pytest.approx((right.lower, right.upper), abs=0.3)
        else:
            assert np.allclose(mirrored_axis, -np.array(left.axis))
            assert (left.lower, left.upper) == pytest.approx((-right.upper, -right.lower), abs=0.3)


def test_servo_ticks_centre_scale_and_round_trip():
    assert darwin.angle_to_ticks(0.0) == 2048
    assert darwin.angle_to_ticks(np.pi / 2) == 2048 + 1024
    assert darwin.angle_to_ticks(-np.pi) == 0
    angles = np.linspace(-3.0, 3.0, 101)
    back = darwin.ticks_to_angle(darwin.angle_to_ticks(angles))
    assert np.max(np.abs(back - angles)) <= darwin.RAD_PER_TICK / 2 + 1e-12


def test_walk_pose_names_exist_and_fit_the_limits():
    for name, angle in darwin.WALK_POSE_UPPER_BODY.items():
        j = darwin.JOINTS[darwin.JOINT_INDEX[name]]
        assert j.lower <= angle <= j.upper


def test_foot_edges_match_the_sole_size():
    assert darwin.FOOT_FRONT + darwin.FOOT_BACK == pytest.approx(darwin.FOOT_LENGTH)
    assert darwin.FOOT_INNER + darwin.FOOT_OUTER == pytest.approx(darwin.FOOT_WIDTH)
    assert darwin.STANCE_WIDTH == pytest.approx(0.074)
