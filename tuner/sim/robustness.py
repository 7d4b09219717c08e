"""Judge a gait over a small set of plausible robots, not one run (DESIGN.md §4–§5).

Near the edge of stability a verdict is chaotic: a servo 10 % softer, a slipperier floor or a torso
CoM 5 mm off turns a walk into a fall. The servo figures and torso CoM are estimates (each with its range
in the robot profile), so a
gait is only trusted when it walks on every variant of :func:`perturbation_set`. The nominal run
comes first; the perturbed runs are run by a :class:`VariantRunner`: :class:`ThreadRunner` spreads them
over every core with threads of this process (the default: the CLI, tools), :class:`PoolRunner` with
forked worker processes (or serially, ``PoolRunner(1)``: the optimiser's study workers), and
:mod:`tuner.sim.variant_runner` in low-priority child processes, one per core, each running its share
serially (the web server). :mod:`tuner.evaluation` stages the two.
"""

from __future__ import annotations

import math
import multiprocessing
import os
from collections.abc import Callable, Generator, Sequence
from concurrent.futures import ThreadPoolExecutor, wait
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from tuner.errors import ParameterError
from tuner.profile import LATERAL_IDS, SAGITTAL_IDS, RobotProfile
from tuner.sim.metrics import Verdict
from tuner.sim.model import ModelVariant, Push
from tuner.sim.run import SimResult, simulate, stepped_robot

if TYPE_CHECKING:
    from tuner.gait import Gait


PERTURBATION_RUNS = 18
"""Runs in the default set, the nominal included (issue 9); count."""
PUSH_IMPULSE = 0.3
"""Impulse of each push; N·s. On the 2.93 kg robot it changes the CoM's speed by 0.1 m/s — about
the CoM's own peak sideways sway speed in a step, twice the default gait's walking speed: a nudge a
robot that "walks two tracks" must ride out, not a knock-down."""
PUSH_DURATION = 0.1
"""The push acts this long (a hand's shove); s."""
PUSH_AT = 0.5
"""The pushes come mid-walk, as a fraction of the gait's duration; dimensionless."""


def perturbation_set(
    profile: RobotProfile | None = None,
    runs: int = PERTURBATION_RUNS,
    seed: int = 0,
    base: ModelVariant | None = None,
) -> tuple[ModelVariant, ...]:
    """The nominal robot, a lateral and a forward push on it, then robots drawn from the profile's ranges.

    Every draw spans the profile's real uncertainty (issue 9): the leg pitch (sagittal) and leg roll
    (lateral) servos' stiffness separately, log-uniform over the profile's stiffness range (sideways
    sag is what the robot shows); the torso CoM in x and y over its range (±10 mm in the shipped
    profile); the floor friction over its range (0.5–1.0); half of the draws one tick of extra bus
    delay (the profile's delay range). The draws are a Latin hypercube (each range cut in as many
    strata as there are draws, each stratum used once), seeded, so the set is the same on every
    call. An identified profile has narrower ranges, so its set is narrower too.

    ``base`` (default: the nominal robot of ``profile``) is what the draws perturb; ``runs`` counts
    the nominal too (at least 3: nominal and the two pushes).
    """
    if base is None:
        base = ModelVariant(profile=RobotProfile.default() if profile is None else profile)
    elif profile is not None and base.profile != profile:
        raise ParameterError("base", base.name, "a variant of the given profile")
    if not (isinstance(runs, int) and runs >= 3):
        raise ParameterError("runs", runs, "an int >= 3 (nominal, lateral push, forward push, draws)")
    prof = base.profile
    impulse = PUSH_IMPULSE / PUSH_DURATION
    variants = [
        base,
        replace(base, push=Push(PUSH_AT, (0.0, impulse, 0.0), PUSH_DURATION), name="push left mid-walk"),
        replace(base, push=Push(PUSH_AT, (impulse, 0.0, 0.0), PUSH_DURATION), name="push forward mid-walk"),
    ]
    n = runs - len(variants)
    if n == 0:
        return tuple(variants)
    rng = np.random.default_rng(seed)
    # Latin hypercube on [0, 1)^6: column j is a random permutation of the n strata, jittered.
    u = (np.argsort(rng.random((6, n)), axis=1).T + rng.random((n, 6))) / n
    sag_lo, sag_hi = prof.stiffness_range(SAGITTAL_IDS)
    lat_lo, lat_hi = prof.stiffness_range(LATERAL_IDS)
    t, mu, bus = prof.torso, prof.floor.friction, prof.bus.delay_ticks
    extra_ticks = round(bus.high - bus.value)
    for i in range(n):
        sag = _log_between(sag_lo, sag_hi, u[i, 0])
        lat = _log_between(lat_lo, lat_hi, u[i, 1])
        dx = _between(t.com_x.low, t.com_x.high, u[i, 2]) - t.com_x.value
        dy = _between(t.com_y.low, t.com_y.high, u[i, 3]) - t.com_y.value
        friction = _between(mu.low, mu.high, u[i, 4])
        delay = extra_ticks if u[i, 5] >= 0.5 else 0
        offset = (base.torso_com_offset[0] + dx, base.torso_com_offset[1] + dy, base.torso_com_offset[2])
        name = (
            f"draw {i + 1}: kp sagittal ×{sag:.2f} lateral ×{lat:.2f},"
            f" torso CoM {1000 * dx:+.0f}/{1000 * dy:+.0f} mm, μ {friction:.2f}"
            + (f", +{delay} tick" if delay else "")
        )
        variants.append(
            replace(
                base,
                sagittal_stiffness_scale=base.sagittal_stiffness_scale * sag,
                lateral_stiffness_scale=base.lateral_stiffness_scale * lat,
                floor_friction=friction,
                torso_com_offset=offset,
                extra_delay_ticks=base.extra_delay_ticks + delay,
                name=name,
            )
        )
    return tuple(variants)


