"""The one evaluation path: params or a gait -> verdict (+ robustness), failures as results, cancellation."""

from __future__ import annotations

import dataclasses
import json
import math

import pytest
import sim_gaits

from tuner.errors import TunerError
from tuner.evaluation import EvaluationCancelled, Evaluator, evaluate
from tuner.gait import GaitParams, plan
from tuner.sim import simulate
from tuner.sim.robustness import PoolRunner, perturbation_set

SMALL_SET = perturbation_set(runs=3)
"""Nominal + the 2 pushes: enough to tell the stages apart, cheap enough for every run."""


def small(runner: PoolRunner | None = None) -> Evaluator:
    return Evaluator(perturbation_set=lambda _base: SMALL_SET, runner=runner or PoolRunner(1))


def test_params_are_planned_and_simulated_like_plan_then_simulate() -> None:
    params = dataclasses.replace(GaitParams(), num_steps=2)
    evaluation = evaluate(params)
    assert evaluation.error is None and evaluation.robustness is None
    assert evaluation.params == params and evaluation.gait is not None
    assert evaluation.verdict == simulate(plan(params)).verdict
    assert evaluation.plan_seconds > 0 and evaluation.sim_seconds > 0
    json.dumps(evaluation.to_dict(), allow_nan=False)


def test_a_saved_gait_is_simulated_as_it_is_and_robustly_on_request() -> None:
    gait = sim_gaits.standing(0.6)
    progress: list[tuple[int, int]] = []
    evaluation = small(PoolRunner(2)).evaluate(
        gait, robust=True, on_progress=lambda k, n: progress.append((k, n))
    )
    assert evaluation.gait is gait and evaluation.params == gait.params
    report = evaluation.robustness
    assert report is not None and report.variants == SMALL_SET and report.skipped == 0
    assert report.verdicts[0] == evaluation.verdict, "the nominal run is not repeated"
    peak = report.verdicts[0].peak_torque_frac_planned  # computed once, on the nominal run
    assert report.verdicts[1:] == tuple(
        simulate(gait, v, planned_torque_peak=peak).verdict for v in SMALL_SET[1:]
    )
    assert progress == [(1, 2), (2, 2)]
    assert evaluation.walked == (report.walked == report.total)
    assert json.loads(json.dumps(evaluation.to_dict()))["robustness"]["total"] == 3


def test_stop_at_first_failure_skips_the_set_after_a_nominal_fall() -> None:
    topple = sim_gaits.topple(lean_start=0.3, duration=2.0, lean=math.radians(25.0))
    evaluation = small().evaluate(topple, robust=True, stop_at_first_failure=True)
    assert evaluation.verdict is not None and evaluation.verdict.fell
    assert evaluation.robustness is None and not evaluation.walked
    # the robustness stage alone stops after its first failing run and says how many it skipped
    report = small().robustness(topple, evaluation.verdict, stop_at_first_failure=True)
    assert report.total == 2 and report.skipped == 1 and "1 more not run" in report.describe()


def test_a_planning_failure_is_a_result_that_says_why() -> None:
    def refuses(_params: GaitParams):
        raise TunerError("stride too long for these legs")

    evaluation = Evaluator(plan=refuses).evaluate(GaitParams(), robust=True)
    assert evaluation.gait is None and evaluation.verdict is None and evaluation.robustness is None
    assert evaluation.error == "stride too long for these legs"
    assert not evaluation.walked and evaluation.to_dict() == {"verdict": None, "error": evaluation.error}


def test_cancelled_work_raises_instead_of_returning_a_stale_result() -> None:
    params = dataclasses.replace(GaitParams(), num_steps=2)
    with pytest.raises(EvaluationCancelled):
        evaluate(params, cancelled=lambda: True)
    gait = sim_gaits.standing(0.3)
    nominal = small().nominal(gait)
    assert nominal.verdict is not None
    with pytest.raises(EvaluationCancelled):
        small(PoolRunner(2)).robustness(gait, nominal.verdict, cancelled=lambda: True)


def test_what_is_not_a_gait_is_an_error_never_a_walk() -> None:
    gait = sim_gaits.standing(0.3)
    broken = dataclasses.replace(gait, footprints=gait.footprints[:0])
    evaluation = evaluate(broken, robust=True)
    assert evaluation.verdict is None and evaluation.robustness is None and not evaluation.walked
    assert evaluation.error is not None and evaluation.error.startswith("not a gait: footprints")


def test_simulate_refuses_a_saved_one_sample_gait_in_one_line(tmp_path, capsys) -> None:
    """Issue 14: ``simulate`` said WALKED (rc 0) for a 1-sample gait file."""
    from tuner.cli import main

    path = tmp_path / "one.npz"
    sim_gaits.sliced(sim_gaits.standing(0.3), slice(0, 1)).save(path)
    assert main(["simulate", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    # refused by the strict gait-file reader, or (a gait made in memory) by the verdict: one line
    assert len(err) == 1 and err[0].startswith("error:") and "(1,)" in err[0], err
