"""The saved-gait file (.npz): its format name, version, keys and array schema, one strict reader, one writer.

Why one module: the simulation (``Gait.save`` / ``Gait.load``), the browser and the deploy path on
the robot's small PC all read the same file, and a reader of its own in each drifted (one had no
version check). numpy + the standard library only, so the deploy path can use it.

Layout (version 1): every member is a ``.npy`` array.

* ``format`` = :data:`FORMAT` (0-d text), ``version`` = :data:`VERSION` (0-d integer; text is refused);
* the per-sample arrays of :data:`SAMPLE_ARRAYS`, n rows each (t in s, q in rad in Dynamixel ID
  order, positions in m in the world frame N);
* ``footprints`` (k, 4): ankle x, ankle y, side (+1 L / −1 R), time set down (s);
* ``reach_margin`` (0-d float, m); ``params`` (JSON object: GaitParams), ``violations`` (JSON list
  of objects: ReachViolation fields);
* optional ``verdict_json`` (JSON object with at least ``"walked": bool``) and ``robustness_json``
  (JSON object);
* optional per-sample arrays :data:`CONTROLLER_ARRAYS` (n rows): what the per-tick controller
  (:mod:`tuner.control`) needs of the gait beyond its angles and cannot compute without MuJoCo.

The reader never trusts the archive: sizes come from the zip directory and every ``.npy`` header
(dtype, shape) is checked against the schema **before** a byte of data is decompressed, so a
zip-bomb or a member claiming a gigabyte is refused in milliseconds; then the values must be
finite, ``t`` strictly increasing, ``stance`` in {−1, 0, 1}.
"""

from __future__ import annotations

import json
import math
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np

from tuner.darwin import NUM_JOINTS
from tuner.errors import FileFormatError
from tuner.files import write_atomically

FORMAT = "darwin-op-gait"
"""Value of the ``format`` key of a saved gait."""
VERSION = 1
"""Value of the ``version`` key; bumped when the layout changes."""
VERDICT_KEY = "verdict_json"
"""Optional key: the simulated verdict (JSON object with at least ``"walked"``)."""
ROBUSTNESS_KEY = "robustness_json"
"""Optional key: the perturbation-set report (JSON object)."""


@dataclass(frozen=True)
class ArraySpec:
    """One numeric member: its dtype (what is stored and returned) and its columns (None = 1-D)."""

    name: str
    dtype: np.dtype
    width: int | None
    doc: str


_F8, _I1, _B = np.dtype(np.float64), np.dtype(np.int8), np.dtype(np.bool_)
SAMPLE_ARRAYS: tuple[ArraySpec, ...] = (
    ArraySpec("t", _F8, None, "sample times from 0, strictly increasing; s"),
    ArraySpec("q", _F8, NUM_JOINTS, "servo angles, columns in ID order 1..20; rad"),
    ArraySpec("com", _F8, 3, "planned CoM (pelvis centre); m"),
    ArraySpec("zmp_ref", _F8, 2, "ZMP reference p_ref (Eq. 3.5); m"),
    ArraySpec("zmp_plan", _F8, 2, "ZMP of the cart-table model under the preview controller; m"),
    ArraySpec("left_ankle", _F8, 3, "left ankle joint centre; m"),
    ArraySpec("right_ankle", _F8, 3, "right ankle joint centre; m"),
    ArraySpec("stance", _I1, None, "stance foot: +1 left, -1 right, 0 both"),
    ArraySpec("double_support", _B, None, "both feet on the ground"),
)
"""The per-sample arrays of a gait, n rows each — declared here once (Gait's fields follow it)."""
FOOTPRINTS = ArraySpec("footprints", _F8, 4, "sole placements: x, y, side, time; m, m, 1, s")
ARRAYS: tuple[ArraySpec, ...] = (*SAMPLE_ARRAYS, FOOTPRINTS)
"""Every numeric (n, …) or (k, 4) member."""
CONTROLLER_ARRAYS: tuple[ArraySpec, ...] = (
    ArraySpec("planned_torque", _F8, NUM_JOINTS, "inverse-dynamics joint torques of the planned motion; N·m"),
    ArraySpec("imu_plan", _F8, 4, "planned IMU tilt pitch, roll (rad) and torso pitch, roll rate (rad/s)"),
)
"""Optional per-sample members (all or none; :class:`tuner.control.ControllerPlan`)."""
_TEXTS = ("format", "params", "violations")
_OPTIONAL_TEXTS = (VERDICT_KEY, ROBUSTNESS_KEY)

MAX_SAMPLES = 2_100_000
"""Most samples a gait may have: the longest plan GaitParams allows (1000 steps of 2 s at 1 ms, plus
the start and stop phases) with room to spare; count."""
MAX_FOOTPRINTS = 4096
"""Most sole placements (1000 steps + the initial two, with room); count."""
MAX_TEXT_BYTES = 16 << 20
"""Largest JSON or text member (violations of a long unbuildable gait are the biggest); bytes."""
MAX_HEADER_BYTES = 4096
"""Allowance for a ``.npy`` member's header on top of its data; bytes."""
MAX_MEMBERS = 32
"""A gait has 18 members (20 with the controller arrays); a directory listing thousands is not a gait."""


