"""Tuning sessions recorded to rerun: every trial, for review after the session (DESIGN.md §7).

A tuning session is an experiment; people come back the next day, compare trials, and show a colleague
why a gait fell. One :class:`Recording` writes one ``.rrd`` file (default ``sessions/<date_time>.rrd``,
:func:`session_path`) that the rerun viewer replays: ``rerun file.rrd`` or ``gait-tuner review``.

Entity layout — every trial gets its own subtree, so no trial overwrites another's replay:

``world/trial_NNN/…`` (3D)
    ``robot/<body>`` the simulated body poses (``Transform3D`` columns, xyzw, every ``REPLAY_EVERY``
    ticks) and, static on the same entity, the body's shapes (boxes, capsules, spheres, cylinders from
    the run's ``SimResult.bodies``, in the body frame), logged once per lane;
    ``footprints`` (planned soles), ``support`` (the support polygon per tick), ``cop``, ``zmp_ref`` and
    ``com`` points per tick, ``com_path`` / ``com_path_planned`` lines. Each trial walks in its own lane,
    ``LANE_SPACING`` to the right of the one before (a static lane offset on ``world/trial_NNN``; the data
    under it stays in world coordinates), so playing ``sim_time`` races all trials side by side and the
    one that fell stands out. Hide lanes in the viewer's blueprint panel to focus on some.
``plots/zmp_x|zmp_y/trial_NNN/<series>``, ``plots/com/trial_NNN/x|y|z/<series>``
    the planned ZMP reference, the planned (cart-table, thesis Eq. 2.11) ZMP, the measured CoP (Eq. 1.1,
    only ticks with foot contact), the multibody ZMP (App. A.2) and the planned and simulated CoM, as
    scalar series: one plot per quantity overlays the trials, so trial 3's CoP can be compared with
    trial 5's; click a ``trial_NNN`` to hide it.
``notes``
    one markdown document per trial (verdict, robustness, parameters; "Accepted as …" once accepted)
    on the ``trial`` timeline: the viewer shows one document at a time, so scrub ``trial`` to read them.
``history/params/<field>``, ``history/metrics/<name>``
    one scalar per trial on the ``trial`` timeline: how each parameter and metric moved over the session.
``session/log``, ``session/accepted``
    a text log line per trial / deployment, and a marker per accepted gait, on the ``trial`` timeline
    (and at ``sim_time`` 0, so the log reads in full while replaying).
``deploy/deploy_NNN/…``
    a deployment to the robot on ``deploy_time`` (s since it started): the goals streamed per joint,
    the servo positions read back, accelerometer, gyro, voltage, events, and the outcome.

Timelines: ``sim_time`` (duration, restarting at 0 for every trial: trials are compared at equal
times) and ``trial`` (sequence, the trial index 1, 2, …). Body poses carry both, so on the ``trial``
timeline each lane shows where its robot ended. Why subtrees rather than one ``world/robot`` whose
``sim_time`` restarts per trial: rerun answers "the pose at time t" with the latest row at or before
t, so a shared entity would mix the last-logged trial with the tail of any longer earlier one, and a
shared plot line would zig-zag between trials. Everything is bulk-logged with ``send_columns`` on a
background writer that flushes the file after each trial, so a crash or a killed server keeps every
trial logged more than a few tens of milliseconds before it (the browser waits for that flush before
it shows a trial, and adds the trial's perturbation-set report later with :meth:`Recording.log_robustness`);
a file torn by a kill in the middle of a write is read up to the tear by :func:`read_recording`.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import functools
import json
import os
import queue
import struct
import subprocess
import sys
import tempfile
import threading
import warnings
from collections.abc import Callable
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any, BinaryIO

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb
from rerun.chunk import ChunkStore, RrdReader

from tuner import darwin, quaternion
from tuner.errors import FileFormatError, TunerError
from tuner.files import write_atomically

if TYPE_CHECKING:
    from tuner.robot.log import DeployLog
    from tuner.sim import SimResult
    from tuner.sim.model import BodyGeometry, ModelVariant

APPLICATION_ID = "darwin_gait_tuner"
LANE_SPACING = 0.4
"""Lateral distance between the lanes of consecutive trials in the 3D view; m."""
REPLAY_EVERY = 2
"""Body poses are logged every this many ticks (2 × 8 ms = 62.5 Hz, smooth to the eye): they are
over half of a trial's bytes; every plotted series keeps every tick; count."""
_RRD_MAGIC = b"RRF"
_WEB_VIEWER_URL = "http://localhost:9090/?url=rerun%2Bhttp%3A%2F%2Flocalhost%3A9876%2Fproxy"
"""Where ``rerun --web-viewer`` (default ports: 9090 web, 9876 gRPC) serves a recording."""
_SOLID = rr.components.FillMode.Solid

