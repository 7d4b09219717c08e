"""The swing ankle path p_swing in the stance foot frame F (thesis §2.3, Eq. 2.15–2.35).

During double support the foot stays where it is (on the ground at f_ref before the swing,
at f_ref + S after it). Single support of length T_SS is split into initial swing (α·T_SS),
midswing and terminal swing (α·T_SS). With u = t/T_SS the ``"thesis"`` profile is the printed
one in its continuous form (errata 4–5):

    progress σ(u) = α(1 − cos(πu/2α))                  initial swing  (Eq. 2.21, shifted by r = αS_x)
                  = u                                  midswing       (Eq. 2.24, b = S_x/T_SS)
                  = α·sin(π(u − 1 + α)/2α) + 1 − α     terminal swing (Eq. 2.33 with T = T_SS)
    height h(u)   = sin(πu/2α), 1, cos(π(u − 1 + α)/2α)                 (Eq. 2.23, 2.26, 2.35)

and p_swing = f_ref + σ·S + c_g·h·k̂. Both x and y follow σ (errata 6: the printed
y = η(x − f_x) + f_y with η = S_y/S_x fails for S_x = 0 and S_x < 0). This path is only position
continuous: x speed jumps by π/2 at the joins and the foot lifts and lands at c_g·π/(2αT_SS).
The ``"smooth"`` profile keeps the three parts but uses minimum-jerk shapes: σ(u) = 10u³ − 15u⁴ + 6u⁵
and the height rises/falls with the same shape over α·T_SS, so speed and acceleration are zero
at lift-off and touch-down.
"""

from __future__ import annotations

import numpy as np


def _minimum_jerk(u: np.ndarray) -> np.ndarray:
    return u * u * u * (10.0 + u * (-15.0 + 6.0 * u))


def phase(u: np.ndarray, alpha: float, profile: str) -> tuple[np.ndarray, np.ndarray]:
    """Progress σ and height fraction h (both 0 → 1 → …) at the single-support fractions ``u`` ∈ [0, 1]."""
    u = np.clip(np.asarray(u, dtype=float), 0.0, 1.0)
    initial = u < alpha
    terminal = u > 1.0 - alpha
    if profile == "thesis":
        w = np.pi / (2.0 * alpha)
        sigma = np.where(initial, alpha * (1.0 - np.cos(w * u)), u)
        sigma = np.where(terminal, 1.0 - alpha * (1.0 - np.sin(w * (u - 1.0 + alpha))), sigma)
        height = np.where(initial, np.sin(w * u), 1.0)
        height = np.where(terminal, np.cos(w * (u - 1.0 + alpha)), height)
    elif profile == "smooth":
        sigma = _minimum_jerk(u)
        height = np.where(initial, _minimum_jerk(u / alpha), 1.0)
        height = np.where(terminal, _minimum_jerk((1.0 - u) / alpha), height)
    else:
        raise ValueError(f"unknown swing profile {profile!r}; use 'thesis' or 'smooth'")
    # Where initial and terminal overlap (α = 0.5 exactly at u = 0.5) both give the same value.
    return sigma, np.clip(height, 0.0, 1.0)


def swing_path(
    num_samples: int,
    lift: int,
    land: int,
    foot_ref: np.ndarray,
    stride: np.ndarray,
    clearance: float,
    alpha: float,
    profile: str,
) -> np.ndarray:
    """p_swing (num_samples, 3) in the F frame for a step that swings from sample ``lift`` to ``land``.

    At ``lift`` the ankle is still at f_ref on the ground; at ``land`` it has arrived at f_ref + S
    (Eq. 2.30–2.32) and stays there to the end of the step. Heights are of the ankle above the
    stance ankle's (the floor); m.
    """
    m = np.arange(num_samples)
    span = max(land - lift, 1)
    sigma, height = phase((m - lift) / span, alpha, profile)
    path = np.empty((num_samples, 3))
    path[:, :2] = foot_ref + sigma[:, None] * stride
    path[:, 2] = clearance * height
    return path
