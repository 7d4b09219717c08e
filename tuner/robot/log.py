"""The record of a deployment: :class:`DeployLog` (.npz) and the journal it is written to as it streams.

Why a journal: a deployment's log used to exist only in memory until the stream ended, so a crash,
a ``kill -9`` or a full disk lost the record of a robot that did move. Now every row is appended
(in chunks of :data:`JOURNAL_CHUNK` rows, one ``write`` each) to ``<log>.journal`` while it
streams — one JSON document a line — and converted to the final ``.npz`` at the end, then
removed. :meth:`DeployLog.load` reads either; a journal torn mid-line (crash, full disk) is read up
to its last complete line. numpy + the standard library only (the robot's PC).

Journal lines (version 2): a header ``{"format": JOURNAL_FORMAT, "version": 2, "port", "gait_name"}``;
a row ``[t, 20 goals, ax, ay, az, gx, gy, gz, volts, (column, position, load) per servo read]`` (NaN
for a failed CM-730 read, no triple for a failed servo read); ``{"event": [t, text]}``;
``{"gait_start": n}``; the last, ``{"outcome": …, "reason": …}``. Version 1 journals (one
``column, present`` pair a row, no load) are still read.
"""

from __future__ import annotations

import io
import json
import os
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from tuner.darwin import NUM_JOINTS
from tuner.errors import FileFormatError
from tuner.files import is_npz, write_atomically
from tuner.robot.checks import DeployRefused

LOG_FORMAT = "darwin-op-deploy-log"
"""The ``format`` key of a saved :class:`DeployLog`."""
LOG_VERSION = 1
"""The ``version`` key of a saved :class:`DeployLog`; bumped when the layout changes."""
JOURNAL_FORMAT = "darwin-op-deploy-journal"
"""The ``format`` of a journal's header line."""
JOURNAL_VERSION = 2
"""The journal layout written (2: every servo read of a row with its load; 1 is still read)."""
JOURNAL_CHUNK = 25
"""Rows per journal write (0.2 s of stream): one small write per chunk keeps the stream's cycle."""
_LOG_WIDTH: dict[str, int | None] = {
    "t": None,
    "goal_ticks": NUM_JOINTS,
    "accel": 3,
    "gyro": 3,
    "voltage": None,
    "present_ticks": NUM_JOINTS,
}
"""Column count of each array of a DeployLog (None = one value per row)."""
_LOG_TEXTS = ("outcome", "reason", "port", "gait_name")
_ROW_START = 1 + NUM_JOINTS + 7
"""Journal row length before its servo reads."""
_ROW_LENGTH_V1 = _ROW_START + 2

LOG_FOLDER = "deploy-logs"
"""Subfolder of the gait's folder where ``gait-tuner deploy`` keeps its logs: a log saved beside the
gait as another ``*.npz`` would show up in the browser's gait list (it globs the gaits folder)."""


