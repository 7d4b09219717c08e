"""The status strip: one line that never scrolls away, over the 3D view.

What a person must see whatever the panel is scrolled to (issue 12): the verdict of the trial on
screen (WALKED / FELL, speed, k of N over the perturbation set, the worst failure), what is being
computed, and — whenever a robot is connected — the stream's state and progress with a STOP button.
viser's panel scrolls as a whole, so the strip is an HTML element of the panel positioned ``fixed``
over the 3D view, between the plots panel (left) and the control panel (right). Its STOP button
clicks the panel's own STOP button (the one with the server callback), on *pointerdown* so a strip
redrawn between press and release cannot swallow the press; Esc does the same
(``tuner/web_assets/page.js``, loaded here once).
"""

from __future__ import annotations

import base64
import html
import threading
from dataclasses import dataclass

import viser

from tuner.ui.panels import WEB_ASSETS

LEFT = 470
"""Left edge of the strip: right of the plots panel (460 px wide); px."""
STOP_WIDTH = 96
"""Room for the strip's STOP button at its left while a robot is connected; px."""
RIGHT = 430
"""Gap kept at the right for the control panel (viser's "large" width plus its margin); px."""
BOTTOM = 12
"""Above the bottom of the page; px. (At the top, viser's notifications would cover it: they are in a
stacking context above the panel's.)"""


def page_script_html() -> str:
    """An HTML element that runs ``page.js`` once when the page renders it (viser has no script API:
    an image that fails to load runs its ``onerror`` handler, which evaluates the script)."""
    code = base64.b64encode((WEB_ASSETS / "page.js").read_bytes()).decode()
    return (
        "<img alt='' src='data:,' style='display:none' "
        f"onerror=\"if(!window.__tuner){{eval(decodeURIComponent(escape(atob('{code}'))))}}\">"
    )


@dataclass(frozen=True)
class RobotLine:
    """What the strip says about the robot: connected at all, streaming, progress, one status line."""

    port: str
    streaming: bool
    progress: float
    """0..1 of the stream sent."""
    text: str


def _bar(fraction: float, colour: str) -> str:
    pct = max(0.0, min(1.0, fraction)) * 100
    return (
        "<span style='display:inline-block;width:70px;height:6px;background:#dde1e6;border-radius:3px;"
        f"vertical-align:middle;margin:0 4px'><span style='display:block;width:{pct:.0f}%;height:6px;"
        f"background:{colour};border-radius:3px'></span></span>"
    )


class StatusStrip:
    """The strip's state (trial line, work in progress, robot) and its one HTML element."""

    def __init__(self, server: viser.ViserServer) -> None:
        self._lock = threading.Lock()
        self._trial = "<i>no trial yet</i>"
        self._work: str | None = None
        self._work_fraction: float | None = None
        self._robot: RobotLine | None = None
        self._html = server.gui.add_html("", order=-100)
        self._stop = server.gui.add_html("", order=-99)
        self._stop_state: bool | None = None
        """None: no robot (no button); False: connected, nothing streaming (disabled); True: enabled."""
        server.gui.add_html(page_script_html(), order=-101)
        self._render()

    def set_trial(self, line_html: str) -> None:
        """The one-line verdict of the trial on screen (trusted HTML from panels.verdict_line)."""
        with self._lock:
            self._trial = line_html
            self._render()

    def set_work(self, text: str | None, fraction: float | None = None) -> None:
        """What is being computed (None: up to date) and how far, 0..1 (None: unknown)."""
        with self._lock:
            self._work, self._work_fraction = text, fraction
            self._render()

    def set_robot(self, robot: RobotLine | None) -> None:
        with self._lock:
            self._robot = robot
            self._render()

    @property
    def content(self) -> str:
        return self._html.content

    def _render(self) -> None:
        parts = [f"<span data-part='trial'>{self._trial}</span>"]
        if self._work:
            bar = "" if self._work_fraction is None else _bar(self._work_fraction, "#3478f6")
            work = f"⟳ {html.escape(self._work)}{bar}"
            parts.append(f"<span data-part='work' style='color:#5a6470'>{work}</span>")
        else:
            parts.append("<span data-part='work' style='color:#1a7f37'>✓ up to date</span>")
        robot = self._robot
        left = LEFT
        if robot is not None:
            left += STOP_WIDTH
            state = (
                f"<b style='color:#b00020'>STREAMING</b>{_bar(robot.progress, '#b00020')}"
                f"{robot.progress * 100:.0f} %"
                if robot.streaming
                else "<b>robot idle</b>"
            )
            parts.append(
                f"<span data-part='robot' style='flex-basis:100%'><code>{html.escape(robot.port)}</code> "
                f"{state} <span style='color:#5a6470'>{html.escape(robot.text)}</span></span>"
            )
        self._html.content = (
            f"<div id='tuner-strip' role='status' style='position:fixed;bottom:{BOTTOM}px;left:{left}px;"
            f"right:{RIGHT}px;z-index:100;display:flex;flex-wrap:wrap;gap:4px 12px;align-items:center;"
            f"{_BOX}font-size:13px'>" + "".join(parts) + "</div>"
        )
        stop = None if robot is None else robot.streaming
        if stop != self._stop_state:  # redrawn only when it changes: a press never meets a new button
            self._stop_state = stop
            self._stop.content = "" if stop is None else _stop_button(stop)


_BOX = (
    "background:rgba(255,255,255,0.94);border:1px solid #d0d5dc;border-radius:6px;padding:5px 10px;"
    "box-shadow:0 1px 4px rgba(0,0,0,0.12);"
)


def _stop_button(enabled: bool) -> str:
    """The strip's STOP: clicks the panel's STOP on pointerdown (also what Esc does)."""
    disabled, opacity = ("", "1") if enabled else (" disabled", "0.55")
    return (
        f"<button id='tuner-strip-stop' type='button' title='Stop streaming now (Esc)' "
        f"onpointerdown='window.__tuner&&window.__tuner.stop()'{disabled} "
        f"style='position:fixed;bottom:{BOTTOM}px;left:{LEFT}px;width:{STOP_WIDTH - 8}px;height:48px;"
        "z-index:101;background:#e03131;color:#fff;border:0;border-radius:6px;font-weight:700;"
        f"font-size:15px;cursor:pointer;opacity:{opacity};box-shadow:0 1px 4px rgba(0,0,0,0.2)'>"
        "STOP<br><span style='font-size:11px;font-weight:400'>(Esc)</span></button>"
    )
