"""Rewrite the ``walk_ready`` keyframe of darwin_op.xml as the default gait's first pose.

Run after the default ``GaitParams`` change (``tests/test_model.py`` fails until then):
``PYTHONPATH=. python tuner/models/darwin_op/update_walk_ready.py``. The pose is
``tuner.gait.plan(GaitParams()).q[0]`` placed by ``tuner.sim.model.standing_qpos`` (soles flat on the
floor, their midpoint at the origin); values are written with 6 decimals.
"""

from __future__ import annotations

import re

import numpy as np

from tuner.gait import GaitParams, plan
from tuner.sim.model import ROBOT_XML, load_model, standing_qpos

_KEY = re.compile(r'(<key name="walk_ready"\s+qpos=")[^"]*("\s+ctrl=")[^"]*(")')


def _numbers(values: np.ndarray) -> str:
    return " ".join(f"{v + 0.0:.6g}" for v in np.round(values, 6))


def main() -> None:
    q = plan(GaitParams()).q[0]
    qpos = standing_qpos(load_model(), q)
    text = ROBOT_XML.read_text()
    text, count = _KEY.subn(lambda m: f"{m[1]}{_numbers(qpos)}{m[2]}{_numbers(q)}{m[3]}", text)
    if count != 1:
        raise SystemExit(f"expected one walk_ready keyframe in {ROBOT_XML}, found {count}")
    ROBOT_XML.write_text(text)
    print(f"walk_ready updated in {ROBOT_XML}: torso {np.round(qpos[:3], 4)} m, ctrl {np.round(q, 4)} rad")


if __name__ == "__main__":
    main()
