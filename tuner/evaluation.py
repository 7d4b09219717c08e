"""The one way a candidate is judged: ``GaitParams`` (or a saved ``Gait``) → Gait → Verdict (+ robustness).

The CLI (``simulate``), the browser tuner, the optimiser (``tuner.optimize``) and the stability map
all evaluate candidates here, so a gait judged in one place is judged the same in
every other (DESIGN.md §5). An evaluation has two stages, because the browser shows the first while
the second runs:

1. :meth:`Evaluator.nominal` plans the gait (unless a saved one is given) and simulates it on the
   nominal model (well under a second);
2. :meth:`Evaluator.robustness` runs it over the rest of the perturbation set (17 more runs, a few
   seconds) with a :class:`~tuner.sim.robustness.VariantRunner`: threads on every core in the CLI and
   tools, low-priority child processes (one per core) in the web server.

:func:`evaluate` runs both. Failures a person caused are part of the result, not exceptions: a
``ParameterError`` or a gait that cannot be planned becomes an :class:`Evaluation` whose ``error``
says why. Work no longer wanted (``cancelled()`` became true: a newer slider value, an optimiser
pruning a trial) raises :class:`EvaluationCancelled`, which callers drop.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

from tuner.errors import TunerError
from tuner.gait import Gait, GaitParams, plan
from tuner.sim import simulate
from tuner.sim.metrics import Verdict
from tuner.sim.model import ModelVariant
from tuner.sim.robustness import (
    Cancelled,
    Progress,
    RobustnessReport,
    ThreadRunner,
    VariantRunner,
    never,
    perturbation_set,
    run_variants,
)
from tuner.sim.run import SimResult


class EvaluationCancelled(TunerError):
    """The evaluation was cancelled (``cancelled()`` became true) before it finished."""


@dataclass(frozen=True, eq=False)
class Evaluation:
    """One candidate carried as far as it goes: planned, simulated, judged (and maybe judged robustly)."""

    params: GaitParams
    """The parameters evaluated (a saved gait's own parameters when a gait was given)."""
    gait: Gait | None
    """The planned gait; None when planning failed."""
    result: SimResult | None
    """The nominal run; None when planning or the simulation failed."""
    verdict: Verdict | None
    """The nominal verdict; None only when there is no run (``error`` says why)."""
    robustness: RobustnessReport | None = None
    """The perturbation-set report, nominal first; None until (or unless) it was run."""
    error: str | None = None
    """Why the candidate could not be judged (one line, for a person); None when it was."""
    plan_seconds: float = 0.0
    """Wall time of planning; s."""
    sim_seconds: float = 0.0
    """Wall time of the nominal simulation (with ``on_planned``'s, when given); s."""
    robust_seconds: float = 0.0
    """Wall time of the perturbed runs; s."""

    @property
    def walked(self) -> bool:
        """Walked on the nominal model and, when the set was run, on every variant of it."""
        if self.verdict is None or not self.verdict.walked:
            return False
        r = self.robustness
        return r is None or (r.walked == r.total and not r.skipped)

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe: the verdict, the robustness report when run, the error when there is one."""
        out: dict[str, Any] = {"verdict": None if self.verdict is None else self.verdict.to_dict()}
        if self.robustness is not None:
            out["robustness"] = self.robustness.to_dict()
        if self.error is not None:
            out["error"] = self.error
        return out


@dataclass
class Evaluator:
    """The stages of an evaluation. The defaults are the real planner, MuJoCo and the perturbation set;
    the browser tuner swaps the runner for a child process, its tests swap in fast fakes."""

    plan: Callable[[GaitParams], Gait] = plan
    """GaitParams -> Gait (tuner.gait.plan)."""
    simulate: Callable[[Gait, ModelVariant], SimResult] = simulate
    """(gait, variant) -> the run (tuner.sim.simulate)."""
    variant: ModelVariant = field(default_factory=ModelVariant)
    """The nominal model; the perturbation set is built around it."""
    perturbation_set: Callable[[ModelVariant], tuple[ModelVariant, ...]] = lambda base: perturbation_set(
        base=base
    )
    """base -> the set, ``base`` first (tuner.sim.perturbation_set)."""
    runner: VariantRunner = field(default_factory=ThreadRunner)
    """Runs the perturbed variants."""

    def start(self) -> None:
        """Start the runner's background resources early (the web server's child process)."""
        self.runner.start()

    def close(self) -> None:
        self.runner.close()

    def nominal(
        self,
        candidate: GaitParams | Gait,
        cancelled: Cancelled | None = None,
        on_planned: Callable[[Gait], None] | None = None,
    ) -> Evaluation:
        """Plan ``candidate`` (a saved Gait is taken as it is) and simulate it on the nominal model;
        ``on_planned(gait)`` runs between the two (the browser shows the plan while it simulates)."""
        cancelled = cancelled or never
        t0 = time.perf_counter()
        if not isinstance(candidate, GaitParams):
            gait, params = candidate, candidate.params
        else:
            params = candidate
            try:
                gait = self.plan(params)
            except TunerError as exc:
                return Evaluation(
                    params, None, None, None, error=str(exc), plan_seconds=time.perf_counter() - t0
                )
        t1 = time.perf_counter()
        if cancelled():
            raise EvaluationCancelled("cancelled after planning")
        if on_planned is not None:
            on_planned(gait)
            if cancelled():
                raise EvaluationCancelled("cancelled after planning")
        try:
            result = self.simulate(gait, self.variant)
        except TunerError as exc:
            return Evaluation(
                params,
                gait,
                None,
                None,
                error=str(exc),
                plan_seconds=t1 - t0,
                sim_seconds=time.perf_counter() - t1,
            )
        return Evaluation(
            params, gait, result, result.verdict, plan_seconds=t1 - t0, sim_seconds=time.perf_counter() - t1
        )

    def robustness(
        self,
        gait: Gait,
        nominal: Verdict,
        *,
        stop_at_first_failure: bool = False,
        cancelled: Cancelled | None = None,
        on_progress: Progress | None = None,
    ) -> RobustnessReport:
        """The perturbation-set report of ``gait`` whose nominal run gave ``nominal``.

        ``on_progress(done, total)`` counts the perturbed runs; with ``stop_at_first_failure`` the runs
        after the first that does not walk are skipped (counted in ``RobustnessReport.skipped``).
        """
        variants = self.perturbation_set(self.variant)
        rest = variants[1:]
        verdicts = run_variants(
            self.runner,
            gait,
            rest,
            planned_torque_peak=nominal.peak_torque_frac_planned,
            cancelled=cancelled,
            on_progress=on_progress,
            stop_at_first_failure=stop_at_first_failure,
        )
        if verdicts is None:
            raise EvaluationCancelled("cancelled during the perturbation set")
        run = 1 + len(verdicts)
        return RobustnessReport(variants[:run], (nominal, *verdicts), skipped=len(variants) - run)

    def evaluate(
        self,
        candidate: GaitParams | Gait,
        *,
        robust: bool = False,
        stop_at_first_failure: bool = False,
        cancelled: Cancelled | None = None,
        on_progress: Progress | None = None,
    ) -> Evaluation:
        """Both stages; the set is skipped when ``stop_at_first_failure`` and the nominal run failed."""
        evaluation = self.nominal(candidate, cancelled)
        if not robust or evaluation.gait is None or evaluation.verdict is None:
            return evaluation
        if stop_at_first_failure and not evaluation.verdict.walked:
            return evaluation
        t0 = time.perf_counter()
        report = self.robustness(
            evaluation.gait,
            evaluation.verdict,
            stop_at_first_failure=stop_at_first_failure,
            cancelled=cancelled,
            on_progress=on_progress,
        )
        return replace(evaluation, robustness=report, robust_seconds=time.perf_counter() - t0)


def evaluate(
    candidate: GaitParams | Gait,
    *,
    robust: bool = False,
    stop_at_first_failure: bool = False,
    cancelled: Cancelled | None = None,
    on_progress: Progress | None = None,
    variant: ModelVariant | None = None,
    workers: int | None = None,
) -> Evaluation:
    """Evaluate ``candidate`` on ``variant`` (the nominal model by default) with the real stages.

    ``robust`` also runs the perturbation set in ``workers`` threads (every core by default,
    :class:`~tuner.sim.robustness.ThreadRunner`).
    """
    evaluator = Evaluator(
        variant=ModelVariant() if variant is None else variant, runner=ThreadRunner(workers)
    )
    return evaluator.evaluate(
        candidate,
        robust=robust,
        stop_at_first_failure=stop_at_first_failure,
        cancelled=cancelled,
        on_progress=on_progress,
    )
