"""DARwIn-OP gait tuner: the thesis' ZMP walking controller, a MuJoCo verdict, a browser tuner."""

import os

# Every matrix product of the tuner is small (the preview law's blocks, 6 × 6 solves), so OpenBLAS's
# threads buy nothing and, on a small machine whose cores the simulation's processes keep busy, spin
# against them: a plan took twice as long at load 7 (benchmarks/bench_plan.py). Set before numpy
# loads OpenBLAS, so it holds where tuner is imported first (the CLI, the web server's children, the
# optimiser's workers); a value the user set wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from tuner.errors import TunerError

__all__ = ["TunerError"]
__version__ = "0.1.0"
