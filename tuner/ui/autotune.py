"""The browser's "Auto-tune" folder: an Optuna study (tuner.optimize) run in the background.

The study runs in a separate low-priority process (``nice`` 10, spawned: forking a process that runs
a web server's threads is unsafe), so the page stays responsive and the manual sliders keep their
own trials going; a poller thread reads the study's storage once a second and shows progress, the
best feasible gait so far with its verdict, trials per minute and the history (objective vs trial).
"Load best into the sliders" puts the best parameters into the controls and evaluates them like
any trial. Each study lives in its own SQLite file in a temporary folder for the session.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import shutil
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import viser
import viser.uplot as uplot

from tuner.errors import TunerError
from tuner.gait import GaitParams
from tuner.optimize import (
    DEFAULT_FREE,
    OBJECTIVES,
    RUNS,
    SearchSpace,
    StudySpec,
    create_study,
    feasible_trials,
    open_storage,
    trial_params,
    worker_main,
)
from tuner.sim.robustness import PERTURBATION_RUNS
from tuner.ui.plots import CHART_PADDING

HISTORY_TRIALS = 10
"""The history chart's trial axis spans at least this many trials (0 … 9), and grows with the study."""
NICE = 10
"""Priority drop of the study process: the manual trials (and the page) come first."""
POLL = 1.0
"""How often the panel reads the study's storage; s."""


