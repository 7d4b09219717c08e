"""Server-side tests of the browser tuner (no browser): worker semantics, app state, errors, save/load.

The worker and app tests use a *fake pipeline* — deterministic, millisecond-fast functions with the
shapes of tuner.gait.plan / tuner.sim.simulate — so debounce, cancellation and newest-wins can be
asserted exactly; one test runs the real pipeline end to end on a short walk.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import resource
import threading
import time
import urllib.request
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import viser
from hypothesis import given, settings
from hypothesis import strategies as st

from tuner import darwin
from tuner.errors import TunerError
from tuner.evaluation import Evaluator
from tuner.gait import Gait, GaitParams
from tuner.gait.trajectory import ROBUSTNESS_KEY, VERDICT_KEY
from tuner.sim import body_geometry, load_model
from tuner.sim.metrics import Verdict
from tuner.sim.model import ModelVariant
from tuner.ui import app as ui_app
from tuner.ui import panels, playback, scene, trials
from tuner.ui import tab as tab_module
from tuner.ui.worker import LatestWorker

# -- a fake pipeline -------------------------------------------------------------------------------
GEOMETRY = body_geometry(load_model())
DEFAULT = GaitParams()
NBODY = len(GEOMETRY)


def fake_plan(params: GaitParams, delay: float = 0.0) -> Gait:
    """A real Gait of made-up, cheap trajectories (no preview control, no IK)."""
    if delay:
        time.sleep(delay)
    n = 100
    t = np.arange(n) * 0.008
    x = params.stride_length * t
    y = 0.03 * np.sin(2 * np.pi * t / (2 * params.step_period))
    com = np.column_stack((x, y, np.full(n, 0.2)))
    zmp = com[:, :2] * 1.1
    left = np.column_stack((x, np.full(n, 0.037), np.full(n, 0.0335)))
    right = np.column_stack((x, np.full(n, -0.037), np.full(n, 0.0335)))
    stance = np.where((t // params.step_period) % 2 == 0, 1, -1).astype(np.int8)
    ds = (t % params.step_period) < 0.1 * params.step_period
    feet = np.array([[0.0, 0.037, 1, 0.0], [0.05, -0.037, -1, 0.4], [0.1, 0.037, 1, 0.8]])
    q = np.tile(np.linspace(-0.1, 0.1, 20), (n, 1)) + params.body_pitch
    return Gait(params, t, q, com, zmp, zmp * 0.99, left, right, stance, ds, feet, reach_margin=0.01)


@dataclasses.dataclass(frozen=True)
class FakeResult:
    gait: Gait
    t: np.ndarray
    com: np.ndarray
    cop: np.ndarray
    cop_valid: np.ndarray
    support_polygon: np.ndarray
    support_count: np.ndarray
    q: np.ndarray
    body_pos: np.ndarray
    body_quat: np.ndarray
    verdict: Verdict


def make_verdict(speed: float, walked: bool = True) -> Verdict:
    return Verdict(
        walked=walked,
        fell=not walked,
        fall_time=None if walked else 0.5,
        fall_direction=None if walked else "left",
        unbuildable=None,
        distance=speed * 10,
        planned_distance=speed * 10,
        speed=speed,
        lateral_drift=0.001,
        yaw_drift=0.01,
        zmp_margin_min=0.004,
        zmp_margin_p5=0.006,
        zmp_margin_multibody_min=-0.001,
        zmp_margin_multibody_p5=0.002,
        cop_edge_fraction=0.1,
        cop_error_rms=0.003,
        peak_torque_frac_planned=0.5,
        peak_torque_frac=0.6,
        peak_speed_frac_planned=0.3,
        peak_speed_frac=0.4,
        foot_slip=0.001,
        swing_load_max=0.05,
        swing_drag_fraction=0.0,
        foot_foot_contact=0,
        torso_roll_per_step=(0.01,),
        steps_completed=3,
        standing_at_end=walked,
        reach_margin=0.01,
    )


def fake_simulate(gait: Gait, delay: float = 0.0) -> FakeResult:
    if delay:
        time.sleep(delay)
    n = len(gait.t)
    poly = np.zeros((n, 8, 2))
    poly[:, :4] = scene.foot_outline(0.0, 0.037, 1)
    pos = np.repeat(gait.com[:, None, :], NBODY, axis=1)
    quat = np.tile([1.0, 0, 0, 0], (n, NBODY, 1))
    speed = gait.params.stride_length / (2 * gait.params.step_period)
    return FakeResult(
        gait,
        gait.t,
        gait.com,
        gait.zmp_plan,
        np.ones(n, bool),
        poly,
        np.full(n, 4),
        gait.q,
        pos,
        quat,
        make_verdict(speed),
    )


def fake_playback(gait: Gait):
    n = len(gait.t)
    return playback_poses(
        np.repeat(gait.com[:, None, :], NBODY, axis=1), np.tile([1.0, 0, 0, 0], (n, NBODY, 1))
    )


@dataclasses.dataclass(frozen=True)
class playback_poses:
    pos: np.ndarray
    quat: np.ndarray


@dataclasses.dataclass(frozen=True)
class FakeReport:
    walked: int
    total: int

    def to_dict(self) -> dict:
        return {"walked": self.walked, "total": self.total}

    def describe(self) -> str:
        return f"robustness: walked {self.walked} of {self.total}"


class Counting:
    """Wraps the fake pipeline and counts (and optionally slows or breaks) its calls."""

    def __init__(self, plan_delay: float = 0.0, sim_delay: float = 0.0) -> None:
        self.plans = 0
        self.sims = 0
        self.robust = 0
        self.fail_sim_when = None
        self.plan_delay, self.sim_delay = plan_delay, sim_delay

    def pipeline(self) -> ui_app.Pipeline:
        counting = self

        def plan(p):
            self.plans += 1
            return fake_plan(p, self.plan_delay)

        class Runner:
            def verdicts(self, g, variants, _planned_torque_peak, cancelled):
                for _variant in variants:
                    if cancelled():
                        return
                    counting.robust += 1
                    yield fake_simulate(g, counting.sim_delay).verdict

            def start(self) -> None:
                pass

            def close(self) -> None:
                pass

        def simulate(g, _variant):
            self.sims += 1
            if self.fail_sim_when is not None and self.fail_sim_when(g.params):
                raise RuntimeError("solver diverged (injected)")
            return fake_simulate(g, self.sim_delay)

        evaluator = Evaluator(
            plan=plan,
            simulate=simulate,
            perturbation_set=lambda base: (base, *[ModelVariant(name=f"v{i}") for i in range(8)]),
            runner=Runner(),
        )
        return ui_app.Pipeline(evaluator, kinematic_playback=fake_playback, geometry=lambda: GEOMETRY)


@pytest.fixture
def server():
    srv = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield srv
    srv.stop()


def wait_for(predicate, timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


@pytest.fixture
def open_tab(server):
    """Open a browser tab without a browser: a websocket client that reports a camera (viser counts a
    client from its first camera message) and reads what the server sends; returns the app's Tab."""
    import msgspec
    from viser._messages import ViewerCameraMessage
    from websockets.sync.client import connect

    sockets = []

    def open_(app: ui_app.TunerApp) -> tab_module.Tab:
        before = set(app.tabs)
        ws = connect(f"ws://127.0.0.1:{server.get_port()}", subprotocols=[f"viser-v{viser.__version__}"])
        sockets.append(ws)
        camera = ViewerCameraMessage(
            wxyz=(1.0, 0.0, 0.0, 0.0),
            position=(0.5, -1.0, 0.5),
            fov=1.0,
            near=0.01,
            far=100.0,
            image_height=720,
            image_width=1280,
            look_at=(0.0, 0.0, 0.2),
            up_direction=(0.0, 0.0, 1.0),
        )
        ws.send(msgspec.msgpack.encode(camera.as_serializable_dict()))

        def drain() -> None:
            with contextlib.suppress(Exception):
                while True:
                    ws.recv()

        threading.Thread(target=drain, daemon=True).start()
        assert wait_for(lambda: set(app.tabs) - before, 5), "the tab did not connect"
        (tab,) = [app.tabs[k] for k in set(app.tabs) - before]
        assert wait_for(lambda: tab in app.presenter.tabs, 5), "the tab was not installed"
        return tab

    yield open_
    for ws in sockets:
        ws.close()