@dataclass(frozen=True)
class GaitFile:
    """The content of a saved gait, checked: arrays by name (:data:`ARRAYS`) and the decoded notes."""

    arrays: dict[str, np.ndarray]
    params: dict[str, Any]
    violations: list[dict[str, Any]] = field(default_factory=list)
    reach_margin: float = 0.0
    verdict: dict[str, Any] | None = None
    robustness: dict[str, Any] | None = None

    @property
    def t(self) -> np.ndarray:
        return self.arrays["t"]

    @property
    def q(self) -> np.ndarray:
        return self.arrays["q"]


def write(path: Path | str, gait: GaitFile) -> None:
    """Write ``gait`` as a compressed ``.npz`` atomically (:func:`tuner.files.write_atomically`):
    neither a crash, a full disk nor a second writer of the same name leaves a torn file."""
    members: dict[str, Any] = {
        "format": np.array(FORMAT),
        "version": np.array(VERSION),
        "params": np.array(json.dumps(gait.params)),
        "violations": np.array(json.dumps(gait.violations)),
        "reach_margin": np.array(float(gait.reach_margin)),
        **{spec.name: np.asarray(gait.arrays[spec.name], dtype=spec.dtype) for spec in ARRAYS},
        **{
            spec.name: np.asarray(gait.arrays[spec.name], dtype=spec.dtype)
            for spec in CONTROLLER_ARRAYS
            if spec.name in gait.arrays
        },
    }
    for key, value in ((VERDICT_KEY, gait.verdict), (ROBUSTNESS_KEY, gait.robustness)):
        if value is not None:
            members[key] = np.array(json.dumps(value))
    write_atomically(path, lambda fh: np.savez_compressed(fh, **members))


def read(path: Path | str) -> GaitFile:
    """Read and check a saved gait; FileFormatError says what is wrong and what is allowed."""
    path = Path(path)
    try:
        with zipfile.ZipFile(path) as archive:
            return _read(path, archive)
    except FileFormatError:
        raise
    except zipfile.BadZipFile as exc:
        raise FileFormatError(f"{path} is not a gait file (not an .npz archive)") from exc
    except (OSError, EOFError, ValueError, zipfile.LargeZipFile, NotImplementedError) as exc:
        raise FileFormatError(f"cannot read gait file {path}: {exc}") from exc


def _read(path: Path, archive: zipfile.ZipFile) -> GaitFile:
    infos = archive.infolist()
    if len(infos) > MAX_MEMBERS:
        raise FileFormatError(f"{path} has {len(infos)} members; a gait file has at most {MAX_MEMBERS}")
    members = {info.filename.removesuffix(".npy"): info for info in infos}
    if "format" not in members:
        raise FileFormatError(f"{path} is not a gait file (no format key {FORMAT!r})")
    member = _Members(path, archive, members)
    if member.text("format") != FORMAT:
        raise FileFormatError(f"{path} is not a gait file (format is not {FORMAT!r})")
    version = member.scalar("version", "iu")
    if version != VERSION:
        raise FileFormatError(f"{path} has gait format version {version}; this tuner reads version {VERSION}")
    t_shape = member.header("t")[0]
    n = t_shape[0] if len(t_shape) == 1 else -1
    if not 2 <= n <= MAX_SAMPLES:
        raise FileFormatError(f"{path}: t has shape {t_shape}; a gait has 2..{MAX_SAMPLES} samples, (n,)")
    arrays = {spec.name: member.array(spec, n) for spec in SAMPLE_ARRAYS}
    arrays[FOOTPRINTS.name] = member.array(FOOTPRINTS, None)
    present = [spec.name in members for spec in CONTROLLER_ARRAYS]
    if any(present) and not all(present):
        names = [spec.name for spec in CONTROLLER_ARRAYS]
        raise FileFormatError(f"{path}: the controller arrays {names} come all together or not at all")
    if all(present):
        arrays.update({spec.name: member.array(spec, n) for spec in CONTROLLER_ARRAYS})
    t = arrays["t"]
    if t[0] < 0 or np.any(np.diff(t) <= 0):
        raise FileFormatError(f"{path}: t must start at ≥ 0 s and increase strictly")
    if not np.isin(arrays["stance"], (-1, 0, 1)).all():
        raise FileFormatError(f"{path}: stance must be -1, 0 or +1 in every sample")
    reach_margin = member.scalar("reach_margin", "f")
    params = member.json("params", dict)
    violations = member.json("violations", list)
    if not all(isinstance(v, dict) for v in violations):
        raise FileFormatError(f"{path}: violations must be a JSON list of objects")
    verdict = member.json(VERDICT_KEY, dict) if VERDICT_KEY in members else None
    if verdict is not None and not isinstance(verdict.get("walked"), bool):
        raise FileFormatError(f'{path}: {VERDICT_KEY} must be an object with "walked": true/false')
    robustness = member.json(ROBUSTNESS_KEY, dict) if ROBUSTNESS_KEY in members else None
    return GaitFile(arrays, params, violations, reach_margin, verdict, robustness)


