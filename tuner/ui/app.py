"""The browser gait tuner: ``serve()`` and the wiring of panels, worker, scene, plots and playback.

Threads and who owns what (viser runs GUI callbacks on its thread pool):

* GUI callbacks only read controls and hand a :class:`~tuner.ui.trials.Request` to the worker.
* The nominal worker (:class:`~tuner.ui.worker.LatestWorker`, debounced, newest wins) plans and
  simulates (:meth:`tuner.evaluation.Evaluator.nominal`), logs the trial to the session recording and
  waits until it is in the file (so the trial on screen survives a crash), shows the verdict,
  publishes the trial to the presenter and hands it to the robustness worker, which runs the
  perturbation set (:meth:`~tuner.evaluation.Evaluator.robustness`) in low-priority child processes
  (:mod:`tuner.sim.variant_runner`; stopped when superseded) and adds the report to the trial's entry
  in the recording when the set finished — so every shown trial is recorded once, in order.
* Between planning and simulating, the nominal worker publishes the plan alone (a trial numbered 0:
  no verdict yet) — its ZMP/CoM charts and footprints at once, its kinematic playback as soon as it is
  computed — so the plan appears well before the physics verdict (issue 12, item 9).
* The presenter (:class:`~tuner.ui.playback.Presenter`) is the only thread that writes the 3D scenes and
  the charts, paced at 50 Hz while a tab plays.
* The Deploy panel (:mod:`tuner.ui.deploy_panel`) connects in its own thread and watches a running
  deployment from another; the stream itself runs in the Deployment's thread.

* The status strip (:mod:`tuner.ui.strip`) is written by whoever changes what it says (the workers,
  the deploy monitor), what is being computed only through :meth:`TunerApp._show_work`, which drops
  news from superseded work; the camera follower (:mod:`tuner.ui.camera`) eases every tab's view in its own
  thread towards the point the presenter last drew in that tab.

The trial, the verdict, the parameters and the Trials / Deploy folders are server-global (``server.gui``,
every tab shows the same); the playback is per tab (:class:`~tuner.ui.tab.Tab`: its clock, Playback
folder, robot, charts and camera), so pausing one tab leaves the others playing.
"""

from __future__ import annotations

import base64
import contextlib
import dataclasses
import functools
import io
import signal
import threading
import time
import tomllib
from collections.abc import Callable
from pathlib import Path

import numpy as np
import viser

from tuner.errors import TunerError
from tuner.evaluation import EvaluationCancelled, Evaluator
from tuner.gait import Gait, GaitParams
from tuner.profile import RobotProfile
from tuner.recording import Recording
from tuner.robot.checks import DeployConfig
from tuner.sim import BodyPoses, RobustnessReport
from tuner.sim.model import BodyGeometry
from tuner.ui import panels, scene, trials
from tuner.ui.autotune import AutoTunePanel
from tuner.ui.camera import CameraFollow
from tuner.ui.deploy_panel import DeployPanel
from tuner.ui.playback import Presenter, Replay
from tuner.ui.stability import StabilityPanel
from tuner.ui.strip import RobotLine, StatusStrip
from tuner.ui.tab import Tab
from tuner.ui.trials import Request, Trial, TrialHistory
from tuner.ui.worker import CancelToken, LatestWorker

HISTORY_BUTTONS = 10
"""Newest trials listed with a restore button; count."""
VERDICT_FIRST = 0.06
"""Delay between showing a trial's verdict and sending its replay and chart data; s."""
UNDO, REDO = "↶ undo", "redo ↷"
PIN = "Pin as reference"
PRESETS: dict[str, Callable[[], GaitParams]] = {
    "default parameters": GaitParams,
    "thesis' best trial (Table 4.2, test 15)": GaitParams.thesis_best_trial,
}
"""The presets listed before the saved gaits in Trials → Preset."""
EXPORT_TOML, EXPORT_CSV = "parameters (TOML)", "plot data (CSV)"


def _theme() -> dict:
    with open(panels.WEB_ASSETS / "theme.toml", "rb") as fh:
        return tomllib.load(fh)


def _logo_data_url() -> str:
    svg = (panels.WEB_ASSETS / "logo.svg").read_bytes()
    return "data:image/svg+xml;base64," + base64.b64encode(svg).decode()


