"""Cart-table preview control (thesis §2.2, App. B): golden gains, the zero-error identity, tracking."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from tuner import darwin
from tuner.gait import GaitParams, plan, preview, preview_gains


def test_thesis_gains_are_reproduced_with_zc_the_pendulum_height():
    """Printed: G_I = 257.7, G_x = [10285.4, 1683.3, (1683.3 sic)] with z_c = h_p(40°) (errata 2)."""
    gi, gx, gp = preview_gains(0.1748, 0.008, 0.1, 1e-6, 1.6)
    assert gi == pytest.approx(257.7, abs=0.05)
    assert gx[0] == pytest.approx(10285, abs=1.5)  # 10284.2 with g = 9.81 (10285.2 with 9.80665)
    assert gx[1] == pytest.approx(1683.3, abs=0.5)
    assert gx[2] == pytest.approx(48.6, abs=0.05)  # the print repeats 1683.3 here
    assert gp.shape == (200,)


def test_kajita_2003_reference_case():
    """facts/walking-anchors.md §2: z_c = 0.814 m, Ts = 5 ms, Qe = 1, R = 1e-6, 1.6 s."""
    gi, gx, gp = preview_gains(0.814, 0.005, 1.0, 1e-6, 1.6)
    assert gi == pytest.approx(618.70, abs=0.01)
    np.testing.assert_allclose(gx, [72719.4, 21549.6, 177.01], atol=0.1)
    np.testing.assert_allclose(gp[:3], [-618.7, -777.5, -952.3], atol=0.1)
    assert gp.sum() == pytest.approx(-72432.3, abs=0.5)
    assert abs(gp[-1] / gp[0]) == pytest.approx(8.1e-3, abs=0.1e-3)


@pytest.mark.parametrize(
    "case", [(0.1748, 0.008, 0.1, 1e-6, 1.6), (0.23, 0.01, 1.0, 1e-6, 1.0), (0.814, 0.005, 1.0, 1e-6, 1.6)]
)
def test_preview_gains_sum_to_minus_the_position_gain(case):
    """ΣG_p ≈ −G_x[0] (needed for zero steady-state error) and G_p(1) = −G_I (Kajita form)."""
    gi, gx, gp = preview_gains(*case)
    assert gp[0] == pytest.approx(-gi)
    assert gp.sum() == pytest.approx(-gx[0], rel=5e-3)


def test_gains_are_cached_and_read_only():
    a = preview.gains(0.1748, 0.008, 0.1, 1e-6, 1.6)
    assert preview.gains(0.1748, 0.008, 0.1, 1e-6, 1.6) is a
    with pytest.raises(ValueError):
        a.gp[0] = 0.0


def _step_response():
    g = preview.gains(0.1748, 0.008, 0.1, 1e-6, 1.6)
    ref = np.zeros((1000, 2))
    ref[300:, 0] = 0.1
    ref[300:, 1] = -0.05
    return g, ref, preview.preview_com(ref, g)


def test_zmp_step_has_zero_steady_state_error_and_the_expected_undershoot():
    _, ref, track = _step_response()
    np.testing.assert_allclose(track.zmp[-1], ref[-1], atol=1e-8)
    np.testing.assert_allclose(track.com[-1], ref[-1], atol=1e-8)
    np.testing.assert_allclose(track.com_vel[-1], 0.0, atol=1e-8)
    # The CoM leaves early (the preview) and the ZMP first moves the wrong way (non-minimum phase).
    assert track.com[299, 0] > 0.02
    assert -0.01 < track.zmp[:300, 0].min() < -1e-4


def test_track_is_the_cart_table_model():
    """ZMP = x − (z_c/g)·ẍ (Eq. 1.5, errata 1) and the state integrates as Eq. 2.10 says."""
    g, _, track = _step_response()
    np.testing.assert_allclose(track.zmp, track.com - g.zc / darwin.GRAVITY * track.com_acc, atol=1e-15)
    ts = g.ts
    jerk = np.diff(track.com_acc, axis=0) / ts
    predicted = track.com[:-1] + ts * track.com_vel[:-1] + ts**2 / 2 * track.com_acc[:-1] + ts**3 / 6 * jerk
    np.testing.assert_allclose(track.com[1:], predicted, atol=1e-12)


def test_tracking_in_pieces_equals_tracking_at_once():
    """The step manager computes the CoM step by step; carrying the state makes it the same signal."""
    g, ref, whole = _step_response()
    padded = preview.pad_reference(ref, g.horizon)
    state = preview.PreviewState.at_rest()
    pieces, start = [], 0
    for n in (67, 100, 233, 600):
        pieces.append(preview.track(padded[start:], n, state, g).com)
        start += n
    np.testing.assert_allclose(np.concatenate(pieces), whole.com, atol=1e-12)


def test_track_refuses_a_reference_shorter_than_the_preview():
    g = preview.gains(0.1748, 0.008, 0.1, 1e-6, 1.6)
    with pytest.raises(ValueError, match="preview needs"):
        preview.track(np.zeros((250, 2)), 100, preview.PreviewState.at_rest(), g)


def test_planned_zmp_tracks_the_reference_over_a_walk():
    """Bounded error over the default walk: the plan leaves each reference level only near its jumps."""
    gait = plan(GaitParams())
    err = np.abs(gait.zmp_plan - gait.zmp_ref)
    assert err.max() < 0.06  # the reference jumps by a step width; the plan leads it smoothly
    steady = ~np.asarray(gait.double_support)  # single support: the ZMP should sit near its reference
    assert np.median(err[steady], axis=0).max() < 0.005
    assert np.all(err[-10:] < 1e-4)  # settled at the end of the stand


def _track_sample_by_sample(p_ref, num_samples, state, g):
    """Eq. 2.12 and the cart (Eq. 2.10) one sample at a time, written out: the oracle for track()."""
    a, b, c = preview.cart_table(g.zc, g.ts)
    x, e = state.x.copy(), state.error_sum.copy()
    com, zmp = [], []
    for k in range(num_samples):
        p = c @ x
        com.append(x[0].copy())
        zmp.append(p)
        e = e + p - p_ref[k]
        u = -g.gi * e - g.gx @ x - g.gp @ p_ref[k + 1 : k + 1 + g.horizon]
        x = a @ x + np.outer(b, u)
    return np.array(com), np.array(zmp), x, e


@pytest.mark.parametrize("num_samples", [1, 31, 32, 33, 100, 517])
def test_block_recursion_is_the_sample_by_sample_preview_law(num_samples):
    """track() unrolls the closed loop into cached block matrices; it is the printed law to 1e-12 m,
    from a moving start state and across block boundaries."""
    g = preview.gains(0.1748, 0.008, 0.1, 1e-6, 1.6)
    rng = np.random.default_rng(num_samples)
    p_ref = np.cumsum(rng.normal(0.0, 0.01, (num_samples + g.horizon, 2)), axis=0)
    start = preview.PreviewState(x=rng.normal(0.0, 0.05, (3, 2)), error_sum=rng.normal(0.0, 0.01, 2))
    com, zmp, x, e = _track_sample_by_sample(p_ref, num_samples, start, g)
    state = preview.PreviewState(x=start.x.copy(), error_sum=start.error_sum.copy())
    cart = preview.track(p_ref, num_samples, state, g)
    np.testing.assert_allclose(cart.com, com, rtol=0, atol=1e-12)
    np.testing.assert_allclose(cart.zmp, zmp, rtol=0, atol=1e-12)
    np.testing.assert_allclose(state.x, x, rtol=0, atol=1e-10)
    np.testing.assert_allclose(state.error_sum, e, rtol=0, atol=1e-12)


@pytest.mark.parametrize("set_by_user", [None, "2"])
def test_openblas_runs_single_threaded_unless_the_user_says_otherwise(set_by_user) -> None:
    """Importing tuner before numpy pins OpenBLAS to one thread (its threads only spin against the
    simulation's processes; tuner/__init__.py), and a user's OPENBLAS_NUM_THREADS is kept: checked
    in the library numpy loaded, not only in the environment."""
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    if set_by_user is not None:
        env["OPENBLAS_NUM_THREADS"] = set_by_user
    probe = textwrap.dedent(
        """
        import tuner, numpy, ctypes, glob, os
        libs = glob.glob(os.path.join(os.path.dirname(numpy.__file__), os.pardir, "numpy.libs", "*openblas*"))
        lib = ctypes.CDLL(libs[0]) if libs else None
        names = ("scipy_openblas_get_num_threads64_", "openblas_get_num_threads64_")
        found = [n for n in names if lib is not None and hasattr(lib, n)]
        print(os.environ["OPENBLAS_NUM_THREADS"], getattr(lib, found[0])() if found else "n/a")
        """
    )
    out = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, check=True)
    environ, threads = out.stdout.split()
    assert environ == (set_by_user or "1")
    if threads != "n/a":  # a numpy built against another BLAS has no OpenBLAS to ask
        assert int(threads) == min(int(environ), os.cpu_count() or 1)  # OpenBLAS caps it at the cores
