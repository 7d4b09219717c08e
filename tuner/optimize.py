"""Search for the best gait with Optuna: ``gait-tuner optimize`` and the browser's Auto-tune (issue 11).

A study maximises the measured forward speed (or another :data:`OBJECTIVES` entry) of gaits
planned from a :class:`SearchSpace` of :class:`~tuner.gait.GaitParams` fields, *subject to* three
constraints told to Optuna (``Trial.set_constraint``, which replaces the ``constraints_func`` that
Optuna 5 deprecated) rather than folded into the score as penalties, so the sampler knows a fast
gait that falls is infeasible, not merely worse (each is feasible at ≤ 0):

1. the runs of the perturbation set that did not walk (DESIGN.md §4: a gait is only trusted when it
   walks on every plausible robot); count;
2. the planned peak joint speed minus :data:`MAX_SPEED_FRACTION` × the MX-28 no-load speed (the
   deploy path refuses more, ``tuner.robot.checks``), as a fraction of the no-load speed;
3. the planned torque (inverse dynamics of the planned motion) sustained over 40 ms, minus the stall
   torque, as a fraction of the stall torque (:func:`sustained_torque_fraction` says why not the
   single-tick peak).

A candidate is carried only as far as it must be (multi-fidelity): plan → the planned speed and torque
checks → the nominal run → the rest of the set, stopping at the first run that does not walk. The set
is run hardest-first (the variants that failed most often so far in this process lead), so an
infeasible candidate usually costs one or two runs instead of nine. A candidate stopped early is
still a *complete* trial with its constraint values (the TPE sampler learns from infeasible trials;
a pruned one would carry none); with CMA-ES, whose Optuna sampler has no ``constraints_func``, it is
recorded as pruned instead, which CMA-ES ignores: the infeasible sample is rejected, not penalised.

Every candidate is evaluated by :class:`tuner.evaluation.Evaluator` (the path ``simulate`` and the
browser judge on), serially in the worker process: on this 2-core machine the forked perturbation pool
was slower than a serial loop, so parallelism comes from several study workers instead, processes
sharing one Optuna storage (SQLite by default; any RDB URL lets several machines share a study,
``docs/optimize.md``). A heartbeat marks a killed worker's running trial failed, so a study resumes
after ``kill -9`` losing at most that trial.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import math
import multiprocessing
import os
import sys
import tomllib
import warnings
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from tuner.darwin import STALL_TORQUE
from tuner.errors import ParameterError, TunerError
from tuner.evaluation import Evaluation, Evaluator
from tuner.gait import Gait, GaitParams
from tuner.sim.metrics import SWING_LOAD_WINDOW, planned_peak_speed_fraction
from tuner.sim.model import ModelVariant
from tuner.sim.robustness import PERTURBATION_RUNS, Cancelled, PoolRunner, perturbation_set
from tuner.sim.run import SimResult, planned_torque, robot_for, simulate

if TYPE_CHECKING:
    import optuna

MAX_SPEED_FRACTION = 0.9
"""Planned peak joint speed allowed, as a fraction of the MX-28 no-load speed: the deploy path
(``DeployConfig.speed_fraction``) refuses a gait whose per-tick change is larger."""
MAX_TORQUE_FRACTION = 1.0
"""Planned peak joint torque allowed, as a fraction of the stall torque (a servo cannot give more)."""
OBJECTIVES: dict[str, Literal["maximize", "minimize"]] = {
    "speed": "maximize",
    "margin": "maximize",
    "energy": "minimize",
}
"""What a study optimises, and which way: ``speed`` the nominal run's measured forward speed (m/s);
``margin`` 1 − the worst run's share of ticks with the CoP on a sole edge (the sole rolling,
``Verdict.cop_edge_fraction``: the CoP margin itself is ~0 for every gait); ``energy`` the nominal
run's cost of transport Σ|τ·q̇|·Δt / (m g · distance) (dimensionless)."""
RUNS = (3, 64)
"""Sizes a study's perturbation set may have: at least the nominal robot and the two pushes; count."""
WORST = {"speed": 0.0, "margin": 0.0, "energy": 1e3}
"""The objective told for a candidate that has no run to measure (finite: Optuna's samplers take no
NaN and TPE handles no infinity); it is infeasible anyway."""
DEFAULT_FREE = (
    "stride_length",
    "step_period",
    "double_support_ratio",
    "zmp_offset",
    "body_pitch",
    "com_offset",
    "ground_clearance",
    "swing_fraction",
    "knee_flexion",
)
"""Parameters searched when no space is given: those the default-gait search found to matter
(DESIGN.md §4: double support, ZMP offset δ, body pitch θbp, CoM offset ν, swing height, period,
stride) and those that set the swing leg's joint speed (swing fraction α, knee flexion θkf)."""
HEARTBEAT = 5
"""A running trial's heartbeat in an RDB storage; s. A trial silent for :data:`GRACE` is failed."""
GRACE = 15
"""Seconds without a heartbeat after which a running trial is taken as dead (its worker was killed)."""