def _between(low: float, high: float, u: float) -> float:
    return float(low + (high - low) * u)


def _log_between(low: float, high: float, u: float) -> float:
    return float(math.exp(_between(math.log(low), math.log(high), u)))


@dataclass(frozen=True)
class RobustnessReport:
    """Walked k of N over the variants, per-variant verdicts, and the worst case."""

    variants: tuple[ModelVariant, ...]
    """The variants, nominal first."""
    verdicts: tuple[Verdict, ...]
    """One verdict per variant, same order."""
    skipped: int = 0
    """Variants of the set not run because an earlier run failed (``stop_at_first_failure``); count."""

    def __post_init__(self) -> None:
        if len(self.variants) != len(self.verdicts) or not self.verdicts:
            raise ParameterError(
                "verdicts", len(self.verdicts), f"one verdict for each of the {len(self.variants)} variants"
            )

    @property
    def walked(self) -> int:
        """Variants on which the gait walked; count."""
        return sum(v.walked for v in self.verdicts)

    @property
    def total(self) -> int:
        """Variants run; count."""
        return len(self.verdicts)

    @property
    def worst_index(self) -> int:
        """The worst run: a failure before any walk, the earliest fall first; among walks the one whose
        CoP sat on a sole edge most (the sole rolling: the CoP margin itself is ~0 for every gait)."""

        def badness(i: int) -> tuple[float, float, float]:
            v = self.verdicts[i]
            fall = v.fall_time if v.fall_time is not None else float("inf")
            edge = v.cop_edge_fraction if v.cop_edge_fraction is not None else 1.0
            return (float(v.walked), fall, -edge)

        return min(range(self.total), key=badness)

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe summary: k of N, the worst case's name, every variant's name and verdict."""
        worst = self.worst_index
        return {
            "walked": self.walked,
            "total": self.total,
            "worst": self.variants[worst].name,
            "skipped": self.skipped,
            "runs": [
                {
                    "variant": var.name,
                    "stiffness_scale": var.stiffness_scale,
                    "sagittal_stiffness_scale": var.sagittal_stiffness_scale,
                    "lateral_stiffness_scale": var.lateral_stiffness_scale,
                    "floor_friction": var.friction,
                    "torso_com_offset": list(var.torso_com_offset),
                    "delay_ticks": var.delay_ticks,
                    "push": None
                    if var.push is None
                    else {"at": var.push.at, "force": list(var.push.force), "duration": var.push.duration},
                    "verdict": ver.to_dict(),
                }
                for var, ver in zip(self.variants, self.verdicts, strict=True)
            ],
        }

    def describe(self) -> str:
        """Multi-line text: walked k of N, then one line per variant."""
        skipped = f" ({self.skipped} more not run after a failure)" if self.skipped else ""
        lines = [
            f"robustness: walked {self.walked} of {self.total}{skipped};"
            f" worst: {self.variants[self.worst_index].name}"
        ]
        for var, ver in zip(self.variants, self.verdicts, strict=True):
            if ver.walked:
                edge = 100 * (ver.cop_edge_fraction or 0.0)
                status = f"walked, CoP on a sole edge {edge:.0f} % of ticks"
            elif ver.fell:
                status = f"fell {ver.fall_direction} at {ver.fall_time:.2f} s"
            else:
                status = "; ".join(ver.reasons)
            lines.append(f"  {var.name}: {status}")
        return "\n".join(lines)


Cancelled = Callable[[], bool]
"""Polled between (and, where a runner can, during) runs: True once the result is no longer wanted."""


def never() -> bool:
    """The :data:`Cancelled` of work that is always wanted."""
    return False


Progress = Callable[[int, int], None]
"""``on_progress(done, total)``: runs finished so far of the runs asked for."""
POLL = 0.05
"""How often a runner waiting for a run checks ``cancelled``; s."""


class VariantRunner(Protocol):
    """Runs one gait on model variants, one verdict at a time (:func:`run_variants` drives it).

    Three implementations: :class:`ThreadRunner` (threads of this process: the CLI, tools),
    :class:`PoolRunner` (this process or forked workers) and
    :class:`tuner.sim.variant_runner.ChildProcessRunner` (low-priority children: the web server).
    """

    def verdicts(
        self,
        gait: Gait,
        variants: Sequence[ModelVariant],
        planned_torque_peak: float | None,
        cancelled: Cancelled,
    ) -> Generator[Verdict, None, None]:
        """The verdicts of ``gait`` on ``variants``, in order; ends early once ``cancelled()``. Closing
        the generator stops the work in flight (the consumer stops after a failure)."""
        ...

    def start(self) -> None:
        """Start background resources early (a no-op where there are none)."""

    def close(self) -> None:
        """Release background resources."""


def run_variants(
    runner: VariantRunner,
    gait: Gait,
    variants: Sequence[ModelVariant],
    *,
    planned_torque_peak: float | None = None,
    cancelled: Cancelled | None = None,
    on_progress: Progress | None = None,
    stop_at_first_failure: bool = False,
) -> list[Verdict] | None:
    """The verdicts of ``gait`` on ``variants`` in order, or None once ``cancelled()`` (nothing partial).

    ``on_progress(done, total)`` after each run; with ``stop_at_first_failure`` the verdicts end with
    the first that did not walk (a prefix of ``variants``). ``planned_torque_peak`` is the nominal
    run's (it hardly depends on the variant, and costs an inverse dynamics pass per run).
    """
    cancelled = cancelled or never
    verdicts: list[Verdict] = []
    stream = runner.verdicts(gait, variants, planned_torque_peak, cancelled)
    try:
        for verdict in stream:
            verdicts.append(verdict)
            if on_progress is not None:
                on_progress(len(verdicts), len(variants))
            if stop_at_first_failure and not verdict.walked:
                break
    finally:
        stream.close()
    return None if cancelled() else verdicts


def _verdict(job: tuple[Gait, ModelVariant, float | None]) -> Verdict:
    gait, variant, planned_torque_peak = job
    return simulate(gait, variant, planned_torque_peak=planned_torque_peak).verdict


def _worker_count(requested: int | None, jobs: int) -> int:
    """Workers for ``jobs`` runs: ``requested`` (None: every core), never more than the runs."""
    return min(requested or os.cpu_count() or 1, jobs)


def check_workers(name: str, value: int | None) -> None:
    """Refuse a worker count that is not an int >= 1 or None (every core): ``name`` is the field's."""
    if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
        raise ParameterError(name, value, "an int >= 1, or None for every core")