class AutoTunePanel:
    """The folder; ``current()`` gives the sliders' parameters, ``load(params)`` sets and evaluates them."""

    def __init__(
        self,
        server: viser.ViserServer,
        current: Callable[[], GaitParams],
        load: Callable[[GaitParams], None],
        order: float = 35,
    ) -> None:
        self.server = server
        self._current = current
        self._load = load
        self._dir = Path(tempfile.mkdtemp(prefix="gait-autotune-"))
        self._count = 0
        self._lock = threading.Lock()
        self._proc: multiprocessing.process.BaseProcess | None = None
        self._poller: threading.Thread | None = None
        self.spec: StudySpec | None = None
        self._storage: Any = None
        self._storage_of: StudySpec | None = None
        self.best: GaitParams | None = None
        self._started = 0.0
        gui = server.gui
        with gui.add_folder("Auto-tune", order=order, expand_by_default=False):
            self.objective = gui.add_dropdown("Objective", tuple(OBJECTIVES), initial_value="speed")
            self.trials = gui.add_number("Trials", 30, min=1, max=10000, step=1)
            self.minutes = gui.add_number("Minutes", 10.0, min=0.1, max=1440.0, step=0.5)
            self.runs = gui.add_number(
                "Perturbation runs",
                PERTURBATION_RUNS,
                min=RUNS[0],
                max=RUNS[1],
                step=1,
                hint="runs every candidate must walk",
            )
            self.span = gui.add_slider(
                "Range ± %", min=0, max=100, step=5, initial_value=30, hint="0 = each field's whole range"
            )
            with gui.add_folder("Parameters to free", expand_by_default=False):
                self.free = {
                    f.name: gui.add_checkbox(f.name, f.name in DEFAULT_FREE, hint=f.metadata["doc"])
                    for f in dataclasses.fields(GaitParams)
                }
            self.start_button = gui.add_button("Start study")
            self.stop_button = gui.add_button("Stop study", disabled=True)
            self.status = gui.add_markdown("No study yet.")
            self.load_button = gui.add_button("Load best into the sliders", disabled=True)
            self.history = gui.add_uplot(
                (np.zeros(0), np.zeros(0), np.zeros(0)),
                (
                    uplot.Series(label="trial"),
                    uplot.Series(
                        label="objective",
                        stroke="rgba(52,120,246,0.9)",
                        points=uplot.Series_Points(show=True, size=7, fill="rgba(52,120,246,0.9)"),
                        width=0,
                    ),
                    uplot.Series(label="best so far", stroke="rgba(0,150,60,0.9)", width=2),
                ),
                title="Feasible trials: objective vs trial",
                aspect=1.6,
                scales=_history_scales(0),
                padding=CHART_PADDING,
            )
        self.start_button.on_click(lambda _e: self.start())
        self.stop_button.on_click(lambda _e: self.stop())
        self.load_button.on_click(lambda _e: self.load_best())

    @property
    def running(self) -> bool:
        return self._proc is not None and self._proc.is_alive()

    def start(self) -> None:
        """Start a new study from the sliders' values over the checked parameters."""
        if self.running:
            return
        try:
            start = self._current()
            names = [name for name, box in self.free.items() if box.value]
            space = SearchSpace.around(start, names, float(self.span.value) / 100.0)
            self._count += 1
            spec = StudySpec(
                storage=str(self._dir / f"study-{self._count}.db"),
                study_name=f"autotune-{self._count}",
                objective=str(self.objective.value),
                space=space,
                start=start,
                runs=int(self.runs.value),
            )
            create_study(spec)
        except TunerError as exc:
            self.status.content = f"**Not started:** {exc}"
            return
        ctx = multiprocessing.get_context("spawn")
        proc = ctx.Process(
            target=worker_main,
            args=(spec, int(self.trials.value), 60.0 * float(self.minutes.value), 0, None, NICE),
            name="auto-tune study",
            daemon=True,
        )
        proc.start()
        with self._lock:
            self.spec, self._proc, self.best, self._started = spec, proc, None, time.monotonic()
        self.start_button.disabled, self.stop_button.disabled, self.load_button.disabled = True, False, True
        self.status.content = f"Study started: {', '.join(space.names)} ({self.objective.value})…"
        self._poller = threading.Thread(target=self._poll_loop, name="auto-tune poller", daemon=True)
        self._poller.start()

    def stop(self) -> None:
        """End the study process (its running trial is lost; the finished ones stay)."""
        proc = self._proc
        if proc is not None and proc.is_alive():
            proc.terminate()
            proc.join(10)
        if self._poller is not None and self._poller is not threading.current_thread():
            self._poller.join(10)

    def load_best(self) -> None:
        if self.best is not None:
            self._load(self.best)

    def _poll_loop(self) -> None:
        while True:
            alive = self.running
            try:
                self.refresh()
            except Exception as exc:  # a storage read racing the study's writes: show it, try again
                self.status.content = f"Study: cannot read its storage ({exc}); retrying"
            if not alive:
                break
            time.sleep(POLL)
        self.start_button.disabled, self.stop_button.disabled = False, True

    def refresh(self) -> dict[str, Any]:
        """Read the study and update the folder; returns what it showed (tests)."""
        import optuna

        spec = self.spec
        if spec is None:
            return {}
        if self._storage is None or self._storage_of is not spec:  # one engine per study, not per poll
            self._storage, self._storage_of = open_storage(spec.storage), spec
        study = optuna.load_study(study_name=spec.study_name, storage=self._storage)
        trials = study.get_trials(deepcopy=False)
        finished = [t for t in trials if t.state.is_finished()]
        minutes = max((time.monotonic() - self._started) / 60.0, 1e-9)
        feasible = feasible_trials(study)
        state = "running" if self.running else "finished"
        lines = [f"**Study {state}:** {len(finished)} trials, {len(finished) / minutes:.1f} trials/min"]
        shown: dict[str, Any] = {"finished": len(finished), "feasible": len(feasible)}
        if feasible:
            best = feasible[0]
            a = best.user_attrs
            lines.append(
                f"**Best so far:** trial {best.number}, {spec.objective} {best.value:.4f}; "
                f"walked {a.get('walked')} of {a.get('total')} — {a.get('reason')}"
            )
            with self._lock:
                self.best = trial_params(spec, best)
            self.load_button.disabled = False
            shown["best"] = best.value
        else:
            lines.append("No feasible gait yet (each must walk every run of the set within the limits).")
        if finished and not feasible:
            last = finished[-1].user_attrs.get("reason", finished[-1].state.name.lower())
            lines.append(f"Last: {last}")
        self.status.content = "\n\n".join(lines)
        ok = sorted((t for t in feasible), key=lambda t: t.number)
        if ok:
            x = np.array([t.number for t in ok], dtype=float)
            y = np.array([t.value for t in ok], dtype=float)
            best_so_far = (
                np.maximum.accumulate(y)
                if OBJECTIVES[spec.objective] == "maximize"
                else np.minimum.accumulate(y)
            )
            self.history.scales = _history_scales(int(x.max()))
            self.history.data = (x, y, best_so_far)
        return shown

    def close(self) -> None:
        self.stop()
        shutil.rmtree(self._dir, ignore_errors=True)


def _history_scales(last_trial: int) -> dict[str, Any]:
    """The history chart's scales: trial numbers on x, from trial 0 to past ``last_trial``. Not uPlot's
    auto range: its x axis is a time scale by default (trial 2 read ":02"), and the range of one
    feasible trial is a single value, on which nothing was drawn, not even the point."""
    return {
        "x": {"time": False, "auto": False, "range": (-0.5, max(HISTORY_TRIALS, last_trial + 1) - 0.5)},
        "y": {"auto": True},
    }
