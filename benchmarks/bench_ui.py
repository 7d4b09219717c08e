"""Browser tuner speed, measured in a real headless Chromium (playwright + Debian's chromium).

1. Slider release -> new verdict in the browser, for the 20-step default walk: a key press moves the
   stride slider one step; the time runs from the page's keydown event (page clock) until a
   MutationObserver sees the new "Trial #n" in the DOM (plan + simulate + transfer + React render).
   Also printed: from just before playwright's press, which adds the time a renderer busy with
   software WebGL takes to even receive the key.
   Measured with the app idle (the previous trial's perturbation set finished) and while the
   perturbation set of the previous trial is still running. Target: median <= 0.6 s idle
   (issue 12, item 9). Also keydown -> the first visible change: the new plan's pose and ZMP/CoM
   charts, which go out before the simulation runs; the page sees them when the status strip says
   "plan shown" (sent right after the plan's scene and chart data, so it is drawn by then); target
   <= 0.2 s. And where the first 0.2 s goes: keydown -> the server's slider callback (the page's
   performance.timeOrigin + now() against the server's time.time(): both read the system clock; the
   offset is measured, ~0), keydown -> the strip's "planning…" in the page (often never drawn: the
   page applies it together with "plan shown"), and the renderer's long tasks meanwhile.
2. Playback cadence: pose frames the presenter sent per second while replaying at 1x real time, the
   jitter of their intervals (viser then coalesces updates to <= 60 messages/s per client).
   Target: >= 30 pose updates/s without stutter.

Measured 2026-12-17 23:42 UTC on 2 shared cores, load average 2.3 at the start, 5.2 at the end (the
benchmark itself keeps ~2 busy), app idle / perturbation set running, medians of 9: keydown -> plan
shown 0.26 / 0.20 s; keydown -> verdict 0.68 / 0.68 s, of which plan + kinematic playback +
simulation 0.61 / 0.60 s. The server runs the slider callback 29 / 43 ms after the keydown; it sends
"planning…" ~3 ms and the plan ~50 ms later (both flushed, no longer held up to 1/60 s in viser's
batching window). The rest of the first 0.2 s is the page: its main thread runs back-to-back long
tasks of ~90 ms (median), the software WebGL frames (a Chromium trace puts ~80 % of the main thread in
Commit -> GLES2::ReadPixels: the software compositor reads the SwiftShader canvas back every frame),
so the websocket worker's messages wait one to three frames, and viser applies a batch that touches
the scene only at the next frame. A GPU draws such a frame in milliseconds: this part belongs to the
machine, not to the tuner or to a viser setting. The code before the flushes, run right after at load
5.2-6.3: plan shown 0.23 / 0.21 s, verdict 0.71 / 0.73 s — the ~16 ms saved is inside the noise.

Run: PYTHONPATH=. .venv/bin/python benchmarks/bench_ui.py [--presses 9]
"""

from __future__ import annotations

import tuner  # noqa: F401  # isort: skip  (first: numpy then loads OpenBLAS single-threaded, as the CLI)

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import viser

from tuner.ui.app import TunerApp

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
OBSERVER = """() => {
  window.__verdicts = [];
  const seen = new Set();
  const note = (text) => {
    const m = (text || "").match(/Trial #(\\d+)/);
    if (m && !seen.has(m[1])) { seen.add(m[1]); window.__verdicts.push([+m[1], performance.now()]); }
  };
  window.__busy = [];
  window.__plan = [];
  const busy = (text) => {
    if ((text || "").includes("planning…")) window.__busy.push(performance.now());
    if ((text || "").includes("plan shown")) window.__plan.push(performance.now());
  };
  window.__frames = [];
  new PerformanceObserver((list) => {
    for (const e of list.getEntries()) window.__frames.push([e.startTime, e.duration]);
  }).observe({type: "longtask"});
  note(document.body.innerText);
  document.addEventListener("keydown", () => { window.__keydown = performance.now(); }, true);
  new MutationObserver((records) => {
    for (const r of records) {
      note(r.target.textContent);
      busy(r.target.textContent);
      for (const n of r.addedNodes) { note(n.textContent); busy(n.textContent); }
    }
  }).observe(document.body, {subtree: true, childList: true, characterData: true});
}"""


def chromium() -> str:
    for path in ("/usr/lib/chromium/chromium", "/usr/bin/chromium"):
        if Path(path).exists():
            return path
    raise SystemExit("no Chromium: apt-get install chromium")


def stride_thumb(page):
    target = page.locator("label", has_text="Stride length").first.get_attribute("for")
    return page.locator(f'[id="{target}"] [role=slider]')


def page_minus_server_clock(page) -> float:
    """The page's wall clock (performance.timeOrigin + now) minus the server's time.time(); s. Both
    read the system clock, so this is ~0; measured (the reading bracketed the tightest of 10 times,
    the error is half that round trip) rather than assumed."""
    samples = []
    for _ in range(10):
        before = time.time()
        page_now = page.evaluate("performance.timeOrigin + performance.now()") / 1000.0
        after = time.time()
        samples.append((after - before, page_now - (before + after) / 2))
    return min(samples)[1]


