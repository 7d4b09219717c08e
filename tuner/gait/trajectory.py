"""The planned gait: every servo angle at every tick plus the trajectories that explain it.

A :class:`Gait` is what every consumer (simulation, browser, recording, deploy) reads; it is saved as
an ``.npz`` file with its :class:`~tuner.gait.params.GaitParams` inside (as JSON), a format name and
a version, so a file is self-describing and a foreign or damaged one is refused with a clear
:class:`~tuner.errors.FileFormatError`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from tuner import gaitfile
from tuner.errors import FileFormatError, TunerError
from tuner.gait.params import GaitParams
from tuner.gaitfile import CONTROLLER_ARRAYS, FORMAT, ROBUSTNESS_KEY, VERDICT_KEY, VERSION

_CONTROLLER_KEYS = frozenset(spec.name for spec in CONTROLLER_ARRAYS)

__all__ = ["FORMAT", "ROBUSTNESS_KEY", "VERDICT_KEY", "VERSION", "Gait", "ReachViolation"]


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
    """"m" (out of reach), "rad" (past a joint limit) or "rad/s" (faster than a servo may move)."""
    detail: str
    """A sentence for a person (which step, for how long, what was done about it)."""

    def __str__(self) -> str:
        how = {"rad": "past its limit", "rad/s": "too fast"}.get(self.unit, "beyond reach")
        what = f"{self.target}: {how} by {self.shortfall:.4g} {self.unit}"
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

    def save(
        self,
        path: str | Path,
        *,
        verdict: dict | None = None,
        robustness: dict | None = None,
        controller_arrays: dict[str, np.ndarray] | None = None,
    ) -> None:
        """Write the gait as ``.npz`` atomically (:func:`tuner.gaitfile.write`).

        ``verdict`` / ``robustness`` (``Verdict.to_dict()``, ``RobustnessReport.to_dict()``) ride
        along under :data:`VERDICT_KEY` / :data:`ROBUSTNESS_KEY`: the deploy path refuses a gait
        without a walking verdict. ``controller_arrays`` (``ControllerPlan.arrays()``,
        :data:`tuner.gaitfile.CONTROLLER_ARRAYS`) let deploy run the feed-forward and the feedback.
        """
        gaitfile.write(
            path,
            gaitfile.GaitFile(
                arrays={spec.name: getattr(self, spec.name) for spec in gaitfile.ARRAYS}
                | (controller_arrays or {}),
                params=self.params.to_dict(),
                violations=[asdict(v) for v in self.violations],
                reach_margin=self.reach_margin,
                verdict=verdict,
                robustness=robustness,
            ),
        )

    @classmethod
    def load(cls, path: str | Path) -> Gait:
        """Read a gait written by :meth:`save` (:func:`tuner.gaitfile.read`, which checks every
        member); a corrupt or foreign file raises FileFormatError."""
        saved = gaitfile.read(path)
        try:
            params = GaitParams.from_dict(saved.params)
            violations = tuple(ReachViolation(**v) for v in saved.violations)
        except (TypeError, ValueError, TunerError) as exc:
            raise FileFormatError(f"cannot read gait {path}: {exc}") from exc
        # The controller's arrays (a closed-loop gait's, gaitfile.CONTROLLER_ARRAYS) are not the plan's.
        arrays = {k: v for k, v in saved.arrays.items() if k not in _CONTROLLER_KEYS}
        return cls(params=params, violations=violations, reach_margin=float(saved.reach_margin), **arrays)
