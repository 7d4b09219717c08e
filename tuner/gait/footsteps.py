"""The step list S0..Sm and its references f_ref, p_ref and F-frame origins (thesis §3.1).

A step is what the step manager queues (§3.4): which foot is the stance foot (the origin of the
F frame), where the swing foot starts in that frame (f_ref) and where it goes (f_ref + S), the ZMP
reference of the step and its period. The thesis' update rules are used:

    f_i^ref = −(f_{i−1}^ref + S_{i−1})            (Eq. 3.2)
    p_i^ref = p_{i−1}^ref − f_i^ref               (Eq. 3.3, = the F-frame origin f_i of Eq. 3.9)
    p_ref   = p_i^ref + stance(S_i)·δ·ĵ           (Eq. 3.5, δ towards the outer edge)

with f_1^ref = (0, −s_w), p_0^ref = (0, −s_w/2). S0 keeps both feet down for T0 with the ZMP
reference between the feet; S1 (left stance, the right foot swings) is a fraction of a stride.
Each later S_i is chosen so the swing ankle lands where the constant-stride recursion settles
(:func:`landing_target`): the same as S_i = S for a steady walk, one transition step after a change.
A finite walk ends with a closing step that puts the swing foot beside the stance foot, then a
stand of :data:`SETTLE_TIME` with the ZMP reference back between the feet so the preview settles.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from tuner import darwin
from tuner.gait.params import GaitParams

LEFT = 1
"""stance(S) of a left stance foot (Eq. 3.1); +y is outward for it."""
RIGHT = -1
"""stance(S) of a right stance foot (Eq. 3.1)."""

SETTLE_TIME = 1.0
"""Standing time after the closing step, for the CoM to come to rest over the feet; s."""

StepKind = Literal["start", "first", "walk", "close", "stand"]


@dataclass(frozen=True, eq=False)
class Step:
    """One entry of the step queue (thesis §3.4, Fig. 3.7); positions on the floor plane, m."""

    index: int
    """i of S_i: 0 = the initialisation period."""
    kind: StepKind
    stance: int
    """The F-frame foot (+1 left, −1 right). S0 and the final stand also use it for the IK."""
    stance_ankle: np.ndarray
    """F-frame origin f_i in world (Eq. 3.9), (2,); m."""
    foot_ref: np.ndarray
    """f_i^ref: the swing ankle before initial swing, in the F frame (Eq. 3.2), (2,); m."""
    stride: np.ndarray
    """S_i: the swing ankle's move, (2,); zero for S0 and the stand; m."""
    zmp_ref: np.ndarray
    """The step's ZMP reference in world (Eq. 3.5), (2,); m."""
    period: float
    """Duration, a whole number of samples; s."""
    num_samples: int

    @property
    def swings(self) -> bool:
        """Whether a foot leaves the ground during this step."""
        return self.kind in ("first", "walk", "close")

    @property
    def both_feet(self) -> bool:
        """Both feet carry weight for the whole step (S0 and the final stand: reported stance 0)."""
        return not self.swings

    @property
    def landing_in_stance(self) -> np.ndarray:
        """Where the swing ankle ends, f_i^ref + S_i, in the F frame, (2,); m."""
        return self.foot_ref + self.stride


def _samples(period: float, ts: float) -> int:
    return max(1, round(period / ts))


def _make(
    index: int,
    kind: StepKind,
    stance: int,
    stance_ankle: np.ndarray,
    foot_ref: np.ndarray,
    stride: np.ndarray,
    zmp_ref: np.ndarray,
    period: float,
    ts: float,
) -> Step:
    n = _samples(period, ts)
    return Step(
        index=index,
        kind=kind,
        stance=stance,
        stance_ankle=stance_ankle,
        foot_ref=foot_ref,
        stride=stride,
        zmp_ref=zmp_ref,
        period=n * ts,
        num_samples=n,
    )


def start_step(params: GaitParams) -> Step:
    """S0: both feet down, ZMP reference at the origin between the feet (Eq. 3.4–3.5, i = 0)."""
    sw = darwin.STANCE_WIDTH
    p0 = np.array([0.0, -0.5 * sw])
    f1 = np.array([0.0, -sw])
    return _make(
        0, "start", LEFT, p0 - f1, f1, np.zeros(2), np.zeros(2), params.init_period, params.sample_time
    )