CONSTRAINTS = ("runs_not_walked", "planned_speed_over_limit", "planned_torque_over_stall")
"""The names of the three constraints (``Trial.set_constraint``), in :attr:`Outcome.constraints` order."""


class OptimizeError(TunerError):
    """A study cannot be run as asked (bad search space, storage, or a study made differently)."""


@dataclass(frozen=True)
class SearchSpace:
    """The GaitParams fields a study frees: numeric ranges and string choices (the rest stay fixed)."""

    ranges: tuple[tuple[str, float, float], ...] = ()
    """(field, low, high) of each numeric field searched, within its GaitParams range; SI units."""
    choices: tuple[tuple[str, tuple[str, ...]], ...] = ()
    """(field, allowed values) of each string field searched."""

    @classmethod
    def from_names(cls, names: Sequence[str]) -> SearchSpace:
        """The named fields over their whole GaitParams ``range`` / ``choices`` metadata."""
        fields = {f.name: f for f in dataclasses.fields(GaitParams)}
        ranges, choices = [], []
        for name in names:
            if name not in fields:
                raise ParameterError(name, None, f"unknown parameter; known: {', '.join(fields)}")
            meta = fields[name].metadata
            if meta["range"] is None:
                choices.append((name, tuple(meta["choices"])))
            else:
                ranges.append((name, float(meta["range"][0]), float(meta["range"][1])))
        if not names:
            raise ParameterError("space", "", "at least one parameter to search")
        return cls(tuple(ranges), tuple(choices))

    @classmethod
    def around(cls, start: GaitParams, names: Sequence[str], span: float) -> SearchSpace:
        """The named fields within ``start`` ± ``span`` × |value| (clipped to their GaitParams range;
        the whole range for a zero value or ``span`` 0): the browser's "search near what I have"."""
        whole = cls.from_names(names)
        if span <= 0:
            return whole
        ranges = []
        for name, lo, hi in whole.ranges:
            v = float(getattr(start, name))
            half = abs(v) * span
            ranges.append((name, max(lo, v - half), min(hi, v + half)) if half > 0 else (name, lo, hi))
        return cls(tuple(ranges), whole.choices)

    @classmethod
    def default(cls) -> SearchSpace:
        """:data:`DEFAULT_FREE` over their GaitParams ranges."""
        return cls.from_names(DEFAULT_FREE)

    @classmethod
    def from_mapping(cls, values: dict[str, Any], source: str = "the search space") -> SearchSpace:
        """``{field: [low, high]}`` for a number (within its GaitParams range) or ``{field: [choice, …]}``.

        The fields listed are the ones searched; each entry narrows the metadata of
        :class:`GaitParams`, never widens it.
        """
        fields = {f.name: f for f in dataclasses.fields(GaitParams)}
        if not values:
            raise OptimizeError(f"{source}: no parameters; list e.g. stride_length = [0.08, 0.14]")
        ranges, choices = [], []
        for name, value in values.items():
            if name not in fields:
                raise OptimizeError(f"{source}: unknown parameter {name!r}; known: {', '.join(fields)}")
            meta = fields[name].metadata
            if meta["range"] is None:
                allowed = tuple(meta["choices"])
                ok = isinstance(value, list) and value and all(v in allowed for v in value)
                if not ok:
                    raise OptimizeError(
                        f"{source}: {name} = {value!r}; give a list of some of {', '.join(allowed)}"
                    )
                choices.append((name, tuple(dict.fromkeys(value))))
                continue
            lo_m, hi_m = meta["range"]
            pair = isinstance(value, list) and len(value) == 2
            numbers = pair and all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)
            if not numbers or not (lo_m <= value[0] < value[1] <= hi_m) or not all(map(math.isfinite, value)):
                raise OptimizeError(
                    f"{source}: {name} = {value!r}; give [low, high] with {lo_m:g} <= low < high <= {hi_m:g}"
                    f" {meta['unit']}".rstrip()
                )
            if fields[name].type in (int, "int") and math.ceil(value[0]) > math.floor(value[1]):
                raise OptimizeError(  # the sampler draws integers: was Optuna's ValueError per trial
                    f"{source}: {name} = {value!r}; an integer field: give [low, high] holding an integer"
                )
            ranges.append((name, float(value[0]), float(value[1])))
        return cls(tuple(ranges), tuple(choices))

    @classmethod
    def load(cls, path: Path) -> SearchSpace:
        """A TOML file of :meth:`from_mapping` entries (e.g. ``stride_length = [0.08, 0.14]``)."""
        try:
            values = tomllib.loads(Path(path).read_text())
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
            raise OptimizeError(f"cannot read the search space {path}: {exc}") from exc
        return cls.from_mapping(values, str(path))

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(r[0] for r in self.ranges) + tuple(c[0] for c in self.choices)

    def to_dict(self) -> dict[str, list]:
        """The inverse of :meth:`from_mapping` (JSON/TOML-safe)."""
        out: dict[str, list] = {name: [lo, hi] for name, lo, hi in self.ranges}
        out.update({name: list(values) for name, values in self.choices})
        return out

    def suggest(self, trial: optuna.Trial, start: GaitParams) -> GaitParams:
        """The trial's parameters: ``start`` with every searched field drawn by the sampler."""
        kinds = {f.name: f.type for f in dataclasses.fields(GaitParams)}
        values: dict[str, Any] = {}
        for name, lo, hi in self.ranges:
            if kinds[name] in (int, "int"):
                values[name] = trial.suggest_int(name, math.ceil(lo), math.floor(hi))
            else:
                values[name] = trial.suggest_float(name, lo, hi)
        for name, allowed in self.choices:
            values[name] = trial.suggest_categorical(name, list(allowed))
        return replace(start, **values)

    def start_values(self, start: GaitParams) -> dict[str, Any]:
        """``start``'s values of the searched fields that lie inside the space (to enqueue it first)."""
        out: dict[str, Any] = {}
        for name, lo, hi in self.ranges:
            if lo <= getattr(start, name) <= hi:
                out[name] = getattr(start, name)
        for name, allowed in self.choices:
            if getattr(start, name) in allowed:
                out[name] = getattr(start, name)
        return out