@dataclass
class ThreadRunner:
    """Runs the variants in threads of this process, every core by default (the fast path).

    Why threads: ``mujoco.mj_step`` releases the interpreter lock and a closed-loop run spends ~60 %
    of its time in it, so two threads keep two cores mostly busy without forking, pickling or loading
    models again (the web server uses processes: :mod:`tuner.sim.variant_runner` says why), and
    it is safe in a process that runs other threads (the web server's child, the optimiser). Each
    thread runs :func:`~tuner.sim.run.simulate` itself, so the verdicts are those of a serial loop, bit
    for bit. A cancelled or closed stream hands out no more runs; the runs in flight (at most one per
    thread, ~0.2 s) finish in their threads and are dropped.
    """

    threads: int | None = None
    """Threads; None for every core, 1 to run in the calling thread."""

    def __post_init__(self) -> None:
        check_workers("threads", self.threads)

    def start(self) -> None:
        """Nothing to start: threads are made per call (~0.1 ms each)."""

    def close(self) -> None:
        """Nothing to release."""

    def verdicts(
        self,
        gait: Gait,
        variants: Sequence[ModelVariant],
        planned_torque_peak: float | None,
        cancelled: Cancelled,
    ) -> Generator[Verdict, None, None]:
        jobs = [(gait, v, planned_torque_peak) for v in variants]
        n_threads = _worker_count(self.threads, len(jobs))
        if n_threads <= 1 or not gait.buildable:
            yield from _serial(jobs, cancelled)
            return
        pool = ThreadPoolExecutor(n_threads, thread_name_prefix="variant-run")
        try:
            pending = [pool.submit(_verdict, job) for job in jobs]
            for future in pending:
                while not cancelled():
                    if wait((future,), POLL).done:
                        break
                else:
                    return
                yield future.result()
        finally:
            pool.shutdown(wait=False, cancel_futures=True)


