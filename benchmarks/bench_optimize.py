"""Evaluations per minute of the optimiser against the old default-gait search (issue 11 item 4).

One evaluation = a candidate that walks judged to the end: plan, the plan checks, the nominal run and
the whole perturbation set (the expensive case; a candidate that fails stops earlier in both). Both
ways are measured in one run on the same walking candidates:

* **old** — ``tools/search_default_gait.py``'s ``score()`` as it was before ``optimize`` replaced it
  (git history): plan, the joint-speed check, a 3-variant screen (nominal + two corners) through an
  ``Evaluator`` with the default forked :class:`~tuner.sim.robustness.PoolRunner` (every core), then
  the 17 perturbed runs again through a second ``Evaluator`` — 20 runs per walking candidate, one
  candidate at a time;
* **new** — :class:`tuner.optimize.CandidateJudge` (the optimiser's evaluation: the planned inverse
  dynamics once, 18 runs serially in the process, hardest first, stopping at the first failure) in as
  many study worker processes as there are cores, which is how ``optimize --workers N`` runs.

It prints the rate of each, their ratio (target ≥ 3×), where one evaluation's time goes, and
whether the verdicts of both ways are identical. The old way runs as the tool ran: on the physics step
of its day (:data:`OLD_PHYSICS_STEP`, 2 ms) through a forked pool; when ``simulate``'s step
(:data:`tuner.sim.run.PHYSICS_STEP`) differs, the verdicts of the two ways are not compared bit for
bit (``benchmarks/bench_physics_step.py`` compares the steps' verdicts over gaits × the set). The
machine is shared: wall times, with the load average printed.

``--old-tool`` also runs the search tool itself as it was when issue 11 was filed (:data:`OLD_TOOL_COMMIT`,
import tuner  # noqa: F401  # isort: skip  (first: numpy then loads OpenBLAS single-threaded, as the CLI)

from git history: its own simulation, model and 9-run set), the literal "today's search tool" of the
target, and prints the optimiser's rate against it.

It also prints the **physics ceiling**: the ``mj_step`` time of one evaluation (measured in the
1-worker run), and the rate the optimiser would reach if nothing but MuJoCo's step ran and every core
were busy — the most any Python speed-up can give on this simulation. ``--physics-step S`` runs the
optimiser's way on another physics step (s; e.g. 0.004), to see what a coarser step would buy.

``--mix N`` also compares both ways on N seeded candidates of ``docs/space.toml`` (what a search
meets: most fail at the plan checks or in the first runs).

By default both ways judge every run of the set whatever the verdicts — the cost of a candidate that
walks them all, which no candidate on the 18-run set does yet (:data:`FULL_SET`); ``--early`` keeps
each way's early stops (the old screen, the optimiser's first failure).

Run: ``PYTHONPATH=. python benchmarks/bench_optimize.py [--early] [--old-tool] [--mix 8] [--physics-step S]``
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import multiprocessing
import os
import resource
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from tuner.darwin import NO_LOAD_SPEED
from tuner.evaluation import Evaluator
from tuner.gait import GaitParams, plan
from tuner.optimize import CandidateJudge, SearchSpace
from tuner.sim import run
from tuner.sim.robustness import PoolRunner, perturbation_set

CANDIDATES: tuple[dict[str, Any], ...] = (
    {},
    {"stride_length": 0.11, "step_period": 0.85},
    {"stride_length": 0.12, "step_period": 0.9},
    {"stride_length": 0.105, "step_period": 0.8},
)
"""Candidates on the default 20-step walk; the first three walk 9 of 9 (every evaluation runs the whole
set), the last walks the nominal run and fails the first perturbed one (each way stops as it did)."""


FULL_SET = True
"""Both ways judge every run of the set, as for a candidate that walks them all (the case the ≥ 3×
target is about; no candidate on the 18-run set walks every run yet); ``--early`` keeps each way's
own early stops (the screen; the first failure)."""
OLD_PHYSICS_STEP = 0.002
"""The physics step the old search tool's runs had (the model's 2 ms, before issue 11 item 4); s."""

Verdicts = dict[str, str]
"""The runs a way judged: variant name -> the verdict as JSON (compared between the ways)."""


def old_score(params: GaitParams) -> Verdicts:
    """The old search's ``score()`` (tools/search_default_gait.py before optimize replaced it), on the
    physics of its day (:data:`OLD_PHYSICS_STEP`) with its forked pool."""
    step, run.PHYSICS_STEP = run.PHYSICS_STEP, OLD_PHYSICS_STEP  # forked workers inherit it
    try:
        return _old_score(params, FULL_SET)
    finally:
        run.PHYSICS_STEP = step


def _old_score(params: GaitParams, full_set: bool) -> Verdicts:
    variants = perturbation_set()
    screen = (variants[0], variants[1], variants[-1])
    gait = plan(params)
    if not gait.buildable:
        return {}
    speeds = np.abs(np.diff(gait.q, axis=0)).max(axis=0) / gait.params.sample_time
    if speeds.max() > 0.9 * NO_LOAD_SPEED:
        return {}
    screened = Evaluator(perturbation_set=lambda _base: screen, runner=PoolRunner()).evaluate(
        gait, robust=True
    )
    assert screened.robustness is not None and screened.verdict is not None
    report = screened.robustness
    if full_set or report.walked == len(screen):
        report = Evaluator(runner=PoolRunner()).robustness(gait, screened.verdict)
    return {
        var.name: json.dumps(ver.to_dict(), sort_keys=True)
        for var, ver in zip(report.variants, report.verdicts, strict=True)
    }


class _EveryRun(Evaluator):
    """An :class:`Evaluator` that never stops at a failure: the optimiser's evaluation of a candidate
    that walks every run (its cost), whatever the runs' verdicts."""

    def evaluate(self, candidate, **kwargs):  # type: ignore[no-untyped-def]
        return super().evaluate(candidate, **{**kwargs, "stop_at_first_failure": False})