# Series styling (name shown in the legend, colour, line width in UI points).
_GREY, _BLUE, _RED, _GREEN, _ORANGE, _PURPLE = (
    (150, 150, 150),
    (40, 110, 220),
    (220, 50, 40),
    (40, 170, 80),
    (240, 150, 20),
    (150, 70, 200),
)
_STYLE = {
    "zmp_ref": ("ZMP reference", _GREY, 1.5),
    "zmp_plan": ("planned ZMP (cart-table)", _BLUE, 1.5),
    "cop": ("measured CoP", _RED, 1.0),
    "zmp_multibody": ("multibody ZMP", _GREEN, 1.0),
    "com_plan": ("planned CoM", _PURPLE, 1.5),
    "com": ("simulated CoM", _ORANGE, 1.5),
}
_SIDE_COLOR = {1: (60, 120, 230, 110), -1: (230, 80, 60, 110)}


class RecordingError(TunerError):
    """A session recording cannot be written (bad path, unwritable folder, closed, unknown trial)."""


class RecordingNotFoundError(RecordingError, FileNotFoundError):
    """There is no recording to review at the named path or in the sessions folder."""


def session_path(sessions_dir: Path) -> Path:
    """``sessions_dir/<YYYY-mm-dd_HH-MM-SS>.rrd`` for a session starting now (``_2``, ``_3`` … if taken)."""
    stem = _dt.datetime.now().strftime("%Y-%m-%d_%H-%M-%S")
    path = Path(sessions_dir) / f"{stem}.rrd"
    n = 2
    while path.exists():
        path = Path(sessions_dir) / f"{stem}_{n}.rrd"
        n += 1
    return path