@dataclass(frozen=True)
class DeployLog:
    """Everything a deployment sent and read, for the session record (plain arrays and strings)."""

    t: np.ndarray
    """(k,) when each goal row's SYNC_WRITE was issued, since the deployment started; s."""
    goal_ticks: np.ndarray
    """(k, 20) goals sent (offsets included), ID order; ticks. Row 0 = the present pose, before torque-on."""
    accel: np.ndarray
    """(k, 3) CM-730 accelerometer after each row, NaN if that read failed; g."""
    gyro: np.ndarray
    """(k, 3) CM-730 gyro after each row, NaN if that read failed; °/s."""
    voltage: np.ndarray
    """(k,) supply voltage after each row, NaN if that read failed; V."""
    present_ticks: np.ndarray
    """(k, 20) present position of the servos read after each row (one in turn, plus any the
    deployment watches), -1 elsewhere; ticks."""
    gait_start: int
    """Row of the gait's first frame; rows before it are the ramp; count."""
    events: tuple[tuple[float, str], ...]
    """(t, text) of everything that is not a row: connect facts, torque-on, warnings, the stop; s."""
    outcome: str
    """"running", "completed", "stopped" (on request), "refused" (nothing moved) or "fault"."""
    reason: str
    """Why it ended, for a person ("" while running)."""
    port: str
    gait_name: str
    present_load: np.ndarray | None = None
    """(k, 20) present load of the servos read after each row, NaN elsewhere: the MX-28's register
    (address 40) as a signed fraction of its maximum torque, + toward increasing ticks; 1. None is
    read as all NaN (a log written before loads were kept)."""

    def __post_init__(self) -> None:
        if self.present_load is None:
            object.__setattr__(self, "present_load", np.full(np.shape(self.present_ticks), np.nan))

    def save(self, path: Path | str) -> None:
        """Write the log as ``.npz`` (numpy only, no pickle), atomically: every array under its
        field name, ``events`` as ``event_t`` (m,) s + ``event_text`` (m,), the strings as 0-d
        arrays, plus ``format`` = :data:`LOG_FORMAT` and ``version`` = :data:`LOG_VERSION`."""
        _write_bytes(path, self.to_npz())

    def to_npz(self) -> bytes:
        """The bytes :meth:`save` writes (a compressed .npz)."""
        arrays: dict[str, Any] = {
            "format": np.array(LOG_FORMAT),
            "version": np.array(LOG_VERSION),
            **{name: np.asarray(getattr(self, name)) for name in _LOG_WIDTH},
            "present_load": np.asarray(self.present_load, dtype=float),
            "gait_start": np.array(self.gait_start),
            "event_t": np.array([t for t, _ in self.events], dtype=float),
            "event_text": np.array([text for _, text in self.events], dtype=str),
            **{name: np.array(getattr(self, name), dtype=str) for name in _LOG_TEXTS},
        }
        buffer = io.BytesIO()
        np.savez_compressed(buffer, **arrays)
        return buffer.getvalue()

    @classmethod
    def load(cls, path: Path | str) -> DeployLog:
        """Read a log written by :meth:`save`, or a journal (torn or not); FileFormatError for a
        corrupt or foreign file."""
        path = Path(path)
        try:
            if not is_npz(path):
                return _read_journal(path)
            with np.load(path, allow_pickle=False) as npz:
                if "format" not in npz or str(npz["format"]) != LOG_FORMAT:
                    raise FileFormatError(f"{path} is not a deployment log (needs format={LOG_FORMAT!r})")
                if int(npz["version"]) != LOG_VERSION:
                    raise FileFormatError(
                        f"{path} has deployment log version {int(npz['version'])}; this reads {LOG_VERSION}"
                    )
                arrays: dict[str, Any] = {name: np.array(npz[name]) for name in _LOG_WIDTH}
                if "present_load" in npz:  # absent in logs written before loads were kept
                    arrays["present_load"] = np.array(npz["present_load"], dtype=float)
                event_t, event_text = np.array(npz["event_t"], dtype=float), npz["event_text"]
                texts: dict[str, Any] = {name: str(npz[name]) for name in _LOG_TEXTS}
                gait_start = int(npz["gait_start"])
        except FileFormatError:
            raise
        except (OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile) as exc:
            raise FileFormatError(f"cannot read deployment log {path}: {exc}") from exc
        k = len(arrays["t"])
        for name, width in {**_LOG_WIDTH, "present_load": NUM_JOINTS}.items():
            if name not in arrays:
                continue
            expected = (k,) if width is None else (k, width)
            if arrays[name].shape != expected:
                raise FileFormatError(f"{path}: {name} has shape {arrays[name].shape}, expected {expected}")
        if event_t.shape != event_text.shape or event_t.ndim != 1:
            raise FileFormatError(f"{path}: event_t {event_t.shape} and event_text {event_text.shape} differ")
        events = tuple((float(t), str(text)) for t, text in zip(event_t, event_text, strict=True))
        return cls(**arrays, gait_start=gait_start, events=events, **texts)