@dataclass(frozen=True)
class Outcome:
    """A candidate judged as far as it needed to be, as the study sees it."""

    value: float
    """The objective (:data:`OBJECTIVES`)."""
    constraints: tuple[float, float, float]
    """(runs not walked, planned speed over its limit, planned torque over its limit); feasible ≤ 0."""
    stage: str
    """How far it went: "plan" (refused by planning or the plan checks), "nominal" (failed the nominal
    run), "set" (reached the perturbation set)."""
    walked: int
    """Runs of the set that walked; count."""
    total: int
    """Runs in the set; count."""
    reason: str
    """One line: why it is infeasible, or "walked k of N"."""
    evaluation: Evaluation | None = None
    """The evaluation (None when planning failed before a gait existed)."""

    @property
    def feasible(self) -> bool:
        return all(c <= 0 for c in self.constraints)

    def attrs(self) -> dict[str, Any]:
        """What a trial stores (``user_attrs``): JSON-safe, the verdict and report only when feasible."""
        out: dict[str, Any] = {
            "constraints": list(self.constraints),
            "stage": self.stage,
            "walked": self.walked,
            "total": self.total,
            "reason": self.reason,
        }
        if self.evaluation is not None and self.evaluation.verdict is not None:
            out["speed"] = self.evaluation.verdict.speed
        if self.feasible and self.evaluation is not None:
            out["evaluation"] = json.dumps(self.evaluation.to_dict())
        return out