def blueprint() -> rrb.Blueprint:
    """The layout the viewer opens on: the 3D replay, ZMP x / ZMP y / CoM plots, the session log."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(origin="world", name="Robot (one lane per trial)"),
                rrb.Tabs(
                    rrb.TextLogView(origin="session", name="Session log"),
                    rrb.TimeSeriesView(origin="history/metrics", name="Metrics per trial"),
                    rrb.TimeSeriesView(origin="history/params", name="Parameters per trial"),
                    rrb.TextDocumentView(origin="notes", name="Trial notes (trial timeline)"),
                    rrb.TimeSeriesView(origin="deploy", name="Deployments"),
                ),
                row_shares=[3, 1],
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="plots/zmp_x", name="ZMP x (forward)"),
                rrb.TimeSeriesView(origin="plots/zmp_y", name="ZMP y (lateral)"),
                rrb.TimeSeriesView(origin="plots/com", name="CoM"),
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline="sim_time", state="expanded"),
        collapse_panels=False,
    )


def _on_floor(xy: np.ndarray, height: float = 0.003) -> np.ndarray:
    """Floor points (n, 2) -> (n, 3) just above the floor, so they are not hidden in it; m."""
    return np.column_stack([xy, np.full(len(xy), height)])


# Per-tick data goes to rerun as ready arrow arrays (one contiguous float32 buffer per column, the
# type the file stores), not through the archetypes' ``columns()``: their per-call validation and
# conversion (~0.2 ms a call, ~80 calls a trial) cost more than sending the data and put the writer
# over its budget (≤ 10 % of a trial's plan + simulate time, benchmarks/bench_recording.py). The
# arrays are the same as ``columns()`` builds (tests/test_recording.py checks it).
_VEC3 = rr.components.Position3DBatch([(0.0, 0.0, 0.0)]).as_arrow_array().type
_QUAT = rr.components.RotationQuatBatch([(0.0, 0.0, 0.0, 1.0)]).as_arrow_array().type
_STRIP = rr.components.LineStrip3DBatch([[(0.0, 0.0, 0.0)]]).as_arrow_array().type
_TRANSLATION = rr.Transform3D.descriptor_translation()
_QUATERNION = rr.Transform3D.descriptor_quaternion()
_POSITIONS = rr.Points3D.descriptor_positions()
_STRIPS = rr.LineStrips3D.descriptor_strips()
_SCALARS = rr.Scalars.descriptor_scalars()


@dataclasses.dataclass(frozen=True)
class _Arrow:
    """A ready arrow array as a rerun component batch (what :class:`rr.ComponentColumn` wraps)."""

    array: pa.Array

    def as_arrow_array(self) -> pa.Array:
        return self.array


def _float32(values: np.ndarray) -> np.ndarray:
    """``values`` as one C-contiguous float32 array (rerun stores positions and rotations as float32)."""
    return np.ascontiguousarray(values, dtype=np.float32)


def _vectors(values: np.ndarray, arrow_type: pa.DataType) -> pa.FixedSizeListArray:
    """(n, d) values -> n fixed-size lists of ``arrow_type`` over one float32 buffer."""
    return pa.FixedSizeListArray.from_arrays(pa.array(_float32(values).reshape(-1)), type=arrow_type)


def _strips(rings: np.ndarray) -> pa.ListArray:
    """(m, v, 3) closed rings -> m line strips of v points each."""
    m, v = rings.shape[:2]
    offsets = pa.array(np.arange(0, m * v + 1, v, dtype=np.int32))
    return pa.ListArray.from_arrays(offsets, _vectors(rings.reshape(-1, 3), _VEC3), type=_STRIP)


def _unit_offsets(n: int) -> np.ndarray:
    """Row offsets for one instance per row; int32."""
    return np.arange(n + 1, dtype=np.int32)


def _offsets(present: np.ndarray) -> np.ndarray:
    """Row offsets for one instance on the rows where ``present`` and none elsewhere; int32."""
    return np.concatenate([[0], np.cumsum(present, dtype=np.int32)]).astype(np.int32)


def _column(
    descriptor: rr.ComponentDescriptor, array: pa.Array, offsets: np.ndarray | None = None
) -> rr.ComponentColumn:
    """``array`` as a ``send_columns`` column: row i holds instances ``offsets[i]:offsets[i+1]``
    (default: one instance per row)."""
    rows = _unit_offsets(len(array)) if offsets is None else offsets
    return rr.ComponentColumn(descriptor, _Arrow(array), offsets=rows)


_SUPPORT_STYLE = rr.LineStrips3D.from_fields(colors=[(40, 40, 40)], radii=[-2.0])
_POINT_STYLE = {
    "cop": rr.Points3D.from_fields(colors=[_RED], radii=[-5.0]),
    "zmp_ref": rr.Points3D.from_fields(colors=[_GREY], radii=[-5.0]),
    "com": rr.Points3D.from_fields(colors=[_ORANGE], radii=[-6.0]),
}


@functools.cache
def _series_style(key: str, axis: str) -> rr.SeriesLines:
    """The static legend name, colour and width of one plotted series (built once per session)."""
    name, color, width = _STYLE[key]
    return rr.SeriesLines(names=f"{name} {axis}".strip(), colors=color, widths=width)


def _geometry_archetypes(
    kind: str, size: np.ndarray, pos: np.ndarray, quat: np.ndarray, rgba: np.ndarray
) -> rr.AsComponents:
    """One rerun archetype for all geoms of one kind of a body (MuJoCo sizes: half sizes / half lengths).

    rerun capsules run from their translation along +z for ``length``; MuJoCo's are centred on ``pos``.
    """
    colors = np.clip(np.rint(rgba * 255), 0, 255).astype(np.uint8)
    q = quaternion.to_xyzw(quat)
    if kind == "box":
        return rr.Boxes3D(half_sizes=size, centers=pos, quaternions=q, colors=colors, fill_mode=_SOLID)
    if kind == "sphere":
        return rr.Ellipsoids3D(
            half_sizes=np.repeat(size[:, :1], 3, axis=1),
            centers=pos,
            quaternions=q,
            colors=colors,
            fill_mode=_SOLID,
        )
    if kind == "capsule":
        return rr.Capsules3D(
            lengths=2 * size[:, 1],
            radii=size[:, 0],
            translations=pos - quaternion.rotate(quat, np.array([0.0, 0.0, 1.0])) * size[:, 1:2],
            quaternions=q,
            colors=colors,
            fill_mode=_SOLID,
        )
    if kind == "cylinder":
        return rr.Cylinders3D(
            lengths=2 * size[:, 1],
            radii=size[:, 0],
            centers=pos,
            quaternions=q,
            colors=colors,
            fill_mode=_SOLID,
        )
    raise RecordingError(f"cannot draw a {kind!r} geom; allowed kinds: box, sphere, capsule, cylinder")


def _robot_shapes(bodies: tuple[BodyGeometry, ...]) -> tuple[tuple[str, tuple[rr.AsComponents, ...]], ...]:
    """``(body, archetypes)``: one Boxes3D / Capsules3D / … per kind of shape the body has.

    They go on the body's own entity, beside its pose: one static log per body and lane."""
    out = []
    for body in bodies:
        archetypes = []
        for kind in sorted({g.kind for g in body.geoms}):
            geoms = [g for g in body.geoms if g.kind == kind]
            arrays = [
                np.array([getattr(g, a) for g in geoms], dtype=float) for a in ("size", "pos", "quat", "rgba")
            ]
            archetypes.append(_geometry_archetypes(kind, *arrays))
        if archetypes:
            out.append((body.name, tuple(archetypes)))
    return tuple(out)


def _log_line(stream: rr.RecordingStream, entity: str, trial: int, text: str, level: str = "INFO") -> None:
    """One session log line at ``trial`` on the trial timeline; also at ``sim_time`` 0, so that the log
    reads in full while replaying on ``sim_time`` (the viewer shows only rows on the active timeline)."""
    stream.send_columns(
        entity,
        indexes=[rr.TimeColumn("trial", sequence=[trial]), rr.TimeColumn("sim_time", duration=[0.0])],
        columns=rr.TextLog.columns(text=[text], level=[level]),
    )


def _log_notes(stream: rr.RecordingStream, trial: int, text: str) -> None:
    """A trial's notes at ``trial`` on the trial timeline (a later row for the same trial replaces it)."""
    stream.send_columns(
        "notes",
        indexes=[rr.TimeColumn("trial", sequence=[trial])],
        columns=rr.TextDocument.columns(text=[text], media_type=["text/markdown"]),
    )