def journal_path(log: Path | str) -> Path:
    """Where the journal of the log ``log`` is appended while streaming: ``<log>.journal``."""
    log = Path(log)
    return log.with_name(log.name + ".journal")


class Journal:
    """An append-only journal of one deployment (see the module docstring).

    Opening writes and syncs the header, so a folder that cannot take the log is found before
    the robot moves. After a write error (a full disk) the journal stops and says so in
    :attr:`failure`; the deployment goes on (a robot mid-step must not stop for want of disk).
    """

    def __init__(self, path: Path | str, port: str, gait_name: str) -> None:
        self.path = Path(path)
        self.failure: str | None = None
        """Why writing stopped (an OSError's text), None while every write succeeded."""
        header = {"format": JOURNAL_FORMAT, "version": JOURNAL_VERSION, "port": port, "gait_name": gait_name}
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_APPEND, 0o644)
        try:
            os.write(self._fd, (json.dumps(header) + "\n").encode())
            os.fsync(self._fd)
        except OSError:
            self.close()
            raise

    def write(self, lines: list[Any]) -> None:
        """Append ``lines`` (JSON values) in one write; on a failure stop journaling, keep what is there."""
        if self.failure is not None or self._fd < 0 or not lines:
            return
        data = "".join(json.dumps(line, separators=(",", ":")) + "\n" for line in lines).encode()
        try:
            while data:
                data = data[os.write(self._fd, data) :]
        except OSError as exc:
            self.failure = str(exc)

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def remove(self) -> None:
        """Close and delete (once the final .npz is safely written)."""
        self.close()
        self.path.unlink(missing_ok=True)


def keep_log(log: DeployLog, path: Path, journal: Journal | None) -> str:
    """Keep ``log`` at ``path`` (.npz) and drop the journal; where it went, or OSError if it could not be
    kept whole.

    On a full disk the journal may hold the space the .npz needs: a complete journal is then kept
    instead (``DeployLog.load`` reads it); a torn one is replaced by the .npz when the .npz (compressed,
    several times smaller) fits in the journal's space plus what is free — otherwise the torn journal
    stays (what was streamed up to the tear) and the OSError says why the rest is lost.
    """
    data = log.to_npz()
    try:
        _write_bytes(path, data)
    except OSError as exc:
        if journal is None:
            raise
        if journal.failure is None:
            return f"{journal.path} (the journal: the .npz could not be written: {exc})"
        stats = os.statvfs(journal.path.parent)
        room = journal.path.stat().st_size + stats.f_bavail * stats.f_frsize
        if len(data) + stats.f_frsize > room:  # one block for the file system's own rounding
            raise OSError(f"{exc}; the journal {journal.path} stopped early ({journal.failure})") from exc
        journal.remove()  # the .npz takes less room than the torn journal did
        _write_bytes(path, data)
        return str(path)
    if journal is not None:
        journal.remove()  # the .npz has it all now
    return str(path)


def _write_bytes(path: Path | str, data: bytes) -> None:
    def write(fh: BinaryIO) -> None:
        fh.write(data)

    write_atomically(path, write)


def journal_row(
    t: float, goals: np.ndarray, sensors: tuple[float, ...], reads: tuple[tuple[int, int, float], ...]
) -> list:
    """One row as its journal line; ``reads``: (column, position ticks, load fraction) per servo read."""
    return [t, *map(int, goals), *sensors, *(v for c, p, load in reads for v in (int(c), int(p), load))]


