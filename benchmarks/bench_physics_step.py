"""Does the physics step change verdicts? Gaits × the 18-run perturbation set at 1, 2, 8/3 and 4 ms.

Why: a longer step — 8/3 ms (three physics steps per 8 ms control tick instead of four; the default
since issue 9's speed work) or 4 ms (two) — makes every run cheaper (issue 9 "Speed", issue 11 item 4),
but a verdict near the edge of stability is chaotic, so the question is not "is every verdict the
same" but "does the step flip more runs than the integration noise already does": the 1 ms runs (a
finer integration) and the 0.1 mm torso-CoM shift are the references for that noise.

For each gait (the default, the thesis' best trial open loop and with feed-forward + balance, a grid
of stride × period around the default, and one-parameter changes that put the default at the edge)
and each variant of :func:`~tuner.sim.robustness.perturbation_set` it runs ``simulate`` at each step
and prints, per gait, walked k of N at each step and the runs whose walked/fell differ from 2 ms; then
over all runs: the walked/fell agreement and the distance differences (median and largest, of the
runs that walked at both steps) and of the largest sideways deviation from the planned path (what the
corridor rule judges; of the runs upright at both) of each against 2 ms, and the CPU cost ratio.

Run: ``PYTHONPATH=. nice -n 10 python benchmarks/bench_physics_step.py [--quick | --edge]`` (``--quick``:
4 gaits; ``--edge``: only the edge gaits).
"""

from __future__ import annotations

import tuner  # noqa: F401  # isort: skip  (first: numpy then loads OpenBLAS single-threaded, as the CLI)

import dataclasses
import resource
import sys
from typing import Any

import numpy as np

from tuner.gait import GaitParams, plan
from tuner.sim import run
from tuner.sim.robustness import PoolRunner, perturbation_set, run_variants

STEPS = (0.002, 0.008 / 3, 0.004, 0.001, "chaos")
"""Physics steps compared (s), the reference (the previous default) first; "chaos" is the reference
step on every variant with its torso CoM 0.1 mm further forward (1 % of the profile's ±10 mm range):
how many verdicts a change far below any model uncertainty flips (the verdict's own noise)."""
CHAOS_SHIFT = 1e-4
"""Torso CoM shift of the "chaos" runs; m."""
GRID: list[dict[str, Any]] = [
    {"stride_length": stride, "step_period": period}
    for stride in (0.12, 0.15, 0.18, 0.2)
    for period in (0.4, 0.43, 0.5)
]
"""Gaits around the default (0.18 m × 0.43 s), shorter, longer, faster and slower, where verdicts start
to fail (the other parameters the default's: feed-forward and balance on)."""
EDGE: list[dict[str, Any]] = [
    {"balance": "off"},
    {"feedforward": "off"},
    {"balance_tilt_gain": 0.3},
    {"zmp_offset": 0.012},
    {"zmp_offset": 0.03},
    {"body_pitch": 0.2},
    {"com_offset": 0.006},
    {"ground_clearance": 0.01},
]
"""Changes of one default parameter that bring the default to the edge: some runs of the set fall
(where a longer step could flip a verdict, unlike in the middle of the stable region)."""


def _cpu() -> float:
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def _runs(params: GaitParams, step: float | str) -> tuple[list[tuple[bool, bool, float, float]], float]:
    """((walked, fell, distance, corridor deviation) per variant of the set, CPU seconds) at ``step``."""
    variants = perturbation_set()
    if step == "chaos":
        step = STEPS[0]
        variants = tuple(
            dataclasses.replace(
                v, torso_com_offset=(v.torso_com_offset[0] + CHAOS_SHIFT, *v.torso_com_offset[1:])
            )
            for v in variants
        )
    assert isinstance(step, float)
    run.PHYSICS_STEP = step  # read by simulate() at call time; the forked workers inherit it
    gait = plan(params)
    start = _cpu()
    verdicts = run_variants(PoolRunner(), gait, variants)
    assert verdicts is not None
    return [(v.walked, v.fell, v.distance, v.corridor_deviation_max) for v in verdicts], _cpu() - start