def make_app(server, tmp_path, counting: Counting, **kwargs) -> ui_app.TunerApp:
    app = ui_app.TunerApp(server, tmp_path / "gaits", None, pipeline=counting.pipeline(), **kwargs)
    assert app.wait_idle(20)
    return app


# -- worker -----------------------------------------------------------------------------------------
def test_worker_debounces_a_burst_and_delivers_only_the_newest():
    delivered = []
    worker = LatestWorker(
        lambda v, tok: v * 10,
        lambda g, v, r: delivered.append((v, r)),
        lambda g, v, e: pytest.fail(str(e)),
        debounce=0.1,
    )
    try:
        for v in range(50):
            worker.submit(v)
            time.sleep(0.002)
        assert worker.wait_idle(5)
        # the first (isolated) value may start at once; the burst collapses into the last one
        assert delivered[-1] == (49, 490)
        assert worker.stats.started <= 2
        assert worker.stats.submitted == 50
    finally:
        worker.close()


def test_worker_shows_results_during_a_long_drag_after_max_wait():
    delivered = []
    worker = LatestWorker(
        lambda v, tok: v,
        lambda g, v, r: delivered.append((time.monotonic(), r)),
        lambda g, v, e: None,
        debounce=0.1,
        max_wait=0.4,
    )
    try:
        t0 = time.monotonic()
        v = 0
        while time.monotonic() - t0 < 1.5:
            v += 1
            worker.submit(v)
            time.sleep(0.01)
        during = [r for t, r in delivered if t - t0 < 1.5]
        assert 3 <= len(during) <= 6, during  # first one at once, then about every max_wait
        assert worker.wait_idle(5) and delivered[-1][1] == v
    finally:
        worker.close()


def test_worker_isolated_change_starts_without_waiting_for_the_debounce():
    done = threading.Event()
    worker = LatestWorker(lambda v, tok: v, lambda g, v, r: done.set(), lambda g, v, e: None, debounce=1.0)
    try:
        t0 = time.monotonic()
        worker.submit(1)
        assert done.wait(2)
        assert time.monotonic() - t0 < 0.5
    finally:
        worker.close()


def test_worker_discards_superseded_results_and_stale_jobs_can_stop_early():
    started = threading.Event()
    release = threading.Event()
    seen_stale = []
    delivered = []

    def job(v, token):
        if v == "slow":
            started.set()
            release.wait(5)
            seen_stale.append(token.stale())
        return v

    worker = LatestWorker(job, lambda g, v, r: delivered.append(r), lambda g, v, e: None, debounce=0.0)
    try:
        worker.submit("slow")
        assert started.wait(2)
        worker.submit("fast")
        release.set()
        assert worker.wait_idle(5)
        assert delivered == ["fast"]
        assert seen_stale == [True]
        assert worker.stats.discarded == 1
    finally:
        worker.close()


def test_worker_survives_a_failing_job_and_reports_it():
    errors, results = [], []

    def job(v, token):
        if v < 0:
            raise RuntimeError("boom")
        return v

    worker = LatestWorker(
        job, lambda g, v, r: results.append(r), lambda g, v, e: errors.append(str(e)), debounce=0.0
    )
    try:
        worker.submit(-1)
        assert worker.wait_idle(5)
        worker.submit(3)
        assert worker.wait_idle(5)
        assert errors == ["boom"] and results == [3]
    finally:
        worker.close()


def test_worker_cancel_drops_pending_and_running_work():
    gate = threading.Event()
    results = []
    worker = LatestWorker(
        lambda v, tok: gate.wait(5) and v,
        lambda g, v, r: results.append(r),
        lambda g, v, e: None,
        debounce=0.0,
    )
    try:
        worker.submit(1)
        time.sleep(0.05)
        worker.cancel()
        gate.set()
        assert worker.wait_idle(5)
        assert results == []
    finally:
        worker.close()


# -- controls ---------------------------------------------------------------------------------------
def test_every_parameter_has_a_control_with_help_and_a_unit():
    help_text = panels.load_help()
    specs = {s.name: s for s in panels.control_specs(GaitParams, help_text)}
    assert set(specs) == {f.name for f in dataclasses.fields(GaitParams)}
    assert set(help_text) == set(specs), (
        "tuner/web_assets/help.toml must document exactly the GaitParams fields"
    )
    for name, info in help_text.items():
        assert info["text"] and info["equation"] and info["label"], name
    assert [s.name for s in specs.values() if not s.advanced] == list(panels.MAIN_FIELDS)
    assert specs["body_pitch"].unit.label == "deg"
    assert "[deg]" in specs["body_pitch"].label and "[mm]" in specs["stride_length"].label
    default = GaitParams()
    for spec in specs.values():
        if spec.kind == "slider":
            shown = spec.to_display(getattr(default, spec.name))
            assert spec.lo <= shown <= spec.hi, spec.name
            back = spec.to_si(shown, isinstance(getattr(default, spec.name), int))
            assert back == pytest.approx(getattr(default, spec.name), rel=1e-9), spec.name
    assert specs["timing"].choices == ("zmp", "fixed")


def test_sliders_show_degrees_and_millimetres_but_hand_back_si(server, tmp_path):
    counting = Counting()
    app = make_app(server, tmp_path, counting)
    try:
        h = app.controls.handles
        assert h["body_pitch"].value == pytest.approx(np.degrees(DEFAULT.body_pitch))
        assert h["stride_length"].value == pytest.approx(DEFAULT.stride_length * 1000)
        assert h["balance_limit"].value == 6.0  # the box shows 6.0, not 6.000000000000001 (rad → deg)
        h["body_pitch"].value = 12.0
        assert wait_for(
            lambda: (
                app.current is not None and app.current.params.body_pitch == pytest.approx(np.radians(12.0))
            )
        )
        assert app.wait_idle(10)
    finally:
        app.close()


def test_showing_values_outside_a_slider_keeps_them_for_the_next_change(server, tmp_path):
    """A restored or loaded gait may use values beyond a slider's UI range (num_steps > 60 from the
    command line): they are shown as they are and survive an edit of another control."""
    counting = Counting()
    app = make_app(server, tmp_path, counting)
    try:
        params = dataclasses.replace(DEFAULT, num_steps=100, step_period=0.25)
        app.controls.show(params)
        values = app.controls.values()
        assert (values["num_steps"], values["step_period"]) == (100, pytest.approx(0.25))
        assert GaitParams.from_dict(values).to_dict() == pytest.approx(params.to_dict())
    finally:
        app.close()


@settings(max_examples=200, deadline=None)
@given(st.floats(-10.0, -1.0), st.floats(-4.0, 4.0))
def test_log10_sliders_hand_back_every_weight_in_range_exactly(log_r, log_qe):
    """Qe and R span decades (R down to 1e-10, below a number box's 7 decimals): their sliders set
    log10 of the value and hand back 10**x, so any weight shown comes back within 1e-12 relative."""
    specs = {s.name: s for s in panels.control_specs(GaitParams, panels.load_help())}
    for name, log_value in (("r", log_r), ("qe", log_qe)):
        spec, value = specs[name], 10.0**log_value
        assert spec.kind == "log10" and spec.lo <= spec.to_display(value) <= spec.hi
        assert spec.to_si(spec.to_display(value), False) == pytest.approx(value, rel=1e-12, abs=0)
        GaitParams.from_dict({**DEFAULT.to_dict(), name: spec.to_si(spec.to_display(value), False)})