def release_to_verdict(page, app: TunerApp, presses: int, wait_robustness: bool) -> dict[str, list]:
    """Latencies (s): from the press (playwright) and from the page's keydown event to the verdict,
    the part of the latter that is not planning + simulation (event to server, transfer, render),
    from the keydown to the plan shown (the first visible change), to the strip's "planning…" and to
    the server's slider callback (page and server clocks compared); and the renderer's frames (long
    tasks on its main thread) between the keydown and the plan shown, ms."""
    out: dict[str, list] = {
        "press": [],
        "verdict": [],
        "overhead": [],
        "plan": [],
        "ack": [],
        "server": [],
        "frame_ms": [],
    }
    thumb = stride_thumb(page)
    received: list[float] = []
    app.controls.handles["stride_length"].on_update(lambda _e: received.append(time.time()))
    for k in range(presses):
        if wait_robustness:
            app.wait_idle(120)
        else:
            app.worker.wait_idle(60)
            time.sleep(0.3)  # the previous trial's perturbation set is now running
        expected = app.history.snapshot()[-1].index + 1
        offset = page_minus_server_clock(page)
        received.clear()
        thumb.focus()
        t0 = page.evaluate("performance.now()")
        thumb.press("ArrowRight" if k % 2 == 0 else "ArrowLeft")
        page.wait_for_function(f"window.__verdicts.some(v => v[0] >= {expected})", timeout=30000, polling=20)
        t1 = page.evaluate(f"window.__verdicts.find(v => v[0] >= {expected})[1]")
        keydown, origin = page.evaluate("[window.__keydown, performance.timeOrigin]")
        if received:
            out["server"].append(received[0] + offset - (origin + keydown) / 1000.0)
        for key, name in (("ack", "__busy"), ("plan", "__plan")):
            seen = page.evaluate(f"window.{name}.find(t => t >= {keydown})")
            if seen is not None and seen <= t1:
                out[key].append((seen - keydown) / 1000.0)
        until = keydown + 1000.0 * out["plan"][-1] if out["plan"] else t1
        out["frame_ms"] += page.evaluate(
            f"window.__frames.filter(f => f[0] + f[1] >= {keydown} && f[0] <= {until}).map(f => f[1])"
        )
        out["press"].append((t1 - t0) / 1000.0)
        out["verdict"].append((t1 - keydown) / 1000.0)
        trial = app.history.get(expected)
        assert trial is not None, f"trial #{expected} was shown but is not in the history"
        out["overhead"].append(out["verdict"][-1] - trial.plan_seconds - trial.sim_seconds)
    return out


def _report(what: str, seconds: list, target: float | None) -> None:
    if not seconds:
        print(f"{what}: not observed")
        return
    median = statistics.median(seconds)
    line = f"{what}: median {median:.3f} s, min {min(seconds):.3f}, max {max(seconds):.3f} (n={len(seconds)})"
    print(line + ("" if target is None else f"; target {target:g} s -> ratio {median / target:.2f}"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--presses", type=int, default=9)
    parser.add_argument("--playback-seconds", type=float, default=8.0)
    args = parser.parse_args()

    from playwright.sync_api import sync_playwright

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    app = TunerApp(server, Path(tempfile.mkdtemp()), None)
    try:
        app.wait_idle(120)
        first = app.history.snapshot()[0]
        assert first.gait is not None, f"the default walk failed: {first.error}"
        print(
            f"default walk: {len(first.gait.t)} samples, {first.gait.duration:.2f} s; "
            f"plan {first.plan_seconds * 1000:.0f} ms, simulate+playback {first.sim_seconds * 1000:.0f} ms "
            f"(no browser attached)"
        )
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=chromium(), args=ARGS)
            page = browser.new_page(viewport={"width": 1440, "height": 900})
            page.goto(f"http://127.0.0.1:{server.get_port()}/")
            page.wait_for_selector("[role=slider]", timeout=30000)
            page.evaluate(OBSERVER)
            time.sleep(2.0)

            for label, wait in (("app idle", True), ("perturbation set running", False)):
                lat = release_to_verdict(page, app, args.presses, wait)
                trials = app.history.snapshot()[-args.presses :]
                sim = statistics.median(t.plan_seconds + t.sim_seconds for t in trials)
                _report(f"keydown -> plan shown, the first visible change ({label})", lat["plan"], 0.2)
                _report(f"keydown -> verdict shown ({label})", lat["verdict"], 0.6)
                print(f"  plan+simulate+kinematic playback median {sim:.3f} s")
                _report("  keydown -> server runs the slider callback (clocks compared)", lat["server"], None)
                if lat["ack"]:
                    _report("  keydown -> strip says planning… in the page", lat["ack"], None)
                frames = [ms / 1000.0 for ms in lat["frame_ms"]]
                _report("  renderer main thread: long tasks from keydown to plan shown", frames, None)
                _report(
                    "  verdict, not plan+simulate (key to server, transfer, render)", lat["overhead"], None
                )
                _report(
                    "  verdict from the playwright key press (+ the renderer's input delay)",
                    lat["press"],
                    None,
                )

            app.wait_idle(120)
            (tab,) = app.tabs.values()
            tab.set_playing(True)
            with app.presenter.lock:
                tab.clock.speed = 1.0
            start = time.perf_counter()
            time.sleep(args.playback_seconds)
            end = time.perf_counter()
            sent = np.array([s for s in app.presenter.sent if start <= s <= end])
            dt = np.diff(sent) * 1000.0
            print(
                f"playback at 1x: {len(sent) / (end - start):.1f} pose frames/s sent (target 30 -> ratio "
                f"{len(sent) / (end - start) / 30:.2f}); interval median {np.median(dt):.1f} ms, "
                f"std {dt.std():.2f} ms, p95 {np.percentile(dt, 95):.1f} ms, max {dt.max():.1f} ms, "
                f"intervals > 2x period: {(dt > 2000 / 50).sum()}"
            )
            browser.close()
    finally:
        app.close()
        server.stop()
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    print(f"({os.cpu_count()} cores, SwiftShader WebGL; load average {load})")


if __name__ == "__main__":
    main()
