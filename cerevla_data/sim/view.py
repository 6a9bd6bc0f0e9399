"""The robot's view of the twin: what an SO-101 with its cameras would know at a tick.

Joints and the grasp point (forward kinematics) are what the arm has. The object comes from the
perception source: `truth` (the simulator's object position and grasp contact, a privileged
stand-in that every table using it names) or the orange estimator on rendered camera frames.
The twin's true observation rides along in `RobotObs.sim` for the expert and named stand-ins.
"""

from __future__ import annotations

from cerevla_data.execution.observation import RobotObs
from cerevla_data.sim.twin import Observation

PERCEPTION_SOURCES = ("truth",)


class TwinView:
    """`view(observation) -> RobotObs` for one perception source."""

    def __init__(self, source: str = "truth"):
        if source not in PERCEPTION_SOURCES:
            raise ValueError(f"unknown perception source {source!r}; known: {', '.join(PERCEPTION_SOURCES)}")
        self.source = source

    def reset(self, seed: int) -> None:
        """Start an episode (a perception source may keep state across ticks)."""

    def __call__(self, o: Observation) -> RobotObs:
        return RobotObs(o.joints.copy(), o.as_dict(), o.eef_pos.copy(), o.env_state.copy(), int(o.stage),
                        bool(o.grasped), None, o)
