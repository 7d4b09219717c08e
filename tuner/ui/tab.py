"""One browser tab's playback: its own clock, Playback controls, 3D robot, charts and camera.

Every tab shows the same trial and verdict (the app's), but plays it on its own (issue 12, item 7):
pausing, seeking, looping, the speed and the replay source in one tab leave the others as they are.
That is cheap because only the clock is per tab: the replays (one :class:`~tuner.ui.playback.Replay`
per trial and source) are shared, and each tab's nodes are the handful a frame writes anyway (viser
sends server-wide nodes to every client too). A tab's controls, robot and charts are viser's
per-client handles (``client.gui``, ``client.scene``); the floor and the trial's footprints are the
server's (:class:`~tuner.ui.scene.WalkScene`). Only the presenter thread draws (``draw``/``on_tick``
and ``show``); the GUI callbacks below change the clock under the presenter's lock and ask it to redraw.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import numpy as np
import viser
from viser._messages import GuiSliderMark

from tuner.ui.playback import FALL_HOLD, SPEEDS, PlaybackClock, Replay
from tuner.ui.plots import Plots
from tuner.ui.scene import TabScene

if TYPE_CHECKING:
    from tuner.ui.camera import CameraFollow
    from tuner.ui.playback import Presenter
    from tuner.ui.trials import Trial

SOURCES = {"simulated (physics)": "simulated", "planned (kinematic)": "planned"}
QUALITIES = {"fast": False, "full (shadows, reflections)": True}
STEP_SECONDS = 0.04
"""One step of the Step buttons and the arrow keys (5 control ticks); s."""
STEP_BACK, STEP_FORWARD = "◀ step", "step ▶"
"""The Step buttons' labels (web_assets/page.js clicks them for the arrow keys)."""
SCRUBBER_PERIOD = 0.2
"""Minimum wall time between two updates of the time scrubber while playing; s."""
PLOTS_WIDTH = 460
"""Width of the plots panel docked at the left (tuner/ui/strip.py keeps the strip right of it); px."""


