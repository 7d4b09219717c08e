"""The browser's "Stability map" folder: the sweep of tuner.stability_map around the sliders' values.

The sweep runs in a separate low-priority process (spawned, ``nice`` 10; it forks its own cell
workers), so the page and the manual trials stay responsive; progress and the finished map come back
over a queue. The map is shown as the same PNG ``gait-tuner map`` writes. viser's image element
reports no clicks (nor where on the image), so a cell is loaded with a cell picker (a dropdown of the
cells, labelled with their values and verdicts) and "Load cell": the sliders take the cell's values
and it is evaluated like any trial.
"""

from __future__ import annotations

import dataclasses
import io
import multiprocessing
import os
import queue
import threading
from collections.abc import Callable

import numpy as np
import viser

from tuner.errors import TunerError
from tuner.gait import GaitParams
from tuner.stability_map import DEFAULT_X, DEFAULT_Y, StabilityMap, render_png, sweep

NICE = 10
"""Priority drop of the sweep process."""


def _sweep_process(base: GaitParams, x: str, y: str, nx: int, ny: int, out: multiprocessing.Queue) -> None:
    os.nice(NICE)
    try:
        result = sweep(base, x, y, nx, ny, on_cell=lambda done, total: out.put(("progress", done, total)))
        out.put(("done", result))
    except TunerError as exc:
        out.put(("error", str(exc)))
    except KeyboardInterrupt:
        pass


def _cell_name(m: StabilityMap, i: int, j: int) -> str:
    cell = m.cells[j][i]
    return f"{m.x} {m.xs[i]:.4g}, {m.y} {m.ys[j]:.4g}: {cell.label().replace(chr(10), ' ')}"


class StabilityPanel:
    """The folder; ``current()`` gives the sliders' parameters, ``load(params)`` sets and evaluates them."""

    def __init__(
        self,
        server: viser.ViserServer,
        current: Callable[[], GaitParams],
        load: Callable[[GaitParams], None],
        order: float = 36,
    ) -> None:
        self._current = current
        self._load = load
        self._proc: multiprocessing.process.BaseProcess | None = None
        self.map: StabilityMap | None = None
        numeric = [f.name for f in dataclasses.fields(GaitParams) if f.metadata["range"] is not None]
        gui = server.gui
        with gui.add_folder("Stability map", order=order, expand_by_default=False):
            self.x = gui.add_dropdown("x", numeric, initial_value=DEFAULT_X)
            self.y = gui.add_dropdown("y", numeric, initial_value=DEFAULT_Y)
            self.nx = gui.add_number("x cells", 5, min=2, max=25, step=1)
            self.ny = gui.add_number("y cells", 5, min=2, max=25, step=1)
            self.sweep_button = gui.add_button("Sweep", hint="every cell over the whole perturbation set")
            self.progress = gui.add_progress_bar(0.0, visible=False)
            self.status = gui.add_markdown("Sweeps the two fields around the sliders' values (± 30 %).")
            self.image = gui.add_image(np.full((8, 8, 3), 255, dtype=np.uint8), label="map", visible=False)
            self.cell = gui.add_dropdown("Cell", ("(sweep first)",), disabled=True)
            self.load_button = gui.add_button("Load cell", disabled=True)
        self.sweep_button.on_click(lambda _e: self.start())
        self.load_button.on_click(lambda _e: self.load_cell())

    def start(self) -> None:
        if self._proc is not None and self._proc.is_alive():
            return
        ctx = multiprocessing.get_context("spawn")
        out = ctx.Queue()
        args = (
            self._current(),
            str(self.x.value),
            str(self.y.value),
            int(self.nx.value),
            int(self.ny.value),
            out,
        )
        self._proc = ctx.Process(target=_sweep_process, args=args, name="stability sweep", daemon=True)
        self._proc.start()
        self.sweep_button.disabled = True
        self.progress.value, self.progress.visible = 0.0, True  # type: ignore[misc]  # viser's value setter
        self.status.content = "Sweeping…"
        threading.Thread(
            target=self._wait, args=(self._proc, out), name="stability poller", daemon=True
        ).start()

    def _wait(self, proc: multiprocessing.process.BaseProcess, out: multiprocessing.Queue) -> None:
        while True:
            try:
                message = out.get(timeout=0.5)
            except queue.Empty:
                if not proc.is_alive():
                    self.status.content = "Sweep stopped."
                    break
                continue
            if message[0] == "progress":
                self.progress.value = 100.0 * message[1] / message[2]  # type: ignore[misc]  # viser's value setter
                self.status.content = f"Sweeping… {message[1]} of {message[2]} cells"
            elif message[0] == "error":
                self.status.content = f"**Not swept:** {message[1]}"
                break
            else:
                self.show(message[1])
                break
        self.progress.visible = False
        self.sweep_button.disabled = False

    def show(self, m: StabilityMap) -> None:
        """Show a finished map and offer its cells."""
        from PIL import Image

        self.map = m
        self.image.image = np.asarray(Image.open(io.BytesIO(render_png(m))).convert("RGB"))
        self.image.visible = True
        names = [_cell_name(m, i, j) for j in range(len(m.ys)) for i in range(len(m.xs))]
        self.cell.options = names
        self.cell.value = names[0]  # type: ignore[misc]  # viser's value setter
        self.cell.disabled = self.load_button.disabled = False
        walked = sum(c.walked == c.total > 0 for row in m.cells for c in row)
        self.status.content = f"{walked} of {len(names)} cells walk every run of the set."

    def load_cell(self) -> None:
        m = self.map
        if m is None:
            return
        names = [_cell_name(m, i, j) for j in range(len(m.ys)) for i in range(len(m.xs))]
        k = names.index(str(self.cell.value))
        self._load(m.params(k % len(m.xs), k // len(m.xs)))

    def close(self) -> None:
        if self._proc is not None and self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(10)
