"""Trials of one tuning session: the history, its labels, and the folder of accepted gaits.

A *trial* is one :class:`~tuner.evaluation.Evaluation` (parameters planned, simulated in MuJoCo, later
judged over the perturbation set) with what the session adds: its number, the kinematic playback,
where it was recorded and under which name it was accepted. Failures are part of the record: an
evaluation whose ``error`` says why is a trial too, so the panel can show it and the session goes on.

Accepted gaits are ``Gait.save`` files (written atomically, so a crash never leaves a half-written
gait the deploy path could pick up) with the simulated verdict and, when there is one, the
robustness report: the deploy path reads the verdict to refuse gaits that fell in simulation.
"""

from __future__ import annotations

import re
import threading
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from tuner.errors import TunerError
from tuner.evaluation import Evaluation
from tuner.gait import Gait, GaitParams
from tuner.profile import RobotProfile
from tuner.sim import BodyPoses, RobustnessReport, SimResult, Verdict

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


class TrialError(TunerError):
    """A trial operation the user asked for is not possible (bad name, nothing to save, …)."""


@dataclass(frozen=True)
class Trial:
    """One evaluated parameter set of this session."""

    index: int
    """Session trial number, from 1."""
    params: GaitParams
    """The parameters evaluated."""
    gait: Gait | None = None
    """The planned Gait; None when planning failed."""
    result: SimResult | None = None
    """The nominal SimResult; None when planning or simulation failed."""
    planned: BodyPoses | None = None
    """Kinematic playback poses (BodyPoses) of the plan; None when planning failed."""
    error: str | None = None
    """Why the trial could not be carried through (one line, for a person); None when it was."""
    robustness: RobustnessReport | None = None
    """RobustnessReport over the perturbation set, once it has finished."""
    plan_seconds: float = 0.0
    """Wall time of planning; s."""
    sim_seconds: float = 0.0
    """Wall time of the nominal simulation and the kinematic playback; s."""
    recording_index: int | None = None
    """Index of this trial in the session recording, once logged."""
    accepted_as: str | None = None
    """Name under which the trial was accepted, if it was."""
    verdict: Verdict | None = None
    """The nominal Verdict (kept when the heavy arrays are dropped from old trials)."""
    source: str = "planned from parameters"
    """Where the gait came from: planned from the parameters, or a saved file."""

    @classmethod
    def of(cls, index: int, evaluation: Evaluation, planned: BodyPoses | None, source: str) -> Trial:
        """Trial ``index`` of an evaluation (its nominal stage) and the plan's kinematic playback."""
        return cls(
            index=index,
            params=evaluation.params,
            gait=evaluation.gait,
            result=evaluation.result,
            planned=planned,
            error=evaluation.error,
            robustness=evaluation.robustness,
            plan_seconds=evaluation.plan_seconds,
            sim_seconds=evaluation.sim_seconds,
            verdict=evaluation.verdict,
            source=source,
        )

    @property
    def complete(self) -> bool:
        """Gait, simulation and kinematic playback are all present (it can be replayed)."""
        return self.gait is not None and self.result is not None and self.planned is not None

    def label(self) -> str:
        """One line for the history list: number, outcome, speed."""
        v = self.verdict
        if v is None:
            outcome = "error"
        elif v.unbuildable:
            outcome = "unbuildable"
        elif v.walked:
            outcome = f"walked {v.speed:.3f} m/s"
        else:
            outcome = f"fell {v.fall_time:.1f} s" if v.fall_time is not None else "fell"
        if self.robustness is not None:
            outcome += f" · {self.robustness.walked}/{self.robustness.total}"
        return f"#{self.index} {outcome}"


@dataclass(frozen=True)
class Request:
    """What the worker evaluates: parameters to plan, or a saved gait to simulate as it is."""

    params: GaitParams
    gait: Gait | None = None
    source: str = "planned from parameters"

    @property
    def candidate(self) -> GaitParams | Gait:
        return self.params if self.gait is None else self.gait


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

    def update(self, index: int, **changes: Any) -> Trial | None:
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


def save_gait(
    folder: Path, name: str, trial: Trial, overwrite: bool = True, profile: RobotProfile | None = None
) -> Path:
    """Write ``trial``'s gait + verdict to ``folder/name.npz`` atomically; the path written. With the
    controller on, its planned arrays are computed on ``profile`` (the one the session simulates)."""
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
        controller_arrays=controller_arrays(trial.gait, profile),
    )
    return final


def list_saved(folder: Path) -> list[str]:
    """Names of the gaits in ``folder`` (newest first); temporary files are skipped."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    files = [p for p in folder.glob("*.npz") if not p.name.startswith(".")]
    files.sort(key=lambda p: p.stat().st_mtime, reverse=True)
    return [p.stem for p in files]


UNDO_DEPTH = 50
"""Parameter changes kept for undo; count."""
UNDO_MERGE = 1.0
"""Changes of the same controls closer together than this are one change (a slider drag sends many
values); s."""


class ParamsUndo:
    """Undo/redo of the parameters on the panel: every change from the panel (a control, Reset, a
    restore, a load) is :meth:`changed`; :meth:`undo` and :meth:`redo` return the parameters to show.
    A drag of one slider is one change: a change of fields the previous change touched, within
    UNDO_MERGE of it, merges into it."""

    def __init__(self, params: GaitParams) -> None:
        self.current = params
        self._undo: list[GaitParams] = []
        self._redo: list[GaitParams] = []
        self._last: tuple[frozenset[str], float] | None = None
        self._lock = threading.Lock()

    def changed(self, params: GaitParams, now: float | None = None) -> None:
        """``params`` are now on the panel; ``now`` (monotonic s) for a control's change, which may
        merge with the previous one; None for a whole new set (a preset, a load, a restore)."""
        with self._lock:
            if params == self.current:
                return
            fields = frozenset(k for k, v in params.to_dict().items() if self.current.to_dict().get(k) != v)
            merge = (
                now is not None
                and self._last is not None
                and fields <= self._last[0]
                and now - self._last[1] < UNDO_MERGE
            )
            if not merge:
                self._undo.append(self.current)
                del self._undo[:-UNDO_DEPTH]
            self._redo.clear()
            self._last = None if now is None else (self._last[0] if merge and self._last else fields, now)
            self.current = params

    def undo(self) -> GaitParams | None:
        """The parameters before the last change (None: nothing to undo)."""
        with self._lock:
            if not self._undo:
                return None
            self._redo.append(self.current)
            self.current, self._last = self._undo.pop(), None
            return self.current

    def redo(self) -> GaitParams | None:
        """The parameters of the last undone change (None: nothing to redo)."""
        with self._lock:
            if not self._redo:
                return None
            self._undo.append(self.current)
            self.current, self._last = self._redo.pop(), None
            return self.current

    @property
    def can_undo(self) -> bool:
        return bool(self._undo)

    @property
    def can_redo(self) -> bool:
        return bool(self._redo)
