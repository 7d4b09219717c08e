"""The step manager and the ZMP walking controller (thesis §3.3–3.4, Fig. 3.6–3.7).

Steps wait in a queue. When a step is about to be walked, the queue is extended until it covers
that step plus the preview horizon, the cart's CoM for the step is computed from the ZMP
reference of the queue (the "calculated" pointer of Fig. 3.7), the step is split into double and
single support from where the planned ZMP enters and leaves the stance sole (Eq. 3.46–3.47, or a
fixed ratio), the swing path is laid out and the legs are solved for every sample. The knee
flexion (Eq. 3.44) and body pitch (Eq. 3.43) controllers are per-tick first-order filters carried
across steps; at a support change the new stance knee starts from its landing angle and θbp is
re-derived from the new stance leg (Eq. 3.42 rearranged; errata 10).

The same :class:`Walker` yields a finite walk (``endless=False``: S0, S1, strides, closing step,
stand — this is :func:`plan`) or an endless one whose parameters may change at every step
boundary (:meth:`Walker.set_params`) until :meth:`Walker.stop` asks for a clean stop.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from tuner import darwin
from tuner.errors import ParameterError
from tuner.gait import footsteps, ik, preview, swing
from tuner.gait.footsteps import Step
from tuner.gait.params import GaitParams
from tuner.gait.trajectory import Gait, ReachViolation

_TOL = 1e-9


@dataclass(frozen=True, eq=False)
class StepChunk:
    """Every sample of one walked step (arrays as in :class:`~tuner.gait.trajectory.Gait`)."""

    step: Step
    start: int
    """Index of the step's first sample in the walk."""
    t: np.ndarray
    q: np.ndarray
    com: np.ndarray
    zmp_ref: np.ndarray
    zmp_plan: np.ndarray
    left_ankle: np.ndarray
    right_ankle: np.ndarray
    stance: np.ndarray
    double_support: np.ndarray
    lift: int | None
    """Sample (within the step) where single support starts; None for S0 and the stand."""
    land: int | None
    """Sample (within the step) where the swing ankle arrives."""
    landing: np.ndarray | None
    """The footprint this step sets down, [x, y, side, t] (4,), or None."""
    violations: tuple[ReachViolation, ...]
    reach_margin: float
    """Smallest leg margin 2a − hip-to-ankle in this step; m."""


@dataclass(frozen=True, eq=False)
class Frame:
    """One controller tick: what a robot needs now (servo angles) and what explains it."""

    t: float
    q: np.ndarray
    com: np.ndarray
    zmp_ref: np.ndarray
    zmp_plan: np.ndarray
    left_ankle: np.ndarray
    right_ankle: np.ndarray
    stance: int
    double_support: bool


def support_split(
    step: Step, zmp_plan: np.ndarray, params: GaitParams, t0: float = 0.0
) -> tuple[int, int, ReachViolation | None]:
    """(lift, land) samples of the single support of a swinging step, and a violation if degenerate.

    timing "zmp" (Eq. 3.47): single support starts at the first sample whose planned ZMP is on the
    stance sole and ends at the last one (found backwards from the end of the step). If the ZMP is
    never on the sole, or only for one sample, the fixed ratio is used and the problem is reported.
    """
    n = step.num_samples
    pre = post = round(0.5 * params.double_support_ratio * n)
    fixed = (min(pre, n - 2), max(n - 1 - post, min(pre, n - 2) + 1))
    if params.timing == "fixed":
        return fixed[0], fixed[1], None
    inside = np.flatnonzero(footsteps.zmp_in_sole(step, zmp_plan))
    if inside.size >= 2 and inside[-1] > inside[0]:
        return int(inside[0]), int(inside[-1]), None
    miss = footsteps.distance_outside_sole(step, zmp_plan)
    worst = int(np.argmin(miss))
    return (
        fixed[0],
        fixed[1],
        ReachViolation(
            t=t0 + worst * params.sample_time,
            target="support foot",
            shortfall=float(miss[worst]),
            unit="m",
            detail=f"step {step.index}: the planned ZMP never stays on the "
            f"{'left' if step.stance > 0 else 'right'} sole; split by double_support_ratio instead",
        ),
    )


