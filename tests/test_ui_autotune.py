"""Auto-tune in a real headless Chromium: start a tiny study, see best-so-far appear, load it.

The study runs in its own low-priority process on short walks (3 steps) over two free parameters, so
it takes seconds of simulation; meanwhile a manual slider change still gets its trial.
"""

from __future__ import annotations

import dataclasses
import re
import time

import pytest
import viser
from conftest import CHART_TEXTS

from tuner.gait import GaitParams
from tuner.optimize import RUNS
from tuner.ui import app as ui_app

pytestmark = [pytest.mark.browser, pytest.mark.slow]

HISTORY = "Feasible trials: objective vs trial"
"""The title of the Auto-tune folder's history chart."""


@pytest.fixture
def tuner(tmp_path):
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    short = dataclasses.replace(GaitParams(), num_steps=3)
    app = ui_app.TunerApp(server, tmp_path, None, initial_params=short)
    assert app.wait_idle(120)
    yield app
    app.close()
    server.stop()


def test_a_background_study_shows_best_so_far_and_loads_it_into_the_sliders(chromium_executable, tuner):
    from playwright.sync_api import sync_playwright

    for name, box in tuner.autotune.free.items():
        box.value = name in ("stride_length", "step_period")
    tuner.autotune.trials.value = 3
    assert (tuner.autotune.runs.min, tuner.autotune.runs.max) == RUNS  # a set a study accepts
    tuner.autotune.runs.value = 4  # nominal, the two pushes, one draw: a study that finishes in minutes
    tuner.autotune.span.value = 10
    with sync_playwright() as p:
        browser = p.chromium.launch(
            executable_path=chromium_executable, args=["--no-sandbox", "--disable-gpu"]
        )
        page = browser.new_page(viewport={"width": 1600, "height": 1400})
        page.goto(f"http://127.0.0.1:{tuner.server.get_port()}/")
        page.wait_for_selector("[role=slider]", timeout=30000)
        page.evaluate(CHART_TEXTS)  # the history chart's tick labels, as it draws them
        page.get_by_text("Auto-tune", exact=True).click()
        page.get_by_role("button", name="Start study").click()
        page.get_by_text(re.compile("Study (started|running)")).first.wait_for(timeout=30000)
        before = tuner.current.index
        tuner._on_controls({**tuner.controls.values(), "zmp_offset": 0.022})  # manual trials go on
        assert tuner.wait_idle(120) and tuner.current.index > before
        page.get_by_text(re.compile(r"Best so far: trial \d+")).first.wait_for(timeout=300000)
        # the best can still change while the study runs: load it once the study is over
        page.get_by_text(re.compile(r"Study finished: 3 trials")).first.wait_for(timeout=300000)
        best = tuner.autotune.best
        assert best is not None and best.num_steps == 3
        tuner.autotune._poller.join(10)  # its last refresh drew the history
        _check_history(page)
        page.get_by_role("button", name="Load best into the sliders").click()
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and tuner.current.params != best:
            time.sleep(0.2)
        assert tuner.current.params == best
        assert tuner.wait_idle(60)
        assert tuner.controls.values()["stride_length"] == pytest.approx(best.stride_length, abs=1e-3)
        browser.close()


HISTORY_INK = """t => {
  // how many of the history chart's canvas pixels are in the objective points' blue
  const chart = [...document.querySelectorAll(".uplot")]
    .find(c => c.querySelector(".u-title").textContent === t);
  const canvas = chart.querySelector("canvas");
  const px = canvas.getContext("2d").getImageData(0, 0, canvas.width, canvas.height).data;
  let n = 0;
  for (let i = 0; i < px.length; i += 4) {
    if (px[i + 2] > 200 && px[i] < 110 && px[i + 1] > 90 && px[i + 1] < 160) n++;
  }
  return n;
}"""


def _check_history(page) -> None:
    """The history chart shows the study's feasible trials as points over a trial axis labelled with
    trial numbers: uPlot's default x axis is a time scale (":02"), and for a single feasible trial
    it drew nothing at all."""

    def x_labels() -> list[str]:
        boxes = page.evaluate("t => window.__chartTexts.byTitle[t] || []", HISTORY)
        # the bottom axis: below the plot area, right of the value axis' labels
        return [b["text"] for b in boxes if b["top"] > 0.75 * b["height"] and b["left"] > 0.2 * b["width"]]

    deadline = time.monotonic() + 15  # the last refresh's data is drawn a moment after it is sent
    while time.monotonic() < deadline and not (x_labels() and page.evaluate(HISTORY_INK, HISTORY) > 10):
        time.sleep(0.2)
    assert x_labels() and all(re.fullmatch(r"-?\d+(\.\d+)?", x) for x in x_labels()), x_labels()
    assert page.evaluate(HISTORY_INK, HISTORY) > 10, "no point drawn on the history chart"