def _judge() -> CandidateJudge:
    return (
        CandidateJudge("speed", evaluator=_EveryRun(runner=PoolRunner(1))) if FULL_SET else CandidateJudge()
    )


def new_score(params: GaitParams) -> Verdicts:
    """The optimiser's evaluation of a candidate (:class:`tuner.optimize.CandidateJudge`)."""
    judge = (
        CandidateJudge("speed", evaluator=_EveryRun(runner=PoolRunner(1))) if FULL_SET else CandidateJudge()
    )
    e = judge(params).evaluation
    if e is None or e.verdict is None:
        return {}
    if e.robustness is None:
        return {"nominal": json.dumps(e.verdict.to_dict(), sort_keys=True)}
    return {
        var.name: json.dumps(ver.to_dict(), sort_keys=True)
        for var, ver in zip(e.robustness.variants, e.robustness.verdicts, strict=True)
    }


def mix(n: int) -> list[GaitParams]:
    """``n`` seeded candidates drawn uniformly from docs/space.toml: what a search evaluates."""
    space = SearchSpace.load(Path(__file__).resolve().parents[1] / "docs" / "space.toml")
    rng = np.random.default_rng(0)
    draws: list[dict[str, Any]] = [
        {name: float(rng.uniform(lo, hi)) for name, lo, hi in space.ranges} for _ in range(n)
    ]
    return [dataclasses.replace(GaitParams(), **d) for d in draws]


OLD_TOOL_COMMIT = "3fc0fda54d6c9c087881035b65ade4b1fac36ea9"
"""The first wave's main, when issue 11 was filed: its ``tools/search_default_gait.py`` is "today's
search tool" of the issue's target, with its own simulation, model and 9-run perturbation set."""
_OLD_TOOL_DRIVER = """
import json, sys, time
sys.path.insert(0, "tools")
import search_default_gait as tool
base = {k: v for k, v in tool.PROPOSAL.items() if k != "timing"}
jobs = [base, {**base, "stride_length": 0.095}, {**base, "step_period": 0.85}]
tool.evaluate(base)  # warm up: model load, caches
start = time.perf_counter()
notes = [tool.evaluate(job)[1] for job in jobs]
print(json.dumps({"seconds": (time.perf_counter() - start) / len(jobs), "notes": notes}))
"""