def sustained_torque_fraction(tau: np.ndarray) -> float:
    """Peak over joints of |τ| averaged over :data:`~tuner.sim.metrics.SWING_LOAD_WINDOW` ticks, / stall.

    The planned torque (:func:`~tuner.sim.run.planned_torque`) jumps for a tick at every change of
    support, where the least-norm split of the ground wrench switches from two feet to one (the
    default gait: 1.34 × stall for one tick, 0.65 at its 99th percentile): an artefact of the split, not
    a demand of the motion, which a servo meets with a tick of tracking error. A demand above stall
    sustained for 40 ms (the window the verdict uses for swing loads) is one the servo cannot meet.
    """
    if len(tau) < SWING_LOAD_WINDOW:
        return float(np.abs(tau).max(initial=0.0) / STALL_TORQUE)
    window = np.lib.stride_tricks.sliding_window_view(np.abs(tau), SWING_LOAD_WINDOW, axis=0)
    return float(window.mean(axis=-1).max() / STALL_TORQUE)


def cost_of_transport(result: SimResult) -> float:
    """Σ|τ·q̇|·Δt / (m g · distance) of a run: the actuators' mechanical work per weight and metre."""
    if len(result.t) < 2 or result.verdict.distance <= 1e-3:
        return math.inf
    dt = float(result.t[1] - result.t[0])
    work = float(np.abs(result.tau * result.qd).sum() * dt)
    return work / (robot_for(result.variant).fcm.weight * result.verdict.distance)


