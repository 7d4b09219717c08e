"""DARwIn-OP gait tuner: the thesis' ZMP walking controller, a MuJoCo verdict, a browser tuner."""

from tuner.errors import TunerError

__all__ = ["TunerError"]
__version__ = "0.1.0"
