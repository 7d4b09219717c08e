"""Search for a default gait that walks on every variant of the perturbation set (issue 3, item 6).

A small, seeded random search over the parameters the prototype found to matter (DESIGN.md §4:
double support, ZMP offset δ, body pitch θbp, CoM offset ν, swing height and profile, period,
stride). Each candidate is first screened on three variants (nominal and the two corners that fail
first: soft servos with the torso CoM 5 mm back on the slippery floor, stiff servos with it 5 mm
forward); survivors are judged by :func:`tuner.sim.evaluate_robustness` over the default 9-run set.
Ranked by runs walked, then by the worst run's torso roll (smaller = more margin), then by the worst
run's distance. Prints every candidate and the best parameter set as a ``GaitParams`` override dict.

Run: ``PYTHONPATH=. python tools/search_default_gait.py [candidates] [seed]`` (~1–3 s per candidate
on 2 cores), or ``... verify`` to check :data:`PROPOSAL` on the default set, on a wider set and
with each of its numbers moved by ±10 %.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time

import numpy as np

from tuner.gait import GaitParams, plan
from tuner.sim.robustness import evaluate_robustness, perturbation_set

DEG = math.pi / 180.0
SPACE = {
    "body_pitch": (12 * DEG, 25 * DEG),
    "double_support_ratio": (0.25, 0.4),
    "zmp_offset": (0.005, 0.02),
    "com_offset": (0.0, 0.008),
    "ground_clearance": (0.02, 0.035),
    "step_period": (0.5, 0.7),
    "stride_length": (0.07, 0.104),
}
CHOICES = {"swing_profile": ("thesis", "smooth"), "hip_yaw": ("zero", "level")}
FIXED = {"timing": "fixed"}


VARIANTS = perturbation_set()
SCREEN = (VARIANTS[0], VARIANTS[1], VARIANTS[-1])


def evaluate(overrides: dict) -> tuple[tuple[float, ...], str]:
    params = dataclasses.replace(GaitParams(), **FIXED, **overrides)
    gait = plan(params)
    if not gait.buildable:
        return (-1.0, 0.0, 0.0), "unbuildable"
    report = evaluate_robustness(gait, variants=SCREEN)
    if report.walked == len(SCREEN):
        report = evaluate_robustness(gait, nominal=None, variants=VARIANTS)
    verdicts = report.verdicts
    roll = max(max(v.torso_roll_per_step, default=math.pi) for v in verdicts)
    dist = min(v.distance / max(v.planned_distance, 1e-9) for v in verdicts)
    score = (float(report.walked) + (0.0 if report.total == len(VARIANTS) else -10.0), -roll, dist)
    fails = "; ".join(
        f"{var.name}: {ver.reasons[0]}"
        for var, ver in zip(report.variants, verdicts, strict=True)
        if not ver.walked
    )
    return (
        score,
        f"walked {report.walked}/{report.total}, worst roll {math.degrees(roll):.1f}°, "
        f"min dist {dist:.2f} | {fails}",
    )


def sample(rng: np.random.Generator) -> dict:
    out = {k: float(rng.uniform(lo, hi)) for k, (lo, hi) in SPACE.items()}
    out.update({k: str(rng.choice(v)) for k, v in CHOICES.items()})
    return out


PROPOSAL = {
    "timing": "fixed",
    "double_support_ratio": 0.3,
    "body_pitch": round(18 * DEG, 4),
    "zmp_offset": 0.014,
    "com_offset": 0.002,
    "ground_clearance": 0.028,
    "step_period": 0.62,
    "stride_length": 0.09,
    "swing_profile": "thesis",
    "hip_yaw": "level",
}
"""A round-numbered point in the middle of the cluster of candidates that walked 9 of 9."""


def verify(overrides: dict) -> None:
    """The proposal on the default set, on a wider set, and with each number moved ±10 %."""
    gait = plan(dataclasses.replace(GaitParams(), **overrides))
    print(gait.summary())
    print(evaluate_robustness(gait).describe())
    wide = perturbation_set(stiffness=(0.85, 1.15), friction=(0.6, 1.0), torso_com_mm=(-8.0, 8.0))
    print("wider set (kp ±15 %, μ 0.6, torso CoM ±8 mm):")
    print(evaluate_robustness(gait, variants=wide).describe())
    for key, value in overrides.items():
        if not isinstance(value, float):
            continue
        for factor in (0.9, 1.1):
            moved = {**overrides, key: value * factor}
            report = evaluate_robustness(plan(dataclasses.replace(GaitParams(), **moved)))
            print(f"  {key} × {factor}: walked {report.walked} of {report.total}", flush=True)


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
        score, text = evaluate(overrides)
        shown = {k: round(v, 4) if isinstance(v, float) else v for k, v in overrides.items()}
        print(f"[{i}] {time.perf_counter() - start:.1f}s {shown} -> {text}", flush=True)
        if best is None or score > best[0]:
            best = (score, overrides)
    print("best:", {**FIXED, **best[1]}, "score", best[0])


if __name__ == "__main__":
    main()
