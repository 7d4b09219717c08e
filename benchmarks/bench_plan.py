"""Speed of ``tuner.gait.plan``: the whole 20-step walk end to end (issue 2 target: < 50 ms, ≥ 200×).

Run: ``PYTHONPATH=. python benchmarks/bench_plan.py``. Prints wall time per plan (median of many),
simulated seconds of gait planned per wall second, and a breakdown: the preview recursion alone
and the first (uncached) plan that also solves the Riccati equation.
"""

from __future__ import annotations

import statistics
import time
from dataclasses import replace

import numpy as np

from tuner.gait import GaitParams, Walker, plan, preview


def _median_time(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    params = GaitParams()
    preview.gains.cache_clear()
    start = time.perf_counter()
    gait = plan(params)
    cold = time.perf_counter() - start
    warm = _median_time(lambda: plan(params), 30)
    g = preview.gains(params.zc, params.sample_time, params.qe, params.r, params.preview_time)
    ref = preview.pad_reference(gait.zmp_ref, g.horizon)
    recursion = _median_time(
        lambda: preview.track(ref, gait.t.shape[0], preview.PreviewState.at_rest(), g), 30
    )
    smooth = _median_time(lambda: plan(replace(params, swing_profile="smooth", hip_yaw="level")), 10)
    n = gait.t.shape[0]
    print(f"plan(GaitParams()): {gait.num_steps} steps, {gait.duration:.2f} s of gait, {n} samples")
    print(
        f"  warm (gains cached): {1000 * warm:.1f} ms -> {gait.duration / warm:.0f} s of gait per wall second"
        " (target < 50 ms, >= 200)"
    )
    print(f"  cold (solves the DARE): {1000 * cold:.1f} ms")
    print(f"  preview recursion alone: {1000 * recursion:.1f} ms ({1e6 * recursion / n:.2f} us/sample)")
    print(f"  smooth swing + level hips: {1000 * smooth:.1f} ms")
    # The endless walker computes a whole step at each boundary: that must fit well inside one 8 ms tick.
    walker, per_step, last = Walker(params), [], time.perf_counter()
    for i, _chunk in enumerate(walker.chunks()):
        now = time.perf_counter()
        per_step.append(now - last)
        if i == 200:
            break
        last = time.perf_counter()
    print(
        f"  endless walker, 200 steps: {1000 * statistics.median(per_step):.2f} ms per step (median), "
        f"{1000 * max(per_step[1:]):.2f} ms worst (one tick is {1000 * params.sample_time:.0f} ms)"
    )
    assert np.all(np.isfinite(gait.q))


if __name__ == "__main__":
    main()
