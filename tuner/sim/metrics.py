"""The verdict on one simulated walk: did it walk, and the numbers that say how well (DESIGN.md §5).

Everything here is a pure function of the per-tick measurements of :mod:`tuner.sim.run` and the
planned :class:`~tuner.gait.Gait`; no MjData. The thresholds that decide ``walked`` are module
constants, each with the reason for its value.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from tuner.darwin import NO_LOAD_SPEED, STALL_TORQUE
from tuner.errors import TunerError
from tuner.gaitfile import SAMPLE_ARRAYS
from tuner.sim.contact import signed_distance_to_polygon

if TYPE_CHECKING:
    from tuner.gait import Gait

FALL_HEIGHT_FRACTION = 0.5
"""Fallen when the torso is below this fraction of its settled height (DESIGN.md §5); dimensionless."""
FALL_TILT = math.radians(45.0)
"""Fallen when the torso's up axis is tilted more than this from vertical (DESIGN.md §5); rad."""
AFTER_FALL = 0.5
"""A run stops this long after a fall (enough to see how it lands); s."""
MIN_DISTANCE_FRACTION = 0.8
"""A walk must cover at least this fraction of the planned forward distance; dimensionless."""
LOADED_FRACTION = 0.25
"""A foot carrying more than this fraction of the weight is 'loaded' for slip measurement; dimensionless."""
SWING_LOAD_FRACTION = 0.15
"""A swing foot carrying more than this fraction of the weight in single support is loaded; dimensionless."""
SWING_LOAD_WINDOW = 5
"""Ticks over which a swing load must persist to count (5 × 8 ms = 40 ms, longer than a touchdown bounce)."""
FOOTPRINT_TOLERANCE = 0.03
"""A step fails when the swing foot lands farther than this from its footprint (relative to the other
foot, in the walk's heading): the thesis' robot scuffed and grazed its stance foot yet walked two
tracks (§4.2), so a scuff only fails a walk when "the swing foot never reached its proper goal".
30 mm is about the sole's inner half-width plus the planned stride's IK reach margin (≈ 10–15 mm):
a foot that far off lands with its inner edge under the other foot's path, and the next step's
plan no longer matches where the robot stands; m."""
FOOTPRINT_SETTLE = 0.04
"""Where the foot landed is read this long after its planned touchdown (5 ticks: past the landing
bounce, still in the double support); s."""
CORRIDOR_HALF_WIDTH = 0.15
"""A walk fails when its CoM strays farther sideways than this from the planned CoM path: leaving a
0.3 m lane, about 1.5 robot widths (shoulders 0.164 m apart, facts §1.2), i.e. walking off a track
or into its neighbour's. The thesis gives no track width; its failures were falls, not drift; m."""
MAX_FOOT_FOOT_EVENTS = 1
"""More foot–foot collisions than this ("repeatedly") and it is not walking; count."""
STAND_LOAD_FRACTION = 0.1
"""Standing at the end needs each foot to carry at least this fraction of the weight; dimensionless."""
STAND_TILT = math.radians(20.0)
"""Standing at the end needs the torso within this tilt from vertical; rad."""
EDGE_MARGIN = 0.001
"""A CoP closer than this to the support polygon's edge means the sole is rolling on that edge: the
CoP of contact forces (thesis Eq. 1.1) cannot leave the polygon, it stops on its edge when the foot
starts to tip, so the share of such ticks is what tells a flat-footed gait from a rolling one; m."""


class NotAGaitError(TunerError):
    """What was handed to the simulation is not a gait it can judge (says what is wrong with it)."""


SAMPLE_TIME_RTOL = 1e-6
"""How far (relative) a step of ``t`` may differ from ``params.sample_time``; dimensionless."""


