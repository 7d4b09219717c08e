"""Quaternion helpers against MuJoCo's own (wxyz) implementation."""

import mujoco
import numpy as np

from tuner import quaternion


def _random_unit(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def test_product_rotation_and_matrix_match_mujoco():
    rng = np.random.default_rng(7)
    a, b, v = _random_unit(rng, 50), _random_unit(rng, 50), rng.normal(size=(50, 3))
    ab, av, mat = quaternion.multiply(a, b), quaternion.rotate(a, v), quaternion.to_matrix(a)
    for i in range(50):
        expected, rotated, m = np.zeros(4), np.zeros(3), np.zeros(9)
        mujoco.mju_mulQuat(expected, a[i], b[i])
        mujoco.mju_rotVecQuat(rotated, v[i], a[i])
        mujoco.mju_quat2Mat(m, a[i])
        np.testing.assert_allclose(ab[i], expected, atol=1e-12)
        np.testing.assert_allclose(av[i], rotated, atol=1e-12)
        np.testing.assert_allclose(mat[i], m.reshape(3, 3), atol=1e-12)


def test_xyzw_moves_the_scalar_last():
    np.testing.assert_array_equal(quaternion.to_xyzw(np.array([[1.0, 2, 3, 4]])), [[2.0, 3, 4, 1]])