def _numeric_items(values: dict[str, Any]) -> list[tuple[str, float]]:
    """The entries of a dict that plot as one scalar (numbers and booleans; not None, text or lists)."""
    return [(k, float(v)) for k, v in values.items() if isinstance(v, bool | int | float) and np.isfinite(v)]


def _params_markdown(params: Any) -> str:
    """A GaitParams as a markdown table with each field's unit (from the field metadata)."""
    rows = ["| parameter | value | unit |", "|---|---|---|"]
    for f in dataclasses.fields(params):
        value = getattr(params, f.name)
        shown = f"{value:.6g}" if isinstance(value, float) else str(value)
        rows.append(f"| `{f.name}` | {shown} | {f.metadata.get('unit', '')} |")
    return "\n".join(rows)


class Recording:
    """One tuning session written to one ``.rrd`` file; ``Recording(None)`` records nothing.

    Writing happens on a background thread, so :meth:`log_trial` returns at once (the UI calls it from
    its re-evaluation worker) and the next plan + simulate is not held up. The writer's own work
    (turning a trial into rerun columns, compressing, writing) is about 18 ms for a 20-step trial
    (~25 ms of CPU with rerun's encoder threads), about 5 % of planning + simulating it
    (``benchmarks/bench_recording.py``), and overlaps the next re-evaluation. The writer flushes the
    file after every trial; :meth:`flush` waits for it, and :meth:`close` (or the ``with`` block)
    drains it. An existing file at ``path`` is replaced (:func:`session_path` never names an existing
    one). Thread-safe; uses its own ``rr.RecordingStream`` (not rerun's global one), so several can be
    open at once.

    ``atomic=True`` is for a recording made in one go (``gait-tuner simulate --record``): it is kept
    in memory and written whole at :meth:`close`, through a temporary file renamed into place, so a
    full disk or a crash leaves no partial file — only the error. A session (``atomic=False``) is
    streamed to its file instead, so a crash keeps every trial written before it; a torn tail is
    read up to the tear.
    """

    def __init__(self, path: Path | str | None, *, atomic: bool = False) -> None:
        self.path = None if path is None else Path(path)
        self._memory: rr.MemoryRecording | None = None
        self._lock = threading.Lock()
        self._trials = 0
        self._deployments = 0
        self._closed = False
        self._failure: BaseException | None = None
        self._stream: rr.RecordingStream | None = None
        # Used by the writer thread only:
        self._shapes: dict[ModelVariant, tuple[tuple[str, tuple[rr.AsComponents, ...]], ...]] = {}
        self._notes: dict[int, str] = {}
        if self.path is None:
            return
        if self.path.suffix != ".rrd":
            raise RecordingError(f"a recording is a .rrd file; got {self.path}")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            stream = rr.RecordingStream(APPLICATION_ID)
            if atomic:
                self._memory = stream.memory_recording()
                stream.send_blueprint(blueprint())
            else:
                stream.save(self.path, default_blueprint=blueprint())
            stream.send_recording_name(self.path.stem)
        except (OSError, RuntimeError) as exc:
            raise RecordingError(f"cannot write the recording {self.path}: {_reason(exc)}") from exc
        stream.set_log_tick_enabled(False)
        stream.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        stream.flush()
        self._stream = stream
        self._jobs: queue.Queue[Callable[[], None] | None] = queue.Queue()
        self._writer = threading.Thread(
            target=self._write_jobs, name=f"recording {self.path.name}", daemon=True
        )
        self._writer.start()

    @property
    def enabled(self) -> bool:
        """Whether anything is written (False for ``Recording(None)`` and after :meth:`close`)."""
        return self._stream is not None and not self._closed

    def __enter__(self) -> Recording:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def log_trial(self, result: SimResult, robustness: dict[str, Any] | None = None) -> int:
        """Append one simulated trial (its gait, parameters, verdict, series and replay); its index 1, 2, ….

        ``robustness`` is ``RobustnessReport.to_dict()`` when the gait was also judged over the
        perturbation set. Returns at once; the writer flushes the trial to disk a few tens of ms later.
        """
        with self._lock:
            self._check_usable()
            self._trials += 1
            trial = self._trials
            self._submit(lambda: self._write_trial(trial, result, robustness))
        return trial

    def log_robustness(self, trial: int, robustness: dict[str, Any]) -> None:
        """Add the perturbation-set report (``RobustnessReport.to_dict()``) to a trial logged without it.

        The browser logs a trial when it shows it (so the trial on screen survives a crash) and its
        report when the set has run, seconds later.
        """
        with self._lock:
            self._check_usable()
            self._check_logged(trial)
            self._submit(lambda: self._write_robustness(trial, robustness))

    def mark_accepted(self, trial: int, name: str) -> None:
        """Mark a logged trial's gait as accepted (saved) under ``name``, on the ``trial`` timeline."""
        with self._lock:
            self._check_usable()
            self._check_logged(trial)
            self._submit(lambda: self._write_accepted(trial, name))

    def log_deployment(self, log: DeployLog) -> int:
        """Append one deployment to the robot under ``deploy/deploy_NNN`` on ``deploy_time``; its index."""
        with self._lock:
            self._check_usable()
            self._deployments += 1
            index, trial = self._deployments, self._trials
            self._submit(lambda: _log_deployment(self._open_stream, index, trial, log))
        return index

    def flush(self) -> None:
        """Wait until everything logged so far is written and flushed to the file."""
        if self._stream is not None:
            self._jobs.join()
        self._raise_failure()

    def close(self) -> None:
        """Write what is queued, then close the file (a streamed one stays readable without this, up
        to the last trial the writer flushed; an atomic one is written now, or not at all)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        if self._stream is not None:
            self._jobs.put(None)
            self._writer.join()
            data = b""
            try:
                self._stream.flush()
                if self._memory is not None:
                    data = self._memory.drain_as_bytes()
                self._stream.disconnect()
            except RuntimeError as exc:  # rerun's file writer stopped: a full disk, a removed folder
                self._failure = self._failure or exc
            if self._memory is not None and self._failure is None and self.path is not None:

                def write(fh: BinaryIO) -> None:
                    fh.write(data)

                try:
                    write_atomically(self.path, write)
                except OSError as exc:
                    self._failure = exc
        self._raise_failure()

    def _submit(self, job: Callable[[], None]) -> None:
        if self._stream is not None:
            self._jobs.put(job)

    def _check_usable(self) -> None:
        """Refuse to log after :meth:`close` (it would be silently lost) or after the writer failed."""
        if self._closed:
            raise RecordingError(f"the recording {self.path} is closed; nothing more can be logged to it")
        self._raise_failure()

    def _check_logged(self, trial: int) -> None:
        if not 1 <= trial <= self._trials:
            raise RecordingError(f"trial {trial} was not logged; logged trials are 1..{self._trials}")

    def _raise_failure(self) -> None:
        if self._failure is not None:
            kept = "nothing was written" if self._memory is not None else "it is readable up to the failure"
            raise RecordingError(
                f"writing the recording {self.path} failed ({kept}): {_reason(self._failure)}"
            ) from self._failure

    @property
    def _open_stream(self) -> rr.RecordingStream:
        """The stream the writer's jobs log to; they exist only for an enabled recording."""
        if self._stream is None:
            raise RecordingError("internal: a logging job ran on a disabled recording")
        return self._stream

    def _write_jobs(self) -> None:
        """The writer thread: one job per logged item, in order, each followed by a flush to disk."""
        while (job := self._jobs.get()) is not None:
            try:
                if self._failure is None:
                    job()
                    self._open_stream.flush()
            except Exception as exc:  # reported to the caller by the next call (see _check_usable)
                self._failure = exc
            finally:
                self._jobs.task_done()
        self._jobs.task_done()

    def _write_trial(self, trial: int, result: SimResult, robustness: dict[str, Any] | None) -> None:
        shapes = self._shapes.get(result.variant)
        if shapes is None:
            shapes = self._shapes[result.variant] = _robot_shapes(result.bodies)
        self._notes[trial] = _TrialWriter(self._open_stream, trial, shapes).write(result, robustness)

    def _write_robustness(self, trial: int, robustness: dict[str, Any]) -> None:
        self._notes[trial] = _with_robustness(self._notes[trial], robustness)
        _log_notes(self._open_stream, trial, self._notes[trial])
        _log_history(self._open_stream, trial, "robustness", robustness)
        line = f"trial {trial}: robustness walked {robustness.get('walked')} of {robustness.get('total')}"
        _log_line(self._open_stream, "session/log", trial, line)

    def _write_accepted(self, trial: int, name: str) -> None:
        stamp = _dt.datetime.now().isoformat(timespec="seconds")
        self._notes[trial] = f"**Accepted** as `{name}` at {stamp}\n\n{self._notes[trial]}"
        _log_notes(self._open_stream, trial, self._notes[trial])
        _log_line(self._open_stream, "session/accepted", trial, f"accepted trial {trial} as {name!r}")


