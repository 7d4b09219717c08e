"""The stable region as a picture: a 2-D sweep over two GaitParams fields (``gait-tuner map``, issue 11).

Hand tuning moves one slider at a time and never sees where the stable region is. The thesis
tabulates its trials (Table 4.2: stride × period × …, walked or fell); this sweeps a grid of any two
fields (default stride length × step period) with every other field at the given values, judges each
cell over the whole perturbation set through :class:`tuner.evaluation.Evaluator` (the path every
other verdict takes), and draws walked k of N as a heat map with each cell's speed or failure mode.

Cells are independent, so they run in forked worker processes (one per core), each judging its
cell's runs serially. The PNG is drawn with matplotlib (Agg, no display): axes, ticks, a colour bar
and cell labels are what it does well, and our own drawing code would only re-do them worse.
"""

from __future__ import annotations

import dataclasses
import io
import math
import multiprocessing
import os
import signal
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from tuner.errors import ParameterError, TunerError
from tuner.evaluation import Evaluator
from tuner.gait import GaitParams
from tuner.optimize import MAX_SPEED_FRACTION
from tuner.sim.metrics import CORRIDOR_HALF_WIDTH, MIN_DISTANCE_FRACTION, planned_peak_speed_fraction
from tuner.sim.model import ModelVariant
from tuner.sim.robustness import PoolRunner

DEFAULT_X = "stride_length"
DEFAULT_Y = "step_period"
DEFAULT_SPAN = 0.3
"""Without explicit limits an axis spans the current value ± 30 %, clipped to the field's range."""


@dataclass(frozen=True)
class Cell:
    """One grid point judged over the set."""

    x: float
    y: float
    walked: int
    """Runs that walked; count."""
    total: int
    """Runs in the set (0 when the gait could not be planned or built); count."""
    speed: float | None
    """The nominal run's measured forward speed; m/s (None without a run)."""
    mode: str
    """"walked", or how it failed: "unbuildable", "cannot plan", "fell forward", "misses footprints",
    "strays", …; "too fast"
    when it walks but plans a joint faster than the deploy path allows."""

    def label(self) -> str:
        """The cell's text in the PNG and the UI's cell picker."""
        if self.total == 0:
            return self.mode
        speed = "" if self.speed is None else f"{100 * self.speed:.1f} cm/s"
        return f"{self.walked}/{self.total}\n{speed if self.mode == 'walked' else self.mode}"


@dataclass(frozen=True)
class StabilityMap:
    """The sweep: axis values and cells, ``cells[j][i]`` at ``(xs[i], ys[j])``."""

    x: str
    y: str
    xs: tuple[float, ...]
    ys: tuple[float, ...]
    cells: tuple[tuple[Cell, ...], ...]
    base: GaitParams
    """The other fields' values (and the marked current point)."""

    def params(self, i: int, j: int) -> GaitParams:
        """The parameters of cell (i, j): what "load this cell" loads."""
        return _at(self.base, self.x, self.xs[i], self.y, self.ys[j])

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> StabilityMap:
        """The inverse of :meth:`to_dict` (redraw a map saved with ``gait-tuner map --json``)."""
        cells = tuple(tuple(Cell(**c) for c in row) for row in data["cells"])
        return cls(
            data["x"],
            data["y"],
            tuple(data["xs"]),
            tuple(data["ys"]),
            cells,
            GaitParams.from_dict(data["base"]),
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "x": self.x,
            "y": self.y,
            "xs": list(self.xs),
            "ys": list(self.ys),
            "base": self.base.to_dict(),
            "cells": [[dataclasses.asdict(c) for c in row] for row in self.cells],
        }


def _field(name: str) -> dataclasses.Field:
    fields = {f.name: f for f in dataclasses.fields(GaitParams)}
    numeric = [n for n, f in fields.items() if f.metadata["range"] is not None]
    if name not in fields or fields[name].metadata["range"] is None:
        raise ParameterError(name, None, f"a numeric GaitParams field: {', '.join(numeric)}")
    return fields[name]


