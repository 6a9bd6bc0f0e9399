"""What the robot knows at a tick, on the twin and on the real arm alike."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class RobotObs:
    """One observation: joints (every robot), the grasp point from forward kinematics, and what
    perception says about the object. Truth from the simulator lives only in `sim`, which is read
    by the privileged expert and by stand-ins that say so, never by the evidence or FRR."""

    state: np.ndarray  # (6,) present joint positions, follower units
    raw: dict[str, Any]  # LeRobot-style observation (`<motor>.pos` floats, camera frames)
    eef_pos: np.ndarray | None = None  # (3,) grasp point, m (forward kinematics)
    env_state: np.ndarray | None = None  # (6,) object xyz (NaN where unseen) + goal xyz, m
    stage: int | None = None  # index into cerevla_data.tables.STAGES, from perception
    held: bool | None = None  # the object is between the jaws, from perception
    perception: np.ndarray | None = None  # (9,) perception features (cerevla_data.perception)
    sim: Any = field(default=None, repr=False)  # the twin's true Observation (privileged)
    # Perception's word the run must hear (a camera no longer agrees with its calibration: the
    # object is then unknown, fail-closed); None while all is well.
    notice: str | None = None


def perceived(o, estimator, est, images: dict | None = None, notice: str | None = None) -> RobotObs:
    """The RobotObs of an estimate (an `OrangeEstimate` of `estimator`) at a simulator's
    `Observation` `o` (the twin's truth rides along in `sim`)."""
    return RobotObs(o.joints.copy(), {**o.as_dict(), **(images or {})}, o.eef_pos.copy(), estimator.env_state(est),
                    estimator.stage(est), est.held, est.features(), o, notice)
