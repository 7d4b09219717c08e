"""Screenshots of the tuner as a person meets it, for issue 12's before/after note.

Starts ``gait-tuner serve`` (the ``tuner`` on PYTHONPATH: run it once with the old tree, once with the
new) on a free port, drives a headless Chromium at 1400x900 through the page only (so the same steps
work on both versions) and saves ``<out>/<label>-<shot>.png``:

  first-page  the first page once the default gait's verdict is shown
  long-walk   the end of a 20-step walk at stride 200 mm, played kinematically (where the camera is)
  garbage     "abc" typed into the stride box and Enter
  fall        a fall (ZMP offset -20 mm) with the plots in view (its markers, if any)
  deploy      a deploy of the default gait to the emulator (``gait-tuner emulate`` on a pty) under way

A shot the version cannot reach is reported and skipped; the exit code is 1 if any was. Each PNG is
reduced to an adaptive palette, then scaled down, until it is at most ``MAX_BYTES``.

    PYTHONPATH=. python tools/ux_screenshots.py --out docs/screenshots --label after
"""

from __future__ import annotations

import argparse
import io
import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager
from pathlib import Path

from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from conftest import _CHROMIUM_CANDIDATES  # noqa: E402
from test_ui_browser import ARGS, _wait, number_box, slider  # noqa: E402

WIDTH, HEIGHT = 1400, 900
"""The issue's window; CSS px."""
MAX_BYTES = 250_000
"""Largest screenshot file; bytes."""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextmanager
def command(args: list[str], ready: str, timeout: float, cwd: Path) -> Iterator[str]:
    """Run ``python -m tuner ARGS`` until the block ends; yields its first stdout line containing
    ``ready`` (the URL, the emulator's port). The child gets this process' environment (PYTHONPATH
    chooses the tuner)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "tuner", *args],
        cwd=cwd,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        deadline = time.monotonic() + timeout
        assert proc.stdout is not None
        for line in proc.stdout:
            if ready in line:
                break
            if time.monotonic() > deadline:
                raise RuntimeError(f"`tuner {' '.join(args)}` said no {ready!r} within {timeout:.0f} s")
        else:
            raise RuntimeError(f"`tuner {' '.join(args)}` ended before saying {ready!r} (exit {proc.wait()})")
        yield line.strip()
    finally:
        proc.terminate()
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def save(page, path: Path) -> int:
    """Screenshot ``page`` to ``path`` (PNG, at most MAX_BYTES); its size in bytes."""
    image = Image.open(io.BytesIO(page.screenshot())).convert("RGB")
    while True:
        buffer = io.BytesIO()
        image.quantize(256, method=Image.Quantize.FASTOCTREE).save(buffer, "PNG", optimize=True)
        if buffer.tell() <= MAX_BYTES or image.width < 700:
            break
        image = image.resize((image.width * 9 // 10, image.height * 9 // 10), Image.Resampling.LANCZOS)
    path.write_bytes(buffer.getvalue())
    return buffer.tell()


def close_notifications(page) -> None:
    """Close viser's toasts (the software-WebGL warning covers part of the 3D view)."""
    close = page.locator("button.mantine-Notification-closeButton, .mantine-Notification-root button")
    for i in reversed(range(close.count())):
        close.nth(i).click()


def trial_number(page) -> int:
    text = page.get_by_text(re.compile(r"Trial #\d+")).first.inner_text()
    return int(re.search(r"Trial #(\d+)", text).group(1))  # type: ignore[union-attr]


