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
stand) or an endless one whose parameters may change at every step boundary
(:meth:`Walker.set_params`) until :meth:`Walker.stop` asks for a clean stop. :func:`plan` is the
finite walk computed at once (issue 11: the planner's cost was its per-step numpy overhead): both
go through :func:`_solve_steps`, the walker with one step, plan with all of them; plan's steps'
start values come from a fixed point (:func:`_start_values`) and agree with the walker's to 1e-9 rad.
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
_SETTLED = 1e-10
"""plan(): the steps' start values are settled when a round changes none by more than this; rad."""
INITIAL_FOOTPRINTS = np.array(
    [[0.0, 0.5 * darwin.STANCE_WIDTH, 1.0, 0.0], [0.0, -0.5 * darwin.STANCE_WIDTH, -1.0, 0.0]]
)
"""The two feet at the start, rows as in :attr:`Gait.footprints`."""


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
        self.initial_footprints = INITIAL_FOOTPRINTS.copy()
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
        n = step.num_samples
        gains = preview.gains(p.zc, p.sample_time, p.qe, p.r, p.preview_time)
        p_ref = self._reference(n + gains.horizon)
        cart = preview.track(p_ref, n, self._cart, gains)
        if self._prev is None or self._last_swing is None:
            knee0, pitch0 = p.knee_flexion, p.body_pitch
        else:
            knee0, pitch0 = (
                float(v[0])
                for v in _controller_start(
                    p,
                    np.array([self._prev.stance != step.stance]),
                    np.array([self._last_knee]),
                    np.array([self._last_pitch]),
                    self._last_swing[None],
                )
            )
        span = _solve_steps(
            [step], p, cart, np.array([knee0]), np.array([pitch0]), self._sample, self._last_q
        )
        self._last_knee, self._last_pitch = float(span.last_knee[0]), float(span.last_pitch[0])
        self._last_swing = span.last_swing[0]
        self._last_q = span.q[-1]
        start = self._sample
        self._sample += n
        return StepChunk(
            step=step,
            start=start,
            t=span.t,
            q=span.q,
            com=span.com,
            zmp_ref=p_ref[:n].copy(),
            zmp_plan=cart.zmp,
            left_ankle=span.left_ankle,
            right_ankle=span.right_ankle,
            stance=span.stance,
            double_support=span.double_support,
            lift=span.lifts[0],
            land=span.lands[0],
            landing=span.landings[0],
            violations=tuple(span.violations),
            reach_margin=span.margins[0],
        )


@dataclass(frozen=True, eq=False)
class _Span:
    """Consecutive steps solved at once: arrays over all their samples, lists with one entry per step."""

    t: np.ndarray
    q: np.ndarray
    com: np.ndarray
    left_ankle: np.ndarray
    right_ankle: np.ndarray
    stance: np.ndarray
    double_support: np.ndarray
    lifts: list[int | None]
    lands: list[int | None]
    landings: list[np.ndarray | None]
    violations: list[ReachViolation]
    margins: list[float]
    last_knee: np.ndarray
    """Stance knee flexion at each step's last sample, (m,); rad."""
    last_pitch: np.ndarray
    """θbp at each step's last sample, (m,); rad."""
    last_swing: np.ndarray
    """Canonical angles of each step's swing leg at its last sample (the landed leg), (m, 6); rad."""


def _controller_start(
    p: GaitParams, change: np.ndarray, last_knee: np.ndarray, last_pitch: np.ndarray, last_swing: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Knee flexion and body pitch at the first sample of steps that follow others (Eq. 3.43–3.44, errata 10).

    With the same stance leg the filters just go on; at a support change (``change``) the landed
    leg is the new stance leg, at its landing angles (``last_swing``, canonical, (m, 6)).
    """
    knee = np.where(change, last_swing[:, ik.KNEE], last_knee + p.knee_gain * (p.knee_flexion - last_knee))
    pitch = last_pitch + p.body_pitch_gain * (p.body_pitch - last_pitch)
    if change.any():
        pitch = np.where(change, ik.body_pitch_of_legs(last_swing), pitch)
    return knee, pitch


def _filter_steps(
    starts: np.ndarray, goal: float, gain: float, local: np.ndarray, owner: np.ndarray
) -> np.ndarray:
    """x(k+1) = x(k) + K (goal − x(k)) (Eq. 3.43/3.44) of every step at once, closed form: sample k of
    step i (``local``, ``owner``) is goal + (start_i − goal)(1 − K)^k."""
    return goal + (starts[owner] - goal) * (1.0 - gain) ** local


def _solve_steps(
    steps: list[Step],
    p: GaitParams,
    cart: preview.CartTrack,
    knee0: np.ndarray,
    pitch0: np.ndarray,
    first_sample: int,
    prev_q: np.ndarray | None,
) -> _Span:
    """Split, swing path and both legs of consecutive ``steps`` whose cart track and start values are known.

    ``cart`` covers all their samples, ``knee0``/``pitch0`` (m,) are each step's controller start
    (:func:`_controller_start`), ``prev_q`` the servo angles just before the first step (for the
    "servo" profile's speed check). The legs of all steps are solved in one vectorised IK call.
    """
    ts = p.sample_time
    counts = np.array([s.num_samples for s in steps])
    offsets = np.concatenate([[0], np.cumsum(counts)])
    total = int(offsets[-1])
    owner = np.repeat(np.arange(len(steps)), counts)
    local = np.arange(total) - offsets[owner]
    t = (first_sample + np.arange(total)) * ts
    stance = np.array([s.stance for s in steps])[owner]
    stance_ankle = np.array([s.stance_ankle for s in steps])[owner]
    knee = _filter_steps(knee0, p.knee_flexion, p.knee_gain, local, owner)
    pitch = _filter_steps(pitch0, p.body_pitch, p.body_pitch_gain, local, owner)
    pelvis_target = cart.com + np.array([0.0, p.com_offset]) - stance_ankle  # Eq. 3.45, 3.10
    pose = ik.stance_pose(stance, pelvis_target, knee, pitch, p.hip_yaw)

    u = np.zeros(total)  # the steps that do not swing keep u = 0: the ankle stays at f_ref
    double_support = np.ones(total, dtype=bool)
    lifts: list[int | None] = []
    lands: list[int | None] = []
    landings: list[np.ndarray | None] = []
    violations: list[ReachViolation] = []
    splits: dict[int, tuple[int, int]] = {}  # swinging step -> (lift, touch-down) sample of the span
    for i, step in enumerate(steps):
        lo, hi = int(offsets[i]), int(offsets[i + 1])
        if not step.swings:
            lifts.append(None)
            lands.append(None)
            landings.append(None)
            continue
        lift, land, problem = support_split(step, cart.zmp[lo:hi], p, float(t[lo]))
        if problem is not None:
            violations.append(problem)
        double_support[lo + lift : lo + land] = False
        lifts.append(lift)
        lands.append(land)
        landings.append(np.array([*(step.stance_ankle + step.landing_in_stance), -step.stance, t[lo + land]]))
        splits[i] = (lo + lift, lo + land)
    timings = _servo_progress(steps, splits, p, pose) if p.swing_profile == "servo" else {}
    for i, (lift, land) in splits.items():
        lo, hi = int(offsets[i]), int(offsets[i + 1])
        u[lo:hi] = swing.progress(hi - lo, lift - lo, land - lo, timings.get(i))
    foot_ref = np.array([s.foot_ref for s in steps])[owner]
    stride = np.array([s.stride for s in steps])[owner]
    path = swing.path(u, foot_ref, stride, p.ground_clearance, p.swing_fraction, p.swing_profile)
    legs = ik.solve_legs(pose, path)

    ankle = np.empty((total, 3))
    ankle[:, :2] = stance_ankle
    ankle[:, 2] = darwin.ANKLE_TO_SOLE
    swing_ankle = ankle + path
    left_stance = (stance > 0)[:, None]
    violations += _reach_violations(steps, offsets, t, legs, ts)
    if p.swing_profile == "servo":
        violations += _speed_violations(steps, offsets, t, legs.q, prev_q, ts)
    # In step order, as the step-by-step walker lists them (disjoint, increasing time spans).
    violations.sort(key=lambda v: int(np.searchsorted(t[offsets[1:-1]], v.t, side="right")))
    last = offsets[1:] - 1
    flags = np.array([0 if s.both_feet else s.stance for s in steps], dtype=np.int8)[owner]
    return _Span(
        t=t,
        q=legs.q,
        com=ankle + legs.pelvis,
        left_ankle=np.where(left_stance, ankle, swing_ankle),
        right_ankle=np.where(left_stance, swing_ankle, ankle),
        stance=flags,
        double_support=double_support,
        lifts=lifts,
        lands=lands,
        landings=landings,
        violations=violations,
        margins=np.minimum.reduceat(legs.leg_margin, offsets[:-1]).tolist(),
        last_knee=knee[last],
        last_pitch=pitch[last],
        last_swing=ik.leg_angles(legs.q[last], -stance[last]),
    )


def _servo_progress(
    steps: list[Step], splits: dict[int, tuple[int, int]], p: GaitParams, pose: ik.StancePose
) -> dict[int, np.ndarray]:
    """The "servo" swing timing (:func:`swing.servo_progresses`) of each swinging step (its index in
    ``steps`` → timing; ``splits`` its lift and touch-down samples) from the stance pose: the swing IK
    of all the steps in one call per re-timing."""
    swinging = list(splits)
    first = np.array([splits[i][0] for i in swinging])
    nums = [splits[i][1] - splits[i][0] for i in swinging]
    foot_ref = np.array([steps[i].foot_ref for i in swinging])
    stride = np.array([steps[i].stride for i in swinging])

    def angles(u: np.ndarray, step: np.ndarray, k: np.ndarray) -> np.ndarray:
        target = swing.path(u, foot_ref[step], stride[step], p.ground_clearance, p.swing_fraction, "servo")
        row = first[step] + k
        return ik.swing_leg(target - pose.swing_hip[row], pose.torso[row], p.hip_yaw)[0]

    budgets = [swing.TARGET_JOINT_SPEED * num * p.sample_time for num in nums]
    return dict(zip(swinging, swing.servo_progresses(nums, angles, budgets, p.swing_fraction), strict=True))


def _speed_violations(
    steps: list[Step], offsets: np.ndarray, t: np.ndarray, q: np.ndarray, prev_q: np.ndarray | None, ts: float
) -> list[ReachViolation]:
    """Joints the plan moves faster than :data:`swing.MAX_JOINT_SPEED` (from the previous tick on)."""
    speed = np.abs(np.diff(q, axis=0, prepend=q[:1] if prev_q is None else prev_q[None])) / ts
    limit = swing.MAX_JOINT_SPEED
    found: list[ReachViolation] = []
    if speed.max() <= limit + _TOL:
        return found
    for i, step in enumerate(steps):
        lo, hi = offsets[i], offsets[i + 1]
        for col in np.flatnonzero(speed[lo:hi].max(axis=0) > limit + _TOL):
            found += _report(
                t[lo:hi],
                speed[lo:hi, col] - limit,
                darwin.JOINTS[col].name,
                "rad/s",
                step,
                f"planned {speed[lo:hi, col].max():.2f} rad/s > {limit:.2f} rad/s "
                f"({swing.SPEED_FRACTION:g} × the MX-28 no-load {darwin.NO_LOAD_SPEED} rad/s); "
                "a longer step period or a lower c_g needs less",
                ts,
            )
    return found


def _reach_violations(
    steps: list[Step], offsets: np.ndarray, t: np.ndarray, legs: ik.LegSolution, ts: float
) -> list[ReachViolation]:
    found: list[ReachViolation] = []
    bad_limits = legs.limit_excess > _TOL
    if (
        not (legs.stance_shortfall > _TOL).any()
        and not (legs.swing_shortfall > _TOL).any()
        and not bad_limits.any()
    ):
        return found
    for i, step in enumerate(steps):
        lo, hi = offsets[i], offsets[i + 1]
        found += _report(
            t[lo:hi],
            legs.stance_shortfall[lo:hi],
            "stance hip",
            "m",
            step,
            "the CoM target is beyond the stance pendulum; pulled in",
            ts,
        )
        found += _report(
            t[lo:hi],
            legs.swing_shortfall[lo:hi],
            "swing foot",
            "m",
            step,
            "the swing ankle is beyond the stretched leg; leg held straight",
            ts,
        )
        for col in np.flatnonzero(np.any(bad_limits[lo:hi], axis=0)):
            joint = darwin.JOINTS[col]
            found += _report(
                t[lo:hi],
                legs.limit_excess[lo:hi, col],
                joint.name,
                "rad",
                step,
                f"clamped to [{joint.lower:.3f}, {joint.upper:.3f}] rad",
                ts,
            )
    return found


def _start_values(steps: list[Step], p: GaitParams, cart: preview.CartTrack) -> tuple[np.ndarray, np.ndarray]:
    """Every step's controller start (knee, θbp) of a finite walk, solved as a fixed point.

    Step i + 1 starts where step i's last sample leaves the filters (or, at a support change, the
    landed leg). That last sample is cheap to solve for all steps at once given all starts, and the
    chain is triangular (a start depends only on earlier steps), so iterating "solve the last samples,
    derive the starts" reaches the sequential answer after at most m rounds; with the thesis' gains
    the filters forget their start within a step and three rounds settle to :data:`_SETTLED`.
    """
    m = len(steps)
    counts = np.array([s.num_samples for s in steps])
    last = np.cumsum(counts) - 1
    stance = np.array([s.stance for s in steps])
    pelvis = cart.com[last] + np.array([0.0, p.com_offset]) - np.array([s.stance_ankle for s in steps])
    landed = np.array([[*s.landing_in_stance, 0.0] for s in steps])
    change = np.concatenate([[False], stance[1:] != stance[:-1]])
    decay_knee = (1.0 - p.knee_gain) ** (counts - 1)
    decay_pitch = (1.0 - p.body_pitch_gain) ** (counts - 1)
    knee0 = np.full(m, p.knee_flexion)
    pitch0 = np.full(m, p.body_pitch)
    for _ in range(m + 1):
        last_knee = p.knee_flexion + (knee0 - p.knee_flexion) * decay_knee
        last_pitch = p.body_pitch + (pitch0 - p.body_pitch) * decay_pitch
        legs = ik.solve_legs(ik.stance_pose(stance, pelvis, last_knee, last_pitch, p.hip_yaw), landed)
        last_swing = ik.leg_angles(legs.q, -stance)
        knee, pitch = _controller_start(p, change[1:], last_knee[:-1], last_pitch[:-1], last_swing[:-1])
        new_knee = np.concatenate([[p.knee_flexion], knee])
        new_pitch = np.concatenate([[p.body_pitch], pitch])
        settled = max(np.abs(new_knee - knee0).max(), np.abs(new_pitch - pitch0).max()) <= _SETTLED
        knee0, pitch0 = new_knee, new_pitch
        if settled:
            break
    return knee0, pitch0


def plan(params: GaitParams) -> Gait:
    """The finite walk of ``params``: S0, ``num_steps`` swing steps and a stand, as one :class:`Gait`.

    The same controller as :class:`Walker` (``endless=False``), batched over the whole walk: the
    reference of a finite walk is known in advance, so the cart runs once over all of it, the steps'
    controller starts come from :func:`_start_values`, and both legs of every sample are solved in
    one IK call. Never NaN: what the legs cannot build is listed in :attr:`Gait.violations`.
    """
    steps = footsteps.walk_steps(params)
    gains = preview.gains(params.zc, params.sample_time, params.qe, params.r, params.preview_time)
    zmp_ref = np.concatenate([np.broadcast_to(s.zmp_ref, (s.num_samples, 2)) for s in steps])
    total = zmp_ref.shape[0]
    cart = preview.track(
        preview.pad_reference(zmp_ref, gains.horizon), total, preview.PreviewState.at_rest(), gains
    )
    knee0, pitch0 = _start_values(steps, params, cart)
    span = _solve_steps(steps, params, cart, knee0, pitch0, 0, None)
    initial = INITIAL_FOOTPRINTS
    landings = [row for row in span.landings if row is not None]
    return Gait(
        params=params,
        t=span.t,
        q=span.q,
        com=span.com,
        zmp_ref=zmp_ref.copy(),
        zmp_plan=cart.zmp,
        left_ankle=span.left_ankle,
        right_ankle=span.right_ankle,
        stance=span.stance,
        double_support=span.double_support,
        footprints=np.vstack([initial, *landings]) if landings else initial,
        violations=tuple(span.violations),
        reach_margin=min(span.margins),
    )