def test_log10_slider_of_r_round_trips_and_shows_the_actual_value(server, tmp_path):
    specs = {s.name: s for s in panels.control_specs(GaitParams, panels.load_help())}
    r, qe = specs["r"], specs["qe"]
    assert (r.lo, r.hi, r.step) == (-10.0, -1.0, 0.1) and (qe.lo, qe.hi) == (-4.0, 4.0)
    assert r.to_display(1e-6) == -6.0
    assert r.to_si(-6.0, False) == pytest.approx(1e-6, rel=1e-12, abs=0)
    assert (r.to_si(-10.0, False), r.to_si(-1.0, False)) == (1e-10, 0.1), "the range's bounds exactly"
    app = make_app(server, tmp_path, Counting())
    try:
        handle = app.controls.handles["r"]
        assert handle.value == -6.0 and handle.label == "Jerk weight R = 1e-06 [log10]"
        assert app.controls.values()["r"] == pytest.approx(1e-6, rel=1e-12, abs=0)
        app.controls.show(dataclasses.replace(DEFAULT, r=3e-8))
        assert app.controls.values()["r"] == pytest.approx(3e-8, rel=1e-12, abs=0)
        assert handle.label == "Jerk weight R = 3e-08 [log10]"
        handle.value = -9.5  # as a person dragging it: below what a 7-decimal number box can hold
        assert wait_for(lambda: app.current.params.r == pytest.approx(10**-9.5, rel=1e-12, abs=0))
        assert handle.label == "Jerk weight R = 3.16e-10 [log10]"
        assert app.wait_idle(10)
    finally:
        app.close()


def test_sliders_span_exactly_the_allowed_range_with_the_default_on_their_grid():
    """The browser snaps a slider to min + k·step, so min is the range's lower bound itself (not
    rounded up to a multiple of the step: step_period starts at 0.25 s, not 0.256 s), both bounds hand
    back values GaitParams accepts, and the default lies on the grid."""
    specs = panels.control_specs(GaitParams, panels.load_help())
    by_name = {s.name: s for s in specs}
    assert (by_name["step_period"].lo, by_name["step_period"].hi) == (0.25, 2.0)
    assert (by_name["body_pitch"].lo, by_name["body_pitch"].hi) == (-20.0, 30.0)
    fields = {f.name: f for f in dataclasses.fields(GaitParams)}
    for spec in specs:
        if spec.kind != "slider":
            continue
        lo, hi = panels.UI_RANGES.get(spec.name, fields[spec.name].metadata["range"])
        is_int = isinstance(getattr(DEFAULT, spec.name), int)
        assert spec.lo == pytest.approx(spec.to_display(lo), abs=1e-9), spec.name
        assert spec.hi == pytest.approx(spec.to_display(hi), abs=1e-9), spec.name
        for bound in (spec.lo, spec.hi):
            GaitParams.from_dict({**DEFAULT.to_dict(), spec.name: spec.to_si(bound, is_int)})
        steps = (spec.to_display(getattr(DEFAULT, spec.name)) - spec.lo) / spec.step
        assert steps == pytest.approx(round(steps), abs=1e-6), f"{spec.name}: default off the slider grid"


def test_labels_write_every_subscript_the_same_way():
    """S_x next to S_y, not Sₓ next to S_y: symbols use the underscore notation throughout."""
    unicode_subscripts = set("₀₁₂₃₄₅₆₇₈₉ₐₑₒₓₔₕₖₗₘₙₚₛₜ")
    specs = {s.name: s for s in panels.control_specs(GaitParams, panels.load_help())}
    assert specs["stride_length"].label == "Stride length S_x [mm]"
    assert specs["stride_width"].label == "Stride width S_y [mm]"
    for name, info in panels.load_help().items():
        for key in ("label", "symbol", "text", "equation"):
            assert not set(info.get(key, "")) & unicode_subscripts, f"{name}.{key}: {info[key]}"


def test_verdict_panel_explains_swing_load_and_the_zmp_margins():
    from html import unescape

    verdict = dataclasses.replace(
        make_verdict(0.1),
        zmp_margin_min=-0.00001,
        zmp_margin_p5=0.0,
        zmp_margin_multibody_min=-0.0123,
        zmp_margin_multibody_p5=0.001,
        cop_edge_fraction=0.31,
        swing_load_max=0.56,
        swing_drag_fraction=0.21,
    )
    text = unescape(panels.verdict_html(trials.Trial(1, DEFAULT, verdict=verdict)))
    assert "WALKED" in text
    assert "scuff: loaded 21 % of a single support (graded, amber > 10 %); max 56 % of weight" in text
    assert "footprints</td><td>worst — off, 0 missed (red > 30 mm)" in text
    assert "CoP min 0.0 / p5 0.0 mm · multibody ZMP min -12.3 / p5 1.0 mm" in text
    assert "31 % of ticks (green ≤ 10 %, red > 30 %)" in text
    assert "-0.0" not in text
    missing = dataclasses.replace(
        verdict, zmp_margin_multibody_min=None, zmp_margin_multibody_p5=None, cop_edge_fraction=None
    )
    text = unescape(panels.verdict_html(trials.Trial(1, DEFAULT, verdict=missing)))
    assert "multibody ZMP min — / p5 — mm" in text and "— of ticks" in text


# -- app state --------------------------------------------------------------------------------------
def test_app_opens_with_the_default_gait_evaluated_and_serves_the_page(server, tmp_path):
    counting = Counting()
    app = make_app(server, tmp_path, counting)
    try:
        assert app.current is not None and app.current.params == GaitParams()
        assert "Trial #1" in app.verdict.content and "WALKED" in app.verdict.content
        assert wait_for(
            lambda: "9/9" in app.history.snapshot()[0].label() and "9 of 9" in app.verdict.content
        )
        assert wait_for(lambda: app.status.content == "Up to date." and not app.progress.visible)
        html = urllib.request.urlopen(f"http://127.0.0.1:{server.get_port()}/", timeout=5).read()
        assert b"<html" in html.lower()
    finally:
        app.close()


def test_out_of_range_values_show_a_message_and_the_ui_keeps_working(server, tmp_path):
    counting = Counting()
    app = make_app(server, tmp_path, counting)
    try:
        before = counting.plans
        app._on_controls({**app.controls.values(), "step_period": 5.0})
        note = app.controls.notes["step_period"]
        assert note.visible and "step_period" in note.content  # next to its control
        assert "Traceback" not in note.content
        assert counting.plans == before
        app.controls.handles["stride_length"].value = 80.0
        assert wait_for(lambda: app.current.params.stride_length == pytest.approx(0.08))
        assert app.wait_idle(10)
        assert not app.message.visible
    finally:
        app.close()


def test_a_typed_value_out_of_range_is_refused_in_the_units_shown_and_the_box_gets_it_back(server, tmp_path):
    """What the browser sends for "-1000" or "500" typed into the stride box (mm): refused next to the
    box with the range in mm, nothing evaluated, box and slider back on the evaluated value."""
    counting = Counting()
    app = make_app(server, tmp_path, counting)
    try:
        assert app.wait_idle(10)
        before, index = counting.plans, app.current.index
        stride = app.controls.handles["stride_length"]
        shown = stride.value
        for typed in (-1000.0, 500.0, float("nan")):
            stride.value = typed
            note = app.controls.notes["stride_length"]
            assert note.visible and "allowed -120 to 200 mm" in note.content, note.content
            assert "Not evaluated" in note.content and " m." not in note.content
            assert stride.value == shown
        time.sleep(0.3)
        assert counting.plans == before and app.current.index == index
        stride.value = shown  # the same value again: nothing new to evaluate
        time.sleep(0.3)
        assert counting.plans == before
        stride.value = 100.0
        assert wait_for(lambda: app.current.params.stride_length == pytest.approx(0.1))
        assert not app.controls.notes["stride_length"].visible
    finally:
        app.close()