@dataclass
class CandidateJudge:
    """Judges candidates for a study: the multi-fidelity stages over one :class:`Evaluator`."""

    objective: str = "speed"
    """A key of :data:`OBJECTIVES`."""
    evaluator: Evaluator = field(default_factory=lambda: Evaluator(runner=PoolRunner(1)))
    """Plans, simulates and runs the set (serially by default: see the module docstring)."""
    failures: Counter[str] = field(default_factory=Counter)
    """How often each variant (by name) was the first to fail here: the set runs hardest-first."""

    def __post_init__(self) -> None:
        if self.objective not in OBJECTIVES:
            raise ParameterError("objective", self.objective, f"one of {', '.join(OBJECTIVES)}")

    def _hardest_first(self, base: ModelVariant) -> tuple[ModelVariant, ...]:
        variants = self.evaluator.perturbation_set(base)
        rest = sorted(variants[1:], key=lambda v: -self.failures[v.name])  # stable: ties keep set order
        return (variants[0], *rest)

    def __call__(self, params: GaitParams, cancelled: Cancelled | None = None) -> Outcome:
        total = len(self.evaluator.perturbation_set(self.evaluator.variant))
        worst = WORST[self.objective]
        try:
            gait = self.evaluator.plan(params)
        except TunerError as exc:
            return Outcome(worst, (float(total), 1.0, 1.0), "plan", 0, total, f"cannot plan: {exc}")
        if not gait.buildable:
            return Outcome(
                worst, (float(total), 1.0, 1.0), "plan", 0, total, f"unbuildable: {gait.violations[0]}"
            )
        speed = planned_peak_speed_fraction(gait) - MAX_SPEED_FRACTION
        # The planned inverse dynamics, once per candidate: every run of the set is given its peak.
        tau = planned_torque(gait, self.evaluator.variant)
        peak = float(np.abs(tau).max() / STALL_TORQUE)
        torque = sustained_torque_fraction(tau) - MAX_TORQUE_FRACTION
        if speed > 0 or torque > 0:
            why = "planned joint speed" if speed > 0 else "planned torque"
            limit = f"{MAX_SPEED_FRACTION:g} × no-load" if speed > 0 else "stall"
            return Outcome(
                worst, (float(total), speed, torque), "plan", 0, total, f"{why} above {limit}", None
            )
        evaluator = replace(
            self.evaluator,
            simulate=lambda g, v: simulate(g, v, planned_torque_peak=peak),
            perturbation_set=self._hardest_first,
        )
        evaluation = evaluator.evaluate(gait, robust=True, stop_at_first_failure=True, cancelled=cancelled)
        value = self._value(evaluation)
        if evaluation.verdict is None or evaluation.result is None:
            reason = evaluation.error or "the simulation failed"
            return Outcome(worst, (float(total), speed, torque), "nominal", 0, total, reason, evaluation)
        report = evaluation.robustness
        if report is None:  # the nominal run failed: the set was not run
            reason = "nominal: " + "; ".join(evaluation.verdict.reasons)
            return Outcome(value, (float(total), speed, torque), "nominal", 0, total, reason, evaluation)
        failed = [
            (var, ver) for var, ver in zip(report.variants, report.verdicts, strict=True) if not ver.walked
        ]
        if failed:
            self.failures[failed[0][0].name] += 1
            reason = f"{failed[0][0].name}: {'; '.join(failed[0][1].reasons)}"
        else:
            reason = f"walked {report.walked} of {total}"
        return Outcome(
            value,
            (float(total - report.walked), speed, torque),
            "set",
            report.walked,
            total,
            reason,
            evaluation,
        )

    def _value(self, evaluation: Evaluation) -> float:
        verdict, result = evaluation.verdict, evaluation.result
        if verdict is None or result is None:
            return WORST[self.objective]
        if self.objective == "speed":
            return float(verdict.speed)
        if self.objective == "energy":
            return min(cost_of_transport(result), WORST["energy"])
        verdicts = (verdict,) if evaluation.robustness is None else evaluation.robustness.verdicts
        return 1.0 - max(v.cop_edge_fraction if v.cop_edge_fraction is not None else 1.0 for v in verdicts)


def storage_url(storage: str) -> str:
    """An Optuna RDB URL: a URL as given (``postgresql://…``, ``mysql+pymysql://…``), a path as SQLite."""
    return storage if "://" in storage else f"sqlite:///{Path(storage).resolve()}"


def open_storage(storage: str) -> optuna.storages.RDBStorage:
    """The study storage with a heartbeat (a killed worker's running trial is failed after GRACE s)."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    try:
        with warnings.catch_warnings():  # the heartbeat is "experimental" since Optuna 2.9
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            return optuna.storages.RDBStorage(
                storage_url(storage),
                heartbeat_interval=HEARTBEAT,
                grace_period=GRACE,
                engine_kwargs={"connect_args": {"timeout": 60}} if "://" not in storage else None,
            )
    except Exception as exc:  # sqlalchemy / driver errors: a bad URL, an unreachable server
        raise OptimizeError(f"cannot open the study storage {storage!r}: {exc}") from exc


def _perturbation_set(base: ModelVariant, runs: int) -> tuple[ModelVariant, ...]:
    return perturbation_set(base=base, runs=runs)


MAX_SEED = 2**32 - 1
"""Largest seed numpy's generator (under Optuna's samplers) takes."""


@dataclass(frozen=True)
class StudySpec:
    """Everything a study worker needs (picklable: workers are separate processes)."""

    storage: str
    """A SQLite file path or an Optuna RDB URL."""
    study_name: str
    objective: str = "speed"
    space: SearchSpace = field(default_factory=SearchSpace.default)
    start: GaitParams = field(default_factory=GaitParams)
    """The fixed fields' values, and the first candidate (enqueued when the study is new)."""
    sampler: str = "tpe"
    """"tpe" or "cmaes"."""
    seed: int | None = None
    variant: ModelVariant = field(default_factory=ModelVariant)
    """The nominal robot the set is built around."""
    runs: int = PERTURBATION_RUNS
    """Size of the perturbation set every candidate must walk (nominal first); count. Fewer runs
    search faster but judge less: the shipped set is the one a gait must pass to be trusted."""

    def __post_init__(self) -> None:
        if self.objective not in OBJECTIVES:
            raise ParameterError("objective", self.objective, f"one of {', '.join(OBJECTIVES)}")
        if self.sampler not in ("tpe", "cmaes"):
            raise ParameterError("sampler", self.sampler, "tpe or cmaes")
        if not (isinstance(self.runs, int) and RUNS[0] <= self.runs <= RUNS[1]):
            raise ParameterError("runs", self.runs, f"an integer within {RUNS[0]}..{RUNS[1]}")
        if not self.study_name.strip():
            raise ParameterError("study_name", self.study_name, "a non-empty name")
        if self.seed is not None and not 0 <= self.seed <= MAX_SEED:
            raise ParameterError("seed", self.seed, f"an integer within 0..{MAX_SEED}")

    def evaluator(self) -> Evaluator:
        """The evaluator of this study's candidates: its robot and its perturbation set, serially."""
        return Evaluator(
            variant=self.variant,
            perturbation_set=functools.partial(_perturbation_set, runs=self.runs),
            runner=PoolRunner(1),
        )

    def identity(self) -> dict[str, Any]:
        """What a study is created with and must be resumed with (stored in its ``user_attrs``)."""
        return {
            "objective": self.objective,
            "space": self.space.to_dict(),
            "start": self.start.to_dict(),
            "runs": self.runs,
        }


