"""Replaying a trial: what is drawn at time t, a playback clock, and the paced presenter thread.

Two sources can be replayed: the *simulated* walk (MuJoCo body poses, the measured centre of pressure
and the support polygon of the feet actually in contact) and the *planned* walk (kinematic playback of
the joint targets with the stance foot pinned, the planned support polygon). The presenter is the only
thread that touches the 3D scenes and the charts: it wakes at a fixed cadence (absolute deadlines,
never a busy loop — viser's sender would starve, ``facts/libraries.md`` §3), applies a newly published
trial, advances every tab's clock and draws one frame per playing tab.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Generic, Protocol, TypeVar

import numpy as np

from tuner import darwin
from tuner.ui.scene import Frame, foot_outline, trail

FRAME_RATE = 50.0
"""Pose updates sent per second while playing (viser coalesces at ~60/s); Hz."""
SPEEDS = (0.25, 0.5, 1.0, 1.5, 2.0)
"""Playback speeds offered; × real time."""
FALL_HOLD = 2.0
"""How long a looping replay holds the fallen pose before it starts again; s of wall time. Long
enough to read as "it fell here" rather than a flash of the last frame."""


def convex_hull(points: np.ndarray) -> np.ndarray:
    """Counter-clockwise convex hull (m,2) of a few 2D points (Andrew's monotone chain)."""
    pts = np.unique(np.round(points, 9), axis=0)
    if len(pts) <= 2:
        return pts

    def half(seq: np.ndarray) -> list[np.ndarray]:
        chain: list[np.ndarray] = []
        for p in seq:
            while len(chain) >= 2:
                a, b = chain[-2], chain[-1]
                if (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0]) > 0:
                    break
                chain.pop()
            chain.append(p)
        return chain

    lower, upper = half(pts), half(pts[::-1])
    return np.array(lower[:-1] + upper[:-1])


def planned_support(gait, i: int) -> np.ndarray:
    """Planned support polygon at sample ``i``: the stance sole, or the hull of both in double support."""
    left = foot_outline(gait.left_ankle[i, 0], gait.left_ankle[i, 1], +1)
    right = foot_outline(gait.right_ankle[i, 0], gait.right_ankle[i, 1], -1)
    stance = int(gait.stance[i])
    if gait.double_support[i] or stance == 0:
        return convex_hull(np.concatenate((left, right)))
    return left if stance > 0 else right


def planned_support_bounds(gait) -> np.ndarray:
    """(n,4) [x_min, x_max, y_min, y_max] of the planned support polygon over time; m."""
    la, ra = gait.left_ankle[:, :2], gait.right_ankle[:, :2]
    left = np.column_stack(
        (
            la[:, 0] - darwin.FOOT_BACK,
            la[:, 0] + darwin.FOOT_FRONT,
            la[:, 1] - darwin.FOOT_INNER,
            la[:, 1] + darwin.FOOT_OUTER,
        )
    )
    right = np.column_stack(
        (
            ra[:, 0] - darwin.FOOT_BACK,
            ra[:, 0] + darwin.FOOT_FRONT,
            ra[:, 1] - darwin.FOOT_OUTER,
            ra[:, 1] + darwin.FOOT_INNER,
        )
    )
    both = np.column_stack(
        (
            np.minimum(left[:, 0], right[:, 0]),
            np.maximum(left[:, 1], right[:, 1]),
            np.minimum(left[:, 2], right[:, 2]),
            np.maximum(left[:, 3], right[:, 3]),
        )
    )
    stance = np.asarray(gait.stance)
    ds = np.asarray(gait.double_support, bool) | (stance == 0)
    return np.where(ds[:, None], both, np.where((stance > 0)[:, None], left, right))


def measured_support_bounds(result) -> np.ndarray:
    """(k,4) [x_min, x_max, y_min, y_max] of the simulated support polygon; NaN without contact; m."""
    poly = np.asarray(result.support_polygon, float)
    count = np.asarray(result.support_count, int)
    used = np.arange(poly.shape[1])[None, :] < count[:, None]
    xs = np.where(used, poly[:, :, 0], np.nan)
    ys = np.where(used, poly[:, :, 1], np.nan)
    out = np.full((len(count), 4), np.nan)
    ok = count > 0
    out[ok] = np.column_stack(
        (np.nanmin(xs[ok], 1), np.nanmax(xs[ok], 1), np.nanmin(ys[ok], 1), np.nanmax(ys[ok], 1))
    )
    return out