def test_a_failed_simulation_shows_its_error_and_the_next_change_works(server, tmp_path):
    counting = Counting()
    app = make_app(server, tmp_path, counting)
    try:
        counting.fail_sim_when = lambda p: p.stride_length > 0.15
        app.controls.handles["stride_length"].value = 160.0
        assert wait_for(lambda: app.message.visible and "solver diverged" in app.message.content)
        assert app.wait_idle(10)
        app.controls.handles["stride_length"].value = 90.0
        assert wait_for(
            lambda: app.current.params.stride_length == pytest.approx(0.09) and not app.message.visible
        )
    finally:
        app.close()


def test_hammering_sliders_from_threads_runs_few_evaluations_and_the_last_value_wins(server, tmp_path):
    counting = Counting(plan_delay=0.02, sim_delay=0.15)
    app = make_app(server, tmp_path, counting)
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    try:
        base = counting.sims
        stop = time.monotonic() + 5.0
        last = {}
        lock = threading.Lock()

        def drag(name: str, lo: float, hi: float, seed: int) -> None:
            rng = np.random.default_rng(seed)
            while time.monotonic() < stop:
                value = float(np.round(rng.uniform(lo, hi)))
                with lock:
                    app.controls.handles[name].value = value
                    last[name] = value
                time.sleep(0.005)

        threads = [
            threading.Thread(target=drag, args=("stride_length", 40, 140, 1)),
            threading.Thread(target=drag, args=("zmp_offset", 0, 20, 2)),
        ]
        for th in threads:
            th.start()
        while any(th.is_alive() for th in threads):
            # the server keeps answering while the worker churns
            t0 = time.monotonic()
            urllib.request.urlopen(f"http://127.0.0.1:{server.get_port()}/", timeout=5).read(64)
            assert time.monotonic() - t0 < 1.0
            time.sleep(0.3)
        assert app.wait_idle(20)
        runs = counting.sims - base
        assert app.worker.stats.submitted > 500
        # back to back it would be ~29 runs; debounce + max_wait (1 s) leave about one per second
        assert runs <= 5.0 / app.worker.max_wait + 4, f"{runs} simulations for a 5 s drag: no coalescing"
        shown = app.current.params
        assert shown.stride_length == pytest.approx(last["stride_length"] / 1000)
        assert shown.zmp_offset == pytest.approx(last["zmp_offset"] / 1000)
        assert f"Trial #{app.current.index}" in app.verdict.content
        full = [t for t in app.history.snapshot() if t.result is not None]
        assert len(full) <= trials.KEEP_FULL
        rss_after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        assert (rss_after - rss_before) / 1024 < 200, "memory grew by more than 200 MB"
    finally:
        app.close()


def test_history_restore_brings_back_parameters_and_replay(server, tmp_path):
    counting = Counting()
    app = make_app(server, tmp_path, counting)
    try:
        app.controls.handles["stride_length"].value = 60.0
        assert wait_for(lambda: app.current.index == 2) and app.wait_idle(10)
        sims = counting.sims
        app.restore(1)
        assert app.controls.handles["stride_length"].value == pytest.approx(DEFAULT.stride_length * 1000)
        assert app.current.index == 1 and "Trial #1" in app.verdict.content
        assert counting.sims == sims, "a kept trial is restored without re-simulating"
        assert [b.label.split()[0] for b in app._history_buttons] == ["#1", "#2"]
        assert [b.color for b in app._history_buttons] == ["teal", None], "the trial on screen is marked"
    finally:
        app.close()


# -- playback ---------------------------------------------------------------------------------------
def test_clock_plays_loops_and_stops():
    clock = playback.PlaybackClock(duration=2.0)
    clock.advance(0.5)
    assert clock.t == pytest.approx(0.5)
    clock.speed = 2.0
    clock.advance(1.0)
    assert clock.t == pytest.approx(0.5)  # 0.5 + 2.0 wraps at 2.0
    clock.loop = False
    clock.advance(1.0)
    assert clock.t == 2.0 and not clock.playing
    clock.seek(-1)
    assert clock.t == 0.0


def test_a_looping_replay_holds_the_fallen_pose_before_it_starts_again():
    clock = playback.PlaybackClock(duration=1.0, end_hold=0.5)
    clock.advance(1.2)
    assert clock.t == 1.0, "the last (fallen) frame is shown, not wrapped past"
    clock.advance(0.3)
    assert clock.t == 1.0
    clock.advance(0.3)
    assert clock.t == 0.0 and clock.playing
    clock.advance(0.25)
    assert clock.t == pytest.approx(0.25)


def falling_simulate(gait: Gait, _variant: object = None) -> FakeResult:
    """A simulation that ends with a fall at 0.5 s (of a 0.8 s plan)."""
    result = fake_simulate(gait)
    k = int(np.searchsorted(result.t, 0.55))
    arrays = {
        f.name: getattr(result, f.name)[:k]
        for f in dataclasses.fields(result)
        if f.name not in ("gait", "verdict")
    }
    return dataclasses.replace(result, **arrays, verdict=make_verdict(0.01, walked=False))


def test_a_fall_is_marked_on_the_timeline_and_the_charts_which_end_with_the_simulation(
    server, tmp_path, open_tab
):
    counting = Counting()
    pipeline = counting.pipeline()
    pipeline.evaluator.simulate = falling_simulate
    app = ui_app.TunerApp(server, tmp_path / "gaits", None, pipeline=pipeline)
    tab = open_tab(app)
    try:
        assert app.wait_idle(20)

        # The plan is shown first (its marks have no fall); wait for the simulated trial's marks.
        def marks() -> dict[str, float]:
            return {m.label: m.value for m in tab.scrubber._marks or ()}

        assert wait_for(lambda: tab.plots.fall_time == pytest.approx(0.5) and "fell 0.5 s" in marks())
        assert marks()["fell 0.5 s"] == pytest.approx(0.5), marks()
        t = tab.plots.zmp["x"].data[0]
        assert t[-1] <= 0.55 < app.current.gait.t[-1], "the charts stop where the simulation stopped"
        for chart in (tab.plots.zmp["x"], tab.plots.zmp["y"], tab.plots.com, tab.plots.joint):
            fell = chart.data[-2]  # the 'fell' series: a spike at the fall
            assert t[int(np.argmax(fell))] == pytest.approx(0.5, abs=0.01) and fell.max() > 1
        assert tab.clock.end_hold == playback.FALL_HOLD
        tab.seek(0.52)
        assert wait_for(lambda: tab.scene.robot._tinted), "the robot is tinted after the fall"
        tab.seek(0.1)
        assert wait_for(lambda: not tab.scene.robot._tinted)
        assert "FELL left at 0.50 s" in app.strip.content
    finally:
        app.close()


def unsimulated(gait: Gait, _variant: object = None) -> FakeResult:
    """What simulate returns for a gait it cannot build: the standing first pose, one sample."""
    result = fake_simulate(gait)
    arrays = {
        f.name: getattr(result, f.name)[:1]
        for f in dataclasses.fields(result)
        if f.name not in ("gait", "verdict")
    }
    return dataclasses.replace(result, **arrays, verdict=make_verdict(0.0, walked=False))