@dataclasses.dataclass
class Pipeline:
    """What the tuner evaluates and draws with (tuner.evaluation and tuner.sim; fast fakes in tests).

    The perturbation set runs in low-priority child processes (:mod:`tuner.sim.variant_runner`), not in
    forked workers: forking a process that runs a web server's threads is unsafe, a pool cannot be
    stopped when the user moves on, and it would take every core from the next nominal trial.
    """

    evaluator: Evaluator
    kinematic_playback: Callable[[Gait], BodyPoses]
    """Gait -> the plan's body poses (the "planned" playback)."""
    geometry: Callable[[], tuple[BodyGeometry, ...]]
    """() -> the robot's bodies (what the 3D view draws)."""
    profile_name: str = ""
    """The robot profile the simulations use (shown in the verdict panel)."""

    @classmethod
    def default(cls, profile: RobotProfile | None = None) -> Pipeline:
        """tuner.evaluation on ``profile`` (default: the shipped one; ``--robot``)."""
        from tuner.sim import ModelVariant, body_geometry, kinematic_playback, load_model
        from tuner.sim.variant_runner import ChildProcessRunner

        profile = RobotProfile.default() if profile is None else profile
        return cls(
            evaluator=Evaluator(variant=ModelVariant(profile=profile), runner=ChildProcessRunner()),
            kinematic_playback=kinematic_playback,
            geometry=lambda: body_geometry(load_model()),
            profile_name=profile.name,
        )


