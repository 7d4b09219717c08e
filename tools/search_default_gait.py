"""Search for a default gait that walks on every variant of the perturbation set (issue 3, item 6).

A small, seeded random search over the parameters the prototype found to matter (DESIGN.md §4:
double support, ZMP offset δ, body pitch θbp, CoM offset ν, swing height and profile, period,
stride) and those that set the swing leg's joint speed (swing fraction α, knee flexion θkf). A
candidate whose planned peak joint speed exceeds :data:`MAX_SPEED_FRACTION` of the MX-28 no-load
speed is rejected before any simulation: the deploy path refuses it. The rest are first screened
on three variants (nominal, the lateral push and the last draw of the set); survivors are judged
over the default set (18 runs) — both through :mod:`tuner.evaluation`, the path the CLI and the
tuner judge gaits on.
Ranked by runs walked, then by the worst run's swing drag (the share of a single support with the
swing foot loaded; the sim fails a run above 25 %, and within the speed limit this is what fails
first), then by the worst run's torso roll, then by the worst run's distance. Prints every
candidate and the best parameter set as a ``GaitParams`` override dict.

Run: ``PYTHONPATH=. python tools/search_default_gait.py [candidates] [seed]`` (~1–3 s per candidate
on 2 cores, ~10 s for one that reaches the 9-run set), or ``... verify`` to check :data:`PROPOSAL`:
planned peak speed per joint, the default set, the nominal run, a larger set, and each of its numbers
moved by ±10 % (runs walked, worst drag, peak speed against the limit).
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time

import numpy as np

from tuner.darwin import JOINT_NAMES, NO_LOAD_SPEED
from tuner.evaluation import Evaluator, evaluate
from tuner.gait import Gait, GaitParams, plan
from tuner.sim.robustness import RobustnessReport, perturbation_set

DEG = math.pi / 180.0
SPACE = {
    "body_pitch": (16 * DEG, 25 * DEG),
    "double_support_ratio": (0.1, 0.2),
    "zmp_offset": (0.015, 0.026),
    "com_offset": (-0.002, 0.006),
    "ground_clearance": (0.019, 0.025),
    "swing_fraction": (0.22, 0.3),
    "knee_flexion": (44 * DEG, 56 * DEG),
    "step_period": (0.8, 0.95),
    "stride_length": (0.08, 0.104),
}
# Within the speed limit the "smooth" profile needs α ≈ 0.5 and then lifts too slowly: the sagging
# stance leg lets the swing foot scuff through single support and the robot falls sideways (0 of 3
# screened runs in every trial), so only the thesis profile is searched.
CHOICES = {"swing_profile": ("thesis",), "hip_yaw": ("zero", "level")}
FIXED = {"timing": "fixed"}
MAX_SPEED_FRACTION = 0.9
"""Planned peak joint speed allowed, as a fraction of the MX-28 no-load speed: the deploy path
(tuner.robot.checks, ``speed_fraction``) refuses a gait whose per-tick change is larger."""


VARIANTS = perturbation_set()
SCREEN = (VARIANTS[0], VARIANTS[1], VARIANTS[-1])
SCREENING = Evaluator(perturbation_set=lambda _base: SCREEN)
FULL = Evaluator()


def joint_speeds(gait: Gait) -> np.ndarray:
    """Planned peak speed of each joint over the whole plan (finite differences per tick); rad/s."""
    return np.abs(np.diff(gait.q, axis=0)).max(axis=0) / gait.params.sample_time


def score(overrides: dict) -> tuple[tuple[float, ...], str]:
    params = dataclasses.replace(GaitParams(), **FIXED, **overrides)
    gait = plan(params)
    if not gait.buildable:
        return (-30.0,), "unbuildable"
    speeds = joint_speeds(gait)
    if speeds.max() > MAX_SPEED_FRACTION * NO_LOAD_SPEED:
        worst = int(np.argmax(speeds))
        return (
            (-20.0,),
            f"too fast: {JOINT_NAMES[worst]} {speeds[worst]:.2f} rad/s planned "
            f"(> {MAX_SPEED_FRACTION:g} × {NO_LOAD_SPEED} rad/s)",
        )
    screened = SCREENING.evaluate(gait, robust=True)
    report = _report(screened.robustness, screened.error)
    if report.walked == len(SCREEN):
        assert screened.verdict is not None
        report = FULL.robustness(gait, screened.verdict)
    verdicts = report.verdicts
    roll = max(max(v.torso_roll_per_step, default=math.pi) for v in verdicts)
    dist = min(v.distance / max(v.planned_distance, 1e-9) for v in verdicts)
    drag = max(v.swing_drag_fraction for v in verdicts)
    value = (float(report.walked) + (0.0 if report.total == len(VARIANTS) else -10.0), -drag, -roll, dist)
    fails = "; ".join(
        f"{var.name}: {ver.reasons[0]}"
        for var, ver in zip(report.variants, verdicts, strict=True)
        if not ver.walked
    )
    return (
        value,
        f"walked {report.walked}/{report.total}, worst drag {drag:.0%}, "
        f"worst roll {math.degrees(roll):.1f}°, min dist {dist:.2f}, peak speed {speeds.max():.2f} rad/s"
        f" | {fails}",
    )


def _report(report: RobustnessReport | None, error: str | None) -> RobustnessReport:
    if report is None:
        raise SystemExit(f"the simulation failed: {error}")
    return report


def sample(rng: np.random.Generator) -> dict:
    out = {k: float(rng.uniform(lo, hi)) for k, (lo, hi) in SPACE.items()}
    out.update({k: str(rng.choice(v)) for k, v in CHOICES.items()})
    return out


PROPOSAL = {
    "timing": "fixed",
    "double_support_ratio": 0.13,
    "body_pitch": 19 * DEG,
    "zmp_offset": 0.023,
    "com_offset": 0.001,
    "ground_clearance": 0.022,
    "swing_fraction": 0.25,
    "knee_flexion": 50 * DEG,
    "step_period": 0.9,
    "stride_length": 0.09,
    "swing_profile": "thesis",
    "hip_yaw": "level",
}
"""A round-numbered 9-of-9 candidate within the speed limit (body pitch 18°–22° all walked 9 of 9 with
the other numbers held; 23° walked 2 of 9)."""


def speed_report(gait: Gait) -> str:
    """Planned peak speed of every joint that moves faster than 1 rad/s, and the verdict on the limit."""
    speeds = joint_speeds(gait)
    limit = MAX_SPEED_FRACTION * NO_LOAD_SPEED
    worst = ", ".join(f"{JOINT_NAMES[i]} {speeds[i]:.2f}" for i in np.argsort(-speeds) if speeds[i] > 1.0)
    verdict = "within" if speeds.max() <= limit else "ABOVE"
    return f"planned peak joint speed (rad/s): {worst}; {verdict} the limit {limit:.2f} rad/s"


def verify(overrides: dict) -> None:
    """The proposal on the default set, on a larger set, and with each number moved ±10 %."""
    gait = plan(dataclasses.replace(GaitParams(), **overrides))
    print(gait.summary())
    print(speed_report(gait))
    judged = evaluate(gait, robust=True)
    print(_report(judged.robustness, judged.error).describe())
    assert judged.verdict is not None
    print(judged.verdict.describe())
    wide = Evaluator(perturbation_set=lambda base: perturbation_set(runs=36, seed=1, base=base))
    print("a larger set (36 runs, other draws from the profile's ranges):")
    wider = wide.evaluate(gait, robust=True)
    print(_report(wider.robustness, wider.error).describe())
    limit = MAX_SPEED_FRACTION * NO_LOAD_SPEED
    for key, value in overrides.items():
        if not isinstance(value, float):
            continue
        for factor in (0.9, 1.1):
            moved = plan(dataclasses.replace(GaitParams(), **{**overrides, key: value * factor}))
            moved_eval = evaluate(moved, robust=True)
            report = _report(moved_eval.robustness, moved_eval.error)
            drag = max(v.swing_drag_fraction for v in report.verdicts)
            peak = joint_speeds(moved).max()
            print(
                f"  {key} × {factor}: walked {report.walked} of {report.total}, worst drag {drag:.0%}, "
                f"peak speed {peak:.2f} rad/s{'' if peak <= limit else ' (above the limit)'}",
                flush=True,
            )


def main() -> None:
    if sys.argv[1:2] == ["verify"]:
        verify(PROPOSAL)
        return
    count = int(sys.argv[1]) if len(sys.argv) > 1 else 40
    rng = np.random.default_rng(int(sys.argv[2]) if len(sys.argv) > 2 else 0)
    best = None
    for i in range(count):
        overrides = sample(rng)
        start = time.perf_counter()
        value, text = score(overrides)
        shown = {k: round(v, 4) if isinstance(v, float) else v for k, v in overrides.items()}
        print(f"[{i}] {time.perf_counter() - start:.1f}s {shown} -> {text}", flush=True)
        if best is None or value > best[0]:
            best = (value, overrides)
    print("best:", {**FIXED, **best[1]}, "score", best[0])


if __name__ == "__main__":
    main()