@dataclasses.dataclass(frozen=True)
class _TrialWriter:
    """Writes one trial's entities (see the module docstring for the layout)."""

    stream: rr.RecordingStream
    trial: int
    geometry: tuple[tuple[str, tuple[rr.AsComponents, ...]], ...]
    """``(body, archetypes)`` of every body's shapes, from :func:`_robot_shapes`."""

    @property
    def tag(self) -> str:
        return f"trial_{self.trial:03d}"

    def write(self, result: SimResult, robustness: dict[str, Any] | None) -> str:
        """Log everything about the trial; its notes (markdown) are returned for ``mark_accepted``."""
        self._replay(result)
        self._plots(result)
        self._history(result, robustness)
        return self._notes(result, robustness)

    def _replay(self, result: SimResult) -> None:
        s, lane, gait = self.stream, f"world/{self.tag}", result.gait
        s.log(lane, rr.Transform3D(translation=[0.0, -LANE_SPACING * (self.trial - 1), 0.0]), static=True)
        ticks = slice(None, None, REPLAY_EVERY)
        t = np.asarray(result.t)[ticks]
        if len(t):
            # One float32 buffer per quantity, body-major, so each body's rows are a contiguous slice.
            pos = _float32(np.swapaxes(result.body_pos[ticks], 0, 1))
            quat = _float32(np.swapaxes(quaternion.to_xyzw(np.asarray(result.body_quat[ticks])), 0, 1))
            indexes = [
                rr.TimeColumn("sim_time", duration=t),
                rr.TimeColumn("trial", sequence=np.full(len(t), self.trial)),
            ]
            rows = _unit_offsets(len(t))
            for b, body in enumerate(shape.name for shape in result.bodies):
                columns = [
                    _column(_TRANSLATION, _vectors(pos[b], _VEC3), rows),
                    _column(_QUATERNION, _vectors(quat[b], _QUAT), rows),
                ]
                s.send_columns(f"{lane}/robot/{body}", indexes=indexes, columns=columns)
        for body, shapes in self.geometry:
            s.log(f"{lane}/robot/{body}", *shapes, static=True)

        feet = np.asarray(gait.footprints, dtype=float).reshape(-1, 4)
        side = np.where(feet[:, 2] > 0, 1, -1)
        centre = np.column_stack(
            [
                feet[:, 0] + (darwin.FOOT_FRONT - darwin.FOOT_LENGTH / 2),
                feet[:, 1] + side * (darwin.FOOT_OUTER - darwin.FOOT_WIDTH / 2),
                np.full(len(feet), 0.001),
            ]
        )
        s.log(
            f"{lane}/footprints",
            rr.Boxes3D(
                centers=centre,
                half_sizes=[[darwin.FOOT_LENGTH / 2, darwin.FOOT_WIDTH / 2, 0.001]] * len(feet),
                colors=[_SIDE_COLOR[int(v)] for v in side],
                fill_mode=_SOLID,
            ),
            static=True,
        )

        # Per tick on sim_time; colour and size are static per entity (one value, not one per row).
        sim_time = rr.TimeColumn("sim_time", duration=result.t)
        count = np.asarray(result.support_count)
        has = count > 0
        ring = np.concatenate([result.support_polygon, result.support_polygon[:, :1]], axis=1)[has]
        ring = np.concatenate([ring, np.full((*ring.shape[:2], 1), 0.002)], axis=2)  # just above the floor
        s.log(f"{lane}/support", _SUPPORT_STYLE, static=True)
        self._send(f"{lane}/support", sim_time, _column(_STRIPS, _strips(ring), _offsets(has)))
        valid = np.asarray(result.cop_valid, dtype=bool) & np.isfinite(result.cop).all(axis=1)
        for name, index, positions, present in (
            ("cop", sim_time, _on_floor(result.cop[valid]), _offsets(valid)),
            ("zmp_ref", rr.TimeColumn("sim_time", duration=gait.t), _on_floor(gait.zmp_ref), None),
            ("com", sim_time, result.com, None),
        ):
            s.log(f"{lane}/{name}", _POINT_STYLE[name], static=True)
            points = _vectors(positions, _VEC3)
            self._send(f"{lane}/{name}", index, _column(_POSITIONS, points, present))
        for name, path, color in (("com_path", result.com, _ORANGE), ("com_path_planned", gait.com, _PURPLE)):
            if len(path) > 1:
                strip = np.asarray(path, dtype=np.float32)[None]
                s.log(f"{lane}/{name}", rr.LineStrips3D(strip, colors=[color], radii=[-1.5]), static=True)

    def _send(self, path: str, index: rr.TimeColumn, column: rr.ComponentColumn) -> None:
        """``send_columns`` of one column on one timeline; nothing for an empty series."""
        if len(index.as_arrow_array()):
            self.stream.send_columns(path, indexes=[index], columns=[column])

    def _series(
        self,
        path: str,
        key: str,
        times: tuple[np.ndarray, rr.TimeColumn],
        values: np.ndarray,
        mask: np.ndarray | None = None,
        axis: str = "",
    ) -> None:
        """One scalar series with its legend name and colour (static styling, bulk values)."""
        t, index = times
        keep = np.isfinite(values) if mask is None else mask & np.isfinite(values)
        if not keep.all():
            index = rr.TimeColumn("sim_time", duration=t[keep])
        self.stream.log(path, _series_style(key, axis), static=True)
        scalars = pa.array(np.asarray(values, dtype=np.float64)[keep])
        self._send(path, index, _column(_SCALARS, scalars))

    def _plots(self, result: SimResult) -> None:
        gait = result.gait
        valid = np.asarray(result.cop_valid, dtype=bool)
        sim = (result.t, rr.TimeColumn("sim_time", duration=result.t))
        planned = (gait.t, rr.TimeColumn("sim_time", duration=gait.t))
        for axis, label in ((0, "zmp_x"), (1, "zmp_y")):
            root = f"plots/{label}/{self.tag}"
            self._series(f"{root}/zmp_ref", "zmp_ref", planned, gait.zmp_ref[:, axis])
            self._series(f"{root}/zmp_plan", "zmp_plan", planned, gait.zmp_plan[:, axis])
            self._series(f"{root}/cop", "cop", sim, result.cop[:, axis], valid)
            self._series(f"{root}/zmp_multibody", "zmp_multibody", sim, result.zmp_multibody[:, axis])
        for axis, label in enumerate("xyz"):
            root = f"plots/com/{self.tag}/{label}"
            self._series(f"{root}/com_plan", "com_plan", planned, gait.com[:, axis], axis=label)
            self._series(f"{root}/com", "com", sim, result.com[:, axis], axis=label)

    def _notes(self, result: SimResult, robustness: dict[str, Any] | None) -> str:
        """The trial's notes (verdict, robustness, parameters) and its session log line; the notes' text."""
        verdict = result.verdict
        text = f"## Trial {self.trial}\n\n### Verdict\n\n```\n{verdict.describe()}\n```\n"
        text += f"{_PARAMETERS}{_params_markdown(result.gait.params)}\n"
        if robustness is not None:
            text = _with_robustness(text, robustness)
        _log_notes(self.stream, self.trial, text)
        headline = "; ".join(line.strip() for line in verdict.describe().splitlines()[:2])
        level = "INFO" if verdict.walked else "WARN"
        _log_line(self.stream, "session/log", self.trial, f"trial {self.trial}: {headline}", level)
        return text

    def _history(self, result: SimResult, robustness: dict[str, Any] | None) -> None:
        groups = [("params", result.gait.params.to_dict()), ("metrics", result.verdict.to_dict())]
        if robustness is not None:
            groups.append(("robustness", robustness))
        for group, values in groups:
            _log_history(self.stream, self.trial, group, values)