@dataclass
class _Members:
    """Reads the members of one archive, each header checked before its data."""

    path: Path
    archive: zipfile.ZipFile
    infos: dict[str, zipfile.ZipInfo]

    def _info(self, name: str) -> zipfile.ZipInfo:
        info = self.infos.get(name)
        if info is None:
            raise FileFormatError(f"{self.path} is not a complete gait file (no {name!r} member)")
        return info

    def header(self, name: str) -> tuple[tuple[int, ...], bool, np.dtype]:
        """(shape, fortran order, dtype) from the member's ``.npy`` header; only the header is read."""
        with self.archive.open(self._info(name)) as fh:
            return _npy_header(fh, self.path, name)

    def _load(self, name: str, kinds: str, shape_ok: Any, allowed: str, max_bytes: int) -> np.ndarray:
        info = self._info(name)
        if info.file_size > max_bytes + MAX_HEADER_BYTES:
            raise FileFormatError(
                f"{self.path}: {name} declares {info.file_size} bytes; {allowed} is at most "
                f"{max_bytes + MAX_HEADER_BYTES}"
            )
        with self.archive.open(info) as fh:
            shape, fortran, dtype = _npy_header(fh, self.path, name)
            if dtype.kind not in kinds or dtype.hasobject or not shape_ok(shape):
                raise FileFormatError(f"{self.path}: {name} has shape {shape} ({dtype}); expected {allowed}")
            count = math.prod(shape)
            data = fh.read(count * dtype.itemsize)
        if len(data) != count * dtype.itemsize:
            raise FileFormatError(f"{self.path}: {name} is truncated")
        if count == 0:
            return np.empty(shape, dtype=dtype)
        return np.frombuffer(data, dtype=dtype).reshape(shape, order="F" if fortran else "C")

    def array(self, spec: ArraySpec, n: int | None) -> np.ndarray:
        rows = "n" if n is not None else "k"
        want = f"({rows},)" if spec.width is None else f"({rows}, {spec.width})"
        allowed = f"{spec.dtype.name} {want} with n = {n}" if n is not None else f"{spec.dtype.name} {want}"
        limit = MAX_FOOTPRINTS if n is None else n

        def shape_ok(shape: tuple[int, ...]) -> bool:
            expected_ndim = 1 if spec.width is None else 2
            return (
                len(shape) == expected_ndim
                and (shape[0] == n if n is not None else 0 <= shape[0] <= MAX_FOOTPRINTS)
                and (spec.width is None or shape[1] == spec.width)
            )

        kinds = {"f": "fiu", "i": "iu", "b": "b"}[spec.dtype.kind]
        max_bytes = limit * (spec.width or 1) * 8
        raw = self._load(spec.name, kinds, shape_ok, allowed, max_bytes)
        if raw.dtype.kind == "f" and not np.isfinite(raw).all():
            raise FileFormatError(
                f"{self.path}: {spec.name} holds NaN or infinite values; every value must be finite"
            )
        if spec.dtype.kind == "i" and raw.size and (raw.min() < -128 or raw.max() > 127):
            raise FileFormatError(f"{self.path}: {spec.name} holds values outside -128..127")
        return np.array(raw, dtype=spec.dtype)

    def scalar(self, name: str, kinds: str) -> float | int:
        kind_name = "an integer" if kinds == "iu" else "a number"
        value = self._load(name, kinds, lambda s: s == (), f"{kind_name} (0-d)", 8)
        if value.dtype.kind == "f" and not np.isfinite(value):
            raise FileFormatError(f"{self.path}: {name} is {value}; expected a finite number")
        return value.item()

    def text(self, name: str) -> str:
        return str(self._load(name, "U", lambda s: s == (), "text (0-d)", MAX_TEXT_BYTES).item())

    def json(self, name: str, kind: type) -> Any:
        try:
            value = json.loads(self.text(name))
        except json.JSONDecodeError as exc:
            raise FileFormatError(f"{self.path}: {name} is not JSON: {exc}") from exc
        except RecursionError:
            raise FileFormatError(f"{self.path}: {name} is nested too deeply") from None
        if not isinstance(value, kind):
            what = "an object" if kind is dict else "a list"
            raise FileFormatError(f"{self.path}: {name} must be a JSON {what}, got {type(value).__name__}")
        return value


def _npy_header(fh: IO[bytes], path: Path, name: str) -> tuple[tuple[int, ...], bool, np.dtype]:
    try:
        major, _minor = np.lib.format.read_magic(fh)
        if major == 1:
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
        elif major == 2:
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(fh)
        else:
            raise ValueError(f".npy format {major} is not written by numpy.savez")
    except (ValueError, SyntaxError) as exc:
        raise FileFormatError(f"{path}: member {name!r} is not a .npy array: {exc}") from exc
    return tuple(int(s) for s in shape), bool(fortran), np.dtype(dtype)
