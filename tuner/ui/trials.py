"""Trials of one tuning session: evaluating parameters, the history, and saving accepted gaits.

A *trial* is one parameter set carried as far as it goes: planned (tuner.gait), simulated in MuJoCo
(tuner.sim), and later judged over the perturbation set. Failures are part of the record, not
exceptions: a ParameterError or a gait that cannot be built becomes a trial whose ``error`` says why,
so the panel can show it and the session goes on.

Accepted gaits are ``Gait.save`` files (written atomically, so a crash never leaves a half-written
gait the deploy path could pick up) with the simulated verdict and, when there is one, the
robustness report: the deploy path reads the verdict to refuse gaits that fell in simulation.
"""

from __future__ import annotations

import functools
import json
import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from tuner.errors import FileFormatError, TunerError
from tuner.gait.trajectory import ROBUSTNESS_KEY, VERDICT_KEY

if TYPE_CHECKING:
    from tuner.profile import RobotProfile

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


class TrialError(TunerError):
    """A trial operation the user asked for is not possible (bad name, nothing to save, …)."""


@dataclass(frozen=True)
class Trial:
    """One evaluated parameter set of this session."""

    index: int
    """Session trial number, from 1."""
    params: object
    """The GaitParams evaluated."""
    gait: object | None = None
    """The planned Gait; None when planning failed."""
    result: object | None = None
    """The nominal SimResult; None when planning or simulation failed."""
    planned: object | None = None
    """Kinematic playback poses (BodyPoses) of the plan; None when planning failed."""
    error: str | None = None
    """Why the trial could not be carried through (one line, for a person); None when it was."""
    robustness: object | None = None
    """RobustnessReport over the perturbation set, once it has finished."""
    plan_seconds: float = 0.0
    """Wall time of planning; s."""
    sim_seconds: float = 0.0
    """Wall time of the nominal simulation and the kinematic playback; s."""
    recording_index: int | None = None
    """Index of this trial in the session recording, once logged."""
    accepted_as: str | None = None
    """Name under which the trial was accepted, if it was."""
    verdict: object | None = None
    """The nominal Verdict (kept when the heavy arrays are dropped from old trials)."""
    source: str = "planned from parameters"
    """Where the gait came from: planned from the parameters, or a saved file."""

    @property
    def complete(self) -> bool:
        """Gait, simulation and kinematic playback are all present (it can be replayed)."""
        return self.gait is not None and self.result is not None and self.planned is not None

    def label(self) -> str:
        """One line for the history list: number, outcome, speed."""
        v = self.verdict
        if v is None:
            outcome = "error"
        elif getattr(v, "unbuildable", None):
            outcome = "unbuildable"
        elif v.walked:
            outcome = f"walked {v.speed:.3f} m/s"
        else:
            outcome = f"fell {v.fall_time:.1f} s" if v.fall_time is not None else "fell"
        if self.robustness is not None:
            outcome += f" · {_robust_fraction(self.robustness)}"
        return f"#{self.index} {outcome}"


def _robust_fraction(report) -> str:
    return f"{report.walked}/{report.total}"


@dataclass
class Pipeline:
    """The functions a trial is evaluated with (tuner.gait / tuner.sim by default; swappable in tests).

    The perturbation set is run variant by variant (``run_variants``, by default in a low-priority
    child process, :mod:`tuner.ui.robust`) rather than through ``evaluate_robustness``'s forked pool:
    forking a process that runs a web server's threads is unsafe, that pool cannot be stopped when the
    user moves on, and it would take every core from the next nominal trial. The report is the same
    RobustnessReport.
    """

    plan: Callable
    """GaitParams -> Gait."""
    simulate: Callable
    """Gait -> SimResult (nominal model)."""
    kinematic_playback: Callable
    """Gait -> BodyPoses."""
    perturbation_set: Callable
    """() -> tuple[ModelVariant, ...], nominal first."""
    run_variants: Callable
    """(gait, variants, stale, on_progress) -> list of Verdicts, or None if stale() became true."""
    robustness_report: Callable
    """(variants, verdicts) -> RobustnessReport."""
    geometry: Callable
    """() -> the robot's BodyGeometry tuple (what the 3D view draws)."""
    profile_name: str = ""
    """The robot profile the simulations use (shown in the verdict panel)."""

    @classmethod
    def default(cls, profile: RobotProfile | None = None) -> Pipeline:
        """tuner.gait / tuner.sim on ``profile`` (default: the shipped one; ``--robot``)."""
        from tuner.gait import plan
        from tuner.profile import RobotProfile
        from tuner.sim import (
            ModelVariant,
            RobustnessReport,
            body_geometry,
            kinematic_playback,
            load_model,
            perturbation_set,
            simulate,
        )
        from tuner.ui.robust import VariantRunner

        profile = RobotProfile.default() if profile is None else profile
        nominal = ModelVariant(profile=profile)
        return cls(
            plan=plan,
            simulate=functools.partial(simulate, variant=nominal),
            kinematic_playback=kinematic_playback,
            perturbation_set=functools.partial(perturbation_set, profile),
            run_variants=VariantRunner(),
            robustness_report=lambda variants, verdicts: RobustnessReport(tuple(variants), tuple(verdicts)),
            geometry=lambda: body_geometry(load_model()),
            profile_name=profile.name,
        )

    def start(self) -> None:
        """Start background resources early (the robustness child process)."""
        getattr(self.run_variants, "start", lambda: None)()

    def close(self) -> None:
        getattr(self.run_variants, "close", lambda: None)()