def test_a_gait_that_is_not_simulated_charts_its_whole_plan(server, tmp_path, open_tab):
    """Not simulated (not buildable: one standing sample): the charts show the plan over its time, not
    a two-sample axis on which the playback and fall spikes become diagonal lines."""
    pipeline = Counting().pipeline()
    pipeline.evaluator.simulate = unsimulated
    app = ui_app.TunerApp(server, tmp_path / "gaits", None, pipeline=pipeline)
    tab = open_tab(app)
    try:
        assert app.wait_idle(20)
        assert wait_for(lambda: app.current.result is not None and len(tab.plots.zmp["x"].data[0]) > 50)
        t = tab.plots.zmp["x"].data[0]
        assert t[-1] == pytest.approx(app.current.gait.t[-1], abs=0.01)
        cop_x, joint_simulated = tab.plots.zmp["x"].data[5], tab.plots.joint.data[2]
        assert np.isfinite(cop_x).sum() <= 1, "nothing measured: no CoP curve (one placeholder sample)"
        assert np.isfinite(joint_simulated).sum() <= 1, "nor a simulated joint angle"
    finally:
        app.close()


def test_play_pause_and_the_presenter_cadence(server, tmp_path, open_tab):
    counting = Counting()
    app = make_app(server, tmp_path, counting)
    tab = open_tab(app)
    try:
        time.sleep(0.6)
        sent = np.diff(np.array(app.presenter.sent)[-20:])
        assert np.median(sent) == pytest.approx(1 / playback.FRAME_RATE, rel=0.3)
        tab.set_playing(False)
        assert tab.play_button.label == "Play"
        n = len(app.presenter.sent)
        t = tab.clock.t
        time.sleep(0.4)
        assert len(app.presenter.sent) <= n + 1 and tab.clock.t == t
        tab.seek(0.3)
        assert wait_for(lambda: abs(tab.scrubber.value - 0.3) < 0.01)
        tab.set_playing(True)
        assert tab.play_button.label == "Pause"
        assert wait_for(lambda: tab.clock.t != pytest.approx(0.3))
        assert not app.presenter.errors
    finally:
        app.close()


def test_two_tabs_keep_separate_playback_of_the_same_trial(server, tmp_path, open_tab):
    """Pause and seek in one tab: the other keeps playing; both show the same trial (item 7)."""
    counting = Counting()
    app = make_app(server, tmp_path, counting)
    one, two = open_tab(app), open_tab(app)
    try:
        assert one.client.client_id != two.client.client_id
        assert wait_for(lambda: one.replay is not None and two.replay is not None)
        one.set_playing(False)
        one.seek(0.2)
        assert one.play_button.label == "Play" and two.play_button.label == "Pause"
        t_two = two.clock.t
        time.sleep(0.3)
        assert one.clock.t == pytest.approx(0.2) and not one.clock.playing
        assert two.clock.playing and two.clock.t != t_two, "the other tab kept playing"
        assert wait_for(lambda: abs(one.scrubber.value - 0.2) < 0.01)
        app.controls.handles["stride_length"].value = 60.0
        assert wait_for(lambda: app.current.index == 2) and app.wait_idle(10)
        for tab in (one, two):  # the new trial reaches both tabs, each still at its own time
            assert wait_for(lambda tab=tab: tab.plots._trial[0].params == app.current.params)
        assert one.clock.t == pytest.approx(0.2) and not one.clock.playing and two.clock.playing
    finally:
        app.close()


def test_frame_the_whole_walk_turns_following_off_in_that_tab_only(server, tmp_path, open_tab):
    """Frame the whole walk in one tab: its camera shows every footprint and stops following; the
    other tab keeps following the robot."""
    from tuner.ui import camera

    counting = Counting()
    app = make_app(server, tmp_path, counting)
    one, two = open_tab(app), open_tab(app)
    try:
        assert wait_for(lambda: one.replay is not None and two.replay is not None)
        one.frame_walk()
        assert one.follow.value is False and two.follow.value is True
        assert not app.camera.following(one.client.client_id) and app.camera.following(two.client.client_id)
        cam = one.client.camera
        for x, y, _side, _t in app.current.gait.footprints:
            at = camera.project(cam, np.array([x, y, 0.0]))
            assert at is not None and 0 <= at[0] <= cam.image_width and 0 <= at[1] <= cam.image_height
        one.follow.value = True
        assert app.camera.following(one.client.client_id)
    finally:
        app.close()


def test_the_plan_and_its_playback_are_shown_before_the_simulation_ends(server, tmp_path, open_tab):
    """A slow simulation: while it runs, the tab replays the new plan kinematically and charts the
    planned curves (all-NaN measured curves must not blank them); the verdict follows."""
    counting = Counting()
    app = make_app(server, tmp_path, counting)
    tab = open_tab(app)
    try:
        counting.sim_delay = 1.5
        app.controls.handles["stride_length"].value = 60.0
        assert wait_for(
            lambda: (
                tab.plots._trial is not None
                and tab.plots._trial[0].params.stride_length == 0.06
                and tab.replay.gait.params.stride_length == 0.06
            ),
            1.0,
        ), "the plan was not shown within 1 s"
        assert app.worker.busy and app.current.index == 1, "shown before the simulation ended"
        assert tab.replay.source == "planned" and tab.plots._trial[1] is None
        for chart in (tab.plots.zmp["x"], tab.plots.zmp["y"], tab.plots.com, tab.plots.joint):
            # every curve uPlot ranges has a finite value (an all-NaN one blanks the chart); the
            # measured ones are nothing but that one sample
            for series, values in zip(chart.series[1:], chart.data[1:], strict=True):
                if series.get("auto", True) is not False:
                    assert np.isfinite(values).any(), (chart.title, series["label"])
            measured = chart.data[5 if chart in tab.plots.zmp.values() else 2]
            assert np.isfinite(measured).sum() == 1, chart.title
        assert wait_for(lambda: "plan shown" in app.strip.content, 2)
        counting.sim_delay = 0.0  # the perturbation set runs fast
        assert wait_for(lambda: app.current.index == 2, 5) and app.wait_idle(10)
        assert wait_for(lambda: tab.plots._trial[1] is not None and tab.replay.source == "simulated")
        assert np.isfinite(tab.plots.zmp["x"].data[5]).sum() > 10, "the measured CoP"
    finally:
        app.close()


def test_the_strip_keeps_plan_shown_while_the_cancelled_perturbation_set_stops(server, tmp_path):
    """A change during the perturbation set cancels it, but its variant in flight ends later, while
    the new trial simulates: the strip must not go back from "plan shown" to "planning…"."""
    counting = Counting()
    app = make_app(server, tmp_path, counting)

    def work() -> str | None:
        content = app.strip.content
        return "plan shown" if "plan shown" in content else "planning…" if "planning…" in content else None

    try:
        counting.sim_delay = 0.3
        app.controls.handles["stride_length"].value = 70.0
        assert wait_for(lambda: app.current.index == 2 and counting.robust >= 1, 10), "no perturbation set"
        started = counting.robust
        assert wait_for(lambda: counting.robust > started, 5)  # a variant has just started: 0.3 s left
        app.controls.handles["stride_length"].value = 60.0
        seen: list[str] = []
        deadline = time.monotonic() + 5
        while app.current.index < 3 and time.monotonic() < deadline:
            now = work()
            if now is not None and (not seen or seen[-1] != now):
                seen.append(now)
            time.sleep(0.005)
        assert app.current.index == 3, "the new trial was not shown"
        assert "plan shown" in seen and seen[seen.index("plan shown") :] == ["plan shown"], seen
    finally:
        app.close()


