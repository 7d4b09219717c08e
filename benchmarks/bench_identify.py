"""Identification end to end: how long the fit of one excitation run takes, and what it recovers.

Builds the physics emulator (hung, lockstep) from a hidden profile (every servo's stiffness ×1.3,
damping ×0.8, Coulomb friction ×1.4, armature ×1.25, as ``tests/test_identify.py``), streams the
excitation to it over a pty through the deploy path (``identify.excitation_deployment``: ~45 s,
paced by deploy's 8 ms clock), fits the shipped profile to the log, and prints the fitted-vs-hidden
table with each figure's 95 % range, the fit's wall and CPU time (the issue's target: ≤ 60 s wall),
and the load average (other work on the machine stretches the wall time, not the CPU time).

    PYTHONPATH=. python benchmarks/bench_identify.py [--run run.npz]   # --run: fit a saved run again
"""

from __future__ import annotations

import tuner  # noqa: F401  # isort: skip  (first: numpy then loads OpenBLAS single-threaded, as the CLI)

import argparse
import os
import time
from pathlib import Path

from tuner.identify import excitation_deployment
from tuner.profile import RobotProfile
from tuner.robot import DeployConfig, DeployLog, connect
from tuner.robot.emulator import Emulator
from tuner.sim.identify import FIGURES, figure_of, fit, scaled_profile
from tuner.sim.model import ModelVariant
from tuner.sim.physical_robot import PhysicalRobot

HIDDEN = {"stiffness": 1.3, "damping": 0.8, "coulomb_friction": 1.4, "armature": 1.25}
CONFIG = DeployConfig(usb_allowance=0.25, sensor_timeout=1.0, max_servo_read_failures=5, lock_memory=False)


def record(hidden: RobotProfile, path: Path) -> DeployLog:
    physical = PhysicalRobot.for_variant(ModelVariant(profile=hidden), hang=True, lockstep=True)
    with Emulator(backend=physical, realtime_priority=30) as emu:
        robot = connect(emu.port, CONFIG)
        try:
            deployment = excitation_deployment(robot, CONFIG)
            deployment.start()
            deployment.wait()
        finally:
            robot.close()
    deployment.log.save(path)
    return deployment.log


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--run", type=Path, help="fit this saved run instead of recording one")
    args = parser.parse_args()
    hidden = scaled_profile(RobotProfile.default(), HIDDEN, "hidden")
    path = args.run or Path("identify-bench.npz")
    log = DeployLog.load(path) if args.run else record(hidden, path)
    print(f"run: {path} ({log.outcome}, {len(log.t)} rows)")
    cpu = time.process_time()
    result = fit(log, RobotProfile.default())
    cpu = time.process_time() - cpu
    print(f"{'group':<15} {'figure':<17} {'hidden':>9} {'fitted':>9}  {'error':>7}   95 % range")
    for g in result.groups:
        for f in g.figures:
            truth = figure_of(hidden, f.figure, g.group.ids[0]).value
            print(
                f"{g.group.name:<15} {f.figure:<17} {truth:>9.4g} {f.value:>9.4g}  "
                f"{f.value / truth - 1:>+7.1%}   [{f.low:.4g}, {f.high:.4g}]"
            )
    worst = max(
        abs(f.value / figure_of(hidden, f.figure, g.group.ids[0]).value - 1)
        for g in result.groups
        for f in g.figures
    )
    print(f"worst error {worst:.1%} over {len(result.groups) * len(FIGURES)} figures")
    print(
        f"fit: {result.wall_time:.1f} s wall, {cpu:.1f} s CPU (ratio {cpu / result.wall_time:.2f}), "
        f"load average {os.getloadavg()[0]:.1f}"
    )


if __name__ == "__main__":
    main()
