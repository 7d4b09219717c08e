"""Robustness over the perturbation set: variants, nominal first, forked runs equal serial runs."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import sim_gaits

from tuner.errors import ParameterError
from tuner.gait import GaitParams, plan
from tuner.sim.model import ModelVariant
from tuner.sim.robustness import PoolRunner, evaluate_robustness, perturbation_set, run_variants


def test_default_perturbation_set_is_nominal_plus_eight_combinations() -> None:
    variants = perturbation_set()
    assert len(variants) == 9
    assert variants[0] == ModelVariant()
    combos = {(v.stiffness_scale, v.floor_friction, round(v.torso_com_offset[0], 6)) for v in variants[1:]}
    assert combos == {(k, f, x) for k in (0.9, 1.1) for f in (0.7, 1.0) for x in (-0.005, 0.005)}
    assert len({v.name for v in variants}) == 9


def test_perturbation_sizes_are_configurable() -> None:
    variants = perturbation_set(stiffness=(0.8,), friction=(0.5, 0.9), torso_com_mm=(10.0,))
    assert len(variants) == 3
    assert {v.floor_friction for v in variants[1:]} == {0.5, 0.9}
    assert all(
        v.stiffness_scale == 0.8 and v.torso_com_offset[0] == pytest.approx(0.01) for v in variants[1:]
    )


def test_nominal_comes_first_and_forked_runs_equal_serial_runs() -> None:
    gait = sim_gaits.standing(0.6)
    variants = perturbation_set(stiffness=(0.9, 1.1), friction=(0.7,), torso_com_mm=(5.0,))
    seen = []
    forked = evaluate_robustness(gait, variants=variants, workers=2, on_nominal=seen.append)
    assert len(seen) == 1 and seen[0].variant == variants[0]
    serial = evaluate_robustness(gait, nominal=seen[0], variants=variants, workers=1)
    assert forked.verdicts == serial.verdicts
    assert forked.walked == forked.total == 3
    report = forked.to_dict()
    json.dumps(report, allow_nan=False)
    assert report["walked"] == 3 and [r["variant"] for r in report["runs"]] == [v.name for v in variants]
    assert "walked 3 of 3" in forked.describe()


def test_worst_case_is_the_earliest_fall() -> None:
    import math

    gait = sim_gaits.topple(lean_start=0.3, duration=2.0, lean=math.radians(25.0))
    report = evaluate_robustness(
        gait, variants=perturbation_set(stiffness=(0.9,), friction=(0.7,), torso_com_mm=(5,)), workers=1
    )
    assert report.walked == 0
    falls = [v.fall_time for v in report.verdicts]
    assert report.verdicts[report.worst_index].fall_time == min(falls)


@pytest.mark.slow
def test_the_default_gait_walks_in_every_perturbation_run() -> None:
    """Issue 3, item 6: ≥ 20 steps forward, no dragging, stops and stands — on every variant."""
    gait = plan(GaitParams())
    assert gait.params.num_steps >= 20
    report = evaluate_robustness(gait)
    assert report.walked == report.total, report.describe()
    assert all(v.steps_completed >= 20 for v in report.verdicts)


def test_a_nominal_run_of_another_variant_is_refused() -> None:
    from tuner.sim.run import simulate

    gait = sim_gaits.standing(0.1)
    variants = perturbation_set(stiffness=(0.9,), friction=(0.7,), torso_com_mm=(5.0,))
    other = simulate(gait, variants[1])
    with pytest.raises(ParameterError, match="first variant"):
        evaluate_robustness(gait, nominal=other, variants=variants)


def test_child_process_runner_matches_in_process_simulation_and_stops_when_cancelled() -> None:
    from tuner.sim import simulate
    from tuner.sim.variant_runner import ChildProcessRunner

    gait = plan(dataclasses.replace(GaitParams(), num_steps=2))
    variant = perturbation_set()[1]
    runner = ChildProcessRunner()
    try:
        verdicts = run_variants(runner, gait, [variant])
        assert verdicts == [simulate(gait, variant).verdict]
        t0 = time.monotonic()
        late = run_variants(runner, gait, [variant] * 4, cancelled=lambda: time.monotonic() - t0 > 0.05)
        assert late is None and runner.restarts == 1
        assert run_variants(runner, gait, [variant]) == verdicts, "a fresh child takes over"
    finally:
        runner.close()
    assert runner._proc is None


def test_pool_runner_stops_at_the_first_failure_and_reports_progress() -> None:
    import math

    gait = sim_gaits.topple(lean_start=0.3, duration=2.0, lean=math.radians(25.0))
    variants = perturbation_set(stiffness=(0.9, 1.1), friction=(0.7,), torso_com_mm=(5.0,))
    seen: list[tuple[int, int]] = []
    for workers in (1, 2):
        seen.clear()
        verdicts = run_variants(
            PoolRunner(workers),
            gait,
            variants,
            stop_at_first_failure=True,
            on_progress=lambda k, n: seen.append((k, n)),
        )
        assert verdicts is not None and len(verdicts) == 1 and not verdicts[0].walked
        assert seen == [(1, 3)]
    assert run_variants(PoolRunner(2), gait, variants, cancelled=lambda: True) is None
    with pytest.raises(ParameterError):
        PoolRunner(0)


def _state(pid: int) -> str:
    """The process state letter (R, S, Z, …) of ``pid``, or "gone"."""
    try:
        with open(f"/proc/{pid}/status") as fh:
            return next(line.split()[1] for line in fh if line.startswith("State:"))
    except FileNotFoundError:
        return "gone"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_a_killed_parent_leaves_no_child_behind() -> None:
    """Issue 14: after ``kill -9`` of serve the perturbation child kept simulating, orphaned."""
    parent = (
        "import dataclasses\n"
        "from tuner.gait import GaitParams, plan\n"
        "from tuner.sim import perturbation_set\n"
        "from tuner.sim.variant_runner import ChildProcessRunner\n"
        "gait = plan(dataclasses.replace(GaitParams(), num_steps=6))\n"
        "runner = ChildProcessRunner()\n"
        "runner.start()\n"
        "print(runner._proc.pid, flush=True)\n"
        "list(runner.verdicts(gait, list(perturbation_set()[1:]) * 3, None, lambda: False))\n"
    )
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    proc = subprocess.Popen([sys.executable, "-c", parent], stdout=subprocess.PIPE, text=True, env=env)
    child = int(proc.stdout.readline())
    try:
        deadline = time.monotonic() + 20
        while _state(child) != "R" and time.monotonic() < deadline:  # simulating, not waiting
            time.sleep(0.02)
        time.sleep(0.3)
        assert _state(child) in ("R", "S")
        proc.kill()  # SIGKILL: the parent cannot tell the child anything
        proc.wait()
        deadline = time.monotonic() + 2.0
        while _state(child) not in ("gone", "Z") and time.monotonic() < deadline:
            time.sleep(0.02)
        assert _state(child) in ("gone", "Z"), "the child outlived its parent"
    finally:
        if _state(child) not in ("gone", "Z"):
            os.kill(child, signal.SIGKILL)
