"""Speed of ``tuner.gait.plan``: the whole 20-step walk end to end (issue 11: ≥ 2000 gait-s per wall-s).

Run: ``PYTHONPATH=. python benchmarks/bench_plan.py``. Prints, per gait, the time per plan (median of
many, wall clock and this process' CPU time: on a shared machine the wall clock also counts the
time other processes hold the cores, the CPU time does not), the seconds of gait planned per
second, the first (uncached) plan that also solves the Riccati equation, the preview recursion
alone, the endless walker's cost per step, and the planned peak joint speed of each swing profile
against 0.9 × the MX-28 no-load speed (issue 10).
"""

from __future__ import annotations

import tuner  # noqa: F401  # isort: skip  (first: numpy then loads OpenBLAS single-threaded, as the CLI)

import statistics
import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from tuner import darwin
from tuner.gait import GaitParams, Walker, plan, preview, swing


def _median_time(fn: Callable[[], object], repeat: int) -> tuple[float, float]:
    """Median wall and CPU seconds of ``fn``."""
    wall, cpu = [], []
    for _ in range(repeat):
        w, c = time.perf_counter(), time.process_time()
        fn()
        cpu.append(time.process_time() - c)
        wall.append(time.perf_counter() - w)
    return statistics.median(wall), statistics.median(cpu)


def _peak_speed(params: GaitParams) -> tuple[float, str]:
    gait = plan(params)
    speed = np.abs(np.diff(gait.q, axis=0)).max(axis=0) / params.sample_time
    return float(speed.max()), darwin.JOINT_NAMES[int(speed.argmax())]


def main() -> None:
    params = GaitParams()
    preview.gains.cache_clear()
    start = time.perf_counter()
    gait = plan(params)
    cold = time.perf_counter() - start
    n = gait.t.shape[0]
    print(f"plan(GaitParams()): {gait.num_steps} steps, {gait.duration:.2f} s of gait, {n} samples")
    print(f"  cold (solves the DARE): {1000 * cold:.1f} ms")
    for name, p in (
        ("default", params),
        ("thesis trial", GaitParams.thesis_best_trial()),
        (
            "default, thesis swing + zero hip yaw (issue 11's default)",
            replace(params, swing_profile="thesis", hip_yaw="zero"),
        ),
    ):
        duration = plan(p).duration
        wall, cpu = _median_time(lambda p=p: plan(p), 30)
        print(
            f"  {name}: {1000 * wall:.1f} ms wall, {1000 * cpu:.1f} ms CPU -> {duration / wall:.0f} s of "
            f"gait per wall second ({duration / cpu:.0f} per CPU second; target >= 2000)"
        )
    g = preview.gains(params.zc, params.sample_time, params.qe, params.r, params.preview_time)
    ref = preview.pad_reference(gait.zmp_ref, g.horizon)
    recursion, _ = _median_time(lambda: preview.track(ref, n, preview.PreviewState.at_rest(), g), 30)
    print(f"  preview recursion alone: {1000 * recursion:.1f} ms ({1e6 * recursion / n:.2f} us/sample)")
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
    print(f"planned peak joint speed (limit {swing.MAX_JOINT_SPEED:.2f} rad/s = 0.9 x no-load):")
    for name, p in (("default", params), ("thesis trial", GaitParams.thesis_best_trial())):
        cells = []
        for profile in swing.PROFILES:
            peak, joint = _peak_speed(replace(p, swing_profile=profile))
            cells.append(f"{profile} {peak:.2f} ({joint})")
        print(f"  {name}: " + ", ".join(cells))
    assert np.all(np.isfinite(gait.q))


if __name__ == "__main__":
    main()
