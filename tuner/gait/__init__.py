"""The thesis' ZMP walking controller as pure numpy: parameters in, a :class:`Gait` out.

``GaitParams`` → footsteps (§3.1) → preview CoM (§2.2) → DS/SS timing (§3.4) → swing path (§2.3)
→ leg IK (§3.2) with the knee/body-pitch controllers (§3.3), driven by the step manager
(:class:`Walker`, §3.4). :func:`plan` is the finite walk of that same machinery.
"""

from tuner.gait.params import GaitParams
from tuner.gait.preview import preview_gains
from tuner.gait.trajectory import Gait, ReachViolation
from tuner.gait.walker import Frame, StepChunk, Walker, plan

__all__ = ["Frame", "Gait", "GaitParams", "ReachViolation", "StepChunk", "Walker", "plan", "preview_gains"]