def make_sampler(spec: StudySpec, worker: int = 0) -> optuna.samplers.BaseSampler:
    """TPE with the constraints, or CMA-ES started at the start values; worker ``i`` seeds ``seed + i``
    (the workers of one seeded study must not draw the same candidates)."""
    import optuna

    seed = None if spec.seed is None else spec.seed + worker
    if spec.sampler == "cmaes":
        x0 = {k: v for k, v in spec.space.start_values(spec.start).items() if not isinstance(v, str)}
        return optuna.samplers.CmaEsSampler(
            x0=x0 or None,
            seed=seed,
            independent_sampler=optuna.samplers.RandomSampler(seed=seed),
            warn_independent_sampling=False,
        )
    return optuna.samplers.TPESampler(seed=seed, multivariate=True)


def create_study(spec: StudySpec) -> optuna.Study:
    """Create the study or load it to resume; refuses one created with another objective/space/start."""
    import optuna

    storage = open_storage(spec.storage)
    study = optuna.create_study(
        storage=storage,
        study_name=spec.study_name,
        direction=OBJECTIVES[spec.objective],
        sampler=make_sampler(spec),
        load_if_exists=True,
    )
    if study.direction.name.lower() != OBJECTIVES[spec.objective]:
        raise OptimizeError(
            f"study {spec.study_name!r} {study.direction.name.lower()}s its objective; "
            f"--objective {spec.objective} needs a new --study-name"
        )
    stored = study.user_attrs.get("identity")
    identity = spec.identity()
    if stored is None:
        study.set_user_attr("identity", identity)
        start = spec.space.start_values(spec.start)
        if start and not study.trials:
            study.enqueue_trial(start)
    elif stored != identity:
        changed = [k for k in identity if stored.get(k) != identity[k]]
        raise OptimizeError(
            f"study {spec.study_name!r} was created with another {' and '.join(changed)}; "
            "resume it with the same options or choose a new --study-name"
        )
    return study


def _tell_state(spec: StudySpec, outcome: Outcome) -> bool:
    """Whether the trial is kept COMPLETE (else pruned: CMA-ES rejects infeasible samples)."""
    return spec.sampler == "tpe" or outcome.feasible


def _no_interrupt_traceback(record: logging.LogRecord) -> bool:
    """Optuna logs the trial a Ctrl-C / SIGTERM ends with its traceback (a failure of the trial, not
    of the tuner); the interrupt itself ends the command with one line."""
    return not (record.exc_info and isinstance(record.exc_info[1], KeyboardInterrupt))


