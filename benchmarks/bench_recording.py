"""Cost of recording trials, against the cost of the trials themselves (target: ≤ 10 % slower).

Run: ``PYTHONPATH=. python benchmarks/bench_recording.py [num_steps]`` (default: the 20-step gait).

Prints, for one trial: plan and simulate times; how long ``log_trial`` blocks its caller (it only
queues the trial); the writer's own time per trial (``log_trial`` + ``flush``: converting, compressing,
writing); and the file size. Then the figure that matters to the UI: a loop of re-evaluations
(plan + simulate, as the UI's worker runs them) with and without logging each one, and the slowdown.
Times are the best of 3.
"""

from __future__ import annotations

import tuner  # noqa: F401  # isort: skip  (first: numpy then loads OpenBLAS single-threaded, as the CLI)

import os
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

LOOP_TRIALS = 4


def best(fn: Callable[[], object], repeats: int = 3) -> tuple[float, object]:
    """Shortest wall time of ``repeats`` calls (s), and the last call's value."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        value = fn()
        times.append(time.perf_counter() - t0)
    return min(times), value


def _clocks(fn: Callable[[], object]) -> tuple[float, float]:
    """Wall time and process CPU time (all threads) of one call; s."""
    wall, cpu = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - wall, time.process_time() - cpu


def main(num_steps: int = 20) -> None:
    from tuner.gait import GaitParams, plan
    from tuner.recording import Recording
    from tuner.sim import simulate

    params = GaitParams(num_steps=num_steps)
    t_plan, gait = best(lambda: plan(params))
    t_sim, result = best(lambda: simulate(gait))
    trial = t_plan + t_sim

    def evaluate(rec: Recording | None) -> None:
        for _ in range(LOOP_TRIALS):
            res = simulate(plan(params))
            if rec is not None:
                rec.log_trial(res)

    with tempfile.TemporaryDirectory() as tmp:
        with Recording(Path(tmp) / "bench.rrd") as rec:
            rec.log_trial(result)
            rec.flush()  # the first trial of a session also builds the robot's shapes
            t_call, _ = best(lambda: rec.log_trial(result))
            rec.flush()
            t_write, _ = best(lambda: (rec.log_trial(result), rec.flush()))
            size_mb = (Path(tmp) / "bench.rrd").stat().st_size / 1e6 / 7
        # Interleaved, best of 5, wall and CPU (all threads) time: other processes on a shared
        # machine disturb wall time far more than CPU time.
        plain, logged = [], []
        with Recording(Path(tmp) / "loop.rrd") as rec:
            for _ in range(5):
                plain.append(_clocks(lambda: evaluate(None)))
                logged.append(_clocks(lambda: (evaluate(rec), rec.flush())))
    (wall_plain, cpu_plain), (wall_logged, cpu_logged) = np.min(plain, axis=0), np.min(logged, axis=0)

    ms = 1e3
    print(f"gait: {num_steps} steps, {gait.duration:.2f} s walked, {len(result.t)} sim ticks")
    print(f"one trial: plan {t_plan * ms:.0f} ms + simulate {t_sim * ms:.0f} ms = {trial * ms:.0f} ms")
    print(f"log_trial blocks its caller for {t_call * ms:.2f} ms (ratio {t_call / trial:.4f})")
    print(f"the writer takes {t_write * ms:.1f} ms per trial (ratio {t_write / trial:.3f})")
    print(f"file size: {size_mb:.2f} MB per trial")
    print(f"{LOOP_TRIALS} re-evaluations back to back, unrecorded -> recorded (last flush included):")
    slowdown = wall_logged / wall_plain - 1
    print(f"  wall {wall_plain * ms:.0f} -> {wall_logged * ms:.0f} ms: slowdown {slowdown:+.3f}")
    print(f"  CPU  {cpu_plain * ms:.0f} -> {cpu_logged * ms:.0f} ms: extra {cpu_logged / cpu_plain - 1:+.3f}")
    print("  target: slowdown <= 0.10")


if __name__ == "__main__":
    main(*(int(a) for a in sys.argv[1:2]))