def check_gait(gait: Gait) -> None:
    """Refuse what is not a gait — a verdict on it would be about nothing (issue 14: a ``t`` with NaN,
    one sample, no footprints, empty or 2-D arrays, a huge ``t`` were judged WALKED).

    A gait has n ≥ 2 samples at ``t = 0, Ts, 2 Ts, …`` (Ts = ``params.sample_time``), every other
    per-sample array has n rows of finite values, ``q`` has one column per servo, ``stance`` is in
    {−1, 0, 1}, and there are at least the two initial footprints (k, 4). :class:`NotAGaitError`
    names the first problem.
    """
    try:
        t = np.asarray(gait.t, dtype=float)
    except (TypeError, ValueError) as exc:
        raise NotAGaitError(f"not a gait: its sample times t are not numbers ({exc})") from exc
    if t.ndim != 1 or t.size < 2:
        raise NotAGaitError(f"not a gait: t must be (n,) with n >= 2 samples; it is {t.shape}")
    ts = float(gait.params.sample_time)
    expected = ts * np.arange(t.size)
    bad = ~(np.abs(t - expected) <= SAMPLE_TIME_RTOL * np.maximum(ts, np.abs(expected)))
    if bad.any():
        i = int(np.argmax(bad))
        raise NotAGaitError(
            f"not a gait: t[{i}] = {t[i]!r} s, expected {expected[i]:.6g} s (samples every"
            f" params.sample_time = {ts:g} s from 0)"
        )
    n = t.size
    for spec in SAMPLE_ARRAYS:  # the per-sample arrays, as the gait file declares them
        try:
            values = np.asarray(getattr(gait, spec.name), dtype=float)
        except (TypeError, ValueError) as exc:
            raise NotAGaitError(f"not a gait: {spec.name} is not numbers ({exc})") from exc
        shape = (n,) if spec.width is None else (n, spec.width)
        if values.shape != shape:
            raise NotAGaitError(
                f"not a gait: {spec.name} has shape {values.shape}; it needs {shape}, one row per t"
            )
        if not np.isfinite(values).all():
            raise NotAGaitError(f"not a gait: {spec.name} has values that are not finite (NaN or inf)")
    if not np.isin(np.asarray(gait.stance), (-1, 0, 1)).all():
        raise NotAGaitError("not a gait: stance has values other than +1 (left), -1 (right) and 0 (both)")
    feet = np.asarray(gait.footprints, dtype=float)
    if feet.ndim != 2 or feet.shape[0] < 2 or feet.shape[1] != 4 or not np.isfinite(feet).all():
        raise NotAGaitError(
            f"not a gait: footprints must be (k, 4) finite rows, k >= 2 (the feet at the start);"
            f" they are {feet.shape}"
        )