def _label(step: float | str) -> str:
    return f"2 ms, CoM +{1e3 * CHAOS_SHIFT:g} mm" if step == "chaos" else f"{1000 * step:.3g} ms"


def main() -> None:
    thesis = GaitParams.thesis_best_trial()
    gaits = [("default", GaitParams()), ("thesis best", thesis)]
    gaits += [("thesis ff+balance", dataclasses.replace(thesis, feedforward="on", balance="on"))]
    gaits += [(f"{g['stride_length']:.2f} m × {g['step_period']:.2f} s", GaitParams(**g)) for g in GRID]
    gaits += [(", ".join(f"{k} {v}" for k, v in g.items()), GaitParams(**g)) for g in EDGE]
    gaits = [(name, dataclasses.replace(p)) for name, p in gaits]
    if "--quick" in sys.argv[1:]:
        gaits = gaits[:4]
    elif "--edge" in sys.argv[1:]:
        gaits = gaits[-len(EDGE) :]
    outcomes: dict[float | str, list[tuple[bool, bool, float, float]]] = {s: [] for s in STEPS}
    cpu: dict[float | str, float] = dict.fromkeys(STEPS, 0.0)
    for name, params in gaits:
        line = [f"{name:>16}:"]
        per_step = {}
        for step in STEPS:
            runs, seconds = _runs(params, step)
            per_step[step] = runs
            outcomes[step] += runs
            cpu[step] += seconds
        ref = per_step[STEPS[0]]
        for step in STEPS:
            runs = per_step[step]
            flips = sum(a[:2] != b[:2] for a, b in zip(ref, runs, strict=True))
            walked = sum(r[0] for r in runs)
            line.append(
                f"{_label(step)} walked {walked:2d}/{len(runs)}" + (f" ({flips} differ)" if flips else "")
            )
        print("  ".join(line), flush=True)
    ref = outcomes[STEPS[0]]
    n = len(ref)
    print(f"over {len(gaits)} gaits × {n // len(gaits)} variants = {n} runs, against {1000 * STEPS[0]:g} ms:")
    for step in STEPS[1:]:
        runs = outcomes[step]
        walked_same = sum(a[0] == b[0] for a, b in zip(ref, runs, strict=True))
        fell_same = sum(a[1] == b[1] for a, b in zip(ref, runs, strict=True))
        both = [(a, b) for a, b in zip(ref, runs, strict=True) if a[0] and b[0]]
        distance = np.array([(a[2], b[2]) for a, b in both]).reshape(-1, 2)
        diff = np.abs(distance[:, 1] - distance[:, 0])
        rel = diff / np.maximum(np.abs(distance[:, 0]), 1e-9)
        upright = np.array([(a[3], b[3]) for a, b in zip(ref, runs, strict=True) if not (a[1] or b[1])])
        sideways = upright[:, 1] - upright[:, 0]
        print(
            f"  {_label(step)}: walked same on {walked_same}/{n}, fell same on {fell_same}/{n}; "
            f"distance of the {len(both)} runs walked at both: median |Δ| {1000 * np.median(diff):.1f} mm "
            f"({100 * np.median(rel):.2f} %), largest {1000 * diff.max():.1f} mm ({100 * rel.max():.1f} %); "
            f"corridor deviation of the {len(upright)} runs upright at both: "
            f"Δ mean {1000 * sideways.mean():+.1f} mm, "
            f"median |Δ| {1000 * np.median(np.abs(sideways)):.1f} mm, "
            f"largest {1000 * np.abs(sideways).max():.1f} mm; "
            f"CPU {cpu[STEPS[0]] / cpu[step]:.2f}× of {_label(STEPS[0])}"
        )


if __name__ == "__main__":
    main()