def old_tool_rate() -> tuple[float, list[str]]:
    """(evaluations per wall minute, its notes) of the search tool at :data:`OLD_TOOL_COMMIT`, run from
    a copy of that commit (``git archive``) in a child process: its proposal and two neighbours, each
    screened on 3 runs and then judged on its 9-run set (all three pass the screen), one at a time
    with its forked pool — the tool as it ran."""
    root = Path(__file__).resolve().parents[1]
    with tempfile.TemporaryDirectory(prefix="old-search-tool-") as tmp:
        got = subprocess.run(["git", "-C", str(root), "archive", OLD_TOOL_COMMIT], capture_output=True)
        if got.returncode:
            why = got.stderr.decode().strip()
            raise SystemExit(f"--old-tool needs a git checkout with commit {OLD_TOOL_COMMIT[:7]}: {why}")
        archive = got.stdout
        subprocess.run(["tar", "-x", "-C", tmp], input=archive, check=True)
        out = subprocess.run(
            [sys.executable, "-c", _OLD_TOOL_DRIVER],
            cwd=tmp,
            env={**os.environ, "PYTHONPATH": tmp},
            check=True,
            capture_output=True,
            text=True,
        ).stdout
    result = json.loads(out.strip().splitlines()[-1])
    return 60.0 / result["seconds"], result["notes"]


def warm_models() -> None:
    """Compile every variant's model at both ways' physics steps before timing (the forked workers
    inherit them): a study worker of ``optimize`` runs hundreds of candidates on its compiled models,
    and the old tool's forked pools inherited its process's; a few candidates would otherwise be
    charged for the ~0.5 s of compiling the set once per worker."""
    for variant in perturbation_set():
        run.robot_for(variant)  # the model's own 2 ms step: the old way's runs
        run.stepped_robot(variant, 0.008)  # simulate's step (run.PHYSICS_STEP)


def _cpu() -> float:
    """CPU seconds of this process and of every child it has waited for (pool workers included)."""
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def _rate(fn, jobs: list[GaitParams], processes: int) -> tuple[float, float, list]:
    """(evaluations per wall minute, CPU seconds per evaluation, the verdicts of each job)."""
    start, cpu = time.perf_counter(), _cpu()
    if processes == 1:
        out = [fn(p) for p in jobs]
    else:
        with multiprocessing.get_context("fork").Pool(processes) as pool:
            out = pool.map(fn, jobs, chunksize=1)
    return 60.0 * len(jobs) / (time.perf_counter() - start), (_cpu() - cpu) / len(jobs), out


@contextlib.contextmanager
def physics_clock() -> Iterator[list[float]]:
    """Sum the CPU time spent in ``mujoco.mj_step`` (every call, settling included; this thread's, so
    other processes on the cores do not count) into the yielded one-element list. ``simulate`` looks
    ``mj_step`` up when called, so it steps through the wrapper (~0.5 µs per call against ~80 µs of
    physics per 8 ms tick)."""
    spent, real = [0.0], mujoco.mj_step

    def timed(*args: Any, **kwargs: Any) -> None:
        start = time.thread_time()
        real(*args, **kwargs)
        spent[0] += time.thread_time() - start

    mujoco.mj_step = timed
    try:
        yield spent
    finally:
        mujoco.mj_step = real


def _line(what: str, rate: float, cpu: float) -> None:
    print(f"{what:<44} {rate:5.1f} evaluations/min, {cpu:.1f} CPU s each")


def breakdown(params: GaitParams) -> str:
    """Where one new evaluation's time goes: planning, inverse dynamics, nominal run, the set."""
    t0 = time.perf_counter()
    gait = plan(params)
    t1 = time.perf_counter()
    run.planned_torque(gait)
    t2 = time.perf_counter()
    outcome = _judge()(params)
    t3 = time.perf_counter()
    e = outcome.evaluation
    assert e is not None
    runs = 0 if e.robustness is None else e.robustness.total - 1
    return (
        f"one evaluation {t3 - t2:.2f} s wall (+ plan {t1 - t0:.2f} s, inverse dynamics {t2 - t1:.2f} s"
        f" measured apart): plan {e.plan_seconds:.2f} s, nominal run {e.sim_seconds:.2f} s, "
        f"{runs} perturbed runs {e.robust_seconds:.2f} s"
    )