_PARAMETERS = "\n### Parameters\n\n"


def _with_robustness(notes: str, robustness: dict[str, Any]) -> str:
    """A trial's notes with the robustness section before its parameters."""
    head, sep, tail = notes.partition(_PARAMETERS)
    report = json.dumps(robustness, indent=2, ensure_ascii=False)
    return f"{head}\n### Robustness\n\n```json\n{report}\n```\n{sep}{tail}"


def _log_history(stream: rr.RecordingStream, trial: int, group: str, values: dict[str, Any]) -> None:
    """One scalar per numeric entry of ``values`` under ``history/<group>/`` at ``trial``."""
    index = [rr.TimeColumn("trial", sequence=[trial])]
    for name, value in _numeric_items(values):
        column = _column(_SCALARS, pa.array([value], pa.float64()))
        stream.send_columns(f"history/{group}/{name}", indexes=index, columns=[column])


def _reason(exc: BaseException) -> str:
    """An OS error as its reason (``No space left on device``), anything else as its message."""
    if isinstance(exc, OSError) and exc.strerror:
        return exc.strerror
    text = str(exc)
    if "shut down prematurely" in text:  # how rerun's file writer reports a failed write
        return f"{text} (is the disk full or the folder gone?)"
    return text


def _log_deployment(stream: rr.RecordingStream, index: int, trial: int, log: DeployLog) -> None:
    """A deployment on ``deploy_time``: goals sent, servo read-backs, IMU and voltage, events, outcome.

    Sensor rows whose read failed (NaN) and servos not read on a row (-1) are left out, not plotted.
    """
    root = f"deploy/deploy_{index:03d}"
    t = np.asarray(log.t, dtype=float)
    series = [
        ("goal_ticks", np.asarray(log.goal_ticks, dtype=float), list(darwin.JOINT_NAMES)),
        ("accel", np.asarray(log.accel, dtype=float), ["x (g)", "y (g)", "z (g)"]),
        ("gyro", np.asarray(log.gyro, dtype=float), ["x (°/s)", "y (°/s)", "z (°/s)"]),
        ("voltage", np.asarray(log.voltage, dtype=float).reshape(-1, 1), ["voltage (V)"]),
    ]
    present = np.asarray(log.present_ticks, dtype=float)
    present[present < 0] = np.nan  # -1 = not read on that row
    series += [
        (f"present_ticks/{name}", present[:, [j]], [name]) for j, name in enumerate(darwin.JOINT_NAMES)
    ]
    for name, values, labels in series:
        keep = np.isfinite(values).all(axis=1)
        if not keep.any():
            continue
        stream.log(f"{root}/{name}", rr.SeriesLines(names=labels), static=True)
        stream.send_columns(
            f"{root}/{name}",
            indexes=[rr.TimeColumn("deploy_time", duration=t[keep])],
            columns=rr.Scalars.columns(scalars=values[keep]),
        )
    events = list(log.events)
    if 0 <= log.gait_start < len(t):
        events.append((float(t[log.gait_start]), f"gait {log.gait_name!r} starts (row {log.gait_start})"))
    if events:
        times, texts = zip(*sorted(events), strict=True)
        stream.send_columns(
            f"{root}/events",
            indexes=[rr.TimeColumn("deploy_time", duration=list(times))],
            columns=rr.TextLog.columns(text=list(texts), level=["INFO"] * len(texts)),
        )
    summary = f"{log.gait_name!r} on {log.port}: {log.outcome}" + (f" ({log.reason})" if log.reason else "")
    duration = f"{t[-1]:.2f} s" if len(t) else "no rows"
    stream.log(
        f"{root}/outcome",
        rr.TextDocument(f"## Deployment {index}\n\n{summary}\n\n{len(t)} rows sent, {duration}"),
        static=True,
    )
    _log_line(
        stream,
        "session/log",
        trial,
        f"deployment {index}: {summary}",
        "WARN" if log.outcome == "fault" else "INFO",
    )