class Tab:
    """The playback of one browser tab (``client``)."""

    def __init__(
        self,
        client: viser.ClientHandle,
        bodies: Sequence,
        presenter: Presenter[Trial, Tab],
        camera: CameraFollow,
        walk_box: Callable[[], tuple[np.ndarray, np.ndarray] | None],
    ) -> None:
        """``walk_box()``: the (lo, hi) world box of the trial on screen, for "Frame the whole walk"."""
        self.client = client
        self.presenter = presenter
        self.camera = camera
        self._walk_box = walk_box
        self.clock = PlaybackClock()
        self._replays: dict[str, Replay] = {}
        self._last_scrub = 0.0
        self._build_controls(client.gui)
        self.scene = TabScene(client, bodies)
        panel = client.gui.add_panel()
        with panel.add_tab("Plots", viser.Icon.CHART_LINE):
            self.plots = Plots(client)
        panel.dock_left()
        panel.set_width(PLOTS_WIDTH)

    def _build_controls(self, gui: viser.GuiApi) -> None:
        with gui.add_folder("Playback", order=20):
            self.play_button = gui.add_button(
                "Pause", icon=viser.Icon.PLAYER_PAUSE, hint="Play or pause the replay in this tab (Space)."
            )
            self.source = gui.add_dropdown(
                "Replay",
                tuple(SOURCES),
                initial_value=next(iter(SOURCES)),
                hint="Simulated = MuJoCo physics with servo models; planned = the "
                "joint targets played kinematically, stance foot pinned.",
            )
            self.speed = gui.add_dropdown("Speed", tuple(f"{s:g}×" for s in SPEEDS), initial_value="1×")
            self.scrubber = gui.add_slider(
                "Time [s]",
                min=0.0,
                max=1.0,
                step=0.008,
                initial_value=0.0,
                hint="Drag to scrub through the walk.",
            )
            self.step_buttons = gui.add_button_group(
                "Step", (STEP_BACK, STEP_FORWARD), hint=f"Pause and step {STEP_SECONDS:g} s (keys ← →)."
            )
            self.loop = gui.add_checkbox("Loop", initial_value=True)
            self.follow = gui.add_checkbox(
                "Camera follows the robot",
                initial_value=True,
                hint="Keep the robot in the middle of the free part of the view; off: the view stays put.",
            )
            self.frame_button = gui.add_button(
                "Frame the whole walk",
                icon=viser.Icon.ZOOM_OUT_AREA,
                hint="Show the whole walk at once (turns following off).",
            )
            self.quality = gui.add_dropdown(
                "Rendering",
                tuple(QUALITIES),
                initial_value=next(iter(QUALITIES)),
                hint="Full lighting and shadows need a GPU; fast keeps software WebGL responsive.",
            )
        self.play_button.on_click(lambda _e: self.set_playing(not self.clock.playing))
        self.source.on_update(lambda _e: self.presenter.add(self))  # re-installed with the new source
        self.speed.on_update(lambda _e: self._speed_changed())
        self.loop.on_update(lambda _e: self._loop_changed())
        self.scrubber.on_update(self._scrubbed)
        self.follow.on_update(lambda _e: self._follow_changed())
        self.frame_button.on_click(lambda _e: self.frame_walk())
        self.step_buttons.on_click(lambda e: self.step(-1 if e.target.value == STEP_BACK else 1))
        self.quality.on_update(lambda _e: self.scene.set_quality(QUALITIES[self.quality.value]))

    # -- the trial (presenter thread) ---------------------------------------------------------------
    @property
    def replay(self) -> Replay | None:
        """The replay this tab shows: its source's, or the plan's while there is no simulation."""
        return self._replays.get(SOURCES[self.source.value]) or self._replays.get("planned")

    def show(self, replays: dict[str, Replay], gait, result, reference: tuple | None) -> None:
        """Install a trial's replays and charts (``gait`` None: the charts stay as they are);
        ``reference``: the pinned (gait, result) overlaid on the charts, or None."""
        if gait is not None:
            self.plots.set_reference(*(reference or (None, None)))
            self.plots.set_trial(gait, result)
        self._replays = replays
        replay = self.replay
        if replay is None:
            return
        with self.presenter.lock:
            self.clock.duration = replay.duration
            self.clock.end_hold = FALL_HOLD if replay.fall_time is not None else 0.0
            self.clock.seek(self.clock.t)
        self.scrubber.max = max(replay.duration, 0.008)
        marks = [(0.0, "0"), (round(replay.duration, 3), f"{replay.duration:.1f} s")]
        if replay.fall_time is not None:  # the fall on the timeline
            marks.insert(1, (round(replay.fall_time, 3), f"fell {replay.fall_time:.1f} s"))
        self.scrubber._marks = tuple(GuiSliderMark(value, label) for value, label in marks)

    def draw(self, t: float) -> None:
        replay = self.replay
        if replay is not None:
            frame = replay.frame(t)
            self.scene.show(frame)
            self.camera.follow(self.client.client_id, frame.com)

    def on_tick(self, t: float, playing: bool) -> None:
        self.plots.set_cursor(t, force=not playing)
        now = time.perf_counter()
        if not playing or now - self._last_scrub >= SCRUBBER_PERIOD:
            self._last_scrub = now
            self.scrubber.value = round(t / 0.008) * 0.008  # type: ignore[misc]  # viser's value setter is not adjacent to its getter

    # -- controls (GUI threads) --------------------------------------------------------------------
    def set_playing(self, playing: bool) -> None:
        with self.presenter.lock:
            if playing and self.clock.t >= self.clock.duration and not self.clock.loop:
                self.clock.t = 0.0
            self.clock.playing = playing
        self.play_button.label = "Pause" if playing else "Play"
        self.play_button.icon = viser.Icon.PLAYER_PAUSE if playing else viser.Icon.PLAYER_PLAY
        self.presenter.redraw(self)

    def step(self, direction: int) -> None:
        """Pause and move the replay by one STEP_SECONDS back (-1) or forward (+1)."""
        if self.clock.playing:
            self.set_playing(False)
        self.seek(self.clock.t + direction * STEP_SECONDS)

    def seek(self, t: float) -> None:
        with self.presenter.lock:
            self.clock.seek(t)
        self.presenter.redraw(self)

    def _scrubbed(self, event) -> None:
        if event.client_id is not None:  # a person dragged it (the presenter's own updates have no client)
            self.seek(float(self.scrubber.value))

    def _speed_changed(self) -> None:
        with self.presenter.lock:
            self.clock.speed = float(self.speed.value.rstrip("×"))

    def _loop_changed(self) -> None:
        with self.presenter.lock:
            self.clock.loop = bool(self.loop.value)

    def _follow_changed(self) -> None:
        self.camera.set_following(self.client.client_id, bool(self.follow.value))
        self.presenter.redraw(self)

    def frame_walk(self) -> None:
        """Show the whole walk of the trial on screen in this tab (following off)."""
        box = self._walk_box()
        if box is None:
            return
        self.follow.value = False  # type: ignore[misc]  # its callback turns following off (viser's setter)
        self.camera.frame_walk(self.client, *box)
