"""Speed of simulate() and of the perturbation set (issue 3, "Speed"): ratios, not timed tests.

Prints, for the 20-step default walk: simulated seconds per wall second of ``simulate`` with every
per-tick measurement and the verdict, beside the bare ``mj_step`` rate of the same model replaying
the same targets (no measurements) — both on one core; the median CPU time of ``simulate`` against
the browser tuner's budget (:data:`SIMULATE_BUDGET`), with the part of it spent inside ``mj_step``
(interleaved runs); then the wall time of the 18-run perturbation set (``evaluate_robustness``) using
both cores, and of its 17 perturbed runs with the nominal already simulated (the UI's case) through
each runner: threads, a forked pool, the web server's low-priority children; and the cost of
the MX-28 servo model (issue 9) as a ratio to a bare position servo.
The machine is shared: the one-core figures use this process's CPU time
(``time.process_time``), so other processes distort the ratio less; the two-core figure is wall time
(printed with the load average, and with the CPU seconds of all processes involved, halved: the wall
time on two free cores). Each is the best of a few repeats, except the budget line (median).
Run: ``PYTHONPATH=. python benchmarks/bench_sim.py ['{"stride_length": 0.09, ...}']`` (an optional
JSON dict of GaitParams overrides; a gait that falls early makes short, flattering runs).
"""

from __future__ import annotations

import tuner  # noqa: F401  # isort: skip  (first: numpy then loads OpenBLAS single-threaded, as the CLI)

import copy
import json
import os
import resource
import sys
import time

import mujoco
import numpy as np

from tuner.gait import GaitParams, plan
from tuner.sim import run
from tuner.sim.model import ModelVariant
from tuner.sim.robustness import PoolRunner, ThreadRunner, evaluate_robustness, perturbation_set, run_variants
from tuner.sim.variant_runner import ChildProcessRunner

REPEATS = 3
MEDIAN_RUNS = 5
SIMULATE_BUDGET = 0.33
"""CPU seconds simulate() of the default walk may take: with planning, transfer and rendering the
browser shows a new verdict within 0.5 s of a slider release (about 60x real time)."""


def _best(fn, clock=time.process_time) -> float:
    times = []
    for _ in range(REPEATS):
        start = clock()
        fn()
        times.append(clock() - start)
    return min(times)


def _cpu(child: ChildProcessRunner) -> float:
    """CPU seconds of this process (all threads), of its waited-for children (pool workers) and of the
    live robustness children: what the set costs, whichever runner ran it."""
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    total = own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime
    for proc in child._procs:
        if proc.poll() is None:
            with open(f"/proc/{proc.pid}/stat") as fh:
                fields = fh.read().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return total


def _median_with_physics(fn) -> tuple[float, float]:
    """Median CPU time of ``fn()`` over :data:`MEDIAN_RUNS` runs, and the median CPU time spent inside
    ``mujoco.mj_step`` in as many runs interleaved with them (``mj_step`` wrapped by a timer, which
    is left out of the first figure)."""
    step = mujoco.mj_step
    inside = [0.0]

    def timed_step(*args, **kwargs) -> None:
        start = time.process_time()
        step(*args, **kwargs)
        inside[0] += time.process_time() - start

    totals, physics = [], []
    for _ in range(MEDIAN_RUNS):
        start = time.process_time()
        fn()
        totals.append(time.process_time() - start)
        inside[0] = 0.0
        mujoco.mj_step = timed_step
        try:
            fn()
        finally:
            mujoco.mj_step = step
        physics.append(inside[0])
    return float(np.median(totals)), float(np.median(physics))


def _replay(gait, model, robot, commands) -> float:
    """The same settle + walk + hold as simulate(), only ctrl writes and mj_step; returns simulated s."""
    data = mujoco.MjData(model)
    data.qpos[:] = run._initial_qpos(robot, gait)
    data.ctrl[:] = commands[0]
    mujoco.mj_forward(model, data)
    settle = round(run.SETTLE_TIME / model.opt.timestep)
    mujoco.mj_step(model, data, nstep=settle)
    nstep = round(gait.params.sample_time / model.opt.timestep)
    for q in commands:
        data.ctrl[:] = q
        mujoco.mj_step(model, data, nstep=nstep)
    return (settle + nstep * len(commands)) * model.opt.timestep


