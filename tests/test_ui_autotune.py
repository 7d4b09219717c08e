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

from tuner.gait import GaitParams
from tuner.ui import app as ui_app

pytestmark = [pytest.mark.browser, pytest.mark.slow]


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
    tuner.autotune.runs.value = 4  # nominal, the two pushes, one draw: a study that finishes in minutes
    tuner.autotune.span.value = 10
    with sync_playwright() as p:
        browser = p.chromium.launch(
            executable_path=chromium_executable, args=["--no-sandbox", "--disable-gpu"]
        )
        page = browser.new_page(viewport={"width": 1600, "height": 1400})
        page.goto(f"http://127.0.0.1:{tuner.server.get_port()}/")
        page.wait_for_selector("[role=slider]", timeout=30000)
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
        page.get_by_role("button", name="Load best into the sliders").click()
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and tuner.current.params != best:
            time.sleep(0.2)
        assert tuner.current.params == best
        assert tuner.wait_idle(60)
        assert tuner.controls.values()["stride_length"] == pytest.approx(best.stride_length, abs=1e-3)
        browser.close()
