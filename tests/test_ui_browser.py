"""The tuner in a real headless Chromium (playwright): what a person sees and clicks.

One server (a short walk, so each trial takes a fraction of a second) and one browser for the whole
module. The README screenshot ``docs/screenshot.png`` is refreshed here, after the page has
rendered a trial; a copy goes to the test artifacts folder ($TUNER_TEST_ARTIFACTS or pytest's tmp).
"""

from __future__ import annotations

import dataclasses
import io
import os
import re
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
import viser
from conftest import CHART_TEXTS

from tuner.gait import GaitParams
from tuner.ui import app as ui_app

pytestmark = pytest.mark.browser

ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--enable-unsafe-swiftshader",
]
SLIDER_LABELS = (
    "Stride length",
    "Stride width",
    "Step period",
    "ZMP offset",
    "Body pitch",
    "CoM offset",
    "Knee-flexion gain",
)


@pytest.fixture(scope="module")
def recording_path(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("sessions") / "session.rrd"


@pytest.fixture(scope="module")
def tuner(tmp_path_factory, recording_path):
    from tuner.recording import Recording

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    params = dataclasses.replace(GaitParams(), num_steps=8)
    with Recording(recording_path) as rec:
        app = ui_app.TunerApp(server, tmp_path_factory.mktemp("gaits"), rec, initial_params=params)
        assert app.wait_idle(120)
        yield app
        app.close()
    server.stop()


@pytest.fixture(scope="module")
def browser(chromium_executable):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=chromium_executable, args=ARGS)
        yield b
        b.close()


@pytest.fixture(scope="module")
def page(browser, tuner):
    pg = browser.new_page(viewport={"width": 1600, "height": 1000})
    pg.goto(f"http://127.0.0.1:{tuner.server.get_port()}/")
    pg.wait_for_selector("[role=slider]", timeout=30000)
    pg.get_by_text(re.compile(r"Trial #\d+")).first.wait_for(timeout=30000)
    yield pg
    pg.close()


@pytest.fixture(scope="module")
def tab(page, tuner):
    """The page's own playback (its viser client's Tab)."""
    assert _wait(lambda: len(tuner.tabs) == 1, 10), tuner.tabs
    (only,) = tuner.tabs.values()
    assert _wait(lambda: only in tuner.presenter.tabs and only.replay is not None, 20)
    return only


def slider(pg, label: str):
    """The slider thumb of the control whose label starts with ``label``."""
    target = pg.locator("label", has_text=re.compile("^" + re.escape(label))).first.get_attribute("for")
    return pg.locator(f'[id="{target}"] [role=slider]')


def verdict_trial(pg) -> int:
    return int(
        re.search(r"Trial #(\d+)", pg.get_by_text(re.compile(r"Trial #\d+")).first.inner_text()).group(1)
    )


def test_page_loads_with_the_named_sliders_and_units(page):
    for label in SLIDER_LABELS:
        thumb = slider(page, label)
        assert thumb.count() == 1, label
    assert page.locator("label", has_text="Body pitch").first.inner_text().endswith("[deg]")
    assert page.locator("label", has_text="Stride length").first.inner_text().endswith("[mm]")
    default_mm = round(GaitParams().stride_length * 1000)
    assert slider(page, "Stride length").get_attribute("aria-valuenow") == str(default_mm)
    assert page.get_by_text("Advanced").count() >= 1


def test_moving_a_slider_runs_a_new_trial_and_changes_the_verdict(page, tuner):
    before = verdict_trial(page)
    thumb = slider(page, "Stride length")
    thumb.focus()
    thumb.press("ArrowRight")
    page.wait_for_function(
        "n => [...document.querySelectorAll('*')].some(e => e.childElementCount === 0 && "
        "/Trial #(\\d+)/.test(e.textContent) && +e.textContent.match(/Trial #(\\d+)/)[1] > n)",
        arg=before,
        timeout=20000,
    )
    assert verdict_trial(page) > before
    assert tuner.current.params.stride_length == pytest.approx(GaitParams().stride_length + 0.001)