@dataclass(frozen=True)
class Request:
    """What the worker evaluates: parameters to plan, or a saved gait to simulate as it is."""

    params: object
    gait: object | None = None
    source: str = "planned from parameters"


def evaluate(
    pipeline: Pipeline, index: int, request: Request, stale: Callable[[], bool] = lambda: False
) -> Trial:
    """Plan (unless a gait is given) and simulate; user-caused failures become ``Trial.error``."""
    params = request.params
    t0 = time.perf_counter()
    gait = request.gait
    if gait is None:
        try:
            gait = pipeline.plan(params)
        except TunerError as exc:
            return Trial(
                index=index,
                params=params,
                error=str(exc),
                plan_seconds=time.perf_counter() - t0,
                source=request.source,
            )
    t1 = time.perf_counter()
    if stale():
        return Trial(
            index=index,
            params=params,
            gait=gait,
            error="superseded",
            plan_seconds=t1 - t0,
            source=request.source,
        )
    try:
        planned = pipeline.kinematic_playback(gait)
        result = pipeline.simulate(gait)
    except TunerError as exc:
        return Trial(
            index=index,
            params=params,
            gait=gait,
            error=str(exc),
            plan_seconds=t1 - t0,
            sim_seconds=time.perf_counter() - t1,
            source=request.source,
        )
    return Trial(
        index=index,
        params=params,
        gait=gait,
        result=result,
        planned=planned,
        verdict=result.verdict,
        plan_seconds=t1 - t0,
        sim_seconds=time.perf_counter() - t1,
        source=request.source,
    )


KEEP_FULL = 6
"""Newest trials whose full trajectories stay in memory (older ones keep parameters and verdict;
restoring them re-simulates). Bounds memory to a few tens of MB however long the session; count."""


@dataclass
class TrialHistory:
    """This session's trials, newest last (thread-safe: the worker appends, the GUI reads)."""

    trials: list[Trial] = field(default_factory=list)
    keep_full: int = KEEP_FULL
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)
    _next: int = 1

    def next_index(self) -> int:
        with self._lock:
            index, self._next = self._next, self._next + 1
            return index

    def add(self, trial: Trial) -> None:
        with self._lock:
            self.trials.append(trial)
            for k in range(max(0, len(self.trials) - self.keep_full)):
                old = self.trials[k]
                if old.gait is not None or old.result is not None:
                    self.trials[k] = replace(old, gait=None, result=None, planned=None)

    def update(self, index: int, **changes) -> Trial | None:
        """Replace fields of trial ``index`` (e.g. its robustness once known); the new trial or None."""
        with self._lock:
            for k, trial in enumerate(self.trials):
                if trial.index == index:
                    self.trials[k] = replace(trial, **changes)
                    return self.trials[k]
        return None

    def get(self, index: int) -> Trial | None:
        with self._lock:
            return next((t for t in self.trials if t.index == index), None)

    def snapshot(self) -> list[Trial]:
        with self._lock:
            return list(self.trials)


def check_name(name: str) -> str:
    """A gait name usable as a file name, or TrialError saying what is allowed."""
    name = name.strip()
    if name.endswith(".npz"):
        name = name[:-4]
    if not _NAME.match(name):
        raise TrialError(
            f"gait name {name!r} is not allowed: use 1-64 letters, digits, '_', '-' or '.', "
            "starting with a letter or digit"
        )
    return name


def save_gait(folder: Path, name: str, trial: Trial, overwrite: bool = True) -> Path:
    """Write ``trial``'s gait + verdict to ``folder/name.npz`` atomically; the path written."""
    if trial.gait is None or trial.result is None:
        raise TrialError(f"trial #{trial.index} has no simulated gait to save ({trial.error or 'no result'})")
    name = check_name(name)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    final = folder / f"{name}.npz"
    if final.exists() and not overwrite:
        raise TrialError(f"{final} exists; choose another name")
    robustness = None if trial.robustness is None else trial.robustness.to_dict()
    from tuner.sim.run import controller_arrays  # MuJoCo: only when a gait is saved

    trial.gait.save(
        final,
        verdict=trial.result.verdict.to_dict(),
        robustness=robustness,
        controller_arrays=controller_arrays(trial.gait, trial.result.variant.profile),
    )
    return final


@dataclass(frozen=True)
class SavedGait:
    """A gait read back from the gaits folder."""

    path: Path
    gait: object
    verdict: dict | None
    """The simulated verdict saved with it (Verdict.to_dict()); None for a bare Gait.save file."""
    robustness: dict | None


def load_gait(path: Path) -> SavedGait:
    """Read a saved gait and its verdict; FileFormatError for corrupt or foreign files."""
    from tuner.gait import Gait

    path = Path(path)
    gait = Gait.load(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            extra = {k: json.loads(str(data[k])) for k in (VERDICT_KEY, ROBUSTNESS_KEY) if k in data.files}
    except (OSError, ValueError) as exc:
        raise FileFormatError(f"{path} has an unreadable verdict: {exc}") from exc
    return SavedGait(
        path=path, gait=gait, verdict=extra.get(VERDICT_KEY), robustness=extra.get(ROBUSTNESS_KEY)
    )


def list_saved(folder: Path) -> list[str]:
    """Names of the gaits in ``folder`` (newest first); temporary files are skipped."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    files = [p for p in folder.glob("*.npz") if not p.name.startswith(".")]
    files.sort(key=lambda p: p.stat().st_mtime, reverse=True)
    return [p.stem for p in files]