_FILE_HEADER = 12
"""Bytes before the first message of an ``.rrd`` (RRF2): magic, version, options."""
_MESSAGE_HEADER = struct.Struct("<QQ")
"""Each message of an ``.rrd``: kind (0 = end of stream, then the footer) and payload length."""


def _whole_messages(data: bytes) -> int:
    """The length of the longest prefix of an ``.rrd`` that ends on a whole message (before the end
    marker): where a writer killed mid-message tore the file."""
    end = offset = _FILE_HEADER
    while offset + _MESSAGE_HEADER.size <= len(data):
        kind, length = _MESSAGE_HEADER.unpack_from(data, offset)
        offset += _MESSAGE_HEADER.size + length
        if kind == 0 or offset > len(data):
            break
        end = offset
    return end


def read_recording(path: Path | str) -> ChunkStore:
    """Every chunk of a recording, in memory (``store.stream().to_chunks()``); FileFormatError if
    it is not one.

    A session is streamed to its file, so a writer killed at a bad moment (kill -9, power loss) tears
    the last message: rerun's reader refuses such a file whole. It is then read up to the tear — the
    last whole message — which holds every trial flushed before it (issue 14).
    """
    path = Path(path)
    try:
        return _collect(path)
    except (RuntimeError, ValueError) as exc:
        data = path.read_bytes()
        end = _whole_messages(data) if data.startswith(_RRD_MAGIC) else 0
        if end <= _FILE_HEADER or end >= len(data):
            raise FileFormatError(f"{path} is not a readable rerun recording: {exc}") from exc
        with tempfile.TemporaryDirectory() as folder:
            whole = Path(folder) / path.name
            whole.write_bytes(data[:end])
            try:
                return _collect(whole)
            except (RuntimeError, ValueError) as again:
                raise FileFormatError(f"{path} is not a readable rerun recording: {again}") from exc


