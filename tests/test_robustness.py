"""Robustness over the perturbation set: variants, nominal first, forked runs equal serial runs."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import sim_gaits

from tuner.errors import ParameterError
from tuner.gait import GaitParams, plan
from tuner.profile import SAGITTAL_IDS, Figure, RobotProfile
from tuner.sim.model import ModelVariant, Push
from tuner.sim.robustness import (
    PERTURBATION_RUNS,
    PoolRunner,
    ThreadRunner,
    evaluate_robustness,
    perturbation_set,
    run_variants,
)
from tuner.sim.run import simulate


def test_default_set_is_nominal_two_pushes_and_draws_from_the_profile_ranges() -> None:
    """Issue 9 item 5: 18 runs, seeded, spanning the profile's ranges."""
    variants = perturbation_set()
    assert len(variants) == PERTURBATION_RUNS == 18
    assert variants[0] == ModelVariant()
    assert variants == perturbation_set()  # seeded: the same set every call
    assert len({v.name for v in variants}) == 18
    pushes = [v.push for v in variants[1:3]]
    assert all(p is not None and p.at == 0.5 for p in pushes)
    impulses = [np.asarray(p.force) * p.duration for p in pushes if p is not None]
    np.testing.assert_allclose(impulses, [[0.0, 0.3, 0.0], [0.3, 0.0, 0.0]])
    draws = variants[3:]
    profile = RobotProfile.default()
    low, high = profile.stiffness_range(SAGITTAL_IDS)
    sag = np.array([v.sagittal_stiffness_scale for v in draws])
    lat = np.array([v.lateral_stiffness_scale for v in draws])
    for scales in (sag, lat):
        assert scales.min() >= low and scales.max() <= high
        # Latin hypercube: one draw per stratum, so the range is spanned, not clustered.
        strata = np.floor((np.log(scales) - np.log(low)) / (np.log(high) - np.log(low)) * len(draws))
        assert sorted(strata) == list(range(len(draws)))
    assert not np.allclose(sag, lat)  # sagittal and lateral drawn separately
    com = np.array([v.torso_com_offset for v in draws])
    assert np.abs(com[:, :2]).max() <= 0.010 + 1e-12 and np.abs(com[:, :2]).max() > 0.008
    assert np.all(com[:, 2] == 0)
    friction = np.array([v.friction for v in draws])
    assert friction.min() >= 0.5 and friction.max() <= 1.0 and friction.min() < 0.55
    delays = {v.delay_ticks for v in draws}
    assert delays == {1, 2}


def test_an_identified_profile_narrows_the_set() -> None:
    """Narrower ranges in the profile -> narrower draws."""
    profile = RobotProfile.default()
    narrow_motor = replace(
        profile.motor,
        resistance=Figure(8.57, 8.4, 8.8, "fit"),
        duty_per_p=Figure(0.158, 0.156, 0.160, "fit"),
        voltage=Figure(12.0, 11.9, 12.1, "measured"),
        torque_constant=Figure(1.786, 1.78, 1.79, "fit"),
    )
    narrow = replace(
        profile,
        motor=narrow_motor,
        torso=replace(profile.torso, com_x=Figure(-0.05, -0.052, -0.048, "fit")),
        floor=replace(profile.floor, friction=Figure(0.8, 0.75, 0.85, "measured")),
    )
    variants = perturbation_set(narrow, runs=10, seed=3)
    assert len(variants) == 10 and variants[0].profile == narrow
    sag = [v.sagittal_stiffness_scale for v in variants[3:]]
    assert 0.95 < min(sag) and max(sag) < 1.05
    assert max(abs(v.torso_com_offset[0]) for v in variants) <= 0.002 + 1e-12
    assert all(0.75 <= v.friction <= 0.85 for v in variants[3:]) and variants[0].friction == 0.8
    assert perturbation_set(narrow, runs=10, seed=4) != variants


def test_a_pushed_run_is_pushed() -> None:
    """The push reaches the torso: a standing robot shoved sideways moves sideways."""
    gait = sim_gaits.standing(1.0)
    base = ModelVariant()
    pushed = replace(base, push=Push(0.3, (0.0, 8.0, 0.0), 0.1), name="push")
    still, moved = simulate(gait, base), simulate(gait, pushed)
    k = int(0.5 * len(gait.t))
    shift = moved.com[k, 1] - still.com[k, 1]
    assert shift > 0.002


def test_threaded_and_forked_runs_equal_serial_runs_bit_for_bit() -> None:
    """Each runner runs ``simulate`` itself, so its verdicts are a serial loop's, in the set's order,
    for pushed and drawn robots alike (every figure of the verdict compared, no tolerance)."""
    gait = plan(dataclasses.replace(GaitParams(), num_steps=3))
    variants = perturbation_set()[1:6]  # both pushes, three draws
    serial = run_variants(PoolRunner(1), gait, variants)
    assert serial is not None and len({json.dumps(v.to_dict()) for v in serial}) == len(variants)
    assert run_variants(ThreadRunner(2), gait, variants) == serial
    assert run_variants(PoolRunner(2), gait, variants) == serial


