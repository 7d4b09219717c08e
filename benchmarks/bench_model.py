"""Raw ``mj_step`` rate of the DARwIn-OP model on one core (DESIGN.md §9: ratios, not timed tests).

Prints steps per second and simulated seconds per wall second for the robot standing in
``walk_ready`` (both soles in contact) and lying on the floor after a push, at the model's own
timestep and at 1 ms, per wall second and per CPU second.
Run: ``PYTHONPATH=. python benchmarks/bench_model.py``.
"""

from __future__ import annotations

import tuner  # noqa: F401  # isort: skip  (first: numpy then loads OpenBLAS single-threaded, as the CLI)

import time

import mujoco

from tuner import darwin
from tuner.sim.model import load_model


def _rate(model: mujoco.MjModel, data: mujoco.MjData, steps: int) -> tuple[float, float]:
    """Steps per wall second and per CPU second (the latter is robust to other jobs on the machine)."""
    wall, cpu = time.perf_counter(), time.process_time()
    mujoco.mj_step(model, data, nstep=steps)
    return steps / (time.perf_counter() - wall), steps / (time.process_time() - cpu)


def main() -> None:
    for timestep in (None, 0.001):
        model = load_model()
        if timestep is not None:
            model.opt.timestep = timestep
        dt = model.opt.timestep
        data = mujoco.MjData(model)
        mujoco.mj_resetDataKeyframe(model, data, model.key(darwin.WALK_READY_KEY).id)
        mujoco.mj_step(model, data, nstep=200)
        standing = _rate(model, data, 20_000)
        data.qvel[0] = 1.5  # push it over
        mujoco.mj_step(model, data, nstep=round(1.0 / dt))
        lying = _rate(model, data, 20_000)
        for label, (wall, cpu) in (("standing", standing), ("fallen", lying)):
            print(
                f"dt={dt * 1e3:.0f} ms {label:9s} {wall / 1e3:5.1f} k steps/s = {wall * dt:5.1f}x real time"
                f" (per CPU second: {cpu / 1e3:5.1f} k = {cpu * dt:5.1f}x)"
            )


if __name__ == "__main__":
    main()