def type_number(page, label: str, value: str) -> None:
    """Type ``value`` into the number box of ``label`` (opening the Advanced folder if it is there),
    Enter, and move the mouse off the panel (no tooltip over the shot)."""
    box = number_box(page, label)
    if not box.is_visible():
        page.get_by_text("Advanced", exact=True).first.click()
        box.wait_for(timeout=10000)
    box.scroll_into_view_if_needed()
    box.click()
    box.fill(value)
    box.press("Enter")
    page.mouse.move(WIDTH // 2, HEIGHT // 2)


def next_trial(page, after: int, timeout: float = 120.0) -> None:
    """Wait until the verdict shows a trial numbered above ``after`` (the new one's physics)."""
    if not _wait(lambda: trial_number(page) > after, timeout):
        raise RuntimeError(f"no trial after #{after} within {timeout:.0f} s")
    time.sleep(1.5)  # its replay, plots and scene are drawn


def scroll_to(page, text: re.Pattern[str]) -> None:
    """Scroll the first element showing ``text`` into view (it may be redrawn meanwhile: retried)."""
    for _attempt in range(10):
        try:
            page.get_by_text(text).first.scroll_into_view_if_needed(timeout=2000)
            break
        except Exception:  # redrawn between finding and scrolling
            time.sleep(0.3)
    time.sleep(1.0)


def choose(page, label: str, option: re.Pattern[str]) -> None:
    """Pick ``option`` in the dropdown labelled ``label`` (a Mantine select)."""
    target = page.locator("label", has_text=re.compile("^" + re.escape(label) + "$")).first.get_attribute(
        "for"
    )
    page.locator(f'[id="{target}"]').click()
    page.get_by_role("option", name=option).first.click()


def pause_at_end(page) -> None:
    """Pause the replay and move the time slider to its end."""
    pause = page.get_by_role("button", name="Pause")
    if pause.count():
        pause.first.click()
    thumb = slider(page, "Time [s]")
    thumb.scroll_into_view_if_needed()
    thumb.focus()
    thumb.press("End")
    thumb.blur()  # no value tooltip over the shot
    time.sleep(3.0)  # the scene and a following camera settle


@contextmanager
def first_page(page, _workdir: Path) -> Iterator[None]:
    page.get_by_text(re.compile("WALKED|FELL")).first.wait_for(timeout=60000)
    yield


@contextmanager
def garbage(page, _workdir: Path) -> Iterator[None]:
    type_number(page, "Stride length", "abc")
    time.sleep(2.0)
    yield


@contextmanager
def long_walk(page, _workdir: Path) -> Iterator[None]:
    shown = trial_number(page)
    type_number(page, "Step period", "0.6")  # at 0.43 s a 200 mm stride asks the servos too much
    type_number(page, "Steps", "20")
    type_number(page, "Stride length", "200")
    next_trial(page, shown)
    choose(page, "Replay", re.compile("planned"))
    pause_at_end(page)
    yield


@contextmanager
def fall(page, _workdir: Path) -> Iterator[None]:
    shown = trial_number(page)
    type_number(page, "Stride length", "180")  # the new tuner's default stride, for both
    type_number(page, "Steps", "20")
    type_number(page, "ZMP offset", "-20")
    next_trial(page, shown)
    if not _wait(lambda: page.get_by_text(re.compile("FELL")).count() > 0, 60):
        raise RuntimeError("the gait with ZMP offset -20 mm did not fall")
    choose(page, "Replay", re.compile("simulated"))
    pause_at_end(page)
    scroll_to(page, re.compile(r"Trial #\d+"))
    yield


@contextmanager
def deploy(page, workdir: Path) -> Iterator[None]:
    """Accept the default gait, connect to an emulator, deploy; the shot is taken mid-stream, then
    STOP, Disconnect."""
    page.get_by_role("button", name="Reset to defaults").click()
    time.sleep(1.0)
    page.get_by_role("button", name="Accept and save").click()
    # the perturbation set's CPU load would make the emulator late (a bus fault): let it finish
    robustness = page.get_by_text(re.compile(r"perturbation set\D*\d+/\d+"))
    _wait(lambda: robustness.count() == 0, 300)
    with command(["emulate"], "Emulated CM-730", 60, workdir) as line:
        port = re.search(r" on (\S+)$", line).group(1)  # type: ignore[union-attr]
        page.get_by_text("Deploy to robot").first.click()
        page.locator("label", has_text=re.compile("^Port$")).first.locator(
            "xpath=ancestor::div[contains(@class, 'mantine-Flex-root')][1]//input"
        ).fill(port)
        page.get_by_role("button", name="Connect").click()
        page.get_by_text(re.compile("20 of 20 servos")).first.wait_for(timeout=30000)
        try:
            fault = page.get_by_text(re.compile("FAULT"))
            for _attempt in range(3):  # a loaded machine can make the emulator late: a bus fault
                page.get_by_role("button", name="Deploy", exact=True).click()
                page.get_by_role("button", name="Move the robot").click(timeout=15000)
                running = page.get_by_text(re.compile("STREAMING|Deploying"))
                _wait(lambda: running.count() > 0 or fault.count() > 0, 20)  # noqa: B023 - used at once
                time.sleep(2.0)
                if not fault.count():
                    break
            else:
                raise RuntimeError("three deploys to the emulator ended in a bus fault (a loaded machine)")
            yield
        finally:
            stop = page.get_by_role("button", name=re.compile("^STOP ROBOT"))
            if stop.count() and stop.first.is_enabled():
                stop.first.click(timeout=10000)
            page.get_by_role("button", name="Disconnect").first.click(timeout=30000)


SHOTS: dict[str, Callable[..., AbstractContextManager[None]]] = {
    "first-page": first_page,
    "garbage": garbage,
    "long-walk": long_walk,
    "fall": fall,
    "deploy": deploy,  # last: a robot streaming must not hold up the other shots
}
"""Each shot's steps in the page, in the order taken; the screenshot is taken inside the context."""


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "screenshots")
    parser.add_argument("--label", required=True, help="file name prefix: before, after")
    parser.add_argument("--only", nargs="*", choices=SHOTS, default=list(SHOTS))
    args = parser.parse_args(argv)
    from playwright.sync_api import sync_playwright

    chromium = next((p for p in _CHROMIUM_CANDIDATES if Path(p).exists()), None) or shutil.which("chromium")
    if chromium is None:
        print("error: no Chromium found (apt-get install chromium)", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    workdir = Path(tempfile.mkdtemp(prefix="ux-shots-"))
    port = free_port()
    serve = ["serve", "--port", str(port), "--no-record", "--gaits", str(workdir / "gaits")]
    skipped = []
    with command(serve, "gait tuner: http", 300, workdir), sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium, args=ARGS)
        page = browser.new_page(viewport={"width": WIDTH, "height": HEIGHT})
        page.goto(f"http://127.0.0.1:{port}/")
        page.wait_for_selector("[role=slider]", timeout=60000)
        page.get_by_text(re.compile(r"Trial #\d+")).first.wait_for(timeout=60000)
        time.sleep(3.0)
        close_notifications(page)
        for name in (n for n in SHOTS if n in args.only):
            path = args.out / f"{args.label}-{name}.png"
            try:
                with SHOTS[name](page, workdir):
                    close_notifications(page)
                    print(f"{path}: {save(page, path) / 1000:.0f} kB", flush=True)
            except Exception as exc:  # a shot the old UI cannot reach is skipped, and said
                skipped.append(name)
                failed = Path(tempfile.gettempdir()) / f"ux-shots-{args.label}-{name}-failed.png"
                page.screenshot(path=str(failed))
                print(
                    f"skipped {name}: {type(exc).__name__}: {str(exc).splitlines()[0]} ({failed})", flush=True
                )
        browser.close()
    shutil.rmtree(workdir, ignore_errors=True)
    return 1 if skipped else 0


if __name__ == "__main__":
    os.environ.setdefault("MUJOCO_GL", "egl")
    sys.exit(main())