def axis_values(
    name: str, base: GaitParams, n: int, limits: tuple[float, float] | None = None
) -> tuple[float, ...]:
    """``n`` values of field ``name``: over ``limits``, else the current value ± :data:`DEFAULT_SPAN`."""
    f = _field(name)
    lo_m, hi_m = f.metadata["range"]
    if not 2 <= n <= 25:
        raise ParameterError(f"cells along {name}", n, "2..25 cells per axis (--nx, --ny)")
    if limits is None:
        v = float(getattr(base, name))
        half = abs(v) * DEFAULT_SPAN or 0.1 * (hi_m - lo_m)
        limits = (max(lo_m, v - half), min(hi_m, v + half))
    lo, hi = limits
    if not (lo_m <= lo < hi <= hi_m):
        raise ParameterError(
            name, list(limits), f"low < high within [{lo_m:g}, {hi_m:g}] {f.metadata['unit']}"
        )
    values = np.linspace(lo, hi, n)
    if f.type in (int, "int"):  # the integers within the limits (rounding the grid left them)
        first, last = math.ceil(lo), math.floor(hi)
        if last <= first:
            raise ParameterError(
                name, list(limits), "limits holding at least two integers (an integer field)"
            )
        values = np.unique(np.round(np.linspace(first, last, min(n, last - first + 1))))
    return tuple(float(v) for v in values)


def judge_cell(params: GaitParams, evaluator: Evaluator | None = None) -> Cell:
    """Cell at ``params``: walked k of N over the whole set (no early stop), speed, failure mode."""
    evaluator = evaluator or Evaluator(runner=PoolRunner(1))
    x, y = 0.0, 0.0  # filled by the caller
    evaluation = evaluator.evaluate(params, robust=True)
    gait, verdict, report = evaluation.gait, evaluation.verdict, evaluation.robustness
    if gait is None or verdict is None:
        return Cell(x, y, 0, 0, None, "cannot plan")
    if not gait.buildable:
        return Cell(x, y, 0, 0, None, "unbuildable")
    assert report is not None
    worst = report.verdicts[report.worst_index]
    if report.walked == report.total:
        mode = "walked" if planned_peak_speed_fraction(gait) <= MAX_SPEED_FRACTION else "too fast"
    elif worst.fell:
        mode = f"fell {worst.fall_direction}"
    elif worst.footprints_missed:
        mode = "misses footprints"
    elif worst.corridor_deviation_max > CORRIDOR_HALF_WIDTH:
        mode = "strays"
    else:
        mode = "short" if worst.distance < MIN_DISTANCE_FRACTION * worst.planned_distance else "fails"
    return Cell(x, y, report.walked, report.total, float(verdict.speed), mode)


def _cell_job(job: tuple[GaitParams, float, float, ModelVariant]) -> Cell:
    params, x, y, variant = job
    return replace(judge_cell(params, Evaluator(variant=variant, runner=PoolRunner(1))), x=x, y=y)


def _at(base: GaitParams, x: str, xv: float, y: str, yv: float) -> GaitParams:
    values: dict[str, Any] = {x: xv, y: yv}
    return replace(base, **values)


