"""``gait-tuner map``: a real sweep over the perturbation set drawn as a PNG; bad axes are one line."""

import io
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import viser
from PIL import Image

from tuner.cli import main
from tuner.gait import GaitParams
from tuner.stability_map import Cell, StabilityMap, axis_values, judge_cell, render_png
from tuner.ui.stability import StabilityPanel


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "tuner.cli", *args],
        capture_output=True,
        text=True,
        timeout=600,
        env={**os.environ, "PYTHONPATH": os.environ.get("PYTHONPATH", ".")},
    )


def test_axes_default_to_the_current_value_plus_minus_30_percent_within_the_field_range():
    here = GaitParams(stride_length=0.09)
    assert axis_values("stride_length", here, 3) == pytest.approx((0.063, 0.09, 0.117))
    assert axis_values("body_pitch", GaitParams(), 2, (0.0, 0.1)) == (0.0, 0.1)
    assert axis_values("num_steps", GaitParams(), 3, (2, 3)) == (2.0, 3.0)  # an int axis has no repeats
    # an int axis keeps to the integers within its limits (rounding the grid gave 2 for 2.5)
    assert axis_values("num_steps", GaitParams(), 5, (2.5, 6.2)) == (3.0, 4.0, 5.0, 6.0)
    assert axis_values("num_steps", GaitParams(), 3, (2, 30)) == (2.0, 16.0, 30.0)
    with pytest.raises(ValueError, match="at least two integers"):
        axis_values("num_steps", GaitParams(), 3, (2.5, 3.9))
    for bad in (("timing", 3, None), ("stride_length", 1, None), ("stride_length", 3, (0.1, 0.05))):
        with pytest.raises(ValueError, match="not allowed"):
            axis_values(bad[0], GaitParams(), bad[1], bad[2])


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("--x", "timing"), "a numeric GaitParams field"),
        (("--x", "step_period"), "a field other than x"),
        (("--nx", "1"), "2..25 cells per axis"),
        (("--x-range", "0.1"), "give LOW,HIGH"),
        (("--workers", "0"), "workers=0 is not allowed: an int >= 1"),  # ran on every core
    ],
)
def test_bad_axes_are_one_line_and_exit_code_2(tmp_path, capsys, args, message):
    assert main(["map", *args, "-o", str(tmp_path / "m.png")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err, err
    assert not (tmp_path / "m.png").exists()


@pytest.mark.parametrize(("name", "message"), [(".", "Is a directory"), ("no/m.png", "No such file")])
def test_an_unwritable_png_is_refused_before_the_sweep(tmp_path, capsys, monkeypatch, name, message):
    """It was refused after every cell had been simulated (11 minutes for the default map)."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr("tuner.stability_map.sweep", lambda *a, **k: pytest.fail("swept"))
    assert main(["map", "-o", name]) == 2
    assert message in capsys.readouterr().err


def test_dash_o_writes_the_png_to_stdout(tmp_path, capsysbinary, monkeypatch):
    """It wrote a file named '-'."""
    monkeypatch.chdir(tmp_path)
    cells = ((Cell(0.06, 0.9, 9, 9, 0.02, "walked"), Cell(0.09, 0.9, 3, 9, 0.03, "fell left")),)
    m = StabilityMap("stride_length", "step_period", (0.06, 0.09), (0.9,), cells, GaitParams())
    monkeypatch.setattr("tuner.stability_map.sweep", lambda *a, **k: m)
    assert main(["map", "-o", "-"]) == 0
    out, err = capsysbinary.readouterr()
    assert out.startswith(b"\x89PNG") and "2 × 1 cells" in err.decode() and not (tmp_path / "-").exists()


@pytest.mark.slow
@pytest.mark.parametrize(("sig", "code"), [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signal_ends_the_sweep_without_a_traceback_per_worker(tmp_path, sig, code):
    """The forked cell workers inherited the command's handlers: each printed a traceback."""
    png = tmp_path / "m.png"
    argv = ["map", "--num-steps", "3", "--nx", "3", "--ny", "3", "--workers", "2", "-o", str(png)]
    proc = subprocess.Popen(
        [sys.executable, "-m", "tuner.cli", *argv],
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": os.environ.get("PYTHONPATH", ".")},
        start_new_session=True,  # a Ctrl-C goes to the whole process group, workers included
    )
    children = f"/proc/{proc.pid}/task/{proc.pid}/children"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and len(open(children).read().split()) < 2:
        time.sleep(0.1)
    time.sleep(1.0)  # the workers are judging cells
    if sig == signal.SIGINT:
        os.killpg(proc.pid, sig)
    else:
        proc.send_signal(sig)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == code and "Traceback" not in stderr, stderr
    assert not png.exists()


@pytest.mark.slow
def test_the_cli_sweeps_the_set_per_cell_and_writes_a_png_and_json(tmp_path):
    out = tmp_path / "map.png"
    run = _cli(
        "map", "--num-steps", "3", "--nx", "2", "--ny", "2", "--x-range", "0.06,0.09",
        "--y-range", "0.9,1.4", "--json", "-o", str(out),
    )  # fmt: skip
    assert run.returncode == 0, run.stderr
    data = json.loads(run.stdout)
    cells = [c for row in data["cells"] for c in row]
    assert data["xs"] == [0.06, 0.09] and data["ys"] == [0.9, 1.4] and len(cells) == 4
    assert all(c["total"] == 18 for c in cells)  # every run of the set, no early stop
    # The same cell judged here agrees with the sweep's worker process.
    here = judge_cell(GaitParams(num_steps=3, stride_length=0.09, step_period=0.9))
    assert (here.walked, here.mode) == (data["cells"][0][1]["walked"], data["cells"][0][1]["mode"])
    assert {c["mode"] for c in cells} <= {
        "walked",
        "too fast",
        "misses footprints",
        "strays",
        "short",
        "fails",
    } | {f"fell {d}" for d in ("forward", "backward", "left", "right")}
    image = Image.open(out)
    assert image.format == "PNG" and image.width > 300 and image.height > 200
    colours = np.asarray(image.convert("RGB")).reshape(-1, 3)
    assert len(np.unique(colours // 16, axis=0)) > 10  # a drawn heat map, not a blank canvas


@pytest.mark.slow
def test_the_browser_panel_shows_a_map_and_loads_the_picked_cell():
    base = GaitParams(num_steps=3)
    cells = ((Cell(0.06, 0.9, 9, 9, 0.02, "walked"), Cell(0.09, 0.9, 3, 9, 0.03, "fell left")),)
    m = StabilityMap("stride_length", "step_period", (0.06, 0.09), (0.9,), cells, base)
    assert Image.open(io.BytesIO(render_png(m))).format == "PNG"
    assert StabilityMap.from_dict(m.to_dict()) == m  # a saved --json map redraws
    loaded = []
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        panel = StabilityPanel(server, lambda: base, loaded.append)
        panel.show(m)
        assert panel.image.visible and panel.image.image.shape[2] == 3
        assert len(panel.cell.options) == 2 and "3/9 fell left" in panel.cell.options[1]
        panel.cell.value = panel.cell.options[1]
        panel.load_cell()
        assert loaded == [GaitParams(num_steps=3, stride_length=0.09, step_period=0.9)]
    finally:
        server.stop()