def _filter(start: float, goal: float, gain: float, n: int) -> np.ndarray:
    """x(k+1) = x(k) + K (goal − x(k)) from x(0) = start, closed form (Eq. 3.43/3.44)."""
    return goal + (start - goal) * (1.0 - gain) ** np.arange(n)


def _report(
    t: np.ndarray, excess: np.ndarray, target: str, unit: str, step: Step, what: str, ts: float
) -> list[ReachViolation]:
    if not np.any(excess > _TOL):
        return []
    worst = int(np.argmax(excess))
    count = int(np.count_nonzero(excess > _TOL))
    return [
        ReachViolation(
            t=float(t[worst]),
            target=target,
            shortfall=float(excess[worst]),
            unit=unit,
            detail=f"step {step.index} ({step.kind}): for {count * ts:.3f} s; {what}",
        )
    ]


class Walker:
    """The step manager: a queue of steps walked one at a time, finite or endless."""

    def __init__(self, params: GaitParams, *, endless: bool = True) -> None:
        self._params = params
        self._pending: GaitParams | None = None
        self._num_steps: int | None = None if endless else params.num_steps
        self._stop_requested = False
        self._queue: deque[Step] = deque([footsteps.start_step(params)])
        self._prev: Step | None = None
        self._cart = preview.PreviewState.at_rest()
        self._sample = 0
        self._last_knee = params.knee_flexion
        self._last_pitch = params.body_pitch
        self._last_swing: np.ndarray | None = None
        self._last_q: np.ndarray | None = None
        sw = darwin.STANCE_WIDTH
        self.initial_footprints = np.array([[0.0, 0.5 * sw, 1.0, 0.0], [0.0, -0.5 * sw, -1.0, 0.0]])
        """The two feet at the start, rows as in :attr:`Gait.footprints`."""

    @property
    def params(self) -> GaitParams:
        """The parameters of the steps being generated now."""
        return self._params

    def set_params(self, params: GaitParams) -> None:
        """Use ``params`` from the next step boundary on (steps not yet started are re-planned).

        The stride moves to the new value in one transition step (:func:`footsteps.landing_target`);
        θkf and θbp reach theirs through the K_kf / K_bp filters. ``sample_time`` cannot change, and a
        finite walk keeps the ``num_steps`` it was started with.
        """
        if params.sample_time != self._params.sample_time:
            raise ParameterError(
                "sample_time",
                params.sample_time,
                f"cannot change while walking (the walk runs at {self._params.sample_time} s)",
            )
        self._pending = params

    def stop(self) -> None:
        """Finish cleanly: at the next boundary plan a closing step and a stand, then end."""
        self._stop_requested = True

    def chunks(self) -> Iterator[StepChunk]:
        """Walk the steps one by one; ends after the stand of a finite or stopped walk."""
        while self._queue:
            self._boundary()
            step = self._queue[0]
            chunk = self._walk(step)
            self._queue.popleft()
            self._prev = step
            yield chunk
            if step.kind == "stand":
                return

    def __iter__(self) -> Iterator[Frame]:
        for c in self.chunks():
            for m in range(c.t.shape[0]):
                yield Frame(
                    t=float(c.t[m]),
                    q=c.q[m],
                    com=c.com[m],
                    zmp_ref=c.zmp_ref[m],
                    zmp_plan=c.zmp_plan[m],
                    left_ankle=c.left_ankle[m],
                    right_ankle=c.right_ankle[m],
                    stance=int(c.stance[m]),
                    double_support=bool(c.double_support[m]),
                )

    # --- the step manager -------------------------------------------------------------------------

    def _boundary(self) -> None:
        """Apply pending parameters or a stop request to the steps that have not started."""
        if self._pending is None and not self._stop_requested:
            return
        if self._pending is not None:
            self._params = self._pending
            self._pending = None
        if self._stop_requested:
            next_index = 0 if self._prev is None else self._prev.index + 1
            closing = max(next_index, 2)
            self._num_steps = closing if self._num_steps is None else min(self._num_steps, closing)
            self._stop_requested = False
        self._queue.clear()
        self._queue.append(
            footsteps.start_step(self._params) if self._prev is None else self._next_after(self._prev)
        )

    def _next_after(self, step: Step) -> Step:
        return footsteps.next_step(step, self._params, footsteps.step_kind(step.index + 1, self._num_steps))

    def _reference(self, needed: int) -> np.ndarray:
        """The ZMP reference of the queue from the current step on, ``needed`` samples (padded at the end)."""
        total = sum(s.num_samples for s in self._queue)
        while total < needed and self._queue[-1].kind != "stand":
            self._queue.append(self._next_after(self._queue[-1]))
            total += self._queue[-1].num_samples
        ref = np.concatenate([np.broadcast_to(s.zmp_ref, (s.num_samples, 2)) for s in self._queue])
        return preview.pad_reference(ref, needed - total) if total < needed else ref[:needed]

    # --- one step of the controller ---------------------------------------------------------------

    def _walk(self, step: Step) -> StepChunk:
        p = self._params
        n, ts = step.num_samples, p.sample_time
        gains = preview.gains(p.zc, ts, p.qe, p.r, p.preview_time)
        p_ref = self._reference(n + gains.horizon)
        cart = preview.track(p_ref, n, self._cart, gains)
        t = (self._sample + np.arange(n)) * ts
        violations: list[ReachViolation] = []
        knee0, pitch0 = self._controller_start(step)
        knee = _filter(knee0, p.knee_flexion, p.knee_gain, n)
        pitch = _filter(pitch0, p.body_pitch, p.body_pitch_gain, n)
        pelvis_target = cart.com + np.array([0.0, p.com_offset]) - step.stance_ankle  # Eq. 3.45, 3.10
        pose = ik.stance_pose(step.stance, pelvis_target, knee, pitch, p.hip_yaw)
        lift: int | None
        land: int | None
        if step.swings:
            lift, land, problem = support_split(step, cart.zmp, p, float(t[0]))
            if problem is not None:
                violations.append(problem)
            progress = self._servo_progress(step, pose, lift, land) if p.swing_profile == "servo" else None
            path = swing.swing_path(
                n,
                lift,
                land,
                step.foot_ref,
                step.stride,
                p.ground_clearance,
                p.swing_fraction,
                p.swing_profile,
                progress,
            )
            m = np.arange(n)
            double_support = (m < lift) | (m >= land)
        else:
            lift = land = None
            path = np.zeros((n, 3))
            path[:, :2] = step.foot_ref
            double_support = np.ones(n, dtype=bool)
        legs = ik.solve_legs(pose, path)

        ankle = np.array([*step.stance_ankle, darwin.ANKLE_TO_SOLE])
        stance_ankle = np.broadcast_to(ankle, (n, 3))
        swing_ankle = ankle + path
        left, right = (stance_ankle, swing_ankle) if step.stance > 0 else (swing_ankle, stance_ankle)
        violations += self._reach_violations(step, t, legs)
        if p.swing_profile == "servo":
            violations += self._speed_violations(step, t, legs.q)

        self._last_knee, self._last_pitch = float(knee[-1]), float(pitch[-1])
        self._last_swing = ik.leg_angles(legs.q[-1], -step.stance)
        self._last_q = legs.q[-1]
        start = self._sample
        self._sample += n
        landing = None
        if step.swings:
            landing = np.array([*(step.stance_ankle + step.landing_in_stance), -step.stance, t[land]])
        stance_flag = np.full(n, 0 if step.both_feet else step.stance, dtype=np.int8)
        return StepChunk(
            step=step,
            start=start,
            t=t,
            q=legs.q,
            com=ankle + legs.pelvis,
            zmp_ref=p_ref[:n].copy(),
            zmp_plan=cart.zmp,
            left_ankle=np.array(left),
            right_ankle=np.array(right),
            stance=stance_flag,
            double_support=double_support,
            lift=lift,
            land=land,
            landing=landing,
            violations=tuple(violations),
            reach_margin=float(legs.leg_margin.min()),
        )

    def _controller_start(self, step: Step) -> tuple[float, float]:
        """Knee flexion and body pitch at the step's first sample (Eq. 3.43–3.44, errata 10)."""
        p = self._params
        if self._prev is None or self._last_swing is None:
            return p.knee_flexion, p.body_pitch
        if step.stance == self._prev.stance:  # same stance leg: the filters just go on
            return (
                self._last_knee + p.knee_gain * (p.knee_flexion - self._last_knee),
                self._last_pitch + p.body_pitch_gain * (p.body_pitch - self._last_pitch),
            )
        # Support change: the landed leg is the new stance leg, at its landing angles.
        return float(self._last_swing[ik.KNEE]), ik.body_pitch_of_leg(self._last_swing)

    def _servo_progress(self, step: Step, pose: ik.StancePose, lift: int, land: int) -> np.ndarray:
        """The "servo" swing timing of this step (:func:`swing.servo_progress`) from the stance pose."""
        p = self._params
        span = land - lift
        hip, torso = pose.swing_hip[lift : land + 1], pose.torso[lift : land + 1]

        def angles(u: np.ndarray, k: np.ndarray) -> np.ndarray:
            sigma, height = swing.phase(u, p.swing_fraction, "servo")
            target = np.empty((u.shape[0], 3))
            target[:, :2] = step.foot_ref + sigma[:, None] * step.stride
            target[:, 2] = p.ground_clearance * height
            return ik.swing_leg(target - hip[k], torso[k], p.hip_yaw)[0]

        return swing.servo_progress(span, angles)

    def _speed_violations(self, step: Step, t: np.ndarray, q: np.ndarray) -> list[ReachViolation]:
        """Joints the plan moves faster than :data:`swing.MAX_JOINT_SPEED` (from the previous tick on)."""
        ts = self._params.sample_time
        before = q[:1] if self._last_q is None else self._last_q[None]
        speed = np.abs(np.diff(q, axis=0, prepend=before)) / ts
        found: list[ReachViolation] = []
        limit = swing.MAX_JOINT_SPEED
        for col in np.flatnonzero(speed.max(axis=0) > limit + _TOL):
            found += _report(
                t,
                speed[:, col] - limit,
                darwin.JOINTS[col].name,
                "rad/s",
                step,
                f"planned {speed[:, col].max():.2f} rad/s > {swing.SPEED_FRACTION:g} × the MX-28 no-load "
                f"{darwin.NO_LOAD_SPEED} rad/s",
                ts,
            )
        return found

    def _reach_violations(self, step: Step, t: np.ndarray, legs: ik.LegSolution) -> list[ReachViolation]:
        ts = self._params.sample_time
        found = _report(
            t,
            legs.stance_shortfall,
            "stance hip",
            "m",
            step,
            "the CoM target is beyond the stance pendulum; pulled in",
            ts,
        )
        found += _report(
            t,
            legs.swing_shortfall,
            "swing foot",
            "m",
            step,
            "the swing ankle is beyond the stretched leg; leg held straight",
            ts,
        )
        for col in np.flatnonzero(np.any(legs.limit_excess > _TOL, axis=0)):
            joint = darwin.JOINTS[col]
            found += _report(
                t,
                legs.limit_excess[:, col],
                joint.name,
                "rad",
                step,
                f"clamped to [{joint.lower:.3f}, {joint.upper:.3f}] rad",
                ts,
            )
        return found


def plan(params: GaitParams) -> Gait:
    """The finite walk of ``params``: S0, ``num_steps`` swing steps and a stand, as one :class:`Gait`.

    Never NaN: what the legs cannot build is listed in :attr:`Gait.violations`.
    """
    walker = Walker(params, endless=False)
    chunks = list(walker.chunks())

    def cat(name: str) -> np.ndarray:
        return np.concatenate([getattr(c, name) for c in chunks])

    landings = [c.landing for c in chunks if c.landing is not None]
    footprints = np.vstack([walker.initial_footprints, *landings]) if landings else walker.initial_footprints
    return Gait(
        params=params,
        t=cat("t"),
        q=cat("q"),
        com=cat("com"),
        zmp_ref=cat("zmp_ref"),
        zmp_plan=cat("zmp_plan"),
        left_ankle=cat("left_ankle"),
        right_ankle=cat("right_ankle"),
        stance=cat("stance"),
        double_support=cat("double_support"),
        footprints=footprints,
        violations=tuple(v for c in chunks for v in c.violations),
        reach_margin=min(c.reach_margin for c in chunks),
    )