def sweep(
    base: GaitParams,
    x: str = DEFAULT_X,
    y: str = DEFAULT_Y,
    nx: int = 7,
    ny: int = 7,
    *,
    x_limits: tuple[float, float] | None = None,
    y_limits: tuple[float, float] | None = None,
    workers: int | None = None,
    variant: ModelVariant | None = None,
    on_cell: Callable[[int, int], None] | None = None,
) -> StabilityMap:
    """The map of ``x`` × ``y`` around ``base``; ``on_cell(done, total)`` after each cell.

    ``workers`` forked processes judge the cells (every core by default; 1 runs them here).
    """
    if x == y:
        raise ParameterError("y", y, f"a field other than x ({x})")
    if workers is not None and workers < 1:  # 0 and -1 ran on every core
        raise ParameterError("workers", workers, "an int >= 1 (default: every core)")
    xs = axis_values(x, base, nx, x_limits)
    ys = axis_values(y, base, ny, y_limits)
    variant = ModelVariant() if variant is None else variant
    jobs = [(_at(base, x, xv, y, yv), xv, yv, variant) for yv in ys for xv in xs]
    n_workers = min(workers or os.cpu_count() or 1, len(jobs))
    cells: list[Cell] = []
    if n_workers <= 1:
        for job in jobs:
            cells.append(_cell_job(job))
            if on_cell is not None:
                on_cell(len(cells), len(jobs))
    else:
        with multiprocessing.get_context("fork").Pool(n_workers, initializer=_quiet_worker) as pool:
            for cell in pool.imap(_cell_job, jobs):
                cells.append(cell)
                if on_cell is not None:
                    on_cell(len(cells), len(jobs))
    rows = tuple(tuple(cells[j * len(xs) : (j + 1) * len(xs)]) for j in range(len(ys)))
    return StabilityMap(x, y, xs, ys, rows, base)


def _quiet_worker() -> None:
    """A forked cell worker inherits the command's signal handlers: Ctrl-C (sent to the whole
    process group) and the pool's terminate() then printed a traceback per worker. The parent
    handles Ctrl-C and ends the pool; terminate() ends a worker by SIGTERM's default action."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _axis_label(name: str) -> tuple[str, float]:
    """Axis title and the factor that shows the field in a readable unit (rad → °, m → cm)."""
    unit = _field(name).metadata["unit"]
    if unit == "rad":
        return f"{name} (°)", 180.0 / math.pi
    if unit == "m":
        return f"{name} (cm)", 100.0
    return f"{name} ({unit})", 1.0


def render_png(m: StabilityMap) -> bytes:
    """The map as a PNG: colour = share of the set walked, text = k/N and speed or failure mode."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt
    from matplotlib.patches import Rectangle

    share = np.array([[c.walked / c.total if c.total else 0.0 for c in row] for row in m.cells])
    xlabel, fx = _axis_label(m.x)
    ylabel, fy = _axis_label(m.y)
    fig, ax = plt.subplots(figsize=(1.1 * len(m.xs) + 2.5, 0.8 * len(m.ys) + 1.8), dpi=100)
    image = ax.imshow(share, origin="lower", cmap="RdYlGn", vmin=0.0, vmax=1.0, aspect="auto")
    for j, row in enumerate(m.cells):
        for i, cell in enumerate(row):
            ax.text(i, j, cell.label(), ha="center", va="center", fontsize=7)
    ax.set_xticks(range(len(m.xs)), [f"{v * fx:.3g}" for v in m.xs])
    ax.set_yticks(range(len(m.ys)), [f"{v * fy:.3g}" for v in m.ys])
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    for j, row in enumerate(m.cells):  # walks the whole set but the deploy path would refuse it
        for i, cell in enumerate(row):
            if cell.mode == "too fast":
                ax.add_patch(Rectangle((i - 0.5, j - 0.5), 1, 1, fill=False, hatch="//", linewidth=0))
    cx = np.interp(getattr(m.base, m.x), m.xs, range(len(m.xs)))
    cy = np.interp(getattr(m.base, m.y), m.ys, range(len(m.ys)))
    ax.add_patch(Rectangle((cx - 0.5, cy - 0.5), 1, 1, fill=False, edgecolor="black", linewidth=2.5))
    ax.set_title(
        f"walked k of N over the perturbation set ({m.x} × {m.y}; outlined: current, hatched: too fast"
        " to deploy)",
        fontsize=9,
    )
    fig.colorbar(image, ax=ax, label="share of the set walked")
    fig.tight_layout()
    out = io.BytesIO()
    fig.savefig(out, format="png")
    plt.close(fig)
    return out.getvalue()


def save_png(m: StabilityMap, path: Path) -> None:
    """Write the map's PNG to ``path``."""
    try:
        Path(path).write_bytes(render_png(m))
    except OSError as exc:
        raise TunerError(f"cannot write the stability map {path}: {exc}") from exc