def run_worker(
    spec: StudySpec,
    n_trials: int | None,
    timeout: float | None,
    worker: int = 0,
    record: Path | None = None,
    nice: int = 0,
    on_trial: Callable[[optuna.trial.FrozenTrial], None] | None = None,
    stop: Callable[[], bool] | None = None,
) -> None:
    """Run trials of the (existing) study until ``n_trials``, ``timeout`` or ``stop()``.

    Each evaluated trial is logged to the rerun recording ``record`` when given. ``nice`` lowers this
    process's priority (the browser's background study). The target of the worker processes.
    """
    import optuna

    if nice:
        os.nice(nice)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    logging.getLogger("optuna.study._optimize").addFilter(_no_interrupt_traceback)
    study = optuna.load_study(
        study_name=spec.study_name, storage=open_storage(spec.storage), sampler=make_sampler(spec, worker)
    )
    judge = CandidateJudge(spec.objective, spec.evaluator())
    from tuner.recording import Recording

    with Recording(record) as recording:

        def objective(trial: optuna.Trial) -> float:
            outcome = judge(spec.space.suggest(trial, spec.start))
            trial.set_user_attr("worker", f"{worker} (pid {os.getpid()})")
            for key, value in outcome.attrs().items():
                trial.set_user_attr(key, value)
            for key, value in zip(CONSTRAINTS, outcome.constraints, strict=True):
                trial.set_constraint(key, value)
            evaluation = outcome.evaluation
            if recording.enabled and evaluation is not None and evaluation.result is not None:
                report = evaluation.robustness
                recording.log_trial(evaluation.result, None if report is None else report.to_dict())
            if not _tell_state(spec, outcome):
                raise optuna.TrialPruned(outcome.reason)
            return outcome.value

        callbacks = []
        if on_trial is not None:
            callbacks.append(lambda _study, trial: on_trial(trial))
        if stop is not None:
            callbacks.append(lambda study, _trial: study.stop() if stop() else None)
        study.optimize(objective, n_trials=n_trials, timeout=timeout, callbacks=callbacks)


def worker_main(
    spec: StudySpec, n_trials: int | None, timeout: float | None, worker: int, record, nice
) -> None:
    """:func:`run_worker` as a process's target (optimize's workers, the browser's background study)."""
    try:
        run_worker(spec, n_trials, timeout, worker, record, nice)
    except KeyboardInterrupt:
        pass


def worker_record_path(record: Path | None, worker: int, workers: int) -> Path | None:
    """Each worker process records its own trials: ``x.rrd`` for one worker, ``x-w1.rrd`` … for more."""
    if record is None or workers == 1:
        return record
    return record.with_name(f"{record.stem}-w{worker + 1}{record.suffix}")


def split_trials(n_trials: int | None, workers: int) -> list[int | None]:
    """``n_trials`` shared out over ``workers`` (None: unlimited, until the timeout)."""
    if n_trials is None:
        return [None] * workers
    return [n_trials // workers + (i < n_trials % workers) for i in range(workers)]


def feasible_trials(study: optuna.Study) -> list[optuna.trial.FrozenTrial]:
    """The complete trials that met every constraint, best first."""
    import optuna

    done = [
        t
        for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))
        if all(c <= 0 for c in t.user_attrs.get("constraints", (1.0,))) and t.value is not None
    ]
    sign = -1.0 if study.direction == optuna.study.StudyDirection.MAXIMIZE else 1.0
    return sorted(done, key=lambda t: sign * float(t.value or 0.0))


def trial_params(spec: StudySpec, trial: optuna.trial.FrozenTrial) -> GaitParams:
    """The GaitParams a trial evaluated."""
    return replace(spec.start, **trial.params)


