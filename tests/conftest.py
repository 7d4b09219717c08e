"""Shared test fixtures: headless Chromium, and the robot emulator on a pty with a patient timeout.

``MUJOCO_GL`` must be set before anything imports mujoco (facts/libraries.md, gotcha 9).
Browser tests need Debian's Chromium: they skip with a reason on a developer machine without it,
and fail instead of skipping in CI (``CI=true``), where ``make test`` installs it.
"""

import os
import shutil
from collections.abc import Iterator
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
from hypothesis import settings

from tuner.robot.emulator import Emulator

# CI replays the same examples every run (a failure there is reproducible, not a coin toss);
# developers get fresh random examples.
settings.register_profile("ci", derandomize=True, print_blob=True)
if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
    settings.load_profile("ci")

PATIENT = 0.25
"""USB allowance for tests that expect replies: a loaded CI machine may deschedule the emulator; s."""

CHART_TEXTS = """() => {
  // record every text uPlot draws on a chart's canvas with its ink box in canvas pixels (from the
  // text's own metrics as drawn: font, alignment, baseline, transform), by chart title
  const proto = CanvasRenderingContext2D.prototype, fill = proto.fillText;
  const texts = (window.__chartTexts = { byTitle: {}, restore: () => { proto.fillText = fill; } });
  proto.fillText = function (text, x, y, ...rest) {
    const chart = this.canvas.closest && this.canvas.closest(".uplot");
    if (chart) {
      const m = this.measureText(text), t = this.getTransform();
      const [u0, v0] = [x - m.actualBoundingBoxLeft, y - m.actualBoundingBoxAscent];
      const [u1, v1] = [x + m.actualBoundingBoxRight, y + m.actualBoundingBoxDescent];
      const xs = [t.a * u0 + t.c * v0 + t.e, t.a * u1 + t.c * v1 + t.e];
      const ys = [t.b * u0 + t.d * v0 + t.f, t.b * u1 + t.d * v1 + t.f];
      const title = chart.querySelector(".u-title").textContent;
      (texts.byTitle[title] = texts.byTitle[title] || []).push({ text: String(text),
        left: Math.min(...xs), right: Math.max(...xs), top: Math.min(...ys), bottom: Math.max(...ys),
        width: this.canvas.width, height: this.canvas.height });
    }
    return fill.call(this, text, x, y, ...rest);
  };
}"""
"""Page script for the browser tests: records every text uPlot draws on a chart's canvas (its tick
labels) with its ink box, by chart title, in ``window.__chartTexts.byTitle``."""


@pytest.fixture
def emulator() -> Iterator[Emulator]:
    """A fake CM-730 + 20 MX-28 on a fresh pty (test_deploy overrides it with an SCHED_RR one)."""
    with Emulator() as emu:
        yield emu


_CHROMIUM_CANDIDATES = ("/usr/lib/chromium/chromium", "/usr/bin/chromium")


@pytest.fixture(scope="session")
def chromium_executable() -> str:
    """Path to a headless-capable Chromium; skip (or fail in CI) when there is none."""
    found = next((p for p in _CHROMIUM_CANDIDATES if Path(p).exists()), None) or shutil.which("chromium")
    problem = None
    if found is None:
        problem = "no Chromium found (apt-get install chromium; `make test` does it as root)"
    else:
        try:
            import playwright.sync_api  # noqa: F401
        except ImportError:
            problem = "playwright is not installed (pip install -e '.[test]')"
    if problem is not None:
        if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
            pytest.fail(f"browser tests are mandatory in CI: {problem}")
        pytest.skip(problem)
    return found
