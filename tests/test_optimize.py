"""``gait-tuner optimize``: constraints exclude what falls, workers share one storage, a kill -9 loses at
most the running trial, bad search spaces are one line. Tiny budgets on short walks (num_steps 3–4)."""

import contextlib
import dataclasses
import math
import os
import signal
import subprocess
import sys
import time

import optuna
import pytest

from tuner.cli import main
from tuner.gait import Gait, GaitParams
from tuner.optimize import (
    CandidateJudge,
    SearchSpace,
    StudySpec,
    create_study,
    feasible_trials,
    optimize,
    split_trials,
    storage_url,
)

SHORT = GaitParams(
    num_steps=4,
    stride_length=0.09,
    step_period=0.9,
    init_period=0.8,
    first_step_period=0.8,
    zmp_offset=0.023,
    body_pitch=math.radians(19.0),
    com_offset=0.001,
    knee_flexion=math.radians(50.0),
    ground_clearance=0.022,
    swing_fraction=0.25,
    double_support_ratio=0.13,
    swing_profile="thesis",
    feedforward="off",
    balance="off",
)
"""The former default gait (open loop) on a 4-step walk: it walks the nominal run but falls to the
mid-walk lateral push."""
FAST = {"stride_length": 0.1, "step_period": 0.75}
"""Faster than SHORT, within the speed limit, and (on the 4-step walk) walks every run of SET."""
SET = 4
"""The tests' perturbation set: nominal, the two pushes and one draw (a tiny, fast study)."""