def _serial(
    jobs: list[tuple[Gait, ModelVariant, float | None]], cancelled: Cancelled
) -> Generator[Verdict, None, None]:
    for job in jobs:
        if cancelled():
            return
        yield _verdict(job)


@dataclass
class PoolRunner:
    """Runs the variants here (one worker) or in forked worker processes, every core by default.

    Forking copies this process: fine for the CLI and tools, unsafe in a process that runs a web
    server's threads (use :class:`~tuner.sim.variant_runner.ChildProcessRunner` there). Each model
    variant is loaded here before forking: the parent's cache outlives the call and the workers
    inherit it, so repeated evaluations pay only the fork (~15 ms). A cancelled or stopped pool is
    terminated at once, not drained.
    """

    workers: int | None = None
    """Worker processes; None for every core, 1 for none (runs in this process)."""

    def __post_init__(self) -> None:
        check_workers("workers", self.workers)

    def start(self) -> None:
        """Nothing to start: workers are forked per call."""

    def close(self) -> None:
        """Nothing to release."""

    def verdicts(
        self,
        gait: Gait,
        variants: Sequence[ModelVariant],
        planned_torque_peak: float | None,
        cancelled: Cancelled,
    ) -> Generator[Verdict, None, None]:
        jobs = [(gait, v, planned_torque_peak) for v in variants]
        n_workers = _worker_count(self.workers, len(jobs))
        if n_workers <= 1 or not gait.buildable:
            yield from _serial(jobs, cancelled)
            return
        for variant in variants:
            stepped_robot(variant, float(gait.params.sample_time))
        pool = multiprocessing.get_context("fork").Pool(n_workers)
        try:
            pending = [pool.apply_async(_verdict, (job,)) for job in jobs]
            for result in pending:
                while not result.ready():
                    if cancelled():
                        return
                    result.wait(POLL)
                yield result.get()
        finally:
            pool.terminate()
            pool.join()


def evaluate_robustness(
    gait: Gait,
    nominal: SimResult | None = None,
    variants: Sequence[ModelVariant] | None = None,
    workers: int | None = None,
    on_nominal: Callable[[SimResult], None] | None = None,
) -> RobustnessReport:
    """Simulate ``gait`` on every variant (default: :func:`perturbation_set` of the nominal run's profile),
    nominal (``variants[0]``) first.

    ``nominal`` reuses an already simulated nominal run; ``on_nominal`` is called with it before the
    perturbed runs start. ``workers`` (default: every core) threads run the rest
    (:class:`ThreadRunner`). With cancellation, progress and early stopping this is
    :func:`tuner.evaluation.evaluate`'s robustness stage.
    """
    if variants is None:
        variants = perturbation_set(None if nominal is None else nominal.variant.profile)
    variants = tuple(variants)
    if not variants:
        raise ParameterError("variants", variants, "at least one model variant (the nominal first)")
    runner = ThreadRunner(workers)
    if nominal is not None and nominal.variant != variants[0]:
        raise ParameterError(
            "nominal", nominal.variant.name, f"a run of the first variant, {variants[0].name!r}"
        )
    first = nominal if nominal is not None else simulate(gait, variants[0])
    if on_nominal is not None:
        on_nominal(first)
    peak = first.verdict.peak_torque_frac_planned
    others = run_variants(runner, gait, variants[1:], planned_torque_peak=peak)
    assert others is not None  # never cancelled
    return RobustnessReport(variants=tuple(variants), verdicts=(first.verdict, *others))