def _read_journal(path: Path) -> DeployLog:
    """A journal read up to its last complete, valid line (a crash or full disk tears the end)."""
    with open(path, "rb") as fh:
        first = fh.readline()
        try:
            header = json.loads(first)
        except (json.JSONDecodeError, UnicodeDecodeError):
            header = None
        if not isinstance(header, dict) or header.get("format") != JOURNAL_FORMAT:
            raise FileFormatError(f"{path} is not a deployment log (.npz) nor its journal")
        version = header.get("version")
        if version not in (1, JOURNAL_VERSION):
            raise FileFormatError(
                f"{path} has journal version {version!r}; this reads 1 and {JOURNAL_VERSION}"
            )
        rows: list[list] = []
        events: list[tuple[float, str]] = []
        gait_start, outcome, reason = 0, "running", "journal ends here (the deployment did not finish it)"
        for raw in fh:
            if not raw.endswith(b"\n"):
                break  # torn: the rest was never written
            try:
                line = json.loads(raw)
            except (json.JSONDecodeError, UnicodeDecodeError):
                break
            if isinstance(line, list) and _row_length_ok(line, version):
                rows.append(line)
            elif isinstance(line, dict) and "event" in line:
                events.append((float(line["event"][0]), str(line["event"][1])))
            elif isinstance(line, dict) and "gait_start" in line:
                gait_start = int(line["gait_start"])
            elif isinstance(line, dict) and "outcome" in line:
                outcome, reason = str(line["outcome"]), str(line["reason"])
            else:
                break
    table = np.array([row[:_ROW_START] for row in rows], dtype=float).reshape(len(rows), _ROW_START)
    present = np.full((len(rows), NUM_JOINTS), -1, dtype=np.int64)
    load = np.full((len(rows), NUM_JOINTS), np.nan)
    for k, row in enumerate(rows):
        reads = row[_ROW_START:]
        if version == 1:  # (column, present), column -1 for a failed read; no load
            if reads[0] >= 0:
                present[k, int(reads[0])] = int(reads[1])
            continue
        for c, p, fraction in zip(reads[0::3], reads[1::3], reads[2::3], strict=True):
            present[k, int(c)], load[k, int(c)] = int(p), float(fraction)
    return DeployLog(
        t=table[:, 0],
        goal_ticks=table[:, 1 : 1 + NUM_JOINTS].astype(np.int64),
        accel=table[:, 1 + NUM_JOINTS : 4 + NUM_JOINTS],
        gyro=table[:, 4 + NUM_JOINTS : 7 + NUM_JOINTS],
        voltage=table[:, 7 + NUM_JOINTS],
        present_ticks=present,
        present_load=load,
        gait_start=gait_start,
        events=tuple(events),
        outcome=outcome,
        reason=reason,
        port=str(header.get("port", "")),
        gait_name=str(header.get("gait_name", "")),
    )


def _row_length_ok(line: list, version: int) -> bool:
    """A journal row of ``version``: v1 exactly one (column, present) pair, v2 whole triples of
    in-range columns."""
    if version == 1:
        return len(line) == _ROW_LENGTH_V1
    extra = len(line) - _ROW_START
    return (
        extra >= 0
        and extra % 3 == 0
        and all(isinstance(c, int) and 0 <= c < NUM_JOINTS for c in line[_ROW_START::3])
    )


def default_log_path(gait_path: Path | str) -> Path:
    """``<gait folder>/deploy-logs/<gait stem>-<YYYYmmdd-HHMMSS>.npz`` for a deployment starting now
    (``_2``, ``_3`` … if taken)."""
    gait_path = Path(gait_path)
    stem = f"{gait_path.stem}-{time.strftime('%Y%m%d-%H%M%S')}"
    folder = gait_path.parent / LOG_FOLDER
    path, n = folder / f"{stem}.npz", 2
    while path.exists():
        path, n = folder / f"{stem}_{n}.npz", n + 1
    return path


def open_journal(log: Path, port: str, gait_name: str) -> Journal:
    """Create the log's folder and its journal; DeployRefused (before connecting) if it cannot be written."""
    if log.is_dir():  # its journal would go next to it, the .npz never be written
        raise DeployRefused(
            f"cannot keep the deployment log {log}: it is a folder (--log FILE.npz or --no-log)"
        )
    try:
        log.parent.mkdir(parents=True, exist_ok=True)
        return Journal(journal_path(log), port, gait_name)
    except OSError as exc:
        raise DeployRefused(
            f"cannot keep the deployment log {log}: {exc} (--log elsewhere or --no-log)"
        ) from exc
