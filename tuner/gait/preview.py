"""Cart-table model and ZMP preview control: the CoM trajectory from the ZMP reference (thesis §2.2, App. B).

Per horizontal axis the cart moves at a constant height z_c with the jerk as input (Eq. 2.10) and
the ZMP as output p = x − (z_c/g)·ẍ (Eq. 1.5; errata 1: the printed C has the wrong sign). The
optimal preview law of Katayama (App. B, Eq. B.9–B.10) in the Kajita form (errata 3) is

    u(k) = −G_I·Σ_{i≤k} (p(i) − p_ref(i)) − G_x·x(k) − Σ_{j=1..N} G_p(j)·p_ref(k+j)    (Eq. 2.12)

with the gains from the discrete algebraic Riccati equation of the augmented system
[e; x] (Q = diag(Q_e, Q_x = 0), R). The two axes are decoupled and share the gains.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from tuner import darwin


@dataclass(frozen=True, eq=False)
class PreviewGains:
    """The preview controller of one (z_c, Ts, Qe, R, horizon); arrays are read-only."""

    zc: float
    """Cart height; m."""
    ts: float
    """Sample time; s."""
    gi: float
    """Integral gain on the accumulated ZMP error; 1/(m·s³)·m = s⁻³."""
    gx: np.ndarray
    """State feedback on [x, ẋ, ẍ], (3,)."""
    gp: np.ndarray
    """Preview gains G_p(1..N) on p_ref(k+1..k+N), (N,)."""

    @property
    def horizon(self) -> int:
        """N, the number of previewed samples."""
        return self.gp.shape[0]


@dataclass
class PreviewState:
    """What carries the preview recursion from one step to the next (per axis x, y)."""

    x: np.ndarray
    """Cart state [[x, y], [ẋ, ẏ], [ẍ, ÿ]], (3, 2); m, m/s, m/s²."""
    error_sum: np.ndarray
    """Σ (p − p_ref) so far, (2,); m."""

    @classmethod
    def at_rest(cls, position: tuple[float, float] = (0.0, 0.0)) -> PreviewState:
        """The cart standing still at ``position`` (m) with no accumulated error."""
        x = np.zeros((3, 2))
        x[0] = position
        return cls(x=x, error_sum=np.zeros(2))


@dataclass(frozen=True, eq=False)
class CartTrack:
    """The cart over some samples: CoM position/velocity/acceleration and its ZMP, each (n, 2)."""

    com: np.ndarray
    com_vel: np.ndarray
    com_acc: np.ndarray
    zmp: np.ndarray


def cart_table(zc: float, ts: float, g: float = darwin.GRAVITY) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The discretised cart-table model of one axis: A (3, 3), B (3,), C (3,) (Eq. 2.10–2.11)."""
    a = np.array([[1.0, ts, ts * ts / 2.0], [0.0, 1.0, ts], [0.0, 0.0, 1.0]])
    b = np.array([ts**3 / 6.0, ts * ts / 2.0, ts])
    c = np.array([1.0, 0.0, -zc / g])
    return a, b, c


@functools.lru_cache(maxsize=64)
def gains(zc: float, ts: float, qe: float, r: float, preview_time: float) -> PreviewGains:
    """Solve the augmented DARE once per setting (cached: the UI replans with the same gains)."""
    a, b, c = cart_table(zc, ts)
    n_preview = max(1, round(preview_time / ts))
    # Augmented state [e; x] with e the accumulated ZMP error (Eq. B.9 in the Kajita form).
    a_aug = np.zeros((4, 4))
    a_aug[0, 0] = 1.0
    a_aug[0, 1:] = c @ a
    a_aug[1:, 1:] = a
    b_aug = np.concatenate([[c @ b], b])[:, None]
    q_aug = np.zeros((4, 4))
    q_aug[0, 0] = qe  # Eq. B.10 with Q_x = 0
    p = scipy.linalg.solve_discrete_are(a_aug, b_aug, q_aug, np.array([[r]]))
    s = r + float((b_aug.T @ p @ b_aug)[0, 0])
    k = (b_aug.T @ p @ a_aug) / s
    gi, gx = float(k[0, 0]), k[0, 1:].copy()
    a_closed = a_aug - b_aug @ k
    gp = np.empty(n_preview)
    gp[0] = -gi
    x = -a_closed.T @ p[:, :1]
    for j in range(1, n_preview):
        gp[j] = float((b_aug.T @ x)[0, 0]) / s
        x = a_closed.T @ x
    gx.flags.writeable = False
    gp.flags.writeable = False
    return PreviewGains(zc=zc, ts=ts, gi=gi, gx=gx, gp=gp)


def preview_gains(
    zc: float, ts: float, qe: float, r: float, preview_time: float
) -> tuple[float, np.ndarray, np.ndarray]:
    """(G_I, G_x (3,), G_p (N,)) of the preview controller; N = round(preview_time / ts)."""
    g = gains(float(zc), float(ts), float(qe), float(r), float(preview_time))
    return g.gi, g.gx, g.gp


_BLOCK = 32
"""Samples per block of :func:`track` (a step is walked in whole blocks, zero-padded)."""


@dataclass(frozen=True, eq=False)
class _BlockResponse:
    """The closed loop over :data:`_BLOCK` samples as two matrices (see :func:`_block_response`)."""

    free: np.ndarray
    """M^k for k = 0..B, stacked ((B + 1)·4, 4): the state's response to its start value."""
    forced: np.ndarray
    """((B + 1)·4, B·2): the state's response to the inputs [p_ref(i), feedforward(i)] of samples i < k."""