def _servo_vs_bare(gait, robot) -> tuple[float, float, float]:
    """(simulated s, CPU s of the MX-28 model, CPU s of a bare position servo) replaying the walk.

    The MX-28 model: per-joint P terms clipped at the full-duty torque, back-EMF damping, Coulomb
    friction (frictionloss: extra constraint rows), armature, goals quantised to ticks and delayed one
    bus tick (:func:`tuner.sim.run.servo_commands`, precomputed). The bare servo: the same model without
    friction, fed the raw goals — what a plain ``<position>`` actuator and ``mj_step`` cost."""
    n = len(gait.q) + round(run.HOLD_TIME / gait.params.sample_time)
    commands = run.servo_commands(gait.q, n, ModelVariant().delay_ticks)
    raw = np.asarray(gait.q)[np.minimum(np.arange(n), len(gait.q) - 1)]
    bare = copy.copy(robot.open_loop_model)
    bare.dof_frictionloss[:] = 0.0
    simulated = _replay(gait, robot.open_loop_model, robot, commands)
    servo = _best(lambda: _replay(gait, robot.open_loop_model, robot, commands))
    plain = _best(lambda: _replay(gait, bare, robot, raw))
    return simulated, servo, plain


def main() -> None:
    overrides = json.loads(sys.argv[1]) if len(sys.argv) > 1 else {}
    gait = plan(GaitParams.from_dict(overrides))
    robot = run.stepped_robot(ModelVariant(), gait.params.sample_time)  # what simulate() steps
    result = run.simulate(gait)  # warm up (model load, caches)
    simulated = run.SETTLE_TIME + (result.t[-1] - result.t[0]) + gait.params.sample_time
    print(
        f"default walk: {gait.num_steps} steps, {simulated:.2f} s simulated (settle + walk + hold), "
        f"{len(result.t)} ticks; walked={result.verdict.walked}"
    )
    wall_full = _best(lambda: run.simulate(gait))
    wall_plan_free = _best(lambda: run.simulate(gait, planned_torque_peak=0.0))
    wall_inverse = _best(lambda: run.planned_torque(gait))
    bare_sim, wall_bare, wall_plain = _servo_vs_bare(gait, robot)
    steps = bare_sim / robot.model.opt.timestep
    print(
        f"  mj_step replay, MX-28 servo model:  {bare_sim / wall_bare:6.1f}x real time "
        f"({steps / wall_bare:,.0f} steps/s at {1000 * robot.model.opt.timestep:g} ms)"
    )
    print(
        f"  MX-28 servo model / bare position servo (mj_step, no friction, raw goals): "
        f"{wall_bare / wall_plain:.2f}x (target <= 1.3x)"
    )
    print(
        f"  simulate, all per-tick measurements: {simulated / wall_plan_free:6.1f}x real time "
        f"({wall_plan_free:.3f} s CPU)"
    )
    print(
        f"  simulate + planned inverse dynamics: {simulated / wall_full:6.1f}x real time "
        f"({wall_full:.3f} s CPU; inverse dynamics alone {wall_inverse:.3f} s)"
    )
    print(f"  measurement overhead: {100 * (wall_plan_free / wall_bare - 1):.0f} % over bare physics")
    cpu, physics = _median_with_physics(lambda: run.simulate(gait))
    print(
        f"  simulate CPU, median of {MEDIAN_RUNS}: {cpu:.3f} s (budget {SIMULATE_BUDGET:.2f} s: "
        f"{'within' if cpu <= SIMULATE_BUDGET else 'OVER'}); of it inside mj_step {physics:.3f} s"
    )

    variants = perturbation_set()
    nominal = run.simulate(gait)
    report = evaluate_robustness(gait, nominal=nominal, variants=variants)
    wall_set = _best(lambda: evaluate_robustness(gait, variants=variants), clock=time.perf_counter)
    print(
        f"perturbation set of {len(variants)} runs (walked {report.walked} of {report.total}), both cores: "
        f"{wall_set:.2f} s wall with the nominal run; load average {os.getloadavg()[0]:.1f}"
    )
    rest, peak = variants[1:], nominal.verdict.peak_torque_frac_planned
    child = ChildProcessRunner()
    child.start()
    run_variants(child, gait, rest[:2], planned_torque_peak=peak)  # every child: imports, model compile
    print(f"  the {len(rest)} other runs with the nominal already simulated (the UI's case):")
    for name, runner in (
        ("threads (ThreadRunner, the default)", ThreadRunner()),
        ("forked pool (PoolRunner)", PoolRunner()),
        ("the UI's children, nice 19, one per core", child),
    ):
        timings = []
        for _ in range(REPEATS):
            start, cpu = time.perf_counter(), _cpu(child)
            run_variants(runner, gait, rest, planned_torque_peak=peak)
            timings.append((time.perf_counter() - start, _cpu(child) - cpu))
        wall, cpu = min(timings)
        print(
            f"    {name:<42} {wall:.2f} s wall (target <= 2 s), {cpu:.2f} s CPU: {cpu / 2:.2f} s on two "
            f"free cores; load average {os.getloadavg()[0]:.1f}"
        )
    child.close()


if __name__ == "__main__":
    main()