def next_step(prev: Step, params: GaitParams, kind: StepKind) -> Step:
    """The step after ``prev`` of the given kind ("first" after S0, "walk", "close", "stand")."""
    ts = params.sample_time
    if kind == "stand":
        feet_mid = prev.stance_ankle + 0.5 * prev.landing_in_stance
        return _make(
            prev.index + 1,
            "stand",
            prev.stance,
            prev.stance_ankle,
            prev.landing_in_stance,
            np.zeros(2),
            feet_mid,
            SETTLE_TIME,
            ts,
        )
    if kind == "first":
        if prev.kind != "start":
            raise ValueError("the first step follows S0")
        # S1 keeps the F frame of S0 (Eq. 3.4: f_ref = f_1^ref for i = 0 and 1).
        f_ref, stance, ankle = prev.foot_ref, prev.stance, prev.stance_ankle
        stride = params.first_step_fraction * np.array([params.stride_length, params.stride_width])
        period = params.first_step_period
    else:
        f_ref = -(prev.foot_ref + prev.stride)  # Eq. 3.2
        ankle = prev.stance_ankle - f_ref  # Eq. 3.3 / 3.9
        stance = -prev.stance
        period = params.step_period
        stride = landing_target(stance, params, closing=kind == "close") - f_ref
    zmp = ankle + np.array([0.0, stance * params.zmp_offset])  # Eq. 3.5
    return _make(prev.index + 1, kind, stance, ankle, f_ref, stride, zmp, period, ts)


def landing_target(stance: int, params: GaitParams, *, closing: bool = False) -> np.ndarray:
    """Where the swing ankle lands relative to the stance ankle, (2,); m.

    For a walk step this is the steady state of Eq. 3.2 with a constant stride and S1 = S/2:
    (S_x/2, ∓s_w + S_y/2). Taking S_i = target − f_i^ref is then exactly S_i = S, and after a
    change of stride (or an uneven first step) it gives one transition step instead of the
    permanent limp the literal recursion would keep. The closing step lands beside the stance
    ankle, s_w away.
    """
    side = -stance * darwin.STANCE_WIDTH
    if closing:
        return np.array([0.0, side])
    return np.array([0.5 * params.stride_length, side + 0.5 * params.stride_width])


def walk_steps(params: GaitParams) -> list[Step]:
    """The whole finite walk: S0, S1, full strides, the closing step and the stand."""
    steps = [start_step(params)]
    for index in range(1, params.num_steps + 2):
        steps.append(next_step(steps[-1], params, step_kind(index, params.num_steps)))
    return steps


def step_kind(index: int, num_steps: int | None) -> StepKind:
    """The kind of step S_index of a walk of ``num_steps`` swing steps (None = endless)."""
    if index == 0:
        return "start"
    if index == 1:
        return "first"
    if num_steps is None or index < num_steps:
        return "walk"
    return "close" if index == num_steps else "stand"


def zmp_in_sole(step: Step, zmp: np.ndarray) -> np.ndarray:
    """Whether each ZMP (n, 2) lies on the stance sole of ``step`` (n,) bool (Eq. 3.46–3.47).

    The thesis tests |f − p| < (0.052, 0.022), i.e. the inner-edge bound on both sides; the sole
    really reaches 0.044 m outward of the ankle (errata 12), so each side gets its own edge here.
    """
    rel = zmp - step.stance_ankle
    outward = step.stance * rel[:, 1]
    return (
        (rel[:, 0] > -darwin.FOOT_BACK)
        & (rel[:, 0] < darwin.FOOT_FRONT)
        & (outward > -darwin.FOOT_INNER)
        & (outward < darwin.FOOT_OUTER)
    )


def distance_outside_sole(step: Step, zmp: np.ndarray) -> np.ndarray:
    """How far each ZMP (n, 2) lies outside the stance sole (0 inside), (n,); m."""
    rel = zmp - step.stance_ankle
    outward = step.stance * rel[:, 1]
    dx = np.maximum(np.maximum(-darwin.FOOT_BACK - rel[:, 0], rel[:, 0] - darwin.FOOT_FRONT), 0.0)
    dy = np.maximum(np.maximum(-darwin.FOOT_INNER - outward, outward - darwin.FOOT_OUTER), 0.0)
    return np.hypot(dx, dy)