def test_a_superseded_perturbation_sets_late_progress_never_reaches_the_strip(server, tmp_path):
    """A new value supersedes a trial whose perturbation set has a verdict in flight; the runner hands
    it on after the new trial's "planning…" is shown (as ChildProcessRunner does with a reply already
    in its pipe): its progress "perturbation set 2/8" must not overwrite "planning…". Deterministic:
    the runner and the new plan wait on events, nothing on the clock."""
    counting = Counting()
    in_flight, hand_on, plan_gate = threading.Event(), threading.Event(), threading.Event()
    held = {"runner": False, "plan": False}

    class LateRunner:
        def verdicts(self, g, variants, _planned_torque_peak, cancelled):
            for k, _variant in enumerate(variants):
                if k == 1 and held["runner"]:  # the first verdict's progress is on the strip
                    in_flight.set()
                    assert hand_on.wait(10)
                elif cancelled():
                    return
                yield fake_simulate(g).verdict

        def start(self) -> None:
            pass

        def close(self) -> None:
            pass

    pipeline = counting.pipeline()
    evaluator = pipeline.evaluator
    plan = evaluator.plan

    def gated_plan(p):
        if held["plan"]:
            assert plan_gate.wait(10)
        return plan(p)

    pipeline.evaluator = dataclasses.replace(evaluator, plan=gated_plan, runner=LateRunner())
    app = ui_app.TunerApp(server, tmp_path / "gaits", None, pipeline=pipeline)
    try:
        assert app.wait_idle(20)
        held["runner"] = True
        app.submit(ui_app.Request(dataclasses.replace(DEFAULT, stride_length=0.07)))
        assert in_flight.wait(10), "the perturbation set did not start"
        # the nominal job's idle report is in (it releases the presenter's hold): the next value is
        # a change from idle to busy, which writes "planning…"
        assert wait_for(lambda: not app.presenter.hold, 10)
        assert "perturbation set" in app.strip.content
        held["plan"] = True
        app.submit(ui_app.Request(dataclasses.replace(DEFAULT, stride_length=0.06)))
        assert "planning…" in app.strip.content and app.status.content == "Planning…"
        hand_on.set()  # the superseded set's second verdict, and its progress, arrive now
        assert app.robust_worker.wait_idle(10)
        assert "planning…" in app.strip.content, app.strip.content
        assert "perturbation set" not in app.strip.content and app.status.content == "Planning…"
        plan_gate.set()
        assert wait_for(lambda: app.current.params.stride_length == 0.06, 10) and app.wait_idle(10)
    finally:
        hand_on.set()
        plan_gate.set()
        app.close()


def test_planned_support_polygon_and_bounds_agree():
    gait = fake_plan(GaitParams())
    bounds = playback.planned_support_bounds(gait)
    for i in (0, 10, 50, 99):
        poly = playback.planned_support(gait, i)
        assert poly[:, 0].min() == pytest.approx(bounds[i, 0])
        assert poly[:, 0].max() == pytest.approx(bounds[i, 1])
        assert poly[:, 1].min() == pytest.approx(bounds[i, 2])
        assert poly[:, 1].max() == pytest.approx(bounds[i, 3])
    hull = playback.convex_hull(np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0.5, 0.5]], float))
    assert len(hull) == 4


def test_robot_mirror_matches_forward_kinematics_of_the_model():
    import mujoco

    model = load_model()
    data = mujoco.MjData(model)
    data.qpos[7:] = np.random.default_rng(0).uniform(-0.3, 0.3, model.nq - 7)
    mujoco.mj_forward(model, data)
    geometry = body_geometry(model)
    srv = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        mirror = scene.RobotMirror(srv, geometry)
        assert mirror.num_handles <= 6, "geoms must be batched by primitive kind"
        pos, quat = mirror.geom_poses(data.xpos[1:], data.xquat[1:])
        visual = [g for g in range(model.ngeom) if model.geom_group[g] == 2]
        np.testing.assert_allclose(pos, data.geom_xpos[visual], atol=1e-9)
        mats = np.array([_mat(q) for q in quat])
        np.testing.assert_allclose(mats, data.geom_xmat[visual].reshape(-1, 3, 3), atol=1e-9)
    finally:
        srv.stop()