@dataclass(frozen=True)
class Verdict:
    """Walked or not, and why; ``None`` marks a number that does not exist for this run (never NaN).

    Built once per run by :func:`judge`; the defaults are the figures of a run that did not happen
    (:func:`unbuildable_verdict` gives only what the plan itself says).
    """

    walked: bool
    """No fall, ≥ 80 % of the planned distance (no stall), inside the corridor, every swing foot on
    its footprint, no repeated foot–foot contact, standing at the end. Scuffing (the swing foot
    loaded in single support) is graded (``swing_drag_fraction``), not a failure by itself."""
    fell: bool = False
    """Torso below half its settled height or tilted past 45°."""
    fall_time: float | None = None
    """Gait time of the fall; s."""
    fall_direction: str | None = None
    """'forward' / 'backward' / 'left' / 'right' relative to the initial heading."""
    unbuildable: str | None = None
    """Why the gait cannot be built (IK reach / joint limits: time, target, shortfall); no physics ran."""
    distance: float = 0.0
    """Forward (x) displacement of the whole-body CoM from the gait's start to its end or the fall; m."""
    planned_distance: float = 0.0
    """Forward displacement of the planned CoM; m."""
    speed: float = 0.0
    """Mean forward speed over the walk (until the fall if it fell); m/s."""
    lateral_drift: float = 0.0
    """Final CoM y minus the planned final CoM y; m."""
    yaw_drift: float = 0.0
    """Final torso yaw minus the initial yaw; rad."""
    zmp_margin_min: float | None = None
    """Minimum signed distance of the CoP to the support polygon's edge (+ inside); never below 0 up
    to rounding, since a CoP of contact forces lies in the hull of the contacts; m."""
    zmp_margin_p5: float | None = None
    """5th percentile of that signed distance; m."""
    zmp_margin_multibody_min: float | None = None
    """Minimum signed distance of the multibody ZMP (from the momentum rates, thesis App. A.2) to the
    same support polygon (+ inside), over the ticks where it is defined (central differences, floor
    loaded); by Newton–Euler it follows the CoP, so it leaves the polygon only while the support
    changes faster than a control tick (tipping, touchdown); m."""
    zmp_margin_multibody_p5: float | None = None
    """5th percentile of that signed distance; m."""
    cop_edge_fraction: float | None = None
    """Share of the ticks with a CoP and a support polygon whose CoP margin is below 1 mm
    (:data:`EDGE_MARGIN`): the sole rolls on an edge instead of standing flat; 0..1, dimensionless."""
    cop_error_rms: float | None = None
    """RMS distance between the measured CoP and the planned ZMP, each relative to its own support
    (the stance ankle in single support, the ankles' midpoint in double support), so that drift of
    the whole walk does not count as ZMP error; m."""
    peak_torque_frac_planned: float | None = None
    """Peak joint torque of the planned motion (inverse dynamics) / the 2.5 N·m stall torque; None if
    not computed; dimensionless."""
    peak_torque_frac: float = 0.0
    """Peak simulated actuator torque / 2.5 N·m; dimensionless."""
    peak_speed_frac_planned: float = 0.0
    """Peak planned joint speed (finite differences of q) / 5.76 rad/s; dimensionless."""
    peak_speed_frac: float = 0.0
    """Peak simulated joint speed / 5.76 rad/s; dimensionless."""
    foot_slip: float = 0.0
    """Largest horizontal sole displacement while the foot stayed loaded; m."""
    swing_load_max: float = 0.0
    """Largest swing-foot load in single support, sustained over 40 ms, / the weight; dimensionless."""
    swing_drag_fraction: float = 0.0
    """Scuff: largest fraction of a single-support phase during which the swing foot was loaded (a
    quality figure; it fails the walk only through a missed footprint); dimensionless."""
    foot_foot_contact: int = 0
    """Number of separate foot/leg-to-leg collisions; count."""
    torso_roll_per_step: tuple[float, ...] = ()
    """Peak |torso roll| during each step (between landings); rad."""
    steps_completed: int = 0
    """Planned footprints that landed before the end (or the fall); count."""
    standing_at_end: bool = False
    """Both feet loaded and the torso upright at the end of the run."""
    reach_margin: float | None = None
    """The planned gait's IK reach margin (Gait.reach_margin); m."""
    reasons: tuple[str, ...] = ()
    """Why ``walked`` is False (empty when it walked)."""
    footprint_error_max: float | None = None
    """Largest distance between a landed swing foot and its planned footprint, relative to the other
    foot in the walk's heading (:data:`FOOTPRINT_TOLERANCE`); None when no step landed; m."""
    footprints_missed: int = 0
    """Steps that landed farther than :data:`FOOTPRINT_TOLERANCE` from their footprint; count."""
    corridor_deviation_max: float = 0.0
    """Largest sideways distance of the CoM from the planned CoM path during the walk; m."""
    tracking_error_rms: float | None = None
    """RMS over the walk (until a fall) and the 12 leg joints of simulated − planned joint angle:
    how far the soft, late servos follow the plan (the feed-forward of :mod:`tuner.control` shrinks
    it); None when the joints were not measured; rad."""
    tracking_error_max: float | None = None
    """Largest |simulated − planned| leg joint angle over the same ticks; rad."""

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe dict (floats, ints, bools, strings, lists, None; never NaN)."""
        return {k: _json_safe(v) for k, v in asdict(self).items()}

    def describe(self) -> str:
        """Multi-line text for a person."""
        if self.unbuildable is not None:
            return f"NOT BUILDABLE: {self.unbuildable}"
        head = "WALKED" if self.walked else "DID NOT WALK"
        if self.fell:
            head += f" — fell {self.fall_direction} at t = {self.fall_time:.2f} s"
            head += f" (run stopped {AFTER_FALL:g} s later)"
        lines = [head]
        lines += [f"  because: {r}" for r in self.reasons]
        mm, pct = _fmt_mm, _fmt_pct
        roll = math.degrees(max(self.torso_roll_per_step, default=0.0))
        lines += [
            f"  distance {_fmt(self.distance, 3)} m of {_fmt(self.planned_distance, 3)} m planned,"
            f" speed {_fmt(self.speed, 3)} m/s, steps {self.steps_completed}",
            f"  drift: lateral {mm(self.lateral_drift)}, yaw {_fmt(math.degrees(self.yaw_drift), 1)}°",
            f"  ZMP margin (CoP): min {mm(self.zmp_margin_min)}, 5th pct {mm(self.zmp_margin_p5)};"
            f" on an edge {pct(self.cop_edge_fraction)} of the time;"
            f" CoP vs planned ZMP rms {mm(self.cop_error_rms)}",
            f"  ZMP margin (multibody): min {mm(self.zmp_margin_multibody_min)},"
            f" 5th pct {mm(self.zmp_margin_multibody_p5)}",
            f"  peak torque {pct(self.peak_torque_frac)} of stall"
            f" (planned {pct(self.peak_torque_frac_planned)}), peak speed {pct(self.peak_speed_frac)}"
            f" of no-load (planned {pct(self.peak_speed_frac_planned)})",
            f"  scuff: swing foot loaded {pct(self.swing_drag_fraction)} of a single support"
            f" (max load {pct(self.swing_load_max)} of weight); footprints: worst"
            f" {mm(self.footprint_error_max)} off, {self.footprints_missed} missed"
            f" (> {_fmt(1000 * FOOTPRINT_TOLERANCE, 0)} mm)",
            f"  foot slip {mm(self.foot_slip)}, foot–foot contacts {self.foot_foot_contact},"
            f" corridor: {mm(self.corridor_deviation_max)} off the planned path",
            f"  torso roll per step: max {_fmt(roll, 1)}°,"
            f" standing at end: {'yes' if self.standing_at_end else 'no'},"
            f" IK reach margin {mm(self.reach_margin)}",
        ]
        if self.tracking_error_rms is not None and self.tracking_error_max is not None:
            lines.append(
                f"  leg joints vs plan: rms {_fmt(math.degrees(self.tracking_error_rms), 2)}°,"
                f" max {_fmt(math.degrees(self.tracking_error_max), 2)}°"
            )
        return "\n".join(lines)


def _fmt(x: float, digits: int) -> str:
    """``x`` with ``digits`` decimals, never "-0.0": a value that rounds to zero prints as 0."""
    return f"{round(x, digits) + 0.0:.{digits}f}"  # -0.0 + 0.0 == +0.0


def _fmt_mm(x: float | None) -> str:
    return "n/a" if x is None else f"{_fmt(1000 * x, 1)} mm"


def _fmt_pct(x: float | None) -> str:
    return "n/a" if x is None else f"{_fmt(100 * x, 0)} %"


def _json_safe(v: Any) -> Any:
    if isinstance(v, bool | int | str) or v is None:
        return v
    if isinstance(v, np.bool_ | np.integer):
        return v.item()
    if isinstance(v, float | np.floating):
        return float(v) if math.isfinite(v) else None
    if isinstance(v, list | tuple):
        return [_json_safe(x) for x in v]
    raise TypeError(f"cannot make {type(v).__name__} JSON-safe")


def unbuildable_verdict(gait: Gait) -> Verdict:
    """The verdict of a gait whose IK fails somewhere: names the first violations, nothing simulated."""
    shown = gait.violations[:3]
    text = "; ".join(
        f"t = {v.t:.3f} s: {v.target} short by {v.shortfall:.4g} {v.unit}"
        + (f" ({v.detail})" if v.detail else "")
        for v in shown
    )
    if len(gait.violations) > len(shown):
        text += f"; and {len(gait.violations) - len(shown)} more"
    return Verdict(
        walked=False,
        unbuildable=text,
        planned_distance=float(gait.com[-1, 0] - gait.com[0, 0]),
        peak_speed_frac_planned=planned_peak_speed_fraction(gait),
        reach_margin=_finite_or_none(gait.reach_margin),
        reasons=("the gait cannot be built",),
    )


@dataclass(frozen=True, eq=False)
class Measurements:
    """What :func:`judge` needs from a run, per control tick (k ticks, gait ticks first, then the hold)."""

    t: np.ndarray
    """(k,) gait time; s."""
    n_gait: int
    """Ticks that replay the gait (the rest hold its last pose); count."""
    base_pos: np.ndarray
    """(k, 3) torso position, world; m."""
    base_rot: np.ndarray
    """(k, 3, 3) torso orientation, world; rotation matrix."""
    com: np.ndarray
    """(k, 3) whole-body CoM, world; m."""
    cop: np.ndarray
    """(k, 2) CoP, world; m."""
    cop_valid: np.ndarray
    """(k,) bool."""
    zmp_multibody: np.ndarray
    """(k, 2) multibody ZMP (thesis App. A.2), world; m."""
    zmp_multibody_valid: np.ndarray
    """(k,) bool: the ground reaction carries load, so the multibody ZMP exists."""
    polygon: np.ndarray
    """(k, 8, 2) support polygon, world; m."""
    polygon_count: np.ndarray
    """(k,) vertices; count."""
    foot_load: np.ndarray
    """(k, 2) vertical load (left, right); N."""
    sole_centre: np.ndarray
    """(k, 2, 3) sole centres (left, right), world; m."""
    ankle: np.ndarray
    """(k, 2, 3) ankle points (foot body origins; left, right), world; m."""
    foot_foot: np.ndarray
    """(k,) bool: legs touching each other."""
    qd: np.ndarray
    """(k, 20) joint speeds; rad/s."""
    tau: np.ndarray
    """(k, 20) actuator torques; N·m."""
    weight: float
    """Robot weight; N."""
    settled_height: float
    """Torso height after settling (the fall reference); m."""
    stopped_early: bool
    """The run stopped ~0.5 s after a fall instead of finishing."""
    peak_torque_frac_planned: float | None
    """From inverse dynamics of the planned motion, if computed; dimensionless."""
    unstable_steps: int = 0
    """Physics steps MuJoCo flagged as numerically unstable (it then resets the state); count."""
    q: np.ndarray | None = None
    """(k, 20) joint angles, for the tracking error against ``gait.q``; None = not measured; rad."""


def fall_index(base_pos: np.ndarray, base_rot: np.ndarray, settled_height: float) -> int | None:
    """First tick at which the torso is below half its settled height or tilted past 45°."""
    fallen = (base_pos[:, 2] < FALL_HEIGHT_FRACTION * settled_height) | (
        base_rot[:, 2, 2] < math.cos(FALL_TILT)
    )
    idx = np.flatnonzero(fallen)
    return int(idx[0]) if idx.size else None


def planned_peak_speed_fraction(gait: Gait) -> float:
    """Peak joint speed of the planned q (finite differences) / the MX-28 no-load speed."""
    if len(gait.t) < 2:
        return 0.0
    qd = np.diff(gait.q, axis=0) / np.diff(gait.t)[:, None]
    return float(np.abs(qd).max() / NO_LOAD_SPEED)


def _yaw(rot: np.ndarray) -> np.ndarray:
    return np.arctan2(rot[..., 1, 0], rot[..., 0, 0])


def _roll(rot: np.ndarray) -> np.ndarray:
    return np.arctan2(rot[..., 2, 1], rot[..., 2, 2])


def _min_p5(margin: np.ndarray) -> tuple[float | None, float | None]:
    """(minimum, 5th percentile) of per-tick margins; (None, None) when there are none."""
    if not margin.size:
        return None, None
    return float(margin.min()), float(np.percentile(margin, 5))


def _finite_or_none(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Half-open [start, end) index ranges where ``mask`` is True."""
    padded = np.concatenate([[False], mask, [False]])
    edges = np.flatnonzero(np.diff(padded.astype(np.int8)))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist(), strict=True))