def _compare(jobs: list[GaitParams], old: list[Verdicts], new: list[Verdicts]) -> None:
    """Per candidate: how many runs each way judged, and whether the runs both made agree bit for bit
    (on the same physics step) or in walked/fell (on another step)."""
    same_step = run.PHYSICS_STEP == OLD_PHYSICS_STEP
    for params, a, b in zip(jobs, old, new, strict=True):
        both = sorted(a.keys() & b.keys())
        if same_step:
            agree = "bit-identical" if all(a[k] == b[k] for k in both) else "DIFFERENT"
        else:
            outcome = [[(json.loads(v[k])["walked"], json.loads(v[k])["fell"]) for k in both] for v in (a, b)]
            agree = f"the same walked/fell on {sum(x == y for x, y in zip(*outcome, strict=True))}"
        print(
            f"  {params.stride_length:.3f} m × {params.step_period:.2f} s: old judged {len(a)} runs, new "
            f"{len(b)}; of the {len(both)} both ran: {agree}"
        )


def main() -> None:
    global FULL_SET
    FULL_SET = "--early" not in sys.argv[1:]  # read by the forked workers too
    if "--physics-step" in sys.argv:  # the optimiser's way only: old_score sets its own step
        run.PHYSICS_STEP = float(sys.argv[sys.argv.index("--physics-step") + 1])
    print(
        "every run of the set judged (a walking candidate's cost)" if FULL_SET else "each way's early stops"
    )
    jobs = [dataclasses.replace(GaitParams(), **c) for c in CANDIDATES]
    cores = os.cpu_count() or 1
    print(
        f"{len(jobs)} candidates, 20-step walks, {cores} cores, optimiser's physics step "
        f"{run.PHYSICS_STEP * 1e3:.3g} ms, load {os.getloadavg()[0]:.1f}"
    )
    warm_models()
    print(breakdown(jobs[0]))
    old_rate, old_cpu, old_verdicts = _rate(old_score, jobs, 1)
    _line("old search (screen 3 + set 17, forked pool)", old_rate, old_cpu)
    with physics_clock() as physics:
        one_rate, one_cpu, _ = _rate(new_score, jobs, 1)
    _line("optimiser, 1 worker process", one_rate, one_cpu)
    physics_s = physics[0] / len(jobs)
    ceiling = 60.0 * cores / physics_s
    print(
        f"physics ceiling: mj_step {physics_s:.2f} s of the {one_cpu:.2f} CPU s per evaluation "
        f"({physics_s / one_cpu:.0%}); with no Python at all on {cores} busy cores at most "
        f"{ceiling:.1f} evaluations/min = {ceiling / old_rate:.2f}× the old search"
    )
    new_rate, new_cpu, new_verdicts = _rate(new_score, jobs, cores)
    _line(f"optimiser, {cores} worker processes", new_rate, new_cpu)
    print(
        f"ratio {new_rate / old_rate:.2f}× wall (target ≥ 3×), {old_cpu / new_cpu:.2f}× CPU per evaluation; "
        f"load {os.getloadavg()[0]:.1f}"
    )
    _compare(jobs, old_verdicts, new_verdicts)
    if "--old-tool" in sys.argv[1:]:
        tool_rate, notes = old_tool_rate()
        print(f"the search tool as it was (commit {OLD_TOOL_COMMIT[:7]}: its 9-run set, its simulation):")
        for note in notes:
            print(f"  {note[:90]}")
        print(
            f"  {tool_rate:5.1f} evaluations/min; the optimiser's {new_rate:.1f} on the 18-run set is "
            f"{new_rate / tool_rate:.2f}× (target ≥ 3×), {2 * new_rate / tool_rate:.2f}× per run of a set; "
            f"load {os.getloadavg()[0]:.1f}"
        )
    n_mix = int(sys.argv[sys.argv.index("--mix") + 1]) if "--mix" in sys.argv else 0
    if n_mix:
        print(f"search mix: {n_mix} seeded candidates from docs/space.toml (most fail early)")
        searched = mix(n_mix)
        old_rate, old_cpu, old_verdicts = _rate(old_score, searched, 1)
        _line("old search", old_rate, old_cpu)
        new_rate, new_cpu, new_verdicts = _rate(new_score, searched, cores)
        _line(f"optimiser, {cores} worker processes", new_rate, new_cpu)
        print(f"ratio {new_rate / old_rate:.2f}× wall, {old_cpu / new_cpu:.2f}× CPU per evaluation")
        _compare(searched, old_verdicts, new_verdicts)


if __name__ == "__main__":
    main()
