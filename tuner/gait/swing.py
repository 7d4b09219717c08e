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

The ``"servo"`` profile keeps the thesis *path* (the same curve in space: vertical lift-off, the
ellipse quarters, touch-down while still moving forward) but chooses *when* the foot is where from
the servos' speed limit (issue 10): the joint path length λ = ∫ max_j |∂q_j/∂u| du of the swing leg
along the curve (u the path parameter, q from the IK with the hip where it is at that sample) is
walked with a smooth-trapezoid speed profile in time (:func:`trapezoid`). Re-timed this way the
path is velocity-continuous (the joins' π/2 jumps are gone) and the fastest joint moves at
λ/((1 − ramp)·T_SS) — the lowest peak the swing time allows — unless there is time to spare: then
lift-off and touch-down are walked faster (up to :data:`TARGET_JOINT_SPEED`), because a soft,
lagging servo under a sagging stance leg lets a slowly lifted foot drag (the "smooth" path, lifted
at the same planned speeds, scuffs and falls in simulation). The walker checks the result against
:data:`MAX_JOINT_SPEED` and reports, per joint, what still exceeds it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from tuner import darwin

PROFILES = ("thesis", "smooth", "servo")
"""The swing profiles, in the order the UI lists them."""
SPEED_FRACTION = 0.9
"""Share of the MX-28 no-load speed a planned joint may use (the deploy path refuses more)."""
MAX_JOINT_SPEED = SPEED_FRACTION * darwin.NO_LOAD_SPEED
"""The planned joint speed bound of the ``"servo"`` profile; rad/s."""
TARGET_JOINT_SPEED = 0.95 * MAX_JOINT_SPEED
"""What the ``"servo"`` timing aims lift-off and touch-down at (the last 5 % of the bound are left for
the hip's own motion under the swing leg); rad/s."""
MAX_BOOST = 16.0
"""Lift-off and touch-down move at most this many times faster than midswing."""
RAMP = 0.05
"""Share of single support the ``"servo"`` timing spends speeding up (and again slowing down)."""
_ITERATIONS = 2
"""Re-timings: the IK's hip position depends on the time a path point is reached."""


def _minimum_jerk(u: np.ndarray) -> np.ndarray:
    return u * u * u * (10.0 + u * (-15.0 + 6.0 * u))


def phase(u: np.ndarray, alpha: float, profile: str) -> tuple[np.ndarray, np.ndarray]:
    """Progress σ and height fraction h (both 0 → 1 → …) at the single-support fractions ``u`` ∈ [0, 1]."""
    u = np.clip(np.asarray(u, dtype=float), 0.0, 1.0)
    initial = u < alpha
    terminal = u > 1.0 - alpha
    if profile in ("thesis", "servo"):  # "servo" re-times the thesis path (servo_progress)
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
        raise ValueError(f"unknown swing profile {profile!r}; use one of {', '.join(PROFILES)}")
    # Where initial and terminal overlap (α = 0.5 exactly at u = 0.5) both give the same value.
    return sigma, np.clip(height, 0.0, 1.0)


def progress(num_samples: int, lift: int, land: int, timing: np.ndarray | None = None) -> np.ndarray:
    """The path parameter u (num_samples,) of a step that swings from sample ``lift`` to ``land``.

    0 up to ``lift`` (the ankle still at f_ref on the ground), 1 from ``land`` on (it has arrived at
    f_ref + S, Eq. 2.30–2.32), linear in time between, or ``timing`` (land − lift + 1,) at the
    samples lift..land (from :func:`servo_progress`).
    """
    m = np.arange(num_samples)
    if timing is None:
        return (m - lift) / max(land - lift, 1)
    return np.interp(m, np.arange(lift, lift + timing.shape[0]), timing)


def path(
    u: np.ndarray, foot_ref: np.ndarray, stride: np.ndarray, clearance: float, alpha: float, profile: str
) -> np.ndarray:
    """p_swing (n, 3) in the F frame at path parameters ``u`` (n,): f_ref + σ·S + c_g·h·k̂.

    ``foot_ref`` and ``stride`` are (2,) or one per sample (n, 2); heights are of the ankle above
    the stance ankle's (the floor); m.
    """
    sigma, height = phase(u, alpha, profile)
    out = np.empty((sigma.shape[0], 3))
    out[:, :2] = foot_ref + sigma[:, None] * stride
    out[:, 2] = clearance * height
    return out


def trapezoid(tau: np.ndarray, ramp: float = RAMP) -> np.ndarray:
    """A 0 → 1 progress over τ ∈ [0, 1] whose speed ramps up over ``ramp``, holds, and ramps down.

    The ramps are smoothsteps (speed 3x² − 2x³), so speed and acceleration start and end at zero;
    the held speed is 1/(1 − ramp) (min-jerk peaks at 1.875).
    """
    tau = np.clip(np.asarray(tau, dtype=float), 0.0, 1.0)
    top = 1.0 / (1.0 - ramp)

    def up(x: np.ndarray) -> np.ndarray:  # ∫ smoothstep speed from 0 to x, in units of ramp
        return ramp * top * x * x * x * (1.0 - 0.5 * x)

    middle = top * (0.5 * ramp + tau - ramp)
    out = np.where(tau < ramp, up(tau / ramp), middle)
    return np.where(tau > 1.0 - ramp, 1.0 - up((1.0 - tau) / ramp), out)


def _midswing_share(u: np.ndarray, alpha: float) -> np.ndarray:
    """0 over lift-off and touch-down, 1 in midswing, blended by smoothsteps around u = α and 1 − α."""

    def smoothstep(x: np.ndarray) -> np.ndarray:
        x = np.clip(x, 0.0, 1.0)
        return x * x * (3.0 - 2.0 * x)

    return np.minimum(smoothstep((u - 0.5 * alpha) / alpha), smoothstep((1.0 - 0.5 * alpha - u) / alpha))


def servo_progress(
    num: int,
    joint_angles: Callable[[np.ndarray, np.ndarray], np.ndarray],
    budget: float | None = None,
    alpha: float = 0.25,
    ramp: float = RAMP,
) -> np.ndarray:
    """Path parameter u at the ``num`` + 1 samples of single support (0 at lift, 1 at touch-down).

    ``joint_angles(u, k)`` returns the swing leg's joint angles (len(u), j) for path parameters u
    with the hip as it is at single-support sample k (int array). The path is re-timed so that the
    joint path length λ(u) (max-norm over the joints) follows :func:`trapezoid` in time; the sample
    a path point is reached at (and so the hip it is solved with) comes from the previous timing.

    ``budget`` (rad) is the joint path length the single support allows at the target speed
    (:data:`TARGET_JOINT_SPEED` × T_SS). With time to spare, lift-off and touch-down (the first and
    last α of the path) are walked up to :data:`MAX_BOOST` × faster than midswing, at most at the
    target speed: the foot clears the floor early (a soft, lagging servo lifts later than planned)
    and hovers at c_g in midswing. Without spare time every part moves at the same, lowest speed.
    """
    return servo_progresses([num], lambda u, step, k: joint_angles(u, k), [budget], alpha, ramp)[0]


def servo_progresses(
    nums: Sequence[int],
    joint_angles: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray],
    budgets: Sequence[float | None],
    alpha: float = 0.25,
    ramp: float = RAMP,
) -> list[np.ndarray]:
    """:func:`servo_progress` of several steps at once, step i swinging over ``nums[i]`` samples with
    ``budgets[i]``: ``joint_angles(u, step, k)`` solves the points of every step in one call (``step``
    the step index of each point), since per-call numpy overhead, not per-point work, bounds a plan
    (issue 11). Each step's result is the one step's of :func:`servo_progress`, bit for bit: the
    per-point arithmetic runs on the steps' points laid end to end, and each sum, cumulative sum and
    interpolation runs over one step's points as before."""
    active = [i for i, num in enumerate(nums) if num >= 2]  # steps still being re-timed
    out = [np.linspace(0.0, 1.0, num + 1) if num < 2 else np.empty(0) for num in nums]  # filled below
    if not active:
        return out
    grids = {i: np.linspace(0.0, 1.0, 2 * nums[i] + 1) for i in active}
    samples = {i: np.arange(nums[i] + 1) for i in active}
    counts = [nums[i] + 1 for i in active]  # the trapezoid of every step in one call, split per step
    every = trapezoid(
        np.concatenate(list(samples.values())) / np.repeat([nums[i] for i in active], counts), ramp
    )
    goals = dict(zip(active, np.split(every, np.cumsum(counts)[:-1]), strict=True))
    u = dict(goals)  # first timing: the trapezoid in u itself
    for _ in range(_ITERATIONS):
        if not active:
            break
        sizes = np.array([grids[i].size for i in active])
        grid = np.concatenate([grids[i] for i in active])
        half_du = np.repeat(0.5 * (0.5 / np.array([nums[i] for i in active], dtype=float)), sizes)
        at = np.rint(np.concatenate([np.interp(grids[i], u[i], samples[i]) for i in active])).astype(int)
        lo, hi = np.clip(grid - half_du, 0.0, 1.0), np.clip(grid + half_du, 0.0, 1.0)
        step = np.repeat(np.array(active), sizes)
        q = joint_angles(np.concatenate([lo, hi]), np.concatenate([step, step]), np.concatenate([at, at]))
        rate = np.abs(q[grid.size :] - q[: grid.size]).max(axis=1) / np.maximum(hi - lo, 1e-12)
        mid = _midswing_share(grid, alpha)
        # np.trapezoid's terms, d·(y[1:] + y[:-1])/2, over all points (the pairs across two steps unused)
        d = np.diff(grid)
        terms = d * (rate[1:] + rate[:-1]) / 2.0
        terms_mid = d * ((rate * mid)[1:] + (rate * mid)[:-1]) / 2.0
        starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        total = np.array([terms[a : a + n - 1].sum() for a, n in zip(starts, sizes, strict=True)])
        in_mid = np.array([terms_mid[a : a + n - 1].sum() for a, n in zip(starts, sizes, strict=True)])
        budget = np.array([np.nan if budgets[i] is None else budgets[i] for i in active])
        # Peak speed ∝ boost·Λ_w with Λ_w = (total − in_mid)/boost + in_mid: solve peak = target.
        with np.errstate(divide="ignore", invalid="ignore"):
            wanted = np.clip((budget * (1.0 - ramp) - total + in_mid) / in_mid, 1.0, MAX_BOOST)
        boost = np.where(~np.isnan(budget) & (in_mid > 1e-12), wanted, 1.0)
        per_point = np.repeat(boost, sizes)
        weighted = rate * (1.0 / per_point + (1.0 - 1.0 / per_point) * mid)
        pieces = 0.5 * (weighted[1:] + weighted[:-1]) * d
        still = []
        for i, a, n, idle in zip(active, starts, sizes, total <= 1e-12, strict=True):
            if idle:  # the path does not move the joints: any timing will do
                out[i] = goals[i]
                continue
            length = np.concatenate([[0.0], np.cumsum(pieces[a : a + n - 1])])
            ui = np.interp(goals[i] * length[-1], length, grids[i])
            ui[0], ui[-1] = 0.0, 1.0
            u[i] = out[i] = ui
            still.append(i)
        active = still
    return out