def _foot_slip(sole_centre: np.ndarray, loaded: np.ndarray) -> float:
    slip = 0.0
    for side in (0, 1):
        for a, b in _runs(loaded[:, side]):
            d = np.linalg.norm(sole_centre[a:b, side, :2] - sole_centre[a, side, :2], axis=1)
            slip = max(slip, float(d.max()))
    return slip


def _swing_load(gait: Gait, m: Measurements, end: int) -> tuple[float, float]:
    """(max 40 ms-sustained swing load / weight, max loaded fraction of a single-support phase)."""
    stance = np.asarray(gait.stance[:end])
    single = (stance != 0) & ~np.asarray(gait.double_support[:end], dtype=bool)
    swing_side = np.where(stance > 0, 1, 0)  # stance left (+1) -> right foot swings
    load = m.foot_load[np.arange(end), swing_side] / m.weight
    load = np.where(single, load, 0.0)
    if end >= SWING_LOAD_WINDOW:
        windows = np.lib.stride_tricks.sliding_window_view(load, SWING_LOAD_WINDOW)
        sustained = float(windows.min(axis=1).max())
    else:
        sustained = 0.0
    drag = 0.0
    for a, b in _runs(single):
        drag = max(drag, float(np.mean(load[a:b] > SWING_LOAD_FRACTION)))
    return sustained, drag


