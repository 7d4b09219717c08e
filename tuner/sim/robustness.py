"""Judge a gait over a small set of plausible robots, not one run (DESIGN.md §4–§5).

Near the edge of stability a verdict is chaotic: a servo 10 % softer, a slipperier floor or a torso
CoM 5 mm off turns a walk into a fall. The model's servo figures and torso CoM are estimates, so a
gait is only trusted when it walks on every variant of :func:`perturbation_set`. The nominal run
comes first; the perturbed runs are run by a :class:`VariantRunner`: :class:`PoolRunner` spreads them
over every core with forked worker processes (the CLI, tools), :mod:`tuner.sim.variant_runner` runs
them in one low-priority child process (the web server). :mod:`tuner.evaluation` stages the two.
"""

from __future__ import annotations

import itertools
import multiprocessing
import os
from collections.abc import Callable, Generator, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, Protocol

from tuner.errors import ParameterError
from tuner.sim.metrics import Verdict
from tuner.sim.model import ModelVariant
from tuner.sim.run import SimResult, robot_for, simulate

if TYPE_CHECKING:
    from tuner.gait import Gait


def perturbation_set(
    stiffness: Sequence[float] = (0.9, 1.1),
    friction: Sequence[float] = (0.7, 1.0),
    torso_com_mm: Sequence[float] = (-5.0, 5.0),
    base: ModelVariant | None = None,
) -> tuple[ModelVariant, ...]:
    """The nominal variant followed by every combination of the perturbations (2·2·2 + 1 = 9 by default).

    ``stiffness`` scales the servos' kp (dimensionless), ``friction`` is the floor friction coefficient
    (dimensionless), ``torso_com_mm`` shifts the torso CoM forward (x, torso frame) in mm.
    """
    base = ModelVariant() if base is None else base
    variants = [base]
    for kp, mu, dx in itertools.product(stiffness, friction, torso_com_mm):
        offset = (base.torso_com_offset[0] + dx / 1000.0, *base.torso_com_offset[1:])
        name = f"kp×{kp:g} μ={mu:g} torso CoM {dx:+g} mm"
        variants.append(
            replace(
                base,
                stiffness_scale=base.stiffness_scale * kp,
                floor_friction=mu,
                torso_com_offset=offset,
                name=name,
            )
        )
    return tuple(variants)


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
                    "floor_friction": var.floor_friction,
                    "torso_com_offset": list(var.torso_com_offset),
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
Progress = Callable[[int, int], None]
"""``on_progress(done, total)``: runs finished so far of the runs asked for."""
POLL = 0.05
"""How often a runner waiting for a run checks ``cancelled``; s."""


class VariantRunner(Protocol):
    """Runs one gait on model variants, one verdict at a time (:func:`run_variants` drives it).

    Two implementations: :class:`PoolRunner` (this process and forked workers: the CLI, tools) and
    :class:`tuner.sim.variant_runner.ChildProcessRunner` (a low-priority child: the web server).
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
    cancelled = cancelled or _never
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


def _never() -> bool:
    return False


def _verdict(job: tuple[Gait, ModelVariant, float | None]) -> Verdict:
    gait, variant, planned_torque_peak = job
    return simulate(gait, variant, planned_torque_peak=planned_torque_peak).verdict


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
        if self.workers is not None and (isinstance(self.workers, bool) or self.workers < 1):
            raise ParameterError("workers", self.workers, "an int >= 1, or None for every core")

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
        n_workers = min(self.workers or os.cpu_count() or 1, len(jobs))
        if n_workers <= 1 or not gait.buildable:
            for job in jobs:
                if cancelled():
                    return
                yield _verdict(job)
            return
        for variant in variants:
            robot_for(variant)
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
    """Simulate ``gait`` on every variant (default :func:`perturbation_set`), nominal (``variants[0]``) first.

    ``nominal`` reuses an already simulated nominal run; ``on_nominal`` is called with it before the
    perturbed runs start. ``workers`` (default: every core) forked processes run the rest
    (:class:`PoolRunner`). With cancellation, progress and early stopping this is
    :func:`tuner.evaluation.evaluate`'s robustness stage.
    """
    variants = perturbation_set() if variants is None else tuple(variants)
    if not variants:
        raise ParameterError("variants", variants, "at least one model variant (the nominal first)")
    runner = PoolRunner(workers)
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