def save_best(spec: StudySpec, trial: optuna.trial.FrozenTrial, path: Path) -> tuple[Gait, str]:
    """Re-plan the trial's gait (planning is deterministic) and save it with its stored verdict and
    robustness report, like ``simulate -o``; returns the gait and whether ``deploy`` would take it."""
    from tuner.gait import plan
    from tuner.robot.checks import DeployRefused, GaitFrames, check_gait
    from tuner.sim.run import controller_arrays

    gait = plan(trial_params(spec, trial))
    report = json.loads(trial.user_attrs["evaluation"])
    path.parent.mkdir(parents=True, exist_ok=True)
    gait.save(
        path,
        verdict=report["verdict"],
        robustness=report.get("robustness"),
        controller_arrays=controller_arrays(gait, spec.variant.profile),
    )
    try:
        check_gait(GaitFrames.read(path))
        deployable = "deployable (deploy's checks pass without --force)"
    except DeployRefused as exc:
        deployable = f"NOT deployable: {exc}"
    return gait, deployable


def describe_trial(trial: optuna.trial.FrozenTrial) -> str:
    """One line: number, objective, k of N, reason."""
    a = trial.user_attrs
    value = "n/a" if trial.value is None else f"{trial.value:.4f}"
    reason = a.get("reason", trial.state.name.lower())
    walked = f"walked {a.get('walked', 0)} of {a.get('total', '?')}"
    return f"trial {trial.number}: objective {value}, {walked} — {reason}"


def optimize(
    spec: StudySpec,
    *,
    n_trials: int | None,
    timeout: float | None,
    workers: int = 1,
    record: Path | None = None,
    progress: bool = False,
) -> optuna.Study:
    """Run the study with ``workers`` processes on its storage (this one when 1) and return it.
    Ctrl-C (KeyboardInterrupt) ends it and propagates; the finished trials are in the storage.

    ``progress`` shows a tqdm bar of the trials finished (by every worker) and the best so far.
    """
    if workers < 1:
        raise ParameterError("workers", workers, "an int >= 1")
    if n_trials is None and timeout is None:
        raise ParameterError("trials", None, "give --trials N, --timeout SECONDS, or both")
    if spec.seed is not None and spec.seed + workers - 1 > MAX_SEED:  # worker i seeds seed + i
        raise ParameterError(
            "seed", spec.seed, f"an integer within 0..{MAX_SEED - workers + 1} for {workers} workers"
        )
    if n_trials is not None and n_trials < 1:
        raise ParameterError("trials", n_trials, "an int >= 1")
    if timeout is not None and not (math.isfinite(timeout) and timeout > 0):  # NaN never times out
        raise ParameterError("timeout", timeout, "a finite number of seconds > 0")
    study = create_study(spec)
    before = len(study.trials)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_trials, unit="trial", file=sys.stderr, dynamic_ncols=True)

    def show() -> None:
        if bar is None:
            return
        trials = study.get_trials(deepcopy=False)
        finished = sum(t.state.is_finished() for t in trials[before:])
        bar.update(finished - bar.n)
        best = feasible_trials(study)
        bar.set_postfix_str("no feasible gait yet" if not best else f"best {best[0].value:.4f}")

    try:
        if workers == 1:
            run_worker(spec, n_trials, timeout, 0, record, on_trial=lambda _t: show())
        else:
            ctx = multiprocessing.get_context("spawn")
            procs = [
                ctx.Process(
                    target=worker_main,
                    args=(spec, n, timeout, i, worker_record_path(record, i, workers), 0),
                    name=f"optimize worker {i + 1}",
                )
                for i, n in enumerate(split_trials(n_trials, workers))
                if n != 0  # more workers than trials: the idle ones would only start (and import)
            ]
            for p in procs:
                p.start()
            try:
                while any(p.is_alive() for p in procs):
                    for p in procs:
                        p.join(0.5)
                    show()
            finally:
                for p in procs:
                    if p.is_alive():
                        p.terminate()
                    p.join()
            failed = [f"{p.name} (exit code {p.exitcode})" for p in procs if p.exitcode != 0]
            if failed:  # its error is on stderr above; the study's count alone would hide it
                logging.getLogger(__name__).warning(
                    "%s failed (the error is above): its share of the trials was not run", ", ".join(failed)
                )
        show()
    finally:  # Ctrl-C / SIGTERM end the study (its running trials fail) and propagate
        if bar is not None:
            bar.close()
    return study
