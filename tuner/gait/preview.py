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


def track(p_ref: np.ndarray, num_samples: int, state: PreviewState, g: PreviewGains) -> CartTrack:
    """Run the preview law over ``num_samples`` samples and advance ``state`` in place.

    ``p_ref`` (num_samples + N, 2) is the ZMP reference from the first sample on: the law at
    sample m previews p_ref[m+1 .. m+N]. The preview sum is one vectorised correlation; only the
    cart recursion itself is a loop, over plain floats for speed.
    """
    n_prev = g.horizon
    if p_ref.shape[0] < num_samples + n_prev:
        raise ValueError(f"p_ref has {p_ref.shape[0]} samples, the preview needs {num_samples + n_prev}")
    windows = np.lib.stride_tricks.sliding_window_view(p_ref[1 : num_samples + n_prev], n_prev, axis=0)
    feedforward = windows @ g.gp  # (num_samples, 2)
    ts = g.ts
    h2, h3 = ts * ts / 2.0, ts**3 / 6.0
    kz = g.zc / darwin.GRAVITY
    gi = g.gi
    g0, g1, g2 = (float(v) for v in g.gx)
    (x0, y0), (x1, y1), (x2, y2) = state.x.tolist()
    ex, ey = state.error_sum.tolist()
    rows: list[list[float]] = [[]] * num_samples
    ref = p_ref[:num_samples].tolist()
    ff = feedforward.tolist()
    for m in range(num_samples):
        px = x0 - kz * x2
        py = y0 - kz * y2
        rows[m] = [x0, y0, x1, y1, x2, y2, px, py]
        rx, ry = ref[m]
        fx, fy = ff[m]
        ex += px - rx
        ey += py - ry
        ux = -gi * ex - g0 * x0 - g1 * x1 - g2 * x2 - fx
        uy = -gi * ey - g0 * y0 - g1 * y1 - g2 * y2 - fy
        x0, x1, x2 = x0 + ts * x1 + h2 * x2 + h3 * ux, x1 + ts * x2 + h2 * ux, x2 + ts * ux
        y0, y1, y2 = y0 + ts * y1 + h2 * y2 + h3 * uy, y1 + ts * y2 + h2 * uy, y2 + ts * uy
    state.x = np.array([[x0, y0], [x1, y1], [x2, y2]])
    state.error_sum = np.array([ex, ey])
    out = np.array(rows, dtype=float).reshape(num_samples, 8)
    return CartTrack(com=out[:, 0:2], com_vel=out[:, 2:4], com_acc=out[:, 4:6], zmp=out[:, 6:8])


def pad_reference(p_ref: np.ndarray, extra: int) -> np.ndarray:
    """``p_ref`` followed by ``extra`` copies of its last value (the reference beyond a finite walk)."""
    return np.concatenate([p_ref, np.repeat(p_ref[-1:], extra, axis=0)], axis=0)


def preview_com(p_ref: np.ndarray, g: PreviewGains, state: PreviewState | None = None) -> CartTrack:
    """The CoM that makes the cart's ZMP follow a whole finite reference (n, 2) from rest."""
    if state is None:
        state = PreviewState.at_rest(tuple(p_ref[0]))
    return track(pad_reference(p_ref, g.horizon), p_ref.shape[0], state, g)
