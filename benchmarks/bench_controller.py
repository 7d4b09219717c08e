"""The per-tick controller (tuner/control.py): its cost, and what feed-forward and feedback buy.

Prints (DESIGN.md §9: ratios and counts, not timed tests):

1. the controller's cost per 8 ms tick with balance feedback on (CPU µs, and as a share of the
   0.5 ms target and of the 8 ms tick);
2. the default gait and the thesis' best trial over the perturbation set (18 runs), with the
   controller off / feed-forward only / feed-forward + balance: runs walked and the nominal run's
   leg-joint tracking error;
3. pushes at mid-stance (the middle of the single support nearest mid-walk, 0.1 s long), forward
   and lateral (to the left), on the nominal robot: the largest impulse of a ladder each mode
   survives, and whether 0.3 N·s forward / 0.2 N·s lateral are survived.

Run: ``PYTHONPATH=. python benchmarks/bench_controller.py`` (about 5 minutes on 2 cores).
"""

from __future__ import annotations

import tuner  # noqa: F401  # isort: skip  (first: numpy then loads OpenBLAS single-threaded, as the CLI)

import dataclasses
import os
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

import numpy as np

from tuner import darwin
from tuner.control import ImuReading
from tuner.gait import Gait, GaitParams, plan
from tuner.sim.model import ModelVariant, Push
from tuner.sim.robustness import evaluate_robustness
from tuner.sim.run import controller_for, simulate

MODES = {
    "off": {"feedforward": "off", "balance": "off"},
    "feed-forward": {"feedforward": "on", "balance": "off"},
    "ff + balance": {"feedforward": "on", "balance": "on"},
}
IMPULSES = (0.2, 0.3, 0.45, 0.6, 0.8, 1.0, 1.2, 1.5, 2.0)
"""The push ladder; N·s."""
PUSH_DURATION = 0.1
TARGETS = {"forward": 0.3, "lateral": 0.2}
"""The pushes issue 10 asks to survive; N·s."""


def controller_cost(ticks: int = 20_000) -> float:
    """CPU seconds per :meth:`Controller.step` with balance on (the closed loop's per-tick work)."""
    gait = plan(GaitParams(feedforward="on", balance="on"))
    ctrl = controller_for(gait, ModelVariant())
    rng = np.random.default_rng(0)
    readings = [
        ImuReading(rng.normal(0, 0.2, 3), np.array([0.0, 0.0, 1.0]) + rng.normal(0, 0.02, 3))
        for _ in range(256)
    ]
    n = ctrl.n
    start = time.process_time()
    for k in range(ticks):
        ctrl.step(k % n, readings[k % 256])
    return (time.process_time() - start) / ticks


def mid_stance(gait: Gait) -> float:
    """``Push.at`` of the middle of the single-support phase nearest mid-walk."""
    single = (np.asarray(gait.stance) != 0) & ~np.asarray(gait.double_support, dtype=bool)
    n = len(gait.t)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], single.astype(int), [0]])))
    phases = list(zip(edges[::2], edges[1::2], strict=True))
    start, stop = min(phases, key=lambda p: abs((p[0] + p[1]) / 2 - n / 2))
    return float((start + stop) / 2 / (n - 1))


def _push_walks(job: tuple[Gait, str, float]) -> bool:
    gait, axis, impulse = job
    force = (impulse / PUSH_DURATION, 0.0, 0.0) if axis == "forward" else (0.0, impulse / PUSH_DURATION, 0.0)
    variant = ModelVariant(push=Push(mid_stance(gait), force, PUSH_DURATION), name=f"{axis} {impulse}")
    return simulate(gait, variant).verdict.walked


def main() -> None:
    cost = controller_cost()
    print(
        f"controller step (balance on): {cost * 1e6:.1f} µs CPU per tick = {cost / 0.5e-3:.3f} of the "
        f"0.5 ms target, {cost / darwin.CONTROL_PERIOD:.4f} of the 8 ms tick"
    )
    gaits = {
        (name, mode): plan(dataclasses.replace(base, **mods))
        for name, base in (("default", GaitParams()), ("thesis best trial", GaitParams.thesis_best_trial()))
        for mode, mods in MODES.items()
    }
    print("\nperturbation set (18 runs): walked, nominal tracking error rms / max (leg joints)")
    for (name, mode), gait in gaits.items():
        report = evaluate_robustness(gait)
        nominal = report.verdicts[0]
        rms, peak = nominal.tracking_error_rms or 0.0, nominal.tracking_error_max or 0.0
        print(
            f"  {name:18s} {mode:13s} {report.walked:2d} of {report.total}"
            f"  tracking {np.degrees(rms):.2f}° / {np.degrees(peak):.2f}°",
            flush=True,
        )
    print("\npushes at mid-stance on the nominal robot (0.1 s): largest impulse of the ladder survived")
    jobs = [
        (gaits[(name, mode)], axis, impulse)
        for name in ("default", "thesis best trial")
        for mode in MODES
        for axis in TARGETS
        for impulse in IMPULSES
    ]
    with ProcessPoolExecutor(max_workers=os.cpu_count() or 1, mp_context=get_context("fork")) as pool:
        walked = dict(zip(jobs, pool.map(_push_walks, jobs), strict=True))
    for name in ("default", "thesis best trial"):
        for mode in MODES:
            parts = []
            for axis, target in TARGETS.items():
                ladder = [walked[(gaits[(name, mode)], axis, i)] for i in IMPULSES]
                survived = [i for i, ok in zip(IMPULSES, ladder, strict=True) if ok]
                best = max(survived, default=0.0)
                target_ok = walked[(gaits[(name, mode)], axis, target)]
                parts.append(
                    f"{axis} {target} N·s {'survived' if target_ok else 'FELL'}, ladder max {best:.2f} N·s"
                    f" ({''.join('+' if ok else '-' for ok in ladder)})"
                )
            print(f"  {name:18s} {mode:13s} " + "; ".join(parts), flush=True)


if __name__ == "__main__":
    main()