def test_the_3d_canvas_renders_the_robot(page):
    from PIL import Image

    canvases = page.locator("canvas")
    sizes = [(canvases.nth(i).bounding_box() or {"width": 0, "height": 0}) for i in range(canvases.count())]
    biggest = max(range(len(sizes)), key=lambda i: sizes[i]["width"] * sizes[i]["height"])
    assert sizes[biggest]["width"] > 400
    time.sleep(1.0)
    image = np.asarray(Image.open(io.BytesIO(canvases.nth(biggest).screenshot())).convert("RGB"))
    colours = len(np.unique(image.reshape(-1, 3) // 8, axis=0))
    assert image.std() > 5 and colours > 20, "the WebGL canvas looks blank"


def test_play_pause_stops_and_resumes_the_replay(page, tab):
    page.get_by_role("button", name="Pause").click()
    assert _wait(lambda: not tab.clock.playing)
    page.get_by_role("button", name="Play").wait_for(timeout=5000)
    t = tab.clock.t
    time.sleep(0.5)
    assert tab.clock.t == t
    page.get_by_role("button", name="Play").click()
    assert _wait(lambda: tab.clock.playing and tab.clock.t != t)
    page.get_by_role("button", name="Pause").wait_for(timeout=5000)


def _time_shown(pg) -> float:
    """The page's time slider (Playback → Time), as the page shows it; s."""
    return float(slider(pg, "Time").get_attribute("aria-valuenow"))


def test_two_tabs_keep_separate_playback_of_the_same_trial(browser, page, tab, tuner):
    """A second tab: pausing it (its own Pause button) leaves the first tab playing, and each page's
    time slider shows its own time; both show the same trial and verdict, also after a change made
    in the second tab (issue 12, item 7)."""
    tab.set_playing(True)
    other = browser.new_page(viewport={"width": 1280, "height": 800})
    try:
        other.goto(f"http://127.0.0.1:{tuner.server.get_port()}/")
        other.wait_for_selector("[role=slider]", timeout=30000)
        assert _wait(lambda: len(tuner.tabs) == 2, 10)
        (second,) = [t for t in tuner.tabs.values() if t is not tab]
        assert _wait(lambda: second in tuner.presenter.tabs and second.replay is not None, 20)
        assert _wait(lambda: verdict_trial(page) == verdict_trial(other) == tuner.current.index, 20)
        other.get_by_role("button", name="Pause").click()
        assert _wait(lambda: not second.clock.playing)
        other.get_by_role("button", name="Play").wait_for(timeout=10000)
        assert tab.clock.playing and page.get_by_role("button", name="Pause").is_visible()
        paused_at, playing_at = _time_shown(other), tab.clock.t
        time.sleep(1.5)
        assert _time_shown(other) == paused_at and second.clock.t == pytest.approx(paused_at, abs=0.01)
        assert tab.clock.t != playing_at
        assert _wait(lambda: _time_shown(page) != _time_shown(other), 5), "the first page's time moves on"
        strip = "#tuner-strip [data-part=trial]"
        assert page.locator(strip).inner_text() == other.locator(strip).inner_text()

        thumb = slider(other, "ZMP offset")
        shown = tuner.current.params.zmp_offset * 1000 + 0.5
        thumb.focus()
        thumb.press("ArrowRight")
        assert _wait(
            lambda: tuner.current.params.zmp_offset == pytest.approx(shown / 1000) and not tuner.worker.busy,
            30,
        )
        assert _wait(lambda: verdict_trial(page) == verdict_trial(other) == tuner.current.index, 20)
        assert _wait(lambda: page.locator(strip).inner_text() == other.locator(strip).inner_text(), 10)
        assert not second.clock.playing and tab.clock.playing, "a new trial keeps each tab's playback"
        page.screenshot(path=str(_artifact("two_tabs_first_playing.png")))
        other.screenshot(path=str(_artifact("two_tabs_second_paused.png")))
    finally:
        other.close()
    assert _wait(lambda: len(tuner.tabs) == 1 and len(tuner.presenter.tabs) == 1, 10), "closed tab dropped"


def test_the_r_slider_moves_in_decades_and_shows_the_actual_weight(page, tuner):
    """R (down to 1e-10, below a number box's 7 decimals) is set on a log10 slider whose label shows R."""
    page.get_by_text("Advanced").first.click()
    try:
        thumb = slider(page, "Jerk weight R")
        thumb.wait_for(timeout=10000)
        assert thumb.get_attribute("aria-valuenow") == "-6"
        page.get_by_text("Jerk weight R = 1e-06 [log10]").wait_for(timeout=5000)
        for key, log_r, shown in (("ArrowLeft", -6.1, "7.94e-07"), ("ArrowRight", -6.0, "1e-06")):
            thumb.focus()
            thumb.press(key)
            assert _wait(
                lambda log_r=log_r: (
                    tuner.current.params.r == pytest.approx(10**log_r, rel=1e-12, abs=0)
                    and not tuner.worker.busy
                ),
                30,
            ), key
            page.get_by_text(f"Jerk weight R = {shown} [log10]").wait_for(timeout=5000)
        assert tuner.current.params.r == 1e-6
    finally:
        page.get_by_text("Advanced").first.click()


def test_an_infeasible_value_shows_a_message_not_a_traceback(page, tuner):
    tuner._on_controls({**tuner.controls.values(), "step_period": 5.0})
    page.get_by_text(re.compile("Not evaluated")).wait_for(timeout=10000)
    page.get_by_text(re.compile(r"step_period=5.0 is not allowed")).wait_for(timeout=10000)
    assert "Traceback" not in page.content()
    tuner.controls.show(tuner.current.params)
    tuner.submit(ui_app.Request(tuner.current.params))
    page.get_by_text(re.compile("Not evaluated")).wait_for(state="hidden", timeout=20000)


def number_box(pg, label: str):
    """The number box next to the slider whose label starts with ``label``."""
    target = pg.locator("label", has_text=re.compile("^" + re.escape(label))).first.get_attribute("for")
    return pg.locator(f'[id="{target}"]').locator(
        "xpath=ancestor::div[contains(@class, 'mantine-Flex-root')][1]"
        "//input[contains(@class, 'NumberInput')]"
    )


def test_garbage_and_out_of_range_numbers_evaluate_nothing_and_box_equals_slider(page, tuner):
    """The issue's sequence in the stride box: -1000, abc, 1e3, 500 — each refused next to the box
    with the range in mm; no trial runs; the box and the slider show the evaluated stride."""
    assert tuner.wait_idle(60)
    index, evaluated = tuner.current.index, tuner.worker.stats.submitted
    shown = f"{tuner.current.params.stride_length * 1000:g}"
    box, thumb = number_box(page, "Stride length"), slider(page, "Stride length")
    for typed in ("-1000", "abc", "1e3", "500"):
        box.click()
        box.fill(typed)
        box.press("Enter")
        note = page.get_by_text(re.compile(r"allowed -120 to 200 mm|within \[-120, 200\] mm")).first
        note.wait_for(timeout=10000)
        assert _wait(
            lambda: box.input_value() == shown and thumb.get_attribute("aria-valuenow") == shown, 5
        ), (
            typed,
            box.input_value(),
            thumb.get_attribute("aria-valuenow"),
        )
    page.mouse.click(700, 860)  # blur the box
    time.sleep(1.0)
    assert box.input_value() == shown == thumb.get_attribute("aria-valuenow")
    assert tuner.current.index == index and tuner.worker.stats.submitted == evaluated, "nothing was evaluated"
    assert f"{tuner.controls.handles['stride_length'].value:g}" == shown


def test_every_tick_label_lies_inside_its_chart(page, tab, tuner):
    """Every chart's tick labels, as uPlot draws them, lie wholly inside its canvas: with data up to
    1,800 (ZMP x of a long walk, in mm) the value range ends on a tick, 2,000, whose label sits on the
    plot area's top edge (its top half was cut off: viser's default top padding is 0), and data down
    to -9,500 (a long backward walk) gives the widest labels, "-10,000" (a 50 px value axis lost their
    minus sign at the left edge)."""
    charts = (tab.plots.zmp["x"], tab.plots.zmp["y"], tab.plots.com, tab.plots.joint)
    titles = [chart.title for chart in charts]
    tab.set_playing(False)
    time.sleep(0.3)  # the presenter's last cursor update is out; paused, it sends nothing more
    page.evaluate(CHART_TEXTS)
    try:
        for low, high, label in ((0.0, 1800.0, "2,000"), (-9500.0, 0.0, "-10,000")):
            page.evaluate("() => { window.__chartTexts.byTitle = {}; }")
            values = np.linspace(low, high, 50)
            for chart in charts:
                chart.data = (np.linspace(0.0, 10.0, 50), *[values] * (len(chart.data) - 1))  # type: ignore[misc]

            def drawn(label: str = label) -> list[list[dict]] | None:
                """Each chart's texts once every chart has drawn the new data (its ``label``)."""
                texts = page.evaluate("ts => ts.map(t => window.__chartTexts.byTitle[t] || [])", titles)
                return texts if all(any(b["text"] == label for b in chart) for chart in texts) else None

            assert _wait(drawn, 10), f"not every chart drew the tick label {label}: {drawn()}"
            for title, boxes in zip(titles, drawn() or [], strict=True):
                outside = [
                    b
                    for b in boxes
                    if b["left"] < 0 or b["top"] < 0 or b["right"] > b["width"] or b["bottom"] > b["height"]
                ]
                assert not outside, f"{title}: tick labels cut off at the chart's edge: {outside}"
    finally:
        page.evaluate("() => window.__chartTexts.restore()")
        tab.plots.set_trial(tuner.current.gait, tuner.current.result)
        tab.set_playing(True)


def test_download_the_parameters_as_toml(page, tuner, tmp_path):
    """Trials → Download → parameters (TOML) saves a file in the browser that reads back to the
    parameters of the trial on screen."""
    assert tuner.wait_idle(60)
    with page.expect_download(timeout=15000) as info:
        page.get_by_role("button", name=ui_app.EXPORT_TOML).click()
    download = info.value
    assert download.suggested_filename == f"my-gait-trial{tuner.current.index}.toml"
    path = tmp_path / download.suggested_filename
    download.save_as(path)
    assert GaitParams.from_toml(path.read_bytes()) == tuner.current.params


def test_a_pinned_reference_is_drawn_dashed_orange_on_the_charts(page, tab, tuner):
    """Pin the trial on screen, run another that walks less far (stride 0.06 m), then one that falls:
    the ZMP x chart shows the whole reference curve in orange — across the time axis, unclipped by
    the value range (it once ranged on the charted trial alone: the farther-walking reference ran off
    the top) — and the time axis runs on past the fall to the reference's end.

    Counted are pixels within the colour tolerance (antialiased edges are paler): the whole 2 px
    dashed curve on the 442x191 px canvas has about 300, nothing pinned 0; the clipped curve spanned
    48 % of the plot's width, the whole one over 99 %."""
    from PIL import Image

    from tuner.ui import plots

    orange = np.array([int(plots.REFERENCE_COLOUR[i : i + 2], 16) for i in (1, 3, 5)])

    def orange_pixels() -> tuple[int, float]:
        """Orange pixels on the ZMP x chart, and the share of the plot area's width they span."""
        chart = page.locator(".uplot", has_text="ZMP x [mm]")
        canvas, over = chart.locator("canvas").first, chart.locator(".u-over").first
        image = np.asarray(Image.open(io.BytesIO(canvas.screenshot())).convert("RGB")).astype(int)
        near = np.abs(image - orange).sum(axis=2) < 60
        columns = np.nonzero(near.any(axis=0))[0]
        if not len(columns):
            return 0, 0.0
        box, area = canvas.bounding_box(), over.bounding_box()
        scale = image.shape[1] / box["width"]
        return int(near.sum()), (columns[-1] - columns[0]) / scale / area["width"]

    def whole_curve() -> bool:
        count, span = orange_pixels()
        return count > 200 and span > 0.9

    assert tuner.wait_idle(60)
    before = tuner.current.params
    assert orange_pixels()[0] < 20, "nothing pinned: no reference curve"
    page.get_by_role("button", name=ui_app.PIN).click()
    assert _wait(lambda: tuner.reference is not None, 10)
    reference = tuner.reference
    reference_end = min(reference.gait.t[-1], reference.result.t[-1])
    try:
        for changed in (
            dataclasses.replace(before, stride_length=0.06),
            dataclasses.replace(before, zmp_offset=-0.02),  # falls at about 1.5 s
        ):
            tuner.submit(ui_app.Request(changed))
            assert _wait(  # the simulated trial's charts (the plan's come first)
                lambda c=changed: (
                    (shown := tab.plots._trial) is not None and shown[0].params == c and shown[1] is not None
                ),
                60,
            )
            assert tab.plots._t[-1] == pytest.approx(reference_end, abs=0.05), (
                "the time axis holds the reference"
            )
            assert _wait(whole_curve, 10), f"the pinned trial's curve is not drawn whole: {orange_pixels()}"
        fell = tab.plots.fall_time
        assert fell is not None and fell < reference_end - 1.0, "the second trial fell well before the end"
    finally:
        tuner.pin(None)
        tuner.controls.show(before)
        tuner.submit(ui_app.Request(before))
        assert _wait(lambda: tuner.current.params == before, 60) and tuner.wait_idle(120)


FALL_RED = (0x7A, 0x00, 0x16)
"""The charts' fall line (tuner/ui/plots.py: the 'fell' series)."""


def test_a_fall_shows_its_marker_on_the_timeline_and_the_charts(page, tab, tuner):
    """A gait that falls fast (ZMP offset δ = −20 mm: falls at ~1.5 s): the time slider carries a
    "fell … s" mark, the ZMP x chart a dark-red line at the fall time, and the strip says FELL."""
    from PIL import Image

    assert tuner.wait_idle(60)
    before = tuner.current.params
    falls = dataclasses.replace(before, zmp_offset=-0.02)
    tuner.controls.show(falls)
    tuner.submit(ui_app.Request(falls))
    try:
        assert _wait(lambda: tuner.current.params == falls, 60)
        verdict = tuner.current.verdict
        assert verdict.fell and verdict.fall_time < 3.0, verdict.fall_time
        page.get_by_text(f"fell {verdict.fall_time:.1f} s").first.wait_for(timeout=15000)
        page.locator("#tuner-strip", has_text="FELL").wait_for(timeout=15000)
        assert _wait(lambda: tab.plots.fall_time == pytest.approx(verdict.fall_time), 15)
        tab.set_playing(False)
        tab.seek(0.0)
        time.sleep(1.0)  # the paused page draws the new charts
        chart = page.locator(".uplot", has_text="ZMP x [mm]")
        canvas, over = chart.locator("canvas").first, chart.locator(".u-over").first
        shot = canvas.screenshot(path=str(_artifact("fall_marker_zmp_x.png")))
        image = np.asarray(Image.open(io.BytesIO(shot)).convert("RGB")).astype(int)
        red = np.abs(image - np.array(FALL_RED)).sum(axis=2) < 60
        assert red.sum() > 40, "no fall line on the ZMP x chart"
        box, area = canvas.bounding_box(), over.bounding_box()
        scale = image.shape[1] / box["width"]
        x = (np.median(np.nonzero(red)[1]) / scale + box["x"] - area["x"]) / area["width"]
        t = tab.plots._t
        assert x == pytest.approx((verdict.fall_time - t[0]) / (t[-1] - t[0]), abs=0.03), (
            "the line is at the fall"
        )
        page.screenshot(path=str(_artifact("fall_marker_page.png")))
    finally:
        tab.set_playing(True)
        tuner.controls.show(before)
        tuner.submit(ui_app.Request(before))
        assert _wait(lambda: tuner.current.params == before, 60) and tuner.wait_idle(120)


def test_trial_numbers_have_no_gaps_and_match_the_recording(page, tuner, recording_path):
    """A burst of slider keys (superseded evaluations use no number): the session's trials are 1..n
    without gaps, each one is in the session's .rrd under the same number, and the page's "Trial #n"
    is the recording's last trial."""
    from tuner.recording import read_recording

    assert tuner.wait_idle(60)
    thumb = slider(page, "Stride length")
    before = float(thumb.get_attribute("aria-valuenow") or "nan")
    thumb.focus()
    for key in ("ArrowLeft",) * 4 + ("ArrowRight",) * 2:
        thumb.press(key)
    shown = float(thumb.get_attribute("aria-valuenow") or "nan")  # mm, the burst's last value
    assert shown < before, "the keys moved the slider"
    # the burst's last value evaluated, whether or not the worker was still busy when we looked (a
    # fast machine finishes it before the last key press returns)
    assert _wait(
        lambda: abs(1000.0 * tuner.current.params.stride_length - shown) < 1e-6 and not tuner.worker.busy, 120
    ), (shown, tuner.current.params.stride_length)
    history = [t.index for t in tuner.history.snapshot()]
    assert history == list(range(1, len(history) + 1)), history
    store = read_recording(recording_path)
    recorded = sorted(
        {
            int(m.group(1))
            for c in store.stream().to_chunks()
            if (m := re.search(r"/trial_(\d+)/", c.entity_path))
        }
    )
    assert recorded == history, "every trial of the session is recorded under its number"
    assert _wait(lambda: verdict_trial(page) == tuner.current.index == recorded[-1], 10)


FREE_REGION = """() => {
  const canvas = [...document.querySelectorAll('canvas')].find(c => c.width > 0 && c.height > 0
                  && c.getBoundingClientRect().width > 500);
  const c = canvas.getBoundingClientRect();
  const panel = [...document.querySelectorAll('.mantine-ScrollArea-root')]
                .find(e => e.textContent.includes('Gait name')).getBoundingClientRect();
  const strip = document.getElementById('tuner-strip').getBoundingClientRect();
  return {canvasLeft: c.left, canvasTop: c.top, cssWidth: c.width,
          left: c.left, right: panel.left, top: c.top, bottom: strip.top};
}"""


def test_the_camera_keeps_the_robot_on_screen_at_the_end_of_a_long_walk(page, tab, tuner):
    """20 steps at stride 0.2 m (about 2 m, out of the first view): at the end of the planned replay
    the robot's CoM, projected with the tab's own camera, is inside the part of the page no panel
    covers."""
    from tuner.ui import camera

    before = tuner.current.params
    long_walk = dataclasses.replace(before, num_steps=20, stride_length=0.2)
    tuner.submit(ui_app.Request(long_walk))
    assert _wait(lambda: tuner.current.params == long_walk, 60)
    tuner.robust_worker.cancel()
    tab.source.value = "planned (kinematic)"
    try:
        assert _wait(
            lambda: (
                tab.replay is not None
                and tab.replay.source == "planned"
                and tab.replay.gait.params == long_walk
            ),
            10,
        )
        tab.set_playing(False)
        tab.seek(tab.replay.duration)
        end = tab.replay.frame(tab.replay.duration).com
        assert end[0] > 1.5, "the walk goes far past the first view (and the floor grid)"
        client = tab.client

        def on_screen() -> bool:
            """The CoM's projection, in page pixels, is right of the plots, left of the control panel
            and above the status strip (all measured in the page)."""
            at = camera.project(client.camera, end)
            if at is None:
                return False
            free = page.evaluate(FREE_REGION)
            # image pixels of the size the tab reported with its camera: viser's adaptive resolution
            # changes the canvas' pixel size on a slow page without a new camera report
            scale = free["cssWidth"] / float(client.camera.image_width)
            x = free["canvasLeft"] + at[0] * scale
            y = free["canvasTop"] + at[1] * scale
            return free["left"] <= x <= free["right"] and free["top"] <= y <= free["bottom"]

        if not _wait(on_screen, 15):
            cam = client.camera
            pytest.fail(
                f"robot off the free region: projected {camera.project(cam, end)} of "
                f"{cam.image_width}x{cam.image_height}, region {page.evaluate(FREE_REGION)}, "
                f"camera at {cam.position} looking at {cam.look_at}, "
                f"following {tuner.camera.following(client.client_id)}"
            )
        time.sleep(1.0)
        page.screenshot(path=str(_artifact("camera_end.png")))
    finally:
        tab.source.value = "simulated (physics)"
        tab.set_playing(True)
        tuner.controls.show(before)
        tuner.submit(ui_app.Request(before))
        assert _wait(lambda: tuner.current.params == before, 60) and tuner.wait_idle(120)


def test_screenshot_for_the_readme(page, tuner, tmp_path_factory):
    assert tuner.wait_idle(60)
    close = page.locator("button.mantine-Notification-closeButton, .mantine-Notification-root button")
    for i in range(close.count()):
        close.nth(i).click()
    page.get_by_text(re.compile(r"Trial #\d+")).first.scroll_into_view_if_needed()
    time.sleep(1.5)
    out = Path(os.environ.get("TUNER_TEST_ARTIFACTS") or tmp_path_factory.mktemp("artifacts"))
    out.mkdir(parents=True, exist_ok=True)
    shot = out / "tuner.png"
    page.screenshot(path=str(shot))
    assert shot.stat().st_size > 50_000
    shutil.copyfile(shot, Path(__file__).resolve().parents[1] / "docs" / "screenshot.png")


def _artifact(name: str) -> Path:
    """Where a test's screenshot goes: $TUNER_TEST_ARTIFACTS (to look at them), else a temp folder."""
    folder = Path(os.environ.get("TUNER_TEST_ARTIFACTS") or tempfile.gettempdir()) / "tuner-shots"
    folder.mkdir(parents=True, exist_ok=True)
    return folder / name


def _wait(predicate, timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return predicate()


def _in_viewport(pg, selector: str) -> bool:
    """The element is drawn wholly inside the viewport (measured in one step in the page: the strip is
    redrawn at 10 Hz while a robot streams)."""
    return pg.evaluate(
        """(sel) => { const e = document.querySelector(sel); if (!e) return false;
        const r = e.getBoundingClientRect();
        return r.width > 0 && r.height > 0 && r.left >= 0 && r.top >= 0 &&
               r.right <= innerWidth && r.bottom <= innerHeight; }""",
        selector,
    )


def _deploy_from_the_page(pg, tuner):
    """Deploy → confirm in the page; the running Deployment."""
    previous = tuner.deploy.deployment
    pg.get_by_role("button", name="Deploy", exact=True).click()
    pg.get_by_text("This moves the robot.").wait_for(timeout=10000)
    assert tuner.deploy.deployment is previous, "nothing starts before the confirmation"
    pg.get_by_role("button", name="Move the robot").click()
    assert _wait(
        lambda: (
            tuner.deploy.deployment is not previous
            and tuner.deploy.deployment is not None
            and tuner.deploy.deployment.progress > 0
        ),
        10,
    )
    return tuner.deploy.deployment


def test_deploy_panel_connect_confirm_and_stop(page, tuner):
    """Last (after the screenshot): connect to the emulator, Deploy → confirm → STOP → "stopped".

    The deployed walk lasts over 15 s, so the stream is surely still running when STOP is clicked:
    the module's 8-step walk (about 6 s with the ramp) could end while a page busy with software
    WebGL kept the button from settling, and a click on a finished stream meets a disabled button.
    STOP is clicked once the stream runs, without waiting for the button to stop moving. The
    perturbation set of the new walk finishes first, so its CPU load cannot make the emulator late."""
    from tuner.robot.emulator import Emulator

    long_walk = dataclasses.replace(tuner.current.params, num_steps=36)  # ~17 s at T = 0.43 s
    tuner.submit(ui_app.Request(long_walk))
    assert _wait(lambda: tuner.current.params == long_walk, 60) and tuner.wait_idle(120)
    assert tuner.current.verdict.walked, "the walk must walk to be deployable"
    assert tuner.current.gait.duration > 15.0
    assert tuner.accept("browser-walk") is not None
    with Emulator(realtime_priority=30) as emu:
        assert not page.get_by_role("button", name="STOP ROBOT").is_visible(), "no STOP before connecting"
        page.get_by_text("Deploy to robot").click()
        page.locator("label", has_text=re.compile("^Port$")).first.locator(
            "xpath=ancestor::div[contains(@class, 'mantine-Flex-root')][1]//input"
        ).fill(emu.port)
        page.get_by_role("button", name="Connect").click()
        page.get_by_text(re.compile("20 of 20 servos")).wait_for(timeout=20000)
        stop = page.get_by_role("button", name="STOP ROBOT")
        assert stop.is_visible() and stop.is_disabled()
        for size, how in (((1400, 900), "Esc"), ((1280, 720), "strip")):
            page.set_viewport_size({"width": size[0], "height": size[1]})
            deployment = _deploy_from_the_page(page, tuner)
            strip_stop = page.locator("#tuner-strip-stop")
            assert _wait(strip_stop.is_enabled, 20)
            assert _in_viewport(page, "#tuner-strip-stop"), f"the strip's STOP is off screen at {size}"
            assert _in_viewport(page, "#tuner-strip"), size
            # a page busy with software WebGL can take seconds to redraw: the walk lasts over 20 s
            page.get_by_text(re.compile("STREAMING")).first.wait_for(timeout=15000)
            assert not deployment.done, f"the stream ended before STOP: {deployment.status}"
            if how == "Esc":
                page.mouse.click(size[0] // 2, size[1] - 40)  # focus on the 3D view, not a control
                page.keyboard.press("Escape")
            else:
                strip_stop.click(force=True, timeout=10000)
            assert _wait(lambda deployment=deployment: deployment.done, 10), f"{how} did not stop the stream"
            page.get_by_text(re.compile("STOPPED")).first.wait_for(timeout=10000)
            page.get_by_text(re.compile("last deployment: browser-walk stopped")).first.wait_for(
                timeout=10000
            )
            log = deployment.log
            assert log.outcome == "stopped", deployment.status
            assert log.t[-1] < tuner.current.gait.duration, "stopped before the walk's end"
        assert "Traceback" not in page.content()
        page.set_viewport_size({"width": 1600, "height": 1000})
        page.get_by_role("button", name="Disconnect").click()
        assert _wait(lambda: tuner.deploy.robot is None)
