"""MuJoCo simulation of a gait: the only package that touches ``MjModel``/``MjData`` (DESIGN.md §1, §5)."""

from tuner.sim.metrics import Verdict
from tuner.sim.model import ModelVariant, Push, body_geometry, load_model
from tuner.sim.robustness import RobustnessReport, evaluate_robustness, perturbation_set
from tuner.sim.run import BodyPoses, SimResult, kinematic_playback, simulate

__all__ = [
    "BodyPoses",
    "ModelVariant",
    "Push",
    "RobustnessReport",
    "SimResult",
    "Verdict",
    "body_geometry",
    "evaluate_robustness",
    "kinematic_playback",
    "load_model",
    "perturbation_set",
    "simulate",
]