def test_a_cancelled_thread_runner_starts_no_more_runs(monkeypatch) -> None:
    """Cancelled after its first verdict, the runner returns at once, without waiting for the runs in
    flight (one per thread), and the queued runs never start."""
    import threading

    from tuner.sim import robustness

    started: list[str] = []
    finished: list[str] = []
    release = threading.Event()

    def held(gait, variant, planned_torque_peak=None):
        started.append(variant.name)
        if variant != variants[0]:  # every other run waits until the test has its answer
            release.wait(30)
        verdict = simulate(gait, variant, planned_torque_peak=planned_torque_peak)
        finished.append(variant.name)
        return verdict

    monkeypatch.setattr(robustness, "simulate", held)
    gait = sim_gaits.standing(0.3)
    variants = perturbation_set()[1:]
    seen: list[int] = []
    verdicts = run_variants(
        ThreadRunner(2), gait, variants, cancelled=lambda: bool(seen), on_progress=lambda k, n: seen.append(k)
    )
    assert verdicts is None and seen == [1]
    assert finished == [variants[0].name]  # returned with the other thread's run still in flight
    release.set()
    deadline = time.monotonic() + 60
    while len(finished) < len(started) and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(0.2)
    assert len(finished) == len(started) <= 3 < len(variants), "the queue was dropped"
    with pytest.raises(ParameterError):
        ThreadRunner(0)


def test_nominal_comes_first_and_forked_runs_equal_serial_runs() -> None:
    gait = sim_gaits.standing(0.6)
    variants = perturbation_set(runs=3)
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
    report = evaluate_robustness(gait, variants=perturbation_set(runs=4), workers=1)
    assert report.walked == 0
    falls = [v.fall_time for v in report.verdicts]
    assert report.verdicts[report.worst_index].fall_time == min(falls)


@pytest.mark.slow
def test_the_default_gait_walks_in_every_perturbation_run() -> None:
    """Issue 3, item 6: ≥ 20 steps forward, stops and stands — on every variant of the set drawn from
    the profile's real ranges (issue 9), with the default's feed-forward and balance feedback (issue 10)."""
    gait = plan(GaitParams())
    assert gait.params.num_steps >= 20
    report = evaluate_robustness(gait)
    assert report.walked == report.total, report.describe()
    assert all(v.steps_completed >= 20 for v in report.verdicts)


def test_a_nominal_run_of_another_variant_is_refused() -> None:

    gait = sim_gaits.standing(0.1)
    variants = perturbation_set(runs=4)
    other = simulate(gait, variants[3])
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
    assert runner._procs == []


def test_child_process_runner_answers_a_whole_set_in_order_and_is_killed_when_read_early() -> None:
    """The children (one per core) run a set dealt round-robin and it is answered in the set's order,
    each verdict the in-process one; a reader that stops early (the first failure) kills the children
    still working, and the next set gets fresh ones."""
    from tuner.sim.variant_runner import ChildProcessRunner

    gait = sim_gaits.topple(lean_start=0.3, duration=1.5, lean=0.45)
    variants = perturbation_set()[1:5]
    expected = run_variants(PoolRunner(1), gait, variants)
    runner = ChildProcessRunner()
    try:
        assert run_variants(runner, gait, variants) == expected
        assert runner.restarts == 0
        first = run_variants(runner, gait, variants, stop_at_first_failure=True)
        assert first == expected[:1] and not first[0].walked
        assert runner.restarts == 1 and runner._procs and all(p.poll() is not None for p in runner._procs)
        assert run_variants(runner, gait, variants[2:]) == expected[2:]
    finally:
        runner.close()


def test_pool_runner_stops_at_the_first_failure_and_reports_progress() -> None:
    import math

    gait = sim_gaits.topple(lean_start=0.3, duration=2.0, lean=math.radians(25.0))
    variants = perturbation_set(runs=3)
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


def _state(pid: int) -> tuple[str, float]:
    """The process state letter (R, S, Z, …) of ``pid`` and the CPU time it used (s); ("gone", 0)."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            fields = fh.read().rsplit(")", 1)[1].split()
    except FileNotFoundError:
        return "gone", 0.0
    return fields[0], (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_a_killed_parent_leaves_no_child_behind() -> None:
    """Issue 14: after ``kill -9`` of serve the perturbation child kept simulating, orphaned. It must
    end at once — judged by the CPU time it still uses (it runs at nice 19: on a loaded machine its
    wall-clock time says little), against the seconds of CPU its simulation needs."""
    parent = (
        "import dataclasses\n"
        "from tuner.gait import GaitParams, plan\n"
        "from tuner.sim import perturbation_set\n"
        "from tuner.sim.variant_runner import ChildProcessRunner\n"
        "gait = plan(GaitParams(num_steps=60))\n"
        "runner = ChildProcessRunner()\n"
        "runner.start()\n"
        "print(*(p.pid for p in runner._procs), flush=True)\n"
        "list(runner.verdicts(gait, list(perturbation_set()[1:]), None, lambda: False))\n"
    )
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    proc = subprocess.Popen([sys.executable, "-c", parent], stdout=subprocess.PIPE, text=True, env=env)
    children = [int(pid) for pid in proc.stdout.readline().split()]
    try:
        deadline = time.monotonic() + 60
        # imported, compiled, simulating (each child runs its share of the set)
        while min(_state(c)[1] for c in children) < 2.0 and time.monotonic() < deadline:
            time.sleep(0.05)
        at_kill = {c: _state(c) for c in children}
        assert all(state in ("R", "S") for state, _cpu in at_kill.values()), at_kill
        proc.kill()  # SIGKILL: the parent cannot tell the children anything
        proc.wait()
        for child in children:
            state, cpu_at_kill = at_kill[child]
            cpu = cpu_at_kill
            while state not in ("gone", "Z") and time.monotonic() < deadline:
                time.sleep(0.02)
                state, used = _state(child)
                cpu = max(cpu, used)
            assert state in ("gone", "Z"), "a child outlived its parent"
            assert cpu - cpu_at_kill < 0.2, f"an orphan simulated on for {cpu - cpu_at_kill:.2f} s of CPU"
    finally:
        for child in children:
            if _state(child)[0] not in ("gone", "Z"):
                os.kill(child, signal.SIGKILL)