def _footprint_errors(gait: Gait, m: Measurements, end: int) -> np.ndarray:
    """(steps,) distance of each landed swing foot from its footprint, read :data:`FOOTPRINT_SETTLE`
    after the planned touchdown: the landed ankle relative to the other ankle, turned back by the
    torso's yaw drift, against the planned ankles' relative position at that tick; m."""
    prints = np.asarray(gait.footprints)
    t = np.asarray(m.t[:end])
    if not len(prints) or not len(t):
        return np.zeros(0)
    t_read = prints[:, 3] + FOOTPRINT_SETTLE
    steps = prints[(prints[:, 3] > float(gait.t[0]) + 1e-9) & (t_read <= t[-1])]
    if not len(steps):
        return np.zeros(0)
    k = np.minimum(np.searchsorted(t, steps[:, 3] + FOOTPRINT_SETTLE), end - 1)
    swing = np.where(steps[:, 2] > 0, 0, 1)  # ankle columns: 0 left, 1 right
    planned = np.stack([np.asarray(gait.left_ankle), np.asarray(gait.right_ankle)], axis=1)
    kp = np.minimum(k, len(gait.t) - 1)
    planned_rel = planned[kp, swing, :2] - planned[kp, 1 - swing, :2]
    measured_rel = m.ankle[k, swing, :2] - m.ankle[k, 1 - swing, :2]
    drift = _yaw(m.base_rot[k]) - _yaw(m.base_rot[0])
    c, s = np.cos(drift), np.sin(drift)
    x, y = measured_rel[:, 0], measured_rel[:, 1]
    unturned = np.stack([c * x + s * y, c * y - s * x], axis=1)  # rotated by -drift
    return np.linalg.norm(unturned - planned_rel, axis=1)