def _cli(*args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "tuner.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, "PYTHONPATH": os.environ.get("PYTHONPATH", ".")},
    )


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("stride_length = [0.1, 0.05]\n", "give [low, high] with -0.12 <= low < high <= 0.2 m"),
        ("stride_length = [0.0, 0.5]\n", "give [low, high]"),
        ("no_such_field = [0, 1]\n", "unknown parameter 'no_such_field'"),
        ("hip_yaw = ['sideways']\n", "give a list of some of zero, level"),
        ("stride_length = [0.1\n", "cannot read the search space"),
        ("", "no parameters"),
        ("num_steps = [2.5, 2.9]\n", "an integer field: give [low, high] holding an integer"),  # a traceback
    ],
)
def test_a_bad_space_file_is_one_line_and_exit_code_2(tmp_path, capsys, text, message):
    space = tmp_path / "space.toml"
    space.write_text(text)
    assert (
        main(["optimize", "--space", str(space), "--trials", "1", "--storage", str(tmp_path / "s.db")]) == 2
    )
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err, err
    assert not (tmp_path / "s.db").exists()


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--trials", "0"], "trials=0 is not allowed: an int >= 1"),  # ran nothing, exit code 1
        (["--trials", "-1"], "trials=-1 is not allowed"),
        (["--timeout", "-5"], "timeout=-5.0 is not allowed: a finite number of seconds > 0"),
        (["--timeout", "nan"], "timeout=nan is not allowed"),  # never timed out: a hang
        (["--trials", "1", "--runs", "2"], "runs=2 is not allowed: an integer within 3..64"),  # a traceback
        (
            ["--trials", "1", "--seed", "-1"],
            "seed=-1 is not allowed: an integer within 0..4294967295",
        ),  # ditto
        (["--trials", "1", "--study-name", ""], "study_name='' is not allowed"),  # saved to gaits/.npz
        (["--trials", "1", "-o", "."], ".: Is a directory"),  # was refused after the study had run
    ],
)
def test_a_bad_budget_is_one_line_and_exit_code_2_before_the_study_exists(tmp_path, capsys, flags, message):
    assert main(["optimize", "--storage", str(tmp_path / "s.db"), "--no-record", *flags]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {message}") and err.count("\n") == 1, err
    assert not (tmp_path / "s.db").exists()


def test_a_failed_worker_is_named_and_a_bad_record_refused_before_the_study(tmp_path, capsys):
    """A worker that failed left only "0 trials, 0 feasible" (and "trials recorded to x.txt")."""
    db = str(tmp_path / "s.db")
    assert main(["optimize", "--storage", db, "--trials", "2", "--record", str(tmp_path / "x.txt")]) == 2
    assert "--record names a .rrd file" in capsys.readouterr().err and not os.path.exists(db)
    spec = StudySpec(storage=db, study_name="w", start=GaitParams.thesis_best_trial())
    optimize(spec, n_trials=2, timeout=None, workers=2, record=tmp_path / "x.txt")  # each worker refuses it
    assert "worker 1 (exit code 1), optimize worker 2 (exit code 1) failed" in capsys.readouterr().err


def test_dash_o_writes_the_best_gait_to_stdout_and_the_report_to_stderr(tmp_path, capsysbinary):
    """``-o -`` wrote a file named '-'."""
    db = str(tmp_path / "s.db")
    argv = ["optimize", "--num-steps", "4", "--runs", "3", "--trials", "1", "--no-record", "--storage", db]
    assert main([*argv, "-o", "-"]) == 0
    out, err = capsysbinary.readouterr()
    (tmp_path / "best.npz").write_bytes(out)
    assert Gait.load(tmp_path / "best.npz").params.num_steps == 4
    assert b"deployable (deploy's checks pass without --force)" in err and not os.path.exists("-")


def test_workers_beyond_the_trials_are_not_started(tmp_path):
    """``--workers 1000 --trials 1`` started 1000 processes, 999 of them with nothing to do."""
    record = tmp_path / "t.rrd"
    spec = StudySpec(storage=str(tmp_path / "s.db"), study_name="w", start=GaitParams.thesis_best_trial())
    study = optimize(spec, n_trials=1, timeout=None, workers=3, record=record)  # refused at the plan check
    assert len(study.trials) == 1
    assert sorted(p.name for p in tmp_path.glob("*.rrd")) == ["t-w1.rrd"]  # each worker opens its own


def test_space_narrows_the_metadata_and_round_trips():
    space = SearchSpace.from_mapping(
        {"stride_length": [0.05, 0.1], "hip_yaw": ["level"], "num_steps": [3, 5]}
    )
    assert space.names == ("stride_length", "num_steps", "hip_yaw")
    assert SearchSpace.from_mapping(space.to_dict()) == space
    assert SearchSpace.default().ranges[0] == ("stride_length", -0.12, 0.2)  # GaitParams metadata
    assert split_trials(5, 2) == [3, 2] and split_trials(None, 2) == [None, None]
    assert storage_url("a.db").startswith("sqlite:////") and storage_url("mysql://h/db") == "mysql://h/db"


@pytest.mark.slow
def test_constraints_exclude_a_faster_candidate_that_does_not_walk_every_run(tmp_path):
    spec = StudySpec(
        storage=str(tmp_path / "s.db"),
        study_name="c",
        space=SearchSpace.from_mapping({"stride_length": [0.08, 0.12], "step_period": [0.6, 0.95]}),
        start=SHORT,
        runs=SET,
    )
    judge = CandidateJudge("speed", spec.evaluator())
    fragile = judge(SHORT)
    fast = judge(dataclasses.replace(SHORT, **FAST))
    assert fast.feasible and fast.walked == fast.total == SET
    assert not fragile.feasible and fragile.stage == "set" and fragile.constraints[0] >= 1
    assert fragile.value > 0  # it walks the nominal run: only the constraint excludes it
    # The variant that failed first now leads the set: the next such candidate stops after 2 runs.
    again = judge(SHORT)
    assert again.evaluation is not None and again.evaluation.robustness is not None
    assert again.evaluation.robustness.total == 2 and again.evaluation.robustness.skipped == SET - 2

    study = create_study(spec)  # enqueues the start (SHORT)
    study.enqueue_trial(FAST)
    optimize(spec, n_trials=2, timeout=None, record=tmp_path / "trials.rrd")
    trials = study.get_trials()
    assert [t.params for t in trials] == [{"stride_length": 0.09, "step_period": 0.9}, FAST]
    assert trials[0].constraints["runs_not_walked"] >= 1  # told to Optuna as a constraint
    assert all(c <= 0 for c in trials[1].constraints.values())
    assert feasible_trials(study) == [trials[1]]
    assert (tmp_path / "trials.rrd").stat().st_size > 10_000  # both evaluated trials recorded


def test_a_plan_check_failure_costs_no_simulation():
    outcome = CandidateJudge("speed")(GaitParams.thesis_best_trial())
    assert outcome.stage == "plan" and outcome.evaluation is None
    assert outcome.constraints[1] > 0 and not outcome.feasible  # 9.1 rad/s at lift-off


@pytest.mark.slow
def test_two_workers_share_one_study_and_the_best_gait_is_saved_deployable(tmp_path):
    db, out = tmp_path / "s.db", tmp_path / "best.npz"
    space = tmp_path / "space.toml"
    space.write_text("stride_length = [0.06, 0.1]\nstep_period = [0.8, 0.95]\n")
    args = ("optimize", "--space", str(space), "--num-steps", "3", "--storage", str(db), "--seed", "3")
    args += ("--runs", str(SET))
    run = _cli(*args, "--workers", "2", "--trials", "4", "--no-record", "-o", str(out))
    assert run.returncode == 0, run.stdout + run.stderr
    study = optuna.load_study(study_name="gait-speed", storage=storage_url(str(db)))
    trials = study.get_trials()
    assert len(trials) == 4 and all(t.state == optuna.trial.TrialState.COMPLETE for t in trials)
    assert len({tuple(sorted(t.params.items())) for t in trials}) == 4  # no duplicated trial
    assert len({t.user_attrs["worker"] for t in trials}) == 2  # both workers counted in one study
    assert "deployable (deploy's checks pass without --force)" in run.stdout
    saved = Gait.load(out)
    assert (
        saved.params.num_steps == 3
        and saved.params.stride_length == feasible_trials(study)[0].params["stride_length"]
    )
    # The same study resumed with another objective is refused in one line.
    again = _cli(*args, "--objective", "energy", "--study-name", "gait-speed", "--trials", "1", "--no-record")
    assert again.returncode == 2 and "needs a new --study-name" in again.stderr


@pytest.mark.slow
@pytest.mark.parametrize(("sig", "code"), [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signal_ends_the_study_saves_the_best_and_exits_with_its_code(tmp_path, sig, code):
    """The exit code was 0, as if the study had run its budget (README: 130 Ctrl-C, 143 SIGTERM)."""
    db, out = tmp_path / "s.db", tmp_path / "best.npz"
    args = ("optimize", "--num-steps", "3", "--runs", "3", "--storage", str(db), "--no-record")
    proc = subprocess.Popen(
        [sys.executable, "-m", "tuner.cli", *args, "--trials", "100", "-o", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": os.environ.get("PYTHONPATH", ".")},
    )
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            time.sleep(0.5)
            with contextlib.suppress(KeyError):  # not created yet
                study = optuna.load_study(study_name="gait-speed", storage=storage_url(str(db)))
                if feasible_trials(study):
                    break
        proc.send_signal(sig)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == code, stderr
    assert "interrupted: the finished trials are kept" in stderr and "Traceback" not in stderr
    assert "saved with its verdict: deployable" in stdout and Gait.load(out).params.num_steps == 3


@pytest.mark.slow
def test_kill_9_loses_at_most_the_running_trial_and_the_study_resumes(tmp_path):
    db = tmp_path / "s.db"
    args = ("optimize", "--num-steps", "3", "--storage", str(db), "--seed", "1", "--no-record")
    proc = subprocess.Popen(
        [sys.executable, "-m", "tuner.cli", *args, "--trials", "100"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env={**os.environ, "PYTHONPATH": os.environ.get("PYTHONPATH", ".")},
    )
    url = storage_url(str(db))
    try:
        deadline = time.monotonic() + 240
        complete = 0
        while complete < 3 and time.monotonic() < deadline:
            time.sleep(0.5)
            try:
                study = optuna.load_study(study_name="gait-speed", storage=url)
            except KeyError:  # not created yet
                continue
            complete = len(study.get_trials(states=(optuna.trial.TrialState.COMPLETE,)))
        assert complete >= 3
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    study = optuna.load_study(study_name="gait-speed", storage=url)
    before = study.get_trials()
    lost = [t for t in before if t.state != optuna.trial.TrialState.COMPLETE]
    assert len(lost) <= 1
    run = _cli(*args, "--trials", "2")
    assert run.returncode in (0, 1), run.stderr
    after = optuna.load_study(study_name="gait-speed", storage=url).get_trials()
    done = [t for t in after if t.state == optuna.trial.TrialState.COMPLETE]
    assert len(done) == len(before) - len(lost) + 2
    assert len(after) - len(done) <= 1  # only the killed worker's trial (RUNNING, or FAIL after GRACE)
