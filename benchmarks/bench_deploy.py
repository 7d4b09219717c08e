"""Deploy timing against the emulator on a pty: does the 8 ms cycle hold, idle and under a CPU hog?

Targets (issues 6, 14): over a 20 s stream the p99 period error is ≤ 1 ms — on an idle machine and
under a CPU hog of 2 × the core count busy processes (``stress``-style, started and stopped here)
— with no crash, and a 20-servo SYNC_WRITE is built and sent in ≤ 0.5 ms of CPU. The emulator
runs in its own process (``gait-tuner emulate``), so it does not share the deploy's GIL — as a
real robot would not. Both run SCHED_RR when allowed (the stream also locks its memory). On a
saturated machine the kernel's pty path (a normal-priority worker moves the bytes) adds stalls no
priority of ours can remove: the load average is printed with each run.

    PYTHONPATH=. python benchmarks/bench_deploy.py [--seconds 20] [--no-wire-time] [--no-hog]
"""

from __future__ import annotations

import tuner  # noqa: F401  # isort: skip  (first: numpy then loads OpenBLAS single-threaded, as the CLI)

import argparse
import contextlib
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from tuner.darwin import JOINT_INDEX, WALK_POSE_UPPER_BODY, angle_to_ticks
from tuner.robot import DeployConfig, Deployment, GaitFrames, connect
from tuner.robot.devices import MX28, SERVO_IDS, stream_entry

ROOT = Path(__file__).resolve().parents[1]


def walking_like_gait(seconds: float) -> GaitFrames:
    """Every leg joint swinging ±0.3 rad at 0.93 Hz (a 0.536 s step), arms in the walking pose."""
    t = np.arange(0.0, seconds, 0.008)
    q = np.zeros((len(t), 20))
    for name, angle in WALK_POSE_UPPER_BODY.items():
        q[:, JOINT_INDEX[name]] = angle
    phase = 2 * np.pi * t / 1.072
    q[:, JOINT_INDEX["r_knee"]] = 0.7 + 0.3 * np.sin(phase)
    q[:, JOINT_INDEX["l_knee"]] = -0.7 + 0.3 * np.sin(phase)
    for name in ("hip_pitch", "ankle_pitch", "hip_roll", "ankle_roll"):
        q[:, JOINT_INDEX[f"r_{name}"]] = 0.2 * np.sin(phase)
        q[:, JOINT_INDEX[f"l_{name}"]] = -0.2 * np.sin(phase)
    return GaitFrames(t, q, {"walked": True}, "bench")


def start_emulator(wire_time: bool) -> tuple[subprocess.Popen, str]:
    code = f"import sys; from tuner.robot.emulator import emulate_cli; sys.exit(emulate_cli({wire_time}, []))"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, env=env)
    return proc, proc.stdout.readline().rsplit(" on ", 1)[1].strip()


@contextlib.contextmanager
def cpu_hog(processes: int) -> Iterator[None]:
    """``processes`` busy-looping Python processes for the duration of the block."""
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(processes)]
    try:
        time.sleep(0.5)  # let them reach the run queue
        yield
    finally:
        for hog in hogs:
            hog.kill()
        for hog in hogs:
            hog.wait()


def stream_once(port: str, seconds: float, label: str, config: DeployConfig) -> float:
    """Stream the walking-like gait once; print the timing figures; the p99 period error (ms)."""
    robot = connect(port, config)
    try:
        deployment = Deployment(robot, walking_like_gait(seconds), config=config)
        deployment.start()
        deployment.wait()
        log = deployment.log
    finally:
        robot.close()
    print(f"--- {label}: outcome {log.outcome} ({log.reason})")
    periods = np.diff(log.t[1:])  # row 0 is sent before torque-on, the schedule starts at row 1
    error = np.abs(periods - config.period) * 1e3
    lateness = (log.t[1:] - log.t[1] - config.period * np.arange(len(log.t) - 1)) * 1e3
    p99 = float(np.percentile(error, 99))
    print(f"rows streamed: {len(log.t)} ({len(log.t) * config.period:.1f} s)")
    print(
        f"period error: median {np.median(error):.3f} ms, p99 {p99:.3f} ms, max {error.max():.3f} ms "
        f"-> p99 / 1 ms target = {p99:.2f}"
    )
    print(f"deadline lateness (absolute schedule): p99 {np.percentile(lateness, 99):.3f} ms")
    print(f"sensor reads failed: {int(np.isnan(log.voltage).sum())} of {len(log.voltage)}")
    late = [f"{t:.2f} s: {text}" for t, text in log.events if text.startswith(("late", "read failed"))]
    print(f"schedule re-anchored or read failed: {len(late)} times")
    for line in late[:5]:
        print(f"  {line}")
    load = os.getloadavg()[0]
    print(f"scheduling: {log.events[0][1]}; load average {load:.1f} on {os.cpu_count()} CPUs")
    return p99


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="length of the streamed gait")
    parser.add_argument(
        "--no-wire-time", action="store_true", help="emulator replies without 1 Mbps wire time"
    )
    parser.add_argument("--no-hog", action="store_true", help="skip the run under a CPU hog")
    args = parser.parse_args()
    proc, port = start_emulator(wire_time=not args.no_wire_time)
    try:
        config = DeployConfig()
        print(f"wire time: {not args.no_wire_time}")
        stream_once(port, args.seconds, "idle", config)
        if not args.no_hog:
            hogs = 2 * (os.cpu_count() or 1)
            with cpu_hog(hogs):
                stream_once(port, args.seconds, f"CPU hog ({hogs} busy processes)", config)
        robot = connect(port, config)
        try:
            goal = angle_to_ticks(walking_like_gait(0.1).q[0])
            gains = [config.gains(i) for i in SERVO_IDS]
            n = 2000
            cpu0, wall0 = time.thread_time(), time.perf_counter()
            for _ in range(n):
                entries = [
                    (i, stream_entry(d, ig, p, int(g)))
                    for i, (d, ig, p), g in zip(SERVO_IDS, gains, goal, strict=True)
                ]
                robot.bus.sync_write(MX28.STREAM_START, MX28.STREAM_LENGTH, entries)
                time.sleep(0.0002)  # let the emulator drain the pty between writes
            cpu = (time.thread_time() - cpu0) / n * 1e6
            wall = ((time.perf_counter() - wall0) / n - 0.0002) * 1e6
            print(
                f"20-servo SYNC_WRITE built and sent: {cpu:.1f} µs CPU (≈{wall:.0f} µs wall) "
                f"-> CPU / 500 µs target = {cpu / 500:.3f}"
            )
        finally:
            robot.close()
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(5)
    return 0


if __name__ == "__main__":
    sys.exit(main())
