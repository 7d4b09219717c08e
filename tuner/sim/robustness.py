"""Judge a gait over a small set of plausible robots, not one run (DESIGN.md §4–§5).

Near the edge of stability a verdict is chaotic: a servo 10 % softer, a slipperier floor or a torso
CoM 5 mm off turns a walk into a fall. The model's servo figures and torso CoM are estimates, so a
gait is only trusted when it walks on every variant of :func:`perturbation_set`. The nominal run
comes first (and is handed to ``on_nominal`` at once, so a UI can show it while the rest runs); the
perturbed runs are spread over every core with forked worker processes.
"""

from __future__ import annotations

import itertools
import multiprocessing
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

from tuner.errors import ParameterError
from tuner.sim.metrics import Verdict
from tuner.sim.model import ModelVariant
from tuner.sim.run import SimResult, robot_for, simulate

if TYPE_CHECKING:
    from tuner.gait import Gait


def perturbation_set(
    stiffness: Sequence[float] = (0.9, 1.1),
    friction: Sequence[float] = (0.7, 1.0),
    torso_com_mm: Sequence[float] = (-5.0, 5.0),
    base: ModelVariant | None = None,
) -> tuple[ModelVariant, ...]:
    """The nominal variant followed by every combination of the perturbations (2·2·2 + 1 = 9 by default).

    ``stiffness`` scales the servos' kp (dimensionless), ``friction`` is the floor friction coefficient
    (dimensionless), ``torso_com_mm`` shifts the torso CoM forward (x, torso frame) in mm.
    """
    base = ModelVariant() if base is None else base
    variants = [base]
    for kp, mu, dx in itertools.product(stiffness, friction, torso_com_mm):
        offset = (base.torso_com_offset[0] + dx / 1000.0, *base.torso_com_offset[1:])
        name = f"kp×{kp:g} μ={mu:g} torso CoM {dx:+g} mm"
        variants.append(
            replace(
                base,
                stiffness_scale=base.stiffness_scale * kp,
                floor_friction=mu,
                torso_com_offset=offset,
                name=name,
            )
        )
    return tuple(variants)


@dataclass(frozen=True)
class RobustnessReport:
    """Walked k of N over the variants, per-variant verdicts, and the worst case."""

    variants: tuple[ModelVariant, ...]
    """The variants, nominal first."""
    verdicts: tuple[Verdict, ...]
    """One verdict per variant, same order."""

    @property
    def walked(self) -> int:
        """Variants on which the gait walked; count."""
        return sum(v.walked for v in self.verdicts)

    @property
    def total(self) -> int:
        """Variants run; count."""
        return len(self.verdicts)

    @property
    def worst_index(self) -> int:
        """The worst run: a failure before any walk, the earliest fall first; among walks the one whose
        CoP sat on a sole edge most (the sole rolling: the CoP margin itself is ~0 for every gait)."""

        def badness(i: int) -> tuple[float, float, float]:
            v = self.verdicts[i]
            fall = v.fall_time if v.fall_time is not None else float("inf")
            edge = v.cop_edge_fraction if v.cop_edge_fraction is not None else 1.0
            return (float(v.walked), fall, -edge)

        return min(range(self.total), key=badness)

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe summary: k of N, the worst case's name, every variant's name and verdict."""
        worst = self.worst_index
        return {
            "walked": self.walked,
            "total": self.total,
            "worst": self.variants[worst].name,
            "runs": [
                {
                    "variant": var.name,
                    "stiffness_scale": var.stiffness_scale,
                    "floor_friction": var.floor_friction,
                    "torso_com_offset": list(var.torso_com_offset),
                    "verdict": ver.to_dict(),
                }
                for var, ver in zip(self.variants, self.verdicts, strict=True)
            ],
        }

    def describe(self) -> str:
        """Multi-line text: walked k of N, then one line per variant."""
        lines = [
            f"robustness: walked {self.walked} of {self.total}; worst: {self.variants[self.worst_index].name}"
        ]
        for var, ver in zip(self.variants, self.verdicts, strict=True):
            if ver.walked:
                edge = 100 * (ver.cop_edge_fraction or 0.0)
                status = f"walked, CoP on a sole edge {edge:.0f} % of ticks"
            elif ver.fell:
                status = f"fell {ver.fall_direction} at {ver.fall_time:.2f} s"
            else:
                status = "; ".join(ver.reasons)
            lines.append(f"  {var.name}: {status}")
        return "\n".join(lines)


def _verdict(job: tuple[Gait, ModelVariant, float | None]) -> Verdict:
    gait, variant, planned_torque_peak = job
    return simulate(gait, variant, planned_torque_peak=planned_torque_peak).verdict


def evaluate_robustness(
    gait: Gait,
    nominal: SimResult | None = None,
    variants: Sequence[ModelVariant] | None = None,
    workers: int | None = None,
    on_nominal: Callable[[SimResult], None] | None = None,
    on_run: Callable[[], None] | None = None,
) -> RobustnessReport:
    """Simulate ``gait`` on every variant (default :func:`perturbation_set`), nominal (``variants[0]``) first.

    ``nominal`` reuses an already simulated nominal run; ``on_nominal`` is called with it before the
    perturbed runs start, and ``on_run`` after each perturbed run (the CLI's progress). ``workers``
    (default: every core) forked processes run the rest; with one worker they run in this process.
    """
    variants = perturbation_set() if variants is None else tuple(variants)
    if not variants:
        raise ParameterError("variants", variants, "at least one model variant (the nominal first)")
    if workers is not None and workers < 1:
        raise ParameterError("workers", workers, "an int >= 1, or None for every core")
    if nominal is not None and nominal.variant != variants[0]:
        raise ParameterError(
            "nominal", nominal.variant.name, f"a run of the first variant, {variants[0].name!r}"
        )
    first = nominal if nominal is not None else simulate(gait, variants[0])
    if on_nominal is not None:
        on_nominal(first)
    rest = variants[1:]
    jobs = [(gait, v, first.verdict.peak_torque_frac_planned) for v in rest]
    n_workers = min(workers or os.cpu_count() or 1, len(jobs))

    def done(verdict: Verdict) -> Verdict:
        if on_run is not None:
            on_run()
        return verdict

    if n_workers <= 1 or not gait.buildable:
        others = [done(_verdict(j)) for j in jobs]
    else:
        # Load every variant's model here, once: the parent's cache outlives this call and the forked
        # workers inherit it, so repeated evaluations (the UI) pay only the fork (~15 ms).
        for variant in rest:
            robot_for(variant)
        context = multiprocessing.get_context("fork")
        with ProcessPoolExecutor(max_workers=n_workers, mp_context=context) as pool:
            others = [done(v) for v in pool.map(_verdict, jobs)]
    return RobustnessReport(variants=tuple(variants), verdicts=(first.verdict, *others))