def _collect(path: Path) -> ChunkStore:
    with warnings.catch_warnings():  # a session killed before close has no footer: scanned instead
        warnings.filterwarnings("ignore", message=".*no footer.*")
        return RrdReader(path).stream().collect()


def _has_display() -> bool:
    """Whether a native viewer window can open here (X11 or Wayland on Linux; always elsewhere)."""
    return not sys.platform.startswith("linux") or bool(
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    )


def _find_recording(file: Path | None, sessions_dir: Path) -> Path:
    if file is None:
        found = sorted(Path(sessions_dir).glob("*.rrd"), key=lambda p: p.stat().st_mtime)
        if not found:
            raise RecordingNotFoundError(
                f"no recordings in {sessions_dir}/ (`gait-tuner serve` records each session there; "
                "or name a file: gait-tuner review FILE.rrd)"
            )
        return found[-1]
    file = Path(file)
    if not file.is_file():
        raise RecordingNotFoundError(f"no recording at {file}")
    with file.open("rb") as fh:
        magic = fh.read(len(_RRD_MAGIC))
    if file.suffix != ".rrd" or magic != _RRD_MAGIC:
        raise FileFormatError(f"{file} is not a rerun recording (a .rrd file written by the tuner or rerun)")
    return file


def review(file: Path | None, sessions_dir: Path) -> int:
    """Open the named (or the newest) session recording in the rerun viewer; exit status 0.

    Without a display, print how to view it instead: copy it to a machine with a display and run
    ``rerun file.rrd``, or serve it to a browser from here with ``rerun --web-viewer file.rrd``.
    """
    path = _find_recording(file, sessions_dir)
    if not _has_display():
        print(
            f"{path}: no display here (DISPLAY/WAYLAND_DISPLAY unset). To review it:\n"
            f"  - copy it to a machine with a display and run:  rerun {path.name}\n"
            f"    (the viewer comes with `pip install rerun-sdk=={rr.__version__}`), or\n"
            f"  - serve it to a browser from here:  {sys.executable} -m rerun --web-viewer {path}\n"
            f"    then open {_WEB_VIEWER_URL}\n"
            "    (from another machine: ssh -L 9090:localhost:9090 -L 9876:localhost:9876 this-host)."
        )
        return 0
    subprocess.Popen(
        [sys.executable, "-m", "rerun", str(path)],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    print(f"opening {path} in the rerun viewer (if no window appears, run: rerun {path})")
    return 0