class TunerApp:
    """One tuning session on one viser server."""

    def __init__(
        self,
        server: viser.ViserServer,
        gaits_dir: Path,
        recording: Recording | None = None,
        *,
        pipeline: Pipeline | None = None,
        initial_params: GaitParams | None = None,
        debounce: float = 0.15,
    ) -> None:
        self.server = server
        self.gaits_dir = Path(gaits_dir)
        self.recording = recording
        self.pipeline = pipeline or Pipeline.default()
        self.params_cls = GaitParams
        self.defaults = initial_params if initial_params is not None else GaitParams()
        self.history = TrialHistory()
        self._recording_on = recording is not None and recording.enabled
        self.current: Trial | None = None
        self.undo_stack = trials.ParamsUndo(self.defaults)
        self.reference: Trial | None = None
        """The trial pinned as the plots' reference (Trials → Pin), or None."""
        self._lock = threading.Lock()
        self._work_lock = threading.RLock()
        """Serialises the writes of what is being computed (:meth:`_show_work`, and the workers' busy
        reports, which read the state they write)."""
        self._help = panels.load_help()
        self._configure_theme()
        self._build_status()
        self.controls = panels.Controls(server, GaitParams, self._help, self._on_controls, self._reset)
        self.controls.show(self.defaults)
        self._build_trials()
        self.deploy = DeployPanel(  # deploy writes the gains of the profile the simulations use
            server,
            self.gaits_dir,
            recording,
            config=DeployConfig(lock_memory=False, profile=self.pipeline.evaluator.variant.profile),
            on_robot=self._robot_changed,
        )
        sliders = lambda: self.params_cls.from_dict(self.controls.values())  # noqa: E731
        self.autotune = AutoTunePanel(server, sliders, self.load_params)  # issue 11
        self.stability = StabilityPanel(server, sliders, self.load_params)
        self._build_help()
        self.scene = scene.WalkScene(server)
        self._bodies = self.pipeline.geometry()
        self.camera = CameraFollow(
            server, np.subtract(_theme()["camera_position"], _theme()["camera_look_at"])
        )
        self._replays: dict[str, Replay] = {}
        self._shown: Trial | None = None
        """The trial the presenter installed last (a plan-only trial while simulating)."""
        self._simulating: tuple[Gait, CancelToken] | None = None
        """The plan the nominal worker simulates last, and its job's token: the presenter says "plan
        shown" only for that plan, while that job is current."""
        self.tabs: dict[int, Tab] = {}
        """Every open browser tab's playback, by viser client id."""
        self.worker: LatestWorker[Request, Trial] = LatestWorker(
            self._evaluate,
            self._show_trial,
            self._show_failure,
            debounce=debounce,
            on_busy=self._busy_changed,
            name="trial-worker",
        )
        self.robust_worker: LatestWorker[Trial, RobustnessReport | None] = LatestWorker(
            self._robustness,
            self._show_robustness,
            self._robustness_failed,
            debounce=0.0,
            on_busy=self._busy_changed,
            name="robustness-worker",
        )
        self.presenter: Presenter[Trial, Tab] = Presenter(self._apply, self._install)
        server.on_client_connect(self._tab_opened)
        server.on_client_disconnect(self._tab_closed)
        self.submit(Request(self.defaults))
        self.pipeline.evaluator.start()

    # -- layout ------------------------------------------------------------------------------------
    def _configure_theme(self) -> None:
        theme = _theme()
        self.server.gui.configure_theme(
            titlebar_content=viser.theme.TitlebarConfig(
                buttons=(),
                image=viser.theme.TitlebarImage(
                    image_url_light=_logo_data_url(), image_url_dark=None, image_alt=theme["title"], href=None
                ),
            ),
            control_width=theme["control_width"],
            dark_mode=theme["dark_mode"],
            brand_color=tuple(theme["brand_color"]),
            show_share_button=False,
        )
        self.server.gui.set_panel_label(theme["title"])
        self.server.initial_camera.position = tuple(theme["camera_position"])
        self.server.initial_camera.look_at = tuple(theme["camera_look_at"])

    def _build_status(self) -> None:
        gui = self.server.gui
        self.strip = StatusStrip(self.server)
        with gui.add_folder("Verdict", order=0):
            self.progress = gui.add_progress_bar(100.0, animated=True, visible=True)
            self.status = gui.add_markdown("Planning and simulating the default gait…")
            if self.pipeline.profile_name:  # which robot the verdicts are for (--robot)
                gui.add_markdown(f"Robot profile: {self.pipeline.profile_name}")
            self.verdict = gui.add_html("<i>no trial yet</i>")
            self.message = gui.add_markdown("", visible=False)

    def _build_trials(self) -> None:
        gui = self.server.gui
        with gui.add_folder("Trials", order=30):
            self.gait_name = gui.add_text("Gait name", "my-gait", hint="File name in the gaits folder.")
            self.accept_button = gui.add_button(
                "Accept and save",
                icon=viser.Icon.DEVICE_FLOPPY,
                hint="Save the current gait (parameters, trajectory, verdict).",
            )
            saved = trials.list_saved(self.gaits_dir)
            self.saved = gui.add_dropdown(
                "Preset",
                (*PRESETS, *saved),
                initial_value=saved[0] if saved else next(iter(PRESETS)),
                hint="The default parameters, the thesis' best trial, or a gait saved in the gaits folder "
                "(newest first).",
            )
            self.load_button = gui.add_button(
                "Load preset",
                icon=viser.Icon.FOLDER_OPEN,
                hint="Show the preset's parameters and simulate them (a saved gait exactly as it was saved).",
            )
            self.pin_button = gui.add_button(
                PIN,
                icon=viser.Icon.PIN,
                hint="Overlay the trial on screen (dashed orange) on every plot, to compare the next "
                "trials with it.",
            )
            self.undo_buttons = gui.add_button_group(
                "Change", (UNDO, REDO), hint="Undo or redo the last change of the parameters."
            )
            self.export_buttons = gui.add_button_group(
                "Download",
                (EXPORT_TOML, EXPORT_CSV),
                hint="The trial on screen: its parameters as TOML (gait-tuner plan --params FILE), "
                "or the plots' data as CSV.",
            )
            self.trials_message = gui.add_markdown("", visible=False)
            self.gaits_info = gui.add_markdown(f"Gaits folder: `{self.gaits_dir}`")
            rec_path = getattr(self.recording, "path", None)
            gui.add_markdown(f"Recording: `{rec_path}`" if rec_path else "Recording: off")
            self.history_folder = gui.add_folder("History")
        self._history_buttons: list[viser.GuiButtonHandle] = []
        self.accept_button.on_click(self._accept_clicked)
        self.load_button.on_click(lambda _e: self.load_preset(self.saved.value))
        self.pin_button.on_click(lambda _e: self.pin(None if self.reference is not None else self.current))
        self.undo_buttons.on_click(lambda e: self.undo() if e.target.value == UNDO else self.redo())
        self.export_buttons.on_click(self._export_clicked)

    def _build_help(self) -> None:
        rows = []
        for spec in self.controls.specs.values():
            info = self._help.get(spec.name, {})
            rows.append(f"**{spec.label}** — {info.get('text', '')} *{info.get('equation', '')}*")
        with self.server.gui.add_folder("Help", order=40, expand_by_default=False):
            self.server.gui.add_markdown("\n\n".join(rows))

    # -- parameters -> worker ----------------------------------------------------------------------
    def _on_controls(self, values: dict) -> None:
        try:
            params = self.params_cls.from_dict(values)
        except TunerError as exc:
            self.worker.cancel()
            self.robust_worker.cancel()
            field = getattr(exc, "field", None)
            if field in self.controls.notes:
                self.controls.note(field, f"Not evaluated: {exc}")
            else:
                self._message(f"**Not evaluated:** {exc}")
            return
        self._message(None)
        self.undo_stack.changed(params, time.monotonic())
        self.submit(Request(params))

    def submit(self, request: Request) -> int:
        """Evaluate a request in the background (the newest one wins)."""
        self.robust_worker.cancel()
        return self.worker.submit(request)

    def load_params(self, params) -> None:
        """Show ``params`` on the sliders and evaluate them like any trial (Auto-tune, Stability map)."""
        self.controls.show(params)
        self.undo_stack.changed(params)
        self.submit(Request(params))

    def _reset(self) -> None:
        self.load_params(self.defaults)

    def pin(self, trial: Trial | None) -> None:
        """Overlay ``trial``'s curves on every plot as the reference (None: unpin)."""
        if trial is not None and trial.gait is None:
            self._trials_message(f"Trial #{trial.index} has no walk to compare with (it was not planned).")
            return
        self.reference = trial
        if trial is None:
            self.pin_button.label, self.pin_button.icon = PIN, viser.Icon.PIN
        else:
            self.pin_button.label = f"Unpin reference (trial #{trial.index})"
            self.pin_button.icon = viser.Icon.PINNED_OFF
        for tab in self.presenter.tabs:
            tab.plots.set_reference(*self._reference_curves())

    def _reference_curves(self) -> tuple:
        """(gait, result) of the pinned trial, or (None, None)."""
        ref = self.reference
        return (None, None) if ref is None else (ref.gait, ref.result)

    def undo(self) -> None:
        """Show and evaluate the parameters before the last change (Trials → Change)."""
        self._show_undone(self.undo_stack.undo(), "nothing to undo")

    def redo(self) -> None:
        self._show_undone(self.undo_stack.redo(), "nothing to redo")

    def _show_undone(self, params: GaitParams | None, nothing: str) -> None:
        if params is None:
            self._trials_message(nothing.capitalize() + ".")
            return
        self._trials_message(None)
        self.controls.show(params)
        self.submit(Request(params))

    def export(self, what: str, tab: Tab | None = None) -> tuple[str, bytes]:
        """(file name, content) of the trial on screen: its parameters as TOML or the plots' data as
        CSV (``what``: EXPORT_TOML or EXPORT_CSV; the charts of ``tab``, default the first tab's)."""
        with self._lock:
            trial = self.current
        if trial is None:
            raise TunerError("no trial on screen yet: wait for the first verdict, then download")
        try:
            name = trials.check_name(self.gait_name.value)
        except TunerError:
            name = "gait"
        if what == EXPORT_TOML:
            return f"{name}-trial{trial.index}.toml", trial.params.to_toml().encode()
        if what == EXPORT_CSV:
            tabs = self.presenter.tabs if tab is None else (tab,)
            if not tabs:
                raise TunerError("no charts to export: open the tuner in a browser tab first")
            return f"{name}-trial{trial.index}.csv", tabs[0].plots.to_csv().encode()
        raise TunerError(f"export {what!r}; allowed: {EXPORT_TOML!r}, {EXPORT_CSV!r}")

    def _export_clicked(self, event: viser.GuiEvent) -> None:
        if event.client is None:
            return
        try:
            filename, content = self.export(event.target.value, self.tabs.get(event.client_id or -1))
        except TunerError as exc:
            self._trials_message(f"**Not downloaded:** {exc}")
            return
        self._trials_message(f"Downloaded `{filename}`.")
        event.client.send_file_download(filename, content, save_immediately=True)

    def _evaluate(self, request: Request, token: CancelToken) -> Trial:
        kinematic: list[BodyPoses | TunerError] = []

        def show_plan(gait: Gait) -> None:
            """Between planning and simulating: the plan's charts and footprints go out at once, its
            kinematic playback (tens of ms to compute) right after, both before the simulation."""
            self._simulating = (gait, token)
            self.presenter.publish(Trial(0, gait.params, gait=gait, source=request.source))
            try:
                poses = self.pipeline.kinematic_playback(gait)
            except TunerError as exc:
                kinematic.append(exc)
                return
            kinematic.append(poses)
            if not token.stale():
                self.presenter.publish(Trial(0, gait.params, gait=gait, planned=poses, source=request.source))

        evaluation = self.pipeline.evaluator.nominal(request.candidate, token.stale, on_planned=show_plan)
        planned = kinematic[0] if kinematic else None
        if isinstance(planned, TunerError):
            evaluation = dataclasses.replace(evaluation, result=None, verdict=None, error=str(planned))
            planned = None
        return Trial.of(0, evaluation, planned, request.source)  # numbered when shown

    def _show_verdict(self, trial: Trial) -> None:
        """The verdict folder and the status strip's line for the trial on screen."""
        self.verdict.content = panels.verdict_html(trial)
        self.strip.set_trial(panels.verdict_line(trial))

    def _show_trial(self, _generation: int, _request: Request, trial: Trial) -> None:
        # numbered only when shown: superseded evaluations never use up a number (no gaps), and the
        # recording uses the same number
        trial = dataclasses.replace(trial, index=self.history.next_index())
        trial, unrecorded = self._record(trial)
        self.history.add(trial)
        with self._lock:
            self.current = trial
        self._show_verdict(trial)
        if trial.error:
            self._message(f"**Trial #{trial.index} failed:** {trial.error}")
        else:
            self._message(unrecorded)
        # the verdict goes out on its own first; the heavier scene and chart data follow a moment later,
        # so the browser renders the verdict without waiting for them (benchmarks/bench_ui.py)
        self.server.flush()
        if trial.gait is not None:
            self.presenter.publish(trial, delay=VERDICT_FIRST)
        self._add_history_button(trial)
        if trial.result is not None:
            self.robust_worker.submit(trial)

    def _record(self, trial: Trial) -> tuple[Trial, str | None]:
        """Log a simulated trial to the session recording and wait until it is in the file, so the
        trial on screen survives a crash (issue 14); the trial with its recording index, and the
        message to show when it could not be recorded."""
        if self.recording is None or not self._recording_on or trial.result is None:
            return trial, None
        try:
            index = self.recording.log_trial(trial.result, index=trial.index)
            self.recording.flush()
        except TunerError as exc:
            return trial, f"**Not recorded:** {exc}"
        return dataclasses.replace(trial, recording_index=index), None

    def _show_failure(self, _generation: int, request: Request, exc: BaseException) -> None:
        self._message(f"**Simulation failed:** {type(exc).__name__}: {exc}")

    # -- robustness --------------------------------------------------------------------------------
    def _robustness(self, trial: Trial, token: CancelToken) -> RobustnessReport | None:
        """Walked k of N over the perturbation set; None if a newer trial superseded it meanwhile.

        A finished report is added to the trial's entry in the session recording.
        """
        if trial.gait is None or trial.verdict is None:
            return None

        def progress(k: int, n: int) -> None:
            self._show_work(
                f"Running the perturbation set… {k}/{n}",
                f"perturbation set {k}/{n}",
                k / n if n else None,
                current=lambda: not token.stale(),
            )

        try:
            report = self.pipeline.evaluator.robustness(
                trial.gait, trial.verdict, cancelled=token.stale, on_progress=progress
            )
        except EvaluationCancelled:
            return None
        if token.stale():
            return None
        if self.recording is not None and trial.recording_index is not None:
            try:
                self.recording.log_robustness(trial.recording_index, report.to_dict())
            except TunerError as exc:
                self._message(f"**Robustness of trial #{trial.index} not recorded:** {exc}")
        return report

    def _show_robustness(self, _generation: int, trial: Trial, report: RobustnessReport | None) -> None:
        if report is None:
            return
        updated = self.history.update(trial.index, robustness=report)
        with self._lock:
            if self.current is None or self.current.index != trial.index:
                return
            self.current = dataclasses.replace(self.current, robustness=report)
            current = self.current
        self._show_verdict(current)
        if updated is not None:
            self._relabel_history(updated)

    def _robustness_failed(self, _generation: int, trial: Trial, exc: BaseException) -> None:
        self._message(f"**Robustness run of trial #{trial.index} failed:** {type(exc).__name__}: {exc}")

    def _busy_changed(self, _busy: bool) -> None:
        with self._work_lock:  # both workers report: the state read and its lines written as one
            nominal, robust = self.worker.busy, self.robust_worker.busy
            was_nominal, self.presenter.hold = self.presenter.hold, nominal
            self.progress.visible = nominal or robust
            self.progress.color = "blue" if nominal else "gray"
            if nominal:
                if was_nominal:  # the cancelled perturbation set stopping: "plan shown · simulating…" stays
                    return
                self._show_work("Planning…", "planning…")
            elif robust:
                self._show_work("Running the perturbation set…", "perturbation set…")
            else:
                self._show_work("Up to date.", None)
        # out now, not at the end of viser's 1/60 s batching window: the strip's "planning…" is the
        # page's first sign that the change arrived (benchmarks/bench_ui.py)
        self.server.flush()

    def _show_work(
        self,
        status: str,
        strip: str | None,
        fraction: float | None = None,
        *,
        current: Callable[[], bool] | None = None,
    ) -> bool:
        """What is being computed, in the Verdict folder (``status``) and the strip (``strip``, None: up
        to date; ``fraction`` done): the one place that writes either. News from work that may have
        been superseded meanwhile comes with ``current``, asked under the lock every writer takes, so
        it is dropped once stale — a cancelled perturbation set's last progress arriving after the new
        trial's "planning…" (the cancel comes before that write). False if dropped."""
        with self._work_lock:
            if current is not None and not current():
                return False
            self.status.content = status
            self.strip.set_work(strip, fraction)
            return True

    def _robot_changed(self, robot: RobotLine | None) -> None:
        self.strip.set_robot(robot)

    def _message(self, text: str | None) -> None:
        self.message.content = text or ""
        self.message.visible = bool(text)

    def _trials_message(self, text: str | None) -> None:
        """A message under the Trials folder's buttons (accept, load, restore): next to what was clicked."""
        self.trials_message.content = text or ""
        self.trials_message.visible = bool(text)

    # -- history, accept, load ---------------------------------------------------------------------
    def _history_label(self, trial: Trial) -> str:
        """The trial's label and what changed since the trial before it ("stride 90→119 mm")."""
        previous = self.history.get(trial.index - 1)
        changed = (
            ""
            if previous is None
            else panels.change_label(self.controls.specs, previous.params, trial.params)
        )
        return f"{trial.label()} · {changed}" if changed else trial.label()

    def _add_history_button(self, trial: Trial) -> None:
        with self.history_folder:
            button = self.server.gui.add_button(
                self._history_label(trial),
                order=-trial.index,
                hint="Restore this trial's parameters and replay it.",
            )
        button.on_click(functools.partial(self._restore_clicked, trial.index))
        self._history_buttons.append(button)
        while len(self._history_buttons) > HISTORY_BUTTONS:
            self._history_buttons.pop(0).remove()
        self._mark_current(trial.index)

    def _mark_current(self, index: int) -> None:
        """Colour the history button of the trial on screen."""
        for button in self._history_buttons:
            button.color = "teal" if button.label.startswith(f"#{index} ") else None

    def _relabel_history(self, trial: Trial) -> None:
        for button in self._history_buttons:
            if button.label.startswith(f"#{trial.index} "):
                button.label = self._history_label(trial)

    def restore(self, index: int) -> None:
        """Show trial ``index`` again: its parameters, and its replay (re-simulated if dropped)."""
        trial = self.history.get(index)
        if trial is None:
            self._trials_message(f"Trial #{index} is not in this session's history.")
            return
        self.controls.show(trial.params)
        self.undo_stack.changed(trial.params)
        if trial.complete:
            self.worker.cancel()
            self.robust_worker.cancel()
            with self._lock:
                self.current = trial
            self._show_verdict(trial)
            self._message(None)
            self.presenter.publish(trial)
            self._mark_current(trial.index)
            if trial.robustness is None:
                self.robust_worker.submit(trial)
        else:
            self.submit(Request(trial.params))

    def accept(self, name: str) -> Path | None:
        """Save the current trial under ``name`` (atomically) and mark it in the recording."""
        with self._lock:
            trial = self.current
        if trial is None:
            self._trials_message("Nothing to accept yet: wait for the first trial.")
            return None
        try:
            path = trials.save_gait(
                self.gaits_dir, name, trial, profile=self.pipeline.evaluator.variant.profile
            )
        except Exception as exc:  # the panel shows every failure to save; the session goes on
            kind = "" if isinstance(exc, TunerError) else f"{type(exc).__name__}: "
            self._trials_message(f"**Not saved:** {kind}{exc}")
            return None
        note = ""
        if self.recording is not None and trial.recording_index is not None:
            try:
                self.recording.mark_accepted(trial.recording_index, path.stem)
            except TunerError as exc:
                note = f" (not marked in the recording: {exc})"
        self.history.update(trial.index, accepted_as=path.stem)
        self._refresh_saved(path.stem)
        self._trials_message(f"Saved trial #{trial.index} to `{path}`{note}.")
        return path

    def _restore_clicked(self, index: int, _event: viser.GuiEvent) -> None:
        self.restore(index)

    def _accept_clicked(self, _event: viser.GuiEvent) -> None:
        self.accept(self.gait_name.value)

    def _refresh_saved(self, select: str | None = None) -> None:
        names = trials.list_saved(self.gaits_dir)
        if not names:
            return
        self.saved.options = (*PRESETS, *names)
        self.saved.value = select if select in names else names[0]  # type: ignore[misc]  # viser's value setter is not adjacent to its getter
        self.deploy.refresh_gaits(select)

    def load_preset(self, name: str) -> None:
        """Trials → Preset: a built-in preset's parameters, or the saved gait ``name`` (:meth:`load`)."""
        preset = PRESETS.get(name)
        if preset is None:
            self.load(name)
            return
        self._trials_message(f"Loaded the {name}; simulating…")
        self.load_params(preset())

    def load(self, name: str) -> None:
        """Load a saved gait, show its parameters and simulate it exactly as saved."""
        try:
            path = self.gaits_dir / f"{trials.check_name(name)}.npz"
            gait = Gait.load(path)
        except (TunerError, OSError) as exc:
            self._trials_message(f"**Not loaded:** {exc}")
            return
        self.controls.show(gait.params)
        self.undo_stack.changed(gait.params)
        self._trials_message(f"Loaded `{path.name}`; simulating it as saved…")
        self.submit(Request(gait.params, gait=gait, source=f"loaded {path.name}"))

    # -- playback (every tab its own: tuner.ui.tab) --------------------------------------------------
    def _tab_opened(self, client: viser.ClientHandle) -> None:
        tab = Tab(client, self._bodies, self.presenter, self.camera, self.walk_box)
        self.tabs[client.client_id] = tab
        self.presenter.add(tab)

    def _tab_closed(self, client: viser.ClientHandle) -> None:
        tab = self.tabs.pop(client.client_id, None)
        if tab is not None:
            self.presenter.remove(tab)
        self.camera.forget(client.client_id)

    def _apply(self, trial: Trial) -> None:
        """Presenter thread: install a trial's replays, static overlays and every tab's charts (the
        charts and overlays only when they changed: the plan's kinematic playback and then its
        simulation arrive as new trials of the same gait). A plan-only trial (numbered 0) says that the
        simulation is still running."""
        if trial.gait is None:
            return
        previous = self._shown
        same_gait = previous is not None and previous.gait is trial.gait
        same_charts = same_gait and previous is not None and previous.result is trial.result
        replays = {}
        if trial.result is not None:
            replays["simulated"] = Replay(trial.gait, "simulated", result=trial.result)
        if trial.planned is not None:
            replays["planned"] = Replay(trial.gait, "planned", planned=trial.planned)
        self._replays, self._shown = replays, trial
        if not same_gait:
            self.scene.set_walk(trial.gait.footprints, trial.gait.com)
        for tab in self.presenter.tabs:
            tab.show(replays, None if same_charts else trial.gait, trial.result, self._reference_curves())
        if (  # after the plan's data: seen first
            trial.index == 0
            and not same_gait
            and self._show_work(
                "Plan shown; simulating…", "plan shown · simulating…", current=lambda: self._simulates(trial)
            )
        ):
            for tab in self.presenter.tabs:  # the first visible change goes out now: each tab's plan
                tab.client.flush()  # scene and charts, then the strip (viser batches for 1/60 s)
            self.server.flush()

    def _simulates(self, trial: Trial) -> bool:
        """The nominal worker is simulating ``trial``'s plan: not a superseded job's (its plan-only
        trial drawn late, after the next value's "planning…"), nor one whose simulation ended."""
        simulating = self._simulating
        return (
            simulating is not None
            and simulating[0] is trial.gait
            and not simulating[1].stale()
            and self.worker.busy
        )

    def _install(self, tab: Tab) -> None:
        """Presenter thread: show the installed trial in ``tab`` (a new tab, or its source changed)."""
        shown = self._shown
        if shown is not None:
            tab.show(self._replays, shown.gait, shown.result, self._reference_curves())

    def walk_box(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The world box (lo, hi; m) around the walk of the trial on screen (Frame the whole walk)."""
        with self._lock:
            trial = self.current
        if trial is None or trial.gait is None:
            return None
        xy = np.asarray(trial.gait.footprints, float)[:, :2]
        if not len(xy):
            xy = np.asarray(trial.gait.com, float)[:, :2]
        return np.array([*xy.min(axis=0), 0.0]), np.array([*xy.max(axis=0), 0.3])

    # -- lifecycle ---------------------------------------------------------------------------------
    def wait_idle(self, timeout: float = 60.0) -> bool:
        """Block until both workers are idle (tests and benchmarks)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if (
                self.worker.wait_idle(deadline - time.monotonic())
                and self.robust_worker.wait_idle(deadline - time.monotonic())
                and not self.worker.busy
            ):
                return True
        return False

    def close(self) -> None:
        self.autotune.close()
        self.stability.close()
        self.deploy.close()
        self.worker.close()
        self.robust_worker.close()
        self.presenter.close()
        self.camera.close()
        self.pipeline.evaluator.close()


def _recording_path(recording) -> Path | None:
    if recording is None:
        return None
    path = Path(recording)
    if path.suffix == ".rrd":
        return path
    from tuner.recording import session_path

    return session_path(path)


def serve(
    host: str = "127.0.0.1",
    port: int = 8080,
    gaits_dir: Path = Path("gaits"),
    recording: Path | str | None = None,
    profile: RobotProfile | None = None,
) -> None:
    """Run the tuner until Ctrl-C; ``recording`` is a .rrd path, a sessions folder, or None; ``profile``
    a RobotProfile the simulations use (default: the shipped one)."""
    from tuner.recording import Recording

    with contextlib.redirect_stdout(io.StringIO()):  # viser's own banner: one URL is printed, below
        server = viser.ViserServer(host=host, port=port, verbose=False)
    if port and server.get_port() != port:  # viser silently moves on to the next free port
        moved = server.get_port()
        with contextlib.redirect_stdout(io.StringIO()):
            server.stop()
        raise TunerError(
            f"port {port} on {host} is busy (another tuner running?): stop it, or choose a free port "
            f"with --port (e.g. --port {moved}, which is free)"
        )
    if threading.current_thread() is threading.main_thread():
        # `kill PID` (SIGTERM) ends the session like Ctrl-C: workers stopped, the recording closed whole
        signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        with Recording(_recording_path(recording)) as rec:
            app = TunerApp(server, gaits_dir, rec, pipeline=Pipeline.default(profile))
            app.worker.wait_idle(60.0)  # the URL only once the page opens on the simulated default gait
            shown = "localhost" if host in ("127.0.0.1", "::1") else host
            print(f"DARwIn-OP gait tuner: http://{shown}:{server.get_port()}/", flush=True)
            if rec.path is not None:
                print(f"recording this session to {rec.path}", flush=True)
            try:
                while True:
                    time.sleep(1.0)
            except KeyboardInterrupt:
                print("stopping", flush=True)
            finally:
                app.close()
    finally:
        server.stop()
