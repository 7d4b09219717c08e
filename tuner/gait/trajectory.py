"""The planned gait: every servo angle at every tick plus the trajectories that explain it.

A :class:`Gait` is what every consumer (simulation, browser, recording, deploy) reads; it is saved as
an ``.npz`` file with its :class:`~tuner.gait.params.GaitParams` inside (as JSON), a format name and
a version, so a file is self-describing and a foreign or damaged one is refused with a clear
:class:`~tuner.errors.FileFormatError`.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tuner import darwin
from tuner.errors import FileFormatError, TunerError
from tuner.files import is_npz, write_atomically
from tuner.gait.params import GaitParams

FORMAT = "darwin-op-gait"
"""Value of the ``format`` key of a saved gait."""
VERSION = 1
"""Value of the ``version`` key; bumped when the layout changes."""
VERDICT_KEY = "verdict_json"
"""Optional key: the simulated verdict (JSON object with at least ``"walked"``)."""
ROBUSTNESS_KEY = "robustness_json"
"""Optional key: the perturbation-set report (JSON object)."""

_ARRAYS = (
    "t",
    "q",
    "com",
    "zmp_ref",
    "zmp_plan",
    "left_ankle",
    "right_ankle",
    "stance",
    "double_support",
    "footprints",
)
_WIDTH = {"q": darwin.NUM_JOINTS, "com": 3, "zmp_ref": 2, "zmp_plan": 2, "left_ankle": 3, "right_ankle": 3}


@dataclass(frozen=True)
class ReachViolation:
    """Something the legs could not build: what, when, by how much."""

    t: float
    """Time of the worst sample; s."""
    target: str
    """"stance hip", "swing foot", "support foot" (planned ZMP never inside it) or a joint name."""
    shortfall: float
    """How far out of reach or past the limit, in ``unit``."""
    unit: str
    """"m" or "rad"."""
    detail: str
    """A sentence for a person (which step, for how long, what was done about it)."""

    def __str__(self) -> str:
        what = f"{self.target}: beyond reach by {self.shortfall:.4g} {self.unit}"
        return f"t={self.t:.3f} s {what} ({self.detail})"


@dataclass(frozen=True, eq=False)
class Gait:
    """A planned walk sampled every ``params.sample_time`` (world frame N: x forward, y left, z up)."""

    params: GaitParams
    t: np.ndarray
    """Sample times from 0, (n,); s."""
    q: np.ndarray
    """Servo angles in Dynamixel ID order 1..20, (n, 20); rad (tick = 2048 + q·4096/2π)."""
    com: np.ndarray
    """The planned CoM: the pelvis centre (midpoint of the hip joints) as the legs place it, (n, 3); m.
    Its x, y are the preview CoM plus the offset ν (Eq. 3.45)."""
    zmp_ref: np.ndarray
    """ZMP reference p_ref (Eq. 3.5), (n, 2); m."""
    zmp_plan: np.ndarray
    """ZMP of the cart-table model driven by the preview controller (without ν), (n, 2); m."""
    left_ankle: np.ndarray
    """Left ankle joint centre (commanded), (n, 3); m; z = 0.0335 on the floor."""
    right_ankle: np.ndarray
    """Right ankle joint centre (commanded), (n, 3); m."""
    stance: np.ndarray
    """Stance foot, (n,) int8: +1 left, −1 right, 0 = both feet carry weight (start and final stand)."""
    double_support: np.ndarray
    """Both feet on the ground, (n,) bool."""
    footprints: np.ndarray
    """Every sole placement, (k, 4): ankle x, ankle y, side (+1 L / −1 R), time it is set down (s)."""
    violations: tuple[ReachViolation, ...] = ()
    """Reach and joint-limit problems (empty for a buildable gait)."""
    reach_margin: float = 0.0
    """Smallest distance of either leg's hip-to-ankle span to full extension 2a over the walk; m."""

    @property
    def duration(self) -> float:
        """Length of the walk; s."""
        return float(self.t.shape[0] * self.params.sample_time)

    @property
    def speed(self) -> float:
        """Nominal walking speed S_x/(2T) of the full strides; m/s."""
        return self.params.speed

    @property
    def buildable(self) -> bool:
        """True when the legs can build every sample (no reach or joint-limit violation)."""
        return not self.violations

    @property
    def num_steps(self) -> int:
        """Number of swing steps (foot placements after the two initial footprints)."""
        return int(self.footprints.shape[0]) - 2

    def summary(self) -> str:
        """A few lines for a person: steps, duration, speed, reach margin, violations."""
        p = self.params
        lines = [
            f"gait: {self.num_steps} steps in {self.duration:.2f} s, nominal speed {self.speed:.3f} m/s "
            f"(stride {p.stride_length:.3f} m, period {p.step_period:.3f} s, timing {p.timing})",
            f"reach margin {1000 * self.reach_margin:.1f} mm, {len(self.violations)} violation(s)"
            + ("" if self.violations else " (buildable)"),
        ]
        lines += [f"  {v}" for v in self.violations[:5]]
        if len(self.violations) > 5:
            lines.append(f"  … and {len(self.violations) - 5} more")
        return "\n".join(lines)

    def save(self, path: str | Path, *, verdict: dict | None = None, robustness: dict | None = None) -> None:
        """Write the gait as ``.npz`` (arrays + params JSON + format/version keys), atomically.

        ``verdict`` / ``robustness`` (``Verdict.to_dict()``, ``RobustnessReport.to_dict()``) are
        stored as JSON under :data:`VERDICT_KEY` / :data:`ROBUSTNESS_KEY`: the deploy path refuses a
        gait without a walking verdict. The file is written to a temporary name of its own, synced
        and renamed (:func:`tuner.files.write_atomically`), so neither a crash nor a second writer
        of the same name (two browser tabs) leaves a half-written or interleaved gait behind.
        """
        notes = {VERDICT_KEY: verdict, ROBUSTNESS_KEY: robustness}
        arrays: dict[str, Any] = {
            "format": np.array(FORMAT),
            "version": np.array(VERSION),
            "params": np.array(json.dumps(self.params.to_dict())),
            "violations": np.array(json.dumps([asdict(v) for v in self.violations])),
            "reach_margin": np.array(self.reach_margin),
            **{name: getattr(self, name) for name in _ARRAYS},
            **{key: np.array(json.dumps(value)) for key, value in notes.items() if value is not None},
        }
        write_atomically(path, lambda fh: np.savez_compressed(fh, **arrays))

    @classmethod
    def load(cls, path: str | Path) -> Gait:
        """Read a gait written by :meth:`save`; a corrupt or foreign file raises FileFormatError."""
        try:
            if not is_npz(path):
                raise FileFormatError(f"{path} is not a gait file (not an .npz archive)")
            with np.load(path, allow_pickle=False) as data:
                if "format" not in data or str(data["format"]) != FORMAT:
                    raise FileFormatError(f"{path} is not a gait file (no format key {FORMAT!r})")
                version = int(data["version"])
                if version != VERSION:
                    raise FileFormatError(
                        f"{path} has gait format version {version}; this tuner reads {VERSION}"
                    )
                params = GaitParams.from_dict(json.loads(str(data["params"])))
                violations = tuple(ReachViolation(**v) for v in json.loads(str(data["violations"])))
                arrays = {name: np.array(data[name]) for name in _ARRAYS}
                reach_margin = float(data["reach_margin"])
        except FileFormatError:
            raise
        except (OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile, TunerError) as exc:
            raise FileFormatError(f"cannot read gait {path}: {exc}") from exc
        n = arrays["t"].shape[0]
        for name, width in _WIDTH.items():
            if arrays[name].shape != (n, width) or not np.all(np.isfinite(arrays[name])):
                raise FileFormatError(
                    f"{path}: {name} has shape {arrays[name].shape}, expected ({n}, {width}) "
                    "of finite numbers"
                )
        if arrays["stance"].shape != (n,) or arrays["double_support"].shape != (n,):
            raise FileFormatError(f"{path}: stance/double_support do not have {n} samples")
        if arrays["footprints"].ndim != 2 or arrays["footprints"].shape[1] != 4:
            raise FileFormatError(
                f"{path}: footprints has shape {arrays['footprints'].shape}, expected (k, 4)"
            )
        arrays["stance"] = arrays["stance"].astype(np.int8)
        arrays["double_support"] = arrays["double_support"].astype(bool)
        return cls(params=params, violations=violations, reach_margin=reach_margin, **arrays)
