"""The physics emulator in real time: does it keep up, and does its walk match ``simulate``?

Deploys ``plan(GaitParams(num_steps=N))`` through the real deploy path (connect, 2 s ramp, 8 ms
stream) to ``Emulator(backend=PhysicalRobot)`` in this process, on the wall clock, and prints the
real-time factor, the largest lag of the physics behind the wall clock, the stepping speed inside
the emulator as a ratio to bare ``mj_step`` on the same model (what the GIL, the bus threads and the
machine's load cost it), and the distance walked next to ``simulate``'s. The load average is
printed: on a saturated machine the figures degrade.

    PYTHONPATH=. python benchmarks/bench_physics_emulator.py [--steps 4] [--lockstep]
"""

from __future__ import annotations

import tuner  # noqa: F401  # isort: skip  (first: numpy then loads OpenBLAS single-threaded, as the CLI)

import argparse
import os
import tempfile
import time
from pathlib import Path

import mujoco
import numpy as np

from tuner.gait import GaitParams, plan
from tuner.robot import DeployConfig, Deployment, GaitFrames, connect
from tuner.robot.emulator import Emulator
from tuner.sim.physical_robot import LiveState, PhysicalRobot
from tuner.sim.run import simulate

CONFIG = DeployConfig(usb_allowance=0.25, sensor_timeout=0.5)


def bare_step_rate(model: mujoco.MjModel, seconds: float = 1.0) -> float:
    """Simulated seconds per wall second of ``mj_step`` alone, standing in the walk_ready pose."""
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, 1)
    steps = round(seconds / model.opt.timestep)
    start = time.perf_counter()
    mujoco.mj_step(model, data, nstep=steps)
    return seconds / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=4, help="num_steps of the planned gait")
    parser.add_argument("--lockstep", action="store_true", help="physics clock follows the bus")
    args = parser.parse_args()
    gait = plan(GaitParams(num_steps=args.steps))
    verdict = simulate(gait).verdict
    physical = PhysicalRobot.for_variant(lockstep=args.lockstep, realtime_priority=30)
    states: list[LiveState] = []
    physical.subscribe(states.append)
    with tempfile.TemporaryDirectory() as folder, Emulator(backend=physical, realtime_priority=30) as emu:
        path = Path(folder) / "gait.npz"
        gait.save(path, verdict=verdict.to_dict())
        robot = connect(emu.port, CONFIG)
        try:
            deployment = Deployment(robot, GaitFrames.read(path), config=CONFIG)
            deployment.start()
            deployment.wait()
        finally:
            robot.close()
        log = deployment.log
        assert physical.motion_start is not None
        if args.lockstep:
            sent = np.arange(len(emu.goal_log)) * CONFIG.period
        else:
            sent = np.array([t for t, _ in emu.goal_log]) - physical.motion_start
    report = physical.report()
    times = np.array([s.t for s in states])

    def com_x(t: float) -> float:
        return float(states[int(np.argmin(np.abs(times - t)))].com[0])

    distance = com_x(sent[log.gait_start + len(gait.t) - 1]) - com_x(sent[log.gait_start])
    bare = bare_step_rate(PhysicalRobot.for_variant().model)
    print(f"deploy: {log.outcome} ({log.reason})")
    print(report.describe())
    print(
        f"stepping in the emulator {report.headroom:.1f}x real time, bare mj_step {bare:.1f}x: "
        f"ratio {bare / report.headroom:.2f}"
    )
    print(
        f"distance walked {distance:.4f} m, simulate {verdict.distance:.4f} m "
        f"({(distance / verdict.distance - 1) * 100:+.1f} %)"
    )
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")


if __name__ == "__main__":
    main()