@functools.lru_cache(maxsize=16)
def _block_response(g: PreviewGains) -> _BlockResponse:
    """The preview law (Eq. 2.12) closed around the cart (Eq. 2.10) as s(k+1) = M s(k) + N w(k).

    s(k) = [Σ_{i<k} (p(i) − p_ref(i)), x, ẋ, ẍ] and w(k) = [p_ref(k), Σ_j G_p(j) p_ref(k+j)]: with
    e(k) = s_e + c·x − p_ref and u = −G_I e − G_x·x − feedforward, M = [[1, c], [−G_I B, A − B(G_I c + G_x)]]
    and N = [[−1, 0], [G_I B, −B]]. Unrolled over a block, s(k) = M^k s(0) + Σ_{i<k} M^{k−1−i} N w(i):
    a lower block-triangular matrix, so zero inputs past the end of a step leave its samples exact.
    """
    a, b, c = cart_table(g.zc, g.ts)
    m = np.zeros((4, 4))
    m[0, 0], m[0, 1:] = 1.0, c
    m[1:, 0] = -g.gi * b
    m[1:, 1:] = a - np.outer(b, g.gi * c + g.gx)
    n_in = np.zeros((4, 2))
    n_in[0, 0] = -1.0
    n_in[1:, 0] = g.gi * b
    n_in[1:, 1] = -b
    powers = np.empty((_BLOCK + 1, 4, 4))
    powers[0] = np.eye(4)
    for k in range(_BLOCK):
        powers[k + 1] = m @ powers[k]
    impulse = powers[:-1] @ n_in  # M^j N, (B, 4, 2)
    forced = np.zeros((_BLOCK + 1, 4, _BLOCK, 2))
    for k in range(1, _BLOCK + 1):
        forced[k, :, :k, :] = np.transpose(impulse[k - 1 :: -1], (1, 0, 2))
    return _BlockResponse(free=powers.reshape(-1, 4), forced=forced.reshape((_BLOCK + 1) * 4, _BLOCK * 2))


def track(p_ref: np.ndarray, num_samples: int, state: PreviewState, g: PreviewGains) -> CartTrack:
    """Run the preview law over ``num_samples`` samples and advance ``state`` in place.

    ``p_ref`` (num_samples + N, 2) is the ZMP reference from the first sample on: the law at
    sample m previews p_ref[m+1 .. m+N]. The preview sum is one vectorised correlation and the
    recursion itself is unrolled into block matrices (:func:`_block_response`): two matrix products
    for all blocks and a loop over the block boundaries instead of a Python loop per sample.
    """
    n_prev = g.horizon
    if p_ref.shape[0] < num_samples + n_prev:
        raise ValueError(f"p_ref has {p_ref.shape[0]} samples, the preview needs {num_samples + n_prev}")
    windows = np.lib.stride_tricks.sliding_window_view(p_ref[1 : num_samples + n_prev], n_prev, axis=0)
    blocks = -(-num_samples // _BLOCK)
    inputs = np.zeros((blocks * _BLOCK, 2, 2))  # sample, [p_ref, feedforward], axis; zero-padded
    inputs[:num_samples, 0] = p_ref[:num_samples]
    inputs[:num_samples, 1] = windows @ g.gp
    block = _block_response(g)
    # Every block's response to its own inputs from a zero state, all blocks in one product ...
    per_block = inputs.reshape(blocks, 2 * _BLOCK, 2).transpose(1, 0, 2).reshape(2 * _BLOCK, 2 * blocks)
    forced = (block.forced @ per_block).reshape(_BLOCK + 1, 4, blocks, 2)
    # ... then only the block boundaries run in sequence: s(b+1) = M^B s(b) + forced end of block b ...
    starts = np.empty((blocks, 4, 2))
    s = np.vstack([state.error_sum[None], state.x])  # (4, 2)
    jump = block.free[4 * _BLOCK :]  # M^B
    ends = forced[_BLOCK]
    for b in range(blocks):
        starts[b] = s
        s = jump @ s + ends[:, b]
    # ... and each block's states are its start's free response plus its forced response.
    free = (block.free @ starts.transpose(1, 0, 2).reshape(4, 2 * blocks)).reshape(_BLOCK + 1, 4, blocks, 2)
    states = np.empty((blocks * _BLOCK + 1, 4, 2))
    states[:-1] = (free[:-1] + forced[:-1]).transpose(2, 0, 1, 3).reshape(blocks * _BLOCK, 4, 2)
    states[-1] = s  # the end of the last block (padded samples only follow it)
    states = states[: num_samples + 1]
    state.x = states[-1, 1:].copy()
    state.error_sum = states[-1, 0].copy()
    x = states[:-1]
    kz = g.zc / darwin.GRAVITY
    return CartTrack(com=x[:, 1], com_vel=x[:, 2], com_acc=x[:, 3], zmp=x[:, 1] - kz * x[:, 3])


def pad_reference(p_ref: np.ndarray, extra: int) -> np.ndarray:
    """``p_ref`` followed by ``extra`` copies of its last value (the reference beyond a finite walk)."""
    return np.concatenate([p_ref, np.repeat(p_ref[-1:], extra, axis=0)], axis=0)


def preview_com(p_ref: np.ndarray, g: PreviewGains, state: PreviewState | None = None) -> CartTrack:
    """The CoM that makes the cart's ZMP follow a whole finite reference (n, 2) from rest."""
    if state is None:
        state = PreviewState.at_rest(tuple(p_ref[0]))
    return track(pad_reference(p_ref, g.horizon), p_ref.shape[0], state, g)