def _mat(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


# -- accept / load ----------------------------------------------------------------------------------
def test_save_keeps_the_verdict_and_robustness(tmp_path):
    gait = fake_plan(GaitParams())
    trial = trials.Trial(
        index=1,
        params=gait.params,
        gait=gait,
        result=fake_simulate(gait),
        verdict=make_verdict(0.1),
        robustness=FakeReport(9, 9),
    )
    path = trials.save_gait(tmp_path, "good", trial)
    with np.load(path) as data:
        verdict = json.loads(str(data[VERDICT_KEY]))
        assert verdict["walked"] is True and verdict["speed"] == pytest.approx(
            DEFAULT.stride_length / (2 * DEFAULT.step_period)
        )
        assert json.loads(str(data[ROBUSTNESS_KEY]))["walked"] == 9
        assert "t" in data.files
    with pytest.raises(trials.TrialError):
        trials.check_name("../etc/passwd")
    with pytest.raises(trials.TrialError):
        trials.save_gait(tmp_path, "x", dataclasses.replace(trial, result=None))


def test_accept_saves_and_load_brings_a_gait_back(server, tmp_path, monkeypatch):
    counting = Counting()
    app = make_app(server, tmp_path, counting)
    try:
        assert app.saved.options == tuple(ui_app.PRESETS), "nothing saved yet: only the presets"
        path = app.accept("first-gait")
        assert path is not None and path.exists()
        assert app.saved.options == (*ui_app.PRESETS, "first-gait") and app.saved.value == "first-gait"
        assert app.deploy.gait.value == "first-gait", "the Deploy panel offers the gait just accepted"
        assert app.deploy.deploy_button.disabled, "not connected: nothing to deploy to"
        assert app.accept("bad/name") is None and "Not saved" in app.trials_message.content

        loaded = fake_plan(dataclasses.replace(GaitParams(), stride_length=0.07))
        monkeypatch.setattr(ui_app.Gait, "load", lambda p: loaded)
        plans = counting.plans
        app.load("first-gait")
        assert wait_for(lambda: app.current.source == "loaded first-gait.npz")
        assert app.wait_idle(10)
        assert counting.plans == plans, "a loaded gait is simulated as saved, not re-planned"
        assert app.controls.handles["stride_length"].value == pytest.approx(70.0)
    finally:
        app.close()


def test_real_pipeline_end_to_end_on_a_short_walk(server, tmp_path, open_tab):
    params = dataclasses.replace(GaitParams(), num_steps=4)
    app = ui_app.TunerApp(server, tmp_path / "gaits", None, initial_params=params)
    tab = open_tab(app)
    try:
        assert wait_for(lambda: app.current is not None, timeout=60)
        trial = app.current
        assert trial.error is None, trial.error
        assert trial.result is not None and trial.planned is not None
        assert "Trial #1" in app.verdict.content
        assert wait_for(lambda: tab.replay is not None and tab.clock.duration > 1.0, timeout=10)
        assert wait_for(lambda: app.current.robustness is not None, timeout=90), app.message.content
        assert app.current.robustness.total == 18 and " of 18" in app.verdict.content
        path = app.accept("short-walk")
        saved = Gait.load(path)
        with np.load(path) as data:
            assert json.loads(str(data[VERDICT_KEY]))["walked"] == trial.result.verdict.walked
            assert json.loads(str(data[ROBUSTNESS_KEY]))["total"] == 18
        np.testing.assert_allclose(saved.q, trial.gait.q)
        assert darwin.NUM_JOINTS == saved.q.shape[1]
    except TunerError as exc:
        pytest.fail(f"the real pipeline raised {exc}")
    finally:
        app.close()


def test_gaits_dir_listing_skips_temporaries(tmp_path):
    (tmp_path / ".x.tmp.npz").write_bytes(b"")
    (tmp_path / "a.npz").write_bytes(b"")
    os.utime(tmp_path / "a.npz", (1, 1))
    (tmp_path / "b.npz").write_bytes(b"")
    assert trials.list_saved(tmp_path) == ["b", "a"]


class FakeRecording:
    enabled = True
    path = Path("session.rrd")

    def __init__(self) -> None:
        self.logged: list[tuple[float, dict | None]] = []
        self.accepted: list[tuple[int, str]] = []
        self.shown: Callable[[], int | None] = lambda: None
        """The index of the trial on screen (set by the test once the app exists)."""
        self.flushed: list[tuple[int, int | None]] = []
        """(trials logged, trial on screen) at each flush."""

    def log_trial(self, result, robustness=None, *, index=None) -> int:
        assert robustness is None, "the browser logs a trial when it shows it, its report later"
        self.logged.append((result.gait.params.stride_length, None))
        return len(self.logged) if index is None else index

    def flush(self) -> None:
        self.flushed.append((len(self.logged), self.shown()))

    def log_robustness(self, trial: int, robustness: dict) -> None:
        count = {k: robustness[k] for k in ("walked", "total")}
        self.logged[trial - 1] = (self.logged[trial - 1][0], count)

    def mark_accepted(self, trial: int, name: str) -> None:
        self.accepted.append((trial, name))


def test_every_trial_is_recorded_once_in_order_with_its_robustness(server, tmp_path):
    counting = Counting(sim_delay=0.01)
    rec = FakeRecording()
    app = ui_app.TunerApp(server, tmp_path / "gaits", rec, pipeline=counting.pipeline())
    rec.shown = lambda: None if app.current is None else app.current.index
    try:
        assert app.wait_idle(20)
        assert rec.logged == [(DEFAULT.stride_length, {"walked": 9, "total": 9})]
        for value in (60.0, 61.0, 62.0):  # quick changes: robustness of the earlier ones is superseded
            app.controls.handles["stride_length"].value = value
            time.sleep(0.03)
        assert app.wait_idle(20)
        simulated = [t.params.stride_length for t in app.history.snapshot() if t.verdict is not None]
        assert [length for length, _ in rec.logged] == simulated, "each simulated trial once, in order"
        assert simulated[-1] == pytest.approx(0.062) and rec.logged[-1][1] == {"walked": 9, "total": 9}
        history = app.history.snapshot()
        assert [t.recording_index for t in history] == list(range(1, len(simulated) + 1))
        # each trial was in the file before it was shown (a crash cannot lose the trial on screen)
        index_of = {t.recording_index: t.index for t in history}
        assert [n for n, _ in rec.flushed] == list(range(1, len(simulated) + 1))
        assert all(on_screen is None or on_screen < index_of[n] for n, on_screen in rec.flushed[1:])
        shown = [t.index for t in app.history.snapshot()]
        assert shown == list(range(1, len(shown) + 1)), "trial numbers without gaps"
        assert [t.recording_index for t in app.history.snapshot()] == shown, (
            "the page's numbers are the recording's"
        )
        path = app.accept("recorded")
        assert path is not None and rec.accepted == [(app.current.index, "recorded")]
    finally:
        app.close()


def test_serve_refuses_a_busy_port_naming_it(tmp_path):
    """viser would silently move to the next port; the tuner says which port is busy instead."""
    import socket

    from tuner.errors import TunerError

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        with pytest.raises(TunerError, match=f"port {port} on 127.0.0.1 is busy"):
            ui_app.serve("127.0.0.1", port, tmp_path / "gaits", None)


@pytest.mark.parametrize("stop_signal", ["SIGINT", "SIGTERM"])
def test_serve_binds_localhost_prints_its_url_and_stops_on_ctrl_c_or_kill(tmp_path, stop_signal):
    """Ctrl-C and ``kill PID`` both end the session cleanly: exit 0, the recording closed whole."""
    import signal
    import subprocess
    import sys

    code = (
        "from tuner.ui.app import serve; from pathlib import Path; "
        f"serve('127.0.0.1', 0, Path({str(tmp_path / 'gaits')!r}), {str(tmp_path / 'sessions')!r})"
    )
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    proc = subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env
    )
    try:
        url = None
        deadline = time.monotonic() + 60
        while url is None and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if "gait tuner: http://" in line:
                url = line.split("gait tuner: ")[1].strip()
        assert url is not None and url.startswith("http://localhost:")
        port = int(url.rsplit(":", 1)[1].strip("/"))
        assert b"<html" in urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=5).read().lower()
        assert "recording this session to" in proc.stdout.readline()
        proc.send_signal(getattr(signal, stop_signal))
        assert proc.wait(30) == 0
        (rrd,) = (tmp_path / "sessions").glob("*.rrd")
        verify = subprocess.run(
            [sys.executable, "-m", "rerun", "rrd", "verify", str(rrd)], capture_output=True, text=True
        )
        assert verify.returncode == 0, verify.stdout + verify.stderr
    finally:
        if proc.poll() is None:
            proc.kill()


def test_replay_source_speed_reset_and_joint_chart(server, tmp_path, open_tab):
    counting = Counting()
    app = make_app(server, tmp_path, counting)
    tab = open_tab(app)
    try:
        assert wait_for(
            lambda: tab.plots._trial is not None and getattr(tab.replay, "source", None) == "simulated"
        )
        tab.source.value = "planned (kinematic)"
        assert wait_for(lambda: getattr(tab.replay, "source", None) == "planned")
        tab.speed.value = "2×"
        assert tab.clock.speed == 2.0
        tab.loop.value = False
        assert tab.clock.loop is False
        tab.plots.joint_dropdown.value = "l_knee"
        j = darwin.JOINT_INDEX["l_knee"]
        commanded = tab.plots.joint.data[1]
        _gait, _result, n, stride = tab.plots._trial
        np.testing.assert_allclose(commanded, np.degrees(app.current.gait.q[:n:stride, j]))
        assert tab.plots.joint.title == "l_knee [deg]"
        app.controls.handles["step_period"].value = 0.6
        assert wait_for(lambda: app.current.params.step_period == pytest.approx(0.6)) and app.wait_idle(10)
        app._reset()
        assert app.controls.handles["step_period"].value == pytest.approx(GaitParams().step_period)
        assert wait_for(lambda: app.current.params == GaitParams()) and app.wait_idle(10)
    finally:
        app.close()


def test_plot_cursor_marks_the_replay_time(server, tmp_path, open_tab):
    counting = Counting()
    app = make_app(server, tmp_path, counting)
    tab = open_tab(app)
    try:
        assert wait_for(lambda: tab.clock.duration > 0.5)
        tab.set_playing(False)
        tab.seek(0.4)
        t = tab.plots.zmp["x"].data[0]
        assert wait_for(
            lambda: int(np.argmax(tab.plots.zmp["x"].data[-1])) == int(np.searchsorted(t, t[0] + 0.4))
        )
        now = tab.plots.zmp["x"].data[-1]
        assert (now > 1).sum() == 1 and (now < 0).sum() == len(now) - 1
    finally:
        app.close()


def test_an_unbuildable_gait_is_a_clear_verdict_and_replays_without_errors(server, tmp_path, open_tab):
    from tuner.gait import plan

    # a long stride on nearly straight knees is beyond the legs' reach
    params = dataclasses.replace(GaitParams(), stride_length=0.2, knee_flexion=np.radians(5.0), num_steps=4)
    assert not plan(params).buildable
    app = ui_app.TunerApp(server, tmp_path / "gaits", None, initial_params=params)
    tab = open_tab(app)
    try:
        assert wait_for(lambda: app.current is not None, timeout=60)
        assert "NOT BUILDABLE" in app.verdict.content and "short by" in app.verdict.content
        assert wait_for(lambda: tab.replay is not None, timeout=10)
        tab.seek(0.5)
        tab.source.value = "planned (kinematic)"
        assert wait_for(lambda: getattr(tab.replay, "source", None) == "planned")
        time.sleep(0.3)
        assert not app.presenter.errors, list(app.presenter.errors)
        assert "Trial #1 failed" not in app.message.content
    finally:
        app.close()


