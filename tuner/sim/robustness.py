"""Judge a gait over a small set of plausible robots, not one run (DESIGN.md §4–§5).

Near the edge of stability a verdict is chaotic: a servo 10 % softer, a slipperier floor or a torso
CoM 5 mm off turns a walk into a fall. The servo figures and torso CoM are estimates (each with its range
in the robot profile), so a
gait is only trusted when it walks on every variant of :func:`perturbation_set`. The nominal run
comes first (and is handed to ``on_nominal`` at once, so a UI can show it while the rest runs); the
perturbed runs are spread over every core with forked worker processes.
"""

from __future__ import annotations

import math
import multiprocessing
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from tuner.errors import ParameterError
from tuner.profile import LATERAL_IDS, SAGITTAL_IDS, RobotProfile
from tuner.sim.metrics import Verdict
from tuner.sim.model import ModelVariant, Push
from tuner.sim.run import SimResult, robot_for, simulate

if TYPE_CHECKING:
    from tuner.gait import Gait


PERTURBATION_RUNS = 18
"""Runs in the default set, the nominal included (issue 9); count."""
PUSH_IMPULSE = 0.3
"""Impulse of each push; N·s. On the 2.93 kg robot it changes the CoM's speed by 0.1 m/s — about
the CoM's own peak sideways sway speed in a step, twice the default gait's walking speed: a nudge a
robot that "walks two tracks" must ride out, not a knock-down."""
PUSH_DURATION = 0.1
"""The push acts this long (a hand's shove); s."""
PUSH_AT = 0.5
"""The pushes come mid-walk, as a fraction of the gait's duration; dimensionless."""


def perturbation_set(
    profile: RobotProfile | None = None,
    runs: int = PERTURBATION_RUNS,
    seed: int = 0,
    base: ModelVariant | None = None,
) -> tuple[ModelVariant, ...]:
    """The nominal robot, a lateral and a forward push on it, then robots drawn from the profile's ranges.

    Every draw spans the profile's real uncertainty (issue 9): the leg pitch (sagittal) and leg roll
    (lateral) servos' stiffness separately, log-uniform over the profile's stiffness range (sideways
    sag is what the robot shows); the torso CoM in x and y over its range (±10 mm in the shipped
    profile); the floor friction over its range (0.5–1.0); half of the draws one tick of extra bus
    delay (the profile's delay range). The draws are a Latin hypercube (each range cut in as many
    strata as there are draws, each stratum used once), seeded, so the set is the same on every
    call. An identified profile has narrower ranges, so its set is narrower too.

    ``base`` (default: the nominal robot of ``profile``) is what the draws perturb; ``runs`` counts
    the nominal too (at least 3: nominal and the two pushes).
    """
    if base is None:
        base = ModelVariant(profile=RobotProfile.default() if profile is None else profile)
    elif profile is not None and base.profile != profile:
        raise ParameterError("base", base.name, "a variant of the given profile")
    if not (isinstance(runs, int) and runs >= 3):
        raise ParameterError("runs", runs, "an int >= 3 (nominal, lateral push, forward push, draws)")
    prof = base.profile
    impulse = PUSH_IMPULSE / PUSH_DURATION
    variants = [
        base,
        replace(base, push=Push(PUSH_AT, (0.0, impulse, 0.0), PUSH_DURATION), name="push left mid-walk"),
        replace(base, push=Push(PUSH_AT, (impulse, 0.0, 0.0), PUSH_DURATION), name="push forward mid-walk"),
    ]
    n = runs - len(variants)
    if n == 0:
        return tuple(variants)
    rng = np.random.default_rng(seed)
    # Latin hypercube on [0, 1)^6: column j is a random permutation of the n strata, jittered.
    u = (np.argsort(rng.random((6, n)), axis=1).T + rng.random((n, 6))) / n
    sag_lo, sag_hi = prof.stiffness_range(SAGITTAL_IDS)
    lat_lo, lat_hi = prof.stiffness_range(LATERAL_IDS)
    t, mu, bus = prof.torso, prof.floor.friction, prof.bus.delay_ticks
    extra_ticks = round(bus.high - bus.value)
    for i in range(n):
        sag = _log_between(sag_lo, sag_hi, u[i, 0])
        lat = _log_between(lat_lo, lat_hi, u[i, 1])
        dx = _between(t.com_x.low, t.com_x.high, u[i, 2]) - t.com_x.value
        dy = _between(t.com_y.low, t.com_y.high, u[i, 3]) - t.com_y.value
        friction = _between(mu.low, mu.high, u[i, 4])
        delay = extra_ticks if u[i, 5] >= 0.5 else 0
        offset = (base.torso_com_offset[0] + dx, base.torso_com_offset[1] + dy, base.torso_com_offset[2])
        name = (
            f"draw {i + 1}: kp sagittal ×{sag:.2f} lateral ×{lat:.2f},"
            f" torso CoM {1000 * dx:+.0f}/{1000 * dy:+.0f} mm, μ {friction:.2f}"
            + (f", +{delay} tick" if delay else "")
        )
        variants.append(
            replace(
                base,
                sagittal_stiffness_scale=base.sagittal_stiffness_scale * sag,
                lateral_stiffness_scale=base.lateral_stiffness_scale * lat,
                floor_friction=friction,
                torso_com_offset=offset,
                extra_delay_ticks=base.extra_delay_ticks + delay,
                name=name,
            )
        )
    return tuple(variants)


def _between(low: float, high: float, u: float) -> float:
    return float(low + (high - low) * u)


def _log_between(low: float, high: float, u: float) -> float:
    return float(math.exp(_between(math.log(low), math.log(high), u)))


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
                    "sagittal_stiffness_scale": var.sagittal_stiffness_scale,
                    "lateral_stiffness_scale": var.lateral_stiffness_scale,
                    "floor_friction": var.friction,
                    "torso_com_offset": list(var.torso_com_offset),
                    "delay_ticks": var.delay_ticks,
                    "push": None
                    if var.push is None
                    else {"at": var.push.at, "force": list(var.push.force), "duration": var.push.duration},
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
    """Simulate ``gait`` on every variant (default: :func:`perturbation_set` of the nominal run's profile),
    nominal (``variants[0]``) first.

    ``nominal`` reuses an already simulated nominal run; ``on_nominal`` is called with it before the
    perturbed runs start, and ``on_run`` after each perturbed run (the CLI's progress). ``workers``
    (default: every core) forked processes run the rest; with one worker they run in this process.
    """
    if variants is None:
        variants = perturbation_set(None if nominal is None else nominal.variant.profile)
    variants = tuple(variants)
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