def _support_point(gait: Gait, end: int):
    """A map (k, 2, 3) ankles -> (k, 2) point of support: stance ankle in single support, else midpoint."""
    stance = np.asarray(gait.stance[:end])
    single = (stance != 0) & ~np.asarray(gait.double_support[:end], dtype=bool)
    weights = np.full((end, 2), 0.5)
    weights[single] = np.where(stance[single, None] > 0, [1.0, 0.0], [0.0, 1.0])

    def point(ankles: np.ndarray) -> np.ndarray:
        return np.einsum("kf,kfi->ki", weights, ankles[:, :, :2])

    return point


def judge(gait: Gait, m: Measurements) -> Verdict:
    """Turn one run's measurements into a :class:`Verdict` (DESIGN.md §5, thresholds above)."""
    k = len(m.t)
    fall = fall_index(m.base_pos, m.base_rot, m.settled_height)
    end = min(m.n_gait, k) if fall is None else min(fall + 1, m.n_gait, k)
    window = slice(0, end)
    fell = fall is not None
    fall_time = float(m.t[fall]) if fell else None
    direction = None
    if fell:
        up = m.base_rot[fall, :, 2]
        yaw0 = float(_yaw(m.base_rot[0]))
        fwd = up[0] * math.cos(yaw0) + up[1] * math.sin(yaw0)
        left = -up[0] * math.sin(yaw0) + up[1] * math.cos(yaw0)
        if abs(fwd) >= abs(left):
            direction = "forward" if fwd > 0 else "backward"
        else:
            direction = "left" if left > 0 else "right"

    last = end - 1
    distance = float(m.com[last, 0] - m.com[0, 0])
    planned_distance = float(gait.com[-1, 0] - gait.com[0, 0])
    elapsed = float(m.t[last] - m.t[0])
    speed = distance / elapsed if elapsed > 0 else 0.0
    lateral = float(m.com[last, 1] - gait.com[min(last, len(gait.t) - 1), 1])
    yaw_drift = float(np.angle(np.exp(1j * (_yaw(m.base_rot[last]) - _yaw(m.base_rot[0])))))

    poly, count = m.polygon[window], m.polygon_count[window]
    has_area = count >= 3
    margin = signed_distance_to_polygon(m.cop[window], poly, count)[m.cop_valid[window] & has_area]
    zmp_min, zmp_p5 = _min_p5(margin)
    edge = float(np.mean(margin < EDGE_MARGIN)) if margin.size else None
    # The first and last ticks of the run have one-sided momentum differences: not counted.
    central = (np.arange(end) > 0) & (np.arange(end) < k - 1)
    mb_ok = m.zmp_multibody_valid[window] & has_area & central
    mb_margin = signed_distance_to_polygon(m.zmp_multibody[window], poly, count)[mb_ok]
    mb_min, mb_p5 = _min_p5(mb_margin[np.isfinite(mb_margin)])
    valid = m.cop_valid[window]
    planned_ankles = np.stack([np.asarray(gait.left_ankle), np.asarray(gait.right_ankle)], axis=1)[:end]
    support = _support_point(gait, end)
    measured = m.cop[window] - support(m.ankle[window])
    planned = np.asarray(gait.zmp_plan)[:end] - support(planned_ankles)
    err = np.linalg.norm(measured[valid] - planned[valid], axis=1)
    cop_rms = float(np.sqrt(np.mean(err**2))) if err.size else None

    loaded = m.foot_load / m.weight > LOADED_FRACTION
    slip = _foot_slip(m.sole_centre[window], loaded[window])
    swing_max, drag = _swing_load(gait, m, end)
    footprint = _footprint_errors(gait, m, end)
    footprint_max = float(footprint.max()) if footprint.size else None
    missed = int(np.count_nonzero(footprint > FOOTPRINT_TOLERANCE))
    planned_y = np.asarray(gait.com)[np.minimum(np.arange(end), len(gait.t) - 1), 1]
    corridor = float(np.abs(m.com[window, 1] - planned_y).max()) if end else 0.0
    touching = m.foot_foot[window]
    ff_events = int(np.count_nonzero(np.diff(np.concatenate([[False], touching]).astype(np.int8)) == 1))

    roll = np.abs(_roll(m.base_rot[window]))
    t0 = float(gait.t[0])
    landings = np.sort(np.asarray(gait.footprints)[:, 3])
    landings = landings[landings > t0 + 1e-9]
    t_stop = float(m.t[last])
    bounds = np.concatenate([[t0], landings[landings <= t_stop]])
    # ticks with a <= t <= b for each step [a, b] (t ascending): one slice per step
    first = np.searchsorted(m.t[window], bounds, side="left")
    past = np.searchsorted(m.t[window], bounds, side="right")
    rolls = [float(roll[lo:hi].max()) for lo, hi in zip(first[:-1], past[1:], strict=True) if hi > lo]
    steps = (
        int(np.count_nonzero(landings <= t_stop))
        if not fell
        else int(np.count_nonzero(landings <= fall_time))
    )

    final_load = m.foot_load[-1] / m.weight
    standing = (
        not fell
        and not m.stopped_early
        and bool(np.all(final_load >= STAND_LOAD_FRACTION))
        and bool(m.base_rot[-1, 2, 2] >= math.cos(STAND_TILT))
    )
    reasons = []
    if fell:
        reasons.append(f"fell {direction} at t = {fall_time:.2f} s")
    if planned_distance > 0.01 and distance < MIN_DISTANCE_FRACTION * planned_distance:
        reasons.append(
            f"covered {distance:.3f} m, less than {MIN_DISTANCE_FRACTION:.0%}"
            f" of the planned {planned_distance:.3f} m"
        )
    if corridor > CORRIDOR_HALF_WIDTH:
        reasons.append(
            f"left the corridor: {1000 * corridor:.0f} mm sideways off the planned path"
            f" (allowed {1000 * CORRIDOR_HALF_WIDTH:.0f} mm)"
        )
    if missed:
        reasons.append(
            f"{missed} step(s) missed the footprint by more than {1000 * FOOTPRINT_TOLERANCE:.0f} mm"
            f" (worst {1000 * (footprint_max or 0.0):.0f} mm"
            + (f"; the swing foot scuffed, loaded {drag:.0%} of a single support)" if drag > 0 else ")")
        )
    if ff_events > MAX_FOOT_FOOT_EVENTS:
        reasons.append(f"the legs collided {ff_events} times")
    if not fell and not standing:
        reasons.append("not standing on both feet at the end")
    if m.unstable_steps:
        reasons.append(
            f"the physics went unstable {m.unstable_steps} times (MuJoCo reset the state): no verdict"
        )
    tau = np.abs(m.tau[window])
    qd = np.abs(m.qd[window])
    return Verdict(
        walked=not reasons,
        fell=fell,
        fall_time=fall_time,
        fall_direction=direction,
        unbuildable=None,
        distance=distance,
        planned_distance=planned_distance,
        speed=speed,
        lateral_drift=lateral,
        yaw_drift=yaw_drift,
        zmp_margin_min=zmp_min,
        zmp_margin_p5=zmp_p5,
        zmp_margin_multibody_min=mb_min,
        zmp_margin_multibody_p5=mb_p5,
        cop_edge_fraction=edge,
        cop_error_rms=cop_rms,
        peak_torque_frac_planned=_finite_or_none(m.peak_torque_frac_planned),
        peak_torque_frac=float(tau.max() / STALL_TORQUE) if tau.size else 0.0,
        peak_speed_frac_planned=planned_peak_speed_fraction(gait),
        peak_speed_frac=float(qd.max() / NO_LOAD_SPEED) if qd.size else 0.0,
        foot_slip=slip,
        swing_load_max=swing_max,
        swing_drag_fraction=drag,
        foot_foot_contact=ff_events,
        torso_roll_per_step=tuple(rolls),
        steps_completed=steps,
        standing_at_end=standing,
        reach_margin=_finite_or_none(gait.reach_margin),
        reasons=tuple(reasons),
        footprint_error_max=footprint_max,
        footprints_missed=missed,
        corridor_deviation_max=corridor,
        **_tracking_error(gait, m.q, end),
    )


LEG_COLUMNS = slice(6, 18)
"""Columns of the leg joints (IDs 7..18) in ID order."""


def _tracking_error(gait: Gait, q: np.ndarray | None, end: int) -> dict[str, float | None]:
    """``tracking_error_rms`` / ``_max`` of the leg joints over the first ``end`` ticks (Verdict)."""
    if q is None or end < 1:
        return {"tracking_error_rms": None, "tracking_error_max": None}
    err = np.asarray(q[:end, LEG_COLUMNS], dtype=float) - np.asarray(gait.q[:end, LEG_COLUMNS], dtype=float)
    return {
        "tracking_error_rms": float(np.sqrt(np.mean(err * err))),
        "tracking_error_max": float(np.abs(err).max()),
    }