def test_the_verdict_colours_rows_against_its_thresholds_flags_planned_overloads_and_says_what_to_move():
    v = dataclasses.replace(
        make_verdict(0.05),
        walked=False,
        swing_drag_fraction=0.4,
        footprints_missed=3,
        footprint_error_max=0.041,
        peak_torque_frac_planned=1.34,
        reasons=("3 swing-foot landings more than 30 mm off their footprints",),
    )
    trial = trials.Trial(index=3, params=DEFAULT, verdict=v)
    text = panels.verdict_html(trial)
    assert "The swing foot misses 3 footprint(s) (worst 41.0 mm off; scuff 40% of single support): " in text
    assert "raise the ground clearance" in text
    assert panels.grade("swing foot loaded", 0.4) == panels.RED, "scuff past a third of single support"
    assert panels.grade("footprint error", 0.041) == panels.RED
    assert "⚠ planned over 100 %" in text
    assert panels.grade("peak torque", 1.34) == panels.RED
    assert panels.grade("peak torque", 0.9) == panels.AMBER
    assert panels.grade("peak torque", 0.5) == panels.GREEN
    assert panels.grade("multibody ZMP p5 margin", -0.001) == panels.RED
    assert panels.grade("IK reach margin", 0.01) == panels.GREEN
    assert "<details" in text, "the rest of the numbers are behind a toggle"
    fell = dataclasses.replace(make_verdict(0.05, walked=False), fall_direction="forward")
    assert "lower the body pitch" in panels.advice(fell)


def test_history_labels_say_what_changed_in_display_units():
    specs = {s.name: s for s in panels.control_specs(GaitParams, panels.load_help())}
    after = dataclasses.replace(DEFAULT, stride_length=0.119)
    assert panels.change_label(specs, DEFAULT, after).startswith("Stride length S_x 180→119 mm")
    assert panels.change_label(specs, DEFAULT, DEFAULT) == ""
    many = dataclasses.replace(after, step_period=1.0, zmp_offset=0.02)
    assert panels.change_label(specs, DEFAULT, many).endswith("+1 more")


# -- undo / redo, downloads -------------------------------------------------------------------------
def test_undo_and_redo_step_through_parameter_changes_a_drag_being_one(server, tmp_path):
    counting = Counting()
    app = make_app(server, tmp_path, counting)
    stride = app.controls.handles["stride_length"]
    try:
        for value in (60.0, 61.0, 62.0):  # one drag: one change
            stride.value = value
        assert wait_for(lambda: app.current.params.stride_length == pytest.approx(0.062)) and app.wait_idle(
            10
        )
        time.sleep(trials.UNDO_MERGE)
        app.controls.handles["step_period"].value = 1.0
        assert wait_for(lambda: app.current.params.step_period == pytest.approx(1.0)) and app.wait_idle(10)
        app.undo()
        assert stride.value == 62.0 and app.controls.handles["step_period"].value == pytest.approx(
            DEFAULT.step_period
        )
        assert wait_for(lambda: app.current.params.step_period == pytest.approx(DEFAULT.step_period))
        app.undo()
        assert stride.value == pytest.approx(DEFAULT.stride_length * 1000)
        assert wait_for(lambda: app.current.params == DEFAULT) and app.wait_idle(10)
        app.undo()
        assert "Nothing to undo" in app.trials_message.content and app.current.params == DEFAULT
        app.redo()
        assert stride.value == 62.0
        assert wait_for(lambda: app.current.params.stride_length == pytest.approx(0.062)) and app.wait_idle(
            10
        )
        stride.value = 70.0  # a new change drops what could be redone
        app.redo()
        assert "Nothing to redo" in app.trials_message.content and stride.value == 70.0
    finally:
        app.close()


def test_downloads_are_the_trial_on_screen_as_toml_and_csv(server, tmp_path, open_tab):
    import csv
    import io

    counting = Counting()
    app = make_app(server, tmp_path, counting)
    tab = open_tab(app)
    try:
        app.controls.handles["stride_length"].value = 60.0
        assert wait_for(lambda: app.current.index == 2) and app.wait_idle(10)
        assert wait_for(
            lambda: tab.plots._trial is not None and tab.plots._trial[0].params == app.current.params
        )
        name, content = app.export(ui_app.EXPORT_TOML)
        assert name == "my-gait-trial2.toml"
        assert GaitParams.from_toml(content) == app.current.params
        name, content = app.export(ui_app.EXPORT_CSV, tab)
        assert name == "my-gait-trial2.csv"
        rows = list(csv.reader(io.StringIO(content.decode())))
        header, body = rows[0], rows[1:]
        assert (
            header[0] == "t [s]" and "ZMP planned x [mm]" in header and "r_hip_roll commanded [deg]" in header
        )
        t = tab.plots.zmp["x"].data[0]
        assert len(body) == len(t) and all(len(r) == len(header) for r in body)
        col = header.index("ZMP planned x [mm]")
        planned = np.array([float(r[col]) for r in body])
        np.testing.assert_allclose(planned, tab.plots.zmp["x"].data[4], rtol=1e-5, atol=1e-3)
        with pytest.raises(TunerError, match="allowed"):
            app.export("pdf")
    finally:
        app.close()


def test_presets_load_the_thesis_trial_and_the_defaults(server, tmp_path):
    counting = Counting()
    app = make_app(
        server, tmp_path, counting, initial_params=dataclasses.replace(DEFAULT, stride_length=0.05)
    )
    try:
        default, thesis = list(ui_app.PRESETS)
        app.load_preset(thesis)
        assert wait_for(lambda: app.current.params == GaitParams.thesis_best_trial()) and app.wait_idle(10)
        assert app.controls.handles["stride_length"].value == pytest.approx(
            GaitParams.thesis_best_trial().stride_length * 1000
        )
        app.load_preset(default)
        assert wait_for(lambda: app.current.params == GaitParams()) and app.wait_idle(10)
        app.undo()
        assert wait_for(lambda: app.current.params == GaitParams.thesis_best_trial())
        app.load_preset("no-such-gait")
        assert "Not loaded" in app.trials_message.content
    finally:
        app.close()


def test_a_pinned_reference_is_overlaid_on_every_chart_until_unpinned(server, tmp_path, open_tab):
    counting = Counting()
    app = make_app(server, tmp_path, counting)
    tab = open_tab(app)
    try:
        first = app.current
        app.pin(first)
        assert app.pin_button.label == "Unpin reference (trial #1)"
        app.controls.handles["stride_length"].value = 60.0
        assert wait_for(lambda: app.current.index == 2)
        assert wait_for(lambda: tab.plots._trial[0].params == app.current.params) and app.wait_idle(10)
        time.sleep(0.2)  # the presenter sent the new trial's charts
        t = tab.plots.zmp["x"].data[0]
        result = first.result
        cop_x = np.where(result.cop_valid, result.cop[:, 0], np.nan)
        expected = np.interp(t, result.t, cop_x) * 1000
        inside = t <= result.t[-1]
        np.testing.assert_allclose(tab.plots.zmp["x"].data[6][inside], expected[inside], atol=1e-6)
        com_y = np.interp(t, result.t, result.com[:, 1]) * 1000
        np.testing.assert_allclose(tab.plots.com.data[4][inside], com_y[inside], atol=1e-6)
        assert np.isfinite(tab.plots.joint.data[3][inside]).all()
        assert "reference ZMP x [mm]" in tab.plots.to_csv().splitlines()[0]
        app.pin(None)
        for chart, k in (
            (tab.plots.zmp["x"], 6),
            (tab.plots.zmp["y"], 6),
            (tab.plots.com, 4),
            (tab.plots.joint, 3),
        ):
            # a curve in the auto range is sent with one finite sample (it draws no line)
            assert np.isfinite(chart.data[k]).sum() <= 1, "unpinned: no reference curve"
        assert app.pin_button.label == ui_app.PIN
    finally:
        app.close()
