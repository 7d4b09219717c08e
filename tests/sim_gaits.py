"""Hand-made gaits for the simulation tests: a pose held still, a slow sway, a lean that topples.

They are real :class:`~tuner.gait.Gait` objects (so the simulation sees exactly what ``plan`` makes)
built around the default gait's first pose.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from tuner import darwin
from tuner.gait import Gait, GaitParams, plan
from tuner.gaitfile import SAMPLE_ARRAYS

TS = 0.008
"""Control tick of the hand-made gaits; s."""


@functools.cache
def default_gait() -> Gait:
    """``plan(GaitParams())``, planned once per test session."""
    return plan(GaitParams())


def first_pose() -> np.ndarray:
    """The default gait's first pose (both feet flat, knees bent), servo angles; rad."""
    return default_gait().q[0].copy()


def held_gait(q: np.ndarray, ts: float = TS) -> Gait:
    """A gait that commands ``q`` (n, 20) every ``ts`` seconds with both feet down (stance 0), no steps."""
    q = np.asarray(q, dtype=float)
    n = q.shape[0]
    start = default_gait()
    left, right = start.left_ankle[0], start.right_ankle[0]
    return Gait(
        params=dataclasses.replace(start.params, sample_time=ts),
        t=np.arange(n) * ts,
        q=q,
        com=np.tile(start.com[0], (n, 1)),
        zmp_ref=np.tile(start.zmp_ref[0], (n, 1)),
        zmp_plan=np.tile(start.zmp_plan[0], (n, 1)),
        left_ankle=np.tile(left, (n, 1)),
        right_ankle=np.tile(right, (n, 1)),
        stance=np.zeros(n, dtype=np.int8),
        double_support=np.ones(n, dtype=bool),
        footprints=np.array([[left[0], left[1], 1.0, 0.0], [right[0], right[1], -1.0, 0.0]]),
        reach_margin=start.reach_margin,
    )


def standing(duration: float) -> Gait:
    """The first pose held for ``duration`` seconds."""
    return held_gait(np.tile(first_pose(), (round(duration / TS), 1)))


def sway(duration: float, amplitude: float, period: float, ts: float = TS) -> Gait:
    """Both legs rolled together (hip roll and ankle roll, feet and torso stay level): a lateral sway.

    The hip-roll servo axis is −x and the ankle-roll servo axis +x on both legs, so equal servo
    angles tilt each leg by the same angle while the foot stays parallel to the torso.
    """
    n = round(duration / ts)
    q = np.tile(first_pose(), (n, 1))
    roll = amplitude * np.sin(2 * np.pi * np.arange(n) * ts / period)
    for name in ("r_hip_roll", "l_hip_roll", "r_ankle_roll", "l_ankle_roll"):
        q[:, darwin.JOINT_INDEX[name]] += roll
    return held_gait(q, ts)


def topple(lean_start: float, duration: float, lean: float) -> Gait:
    """Stand, then at ``lean_start`` command both ankles to pitch the legs ``lean`` (rad) forward.

    A canonical +y ankle rotation (foot relative to shin) leans the shin backward, so forward is −y:
    servo angle = −lean × (servo axis · y).
    """
    n = round(duration / TS)
    q = np.tile(first_pose(), (n, 1))
    start = round(lean_start / TS)
    for name in ("r_ankle_pitch", "l_ankle_pitch"):
        j = darwin.JOINT_INDEX[name]
        q[start:, j] -= lean * darwin.JOINTS[j].axis[1]
    return held_gait(q)


def sliced(gait: Gait, rows: slice) -> Gait:
    """``gait`` with only ``rows`` of every per-sample array (as the gait file declares them)."""
    arrays = {spec.name: getattr(gait, spec.name)[rows] for spec in SAMPLE_ARRAYS}
    return dataclasses.replace(gait, **arrays)