def forward_fill(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Hold the last valid row where ``valid`` is False (the CoP is undefined in flight)."""
    idx = np.where(valid, np.arange(len(valid)), 0)
    np.maximum.accumulate(idx, out=idx)
    return values[idx]


class Replay:
    """What one source of one trial shows at any time."""

    def __init__(self, gait, source: str, result=None, planned=None) -> None:
        self.gait = gait
        self.source = source
        if source == "simulated":
            if result is None:
                raise ValueError("simulated replay needs a SimResult")
            self.t = np.asarray(result.t, float)
            self._pos, self._quat = result.body_pos, result.body_quat
            self._com = np.asarray(result.com, float)
            self._cop = forward_fill(np.asarray(result.cop, float), np.asarray(result.cop_valid, bool))
            self._result = result
        elif source == "planned":
            if planned is None:
                raise ValueError("planned replay needs the kinematic playback poses")
            self.t = np.asarray(gait.t, float)
            self._pos, self._quat = planned.pos, planned.quat
            self._com = np.asarray(gait.com, float)
            self._cop = np.zeros((0, 2))
            self._result = None
        else:
            raise ValueError(f"source={source!r}; allowed: 'simulated', 'planned'")
        gi = np.clip(np.searchsorted(gait.t, self.t), 0, len(gait.t) - 1)
        self._zmp_ref = np.asarray(gait.zmp_ref, float)[gi]
        self._zmp_plan = np.asarray(gait.zmp_plan, float)[gi]
        self._gait_index = gi
        verdict = getattr(result, "verdict", None) if source == "simulated" else None
        fell = verdict is not None and verdict.fell and verdict.fall_time is not None
        self.fall_time: float | None = (
            float(verdict.fall_time) - float(self.t[0]) if fell and verdict is not None else None
        )
        """When the simulated robot fell, from the replay's start; None if it did not (or planned); s."""

    @property
    def duration(self) -> float:
        """Length of this replay; s."""
        return float(self.t[-1] - self.t[0]) if len(self.t) else 0.0

    def index(self, t: float) -> int:
        """Sample shown at replay time ``t`` (seconds from the start)."""
        i = int(np.searchsorted(self.t, self.t[0] + t, side="right")) - 1
        return min(max(i, 0), len(self.t) - 1)

    def frame(self, t: float) -> Frame:
        i = self.index(t)
        if self._result is not None:
            count = int(self._result.support_count[i])
            support = np.asarray(self._result.support_polygon[i][:count], float)
            cop = trail(self._cop, i)
        else:
            support = planned_support(self.gait, int(self._gait_index[i]))
            cop = self._cop
        return Frame(
            body_pos=np.asarray(self._pos[i], float),
            body_quat=np.asarray(self._quat[i], float),
            support_xy=support,
            zmp_ref_trail=trail(self._zmp_ref, i),
            zmp_plan_trail=trail(self._zmp_plan, i),
            cop_trail=cop,
            com=self._com[i],
            fallen=self.fall_time is not None and t >= self.fall_time,
        )


@dataclass
class PlaybackClock:
    """Replay time under play/pause, speed, seeking and looping."""

    duration: float = 0.0
    """Length of the replay; s."""
    t: float = 0.0
    """Current replay time; s."""
    playing: bool = True
    speed: float = 1.0
    """× real time."""
    loop: bool = True
    end_hold: float = 0.0
    """When looping, hold the last frame this long before starting again (a fallen pose); s wall."""
    held: float = 0.0
    """Wall time the last frame has been held so far; s."""

    def advance(self, wall_dt: float) -> None:
        """Move on by ``wall_dt`` seconds of wall time (at ``speed``); stop, hold or wrap at the end."""
        if not self.playing or self.duration <= 0:
            return
        if self.t >= self.duration and self.loop and self.held < self.end_hold:
            self.held += wall_dt
            if self.held < self.end_hold:
                return
            self.t, self.held = 0.0, 0.0
            return
        self.t += wall_dt * self.speed
        if self.t > self.duration:
            if self.loop and self.end_hold <= 0:
                self.t %= self.duration
            elif self.loop:
                self.t, self.held = self.duration, 0.0
            else:
                self.t = self.duration
                self.playing = False

    def seek(self, t: float) -> None:
        self.t = min(max(float(t), 0.0), self.duration)
        self.held = 0.0


T = TypeVar("T")
"""What the presenter installs (the UI's trials)."""


class Tab(Protocol):
    """What the presenter drives in each browser tab: its own clock, a frame drawn at a time."""

    clock: PlaybackClock

    def draw(self, t: float) -> None:
        """Draw the tab's replay at time ``t`` (s from its start)."""

    def on_tick(self, t: float, playing: bool) -> None:
        """After a drawn frame (the tab's scrubber and chart cursor throttle themselves)."""


K = TypeVar("K", bound=Tab)
"""The tabs the presenter draws."""


class Presenter(Generic[T, K]):
    """The paced thread that draws: a new trial → ``apply(item)`` (static overlays, every tab's charts);
    a new tab → ``install(tab)``; each tick → every tab's clock advances and one frame is drawn per tab
    that plays (or was asked to redraw). Every write to the 3D scenes and charts happens in this thread.

    One thread for every tab, each with its own :class:`PlaybackClock`: pausing one tab leaves the others
    playing, and the replay data (one :class:`Replay` per trial and source) is shared.
    """

    def __init__(
        self,
        apply: Callable[[T], None],
        install: Callable[[K], None],
        rate: float = FRAME_RATE,
    ) -> None:
        self._apply, self._install = apply, install
        self.period = 1.0 / rate
        self.lock = threading.Lock()
        """Guards every tab's clock (GUI callbacks seek and pause while this thread advances)."""
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._pending: list[tuple[T, float]] = []
        self._tabs: list[K] = []
        self._new: list[K] = []
        self._dirty: set[int] = set()
        self.hold = False
        """Freeze every replay (no clock, no frames but a redraw) — set while a new trial is computed,
        so the browser stops rendering and the simulation gets the CPU (2 cores: SwiftShader alone
        takes one)."""
        self.sent: deque[float] = deque(maxlen=2000)
        """perf_counter() of every frame drawn (for the cadence benchmark)."""
        self.errors: deque[str] = deque(maxlen=20)
        self._thread = threading.Thread(target=self._loop, name="presenter", daemon=True)
        self._thread.start()

    @property
    def tabs(self) -> tuple[K, ...]:
        """The tabs drawn (installed) so far."""
        with self.lock:
            return tuple(self._tabs)

    def add(self, tab: K) -> None:
        """Draw ``tab`` from the next tick, after ``install(tab)``; again for a tab already drawn
        re-installs it (its replay source changed)."""
        with self.lock:
            if tab not in self._new:
                self._new.append(tab)
        self._wake.set()

    def remove(self, tab: K) -> None:
        with self.lock:
            self._tabs = [t for t in self._tabs if t is not tab]
            self._new = [t for t in self._new if t is not tab]

    def publish(self, item: T, delay: float = 0.0) -> None:
        """Hand over an item for ``apply`` after ``delay`` seconds (the newest pending item wins)."""
        with self.lock:
            self._pending = [(item, time.perf_counter() + delay)]
        self._wake.set()

    def redraw(self, tab: K | None = None) -> None:
        """Draw ``tab`` (every tab: None) at its current time at the next tick (a seek, a pause…)."""
        with self.lock:
            self._dirty.update(id(t) for t in (self._tabs if tab is None else [tab]))
        self._wake.set()

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        self._thread.join(2.0)

    def _loop(self) -> None:
        last = time.perf_counter()
        next_tick = last
        while not self._stop.is_set():
            now = time.perf_counter()
            with self.lock:
                due = [item for item, when in self._pending if when <= now]
                if due:
                    self._pending = []
                new, self._new = self._new, []
            any_playing = False
            try:
                for item in due:
                    self._apply(item)
                    self.redraw()
                for tab in new:
                    self._install(tab)
                    with self.lock:
                        if tab not in self._tabs:
                            self._tabs.append(tab)
                        self._dirty.add(id(tab))
                now = time.perf_counter()
                for tab in self.tabs:
                    with self.lock:
                        if not self.hold:
                            tab.clock.advance(now - last)
                        t, playing = tab.clock.t, tab.clock.playing and not self.hold
                        dirty = id(tab) in self._dirty
                        self._dirty.discard(id(tab))
                    any_playing |= playing
                    if playing or dirty:
                        tab.draw(t)
                        self.sent.append(time.perf_counter())
                        tab.on_tick(t, playing)
            except Exception as exc:  # a drawing bug must not kill playback; it is shown in the panel
                self.errors.append(f"{type(exc).__name__}: {exc}")
            last = now
            if any_playing:
                next_tick += self.period
                delay = next_tick - time.perf_counter()
                if delay < -self.period:  # fell behind (e.g. a large trial upload): resynchronise
                    next_tick = time.perf_counter()
                    delay = 0.0
                time.sleep(max(delay, 0.0))
            else:
                with self.lock:
                    waiting = [when for _item, when in self._pending]
                timeout = min([0.25, *(max(w - time.perf_counter(), 0.0) for w in waiting)])
                self._wake.wait(timeout)
                self._wake.clear()
                next_tick = last = time.perf_counter()
