"""Configuration of FutureRTC's handoff predictor (a typed dataclass, `config.json`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from cerevla_data.sim.policies.base import REPLAN_EVERY
from cerevla_data.sim.units import ROBOT_TYPE
from cerevla_models.pretrained import PretrainedConfig


@dataclass(frozen=True)
class HandoffConfig(PretrainedConfig):
    type: ClassVar[str] = "handoff"
    state_dim: int = 6  # the SO-101's joints; LIBERO: EEF position, axis-angle, fingers (8)
    action_dim: int = 6  # goal positions; LIBERO: OSC deltas + gripper (7)
    delta_actions: bool = False  # the actions are increments (OSC), not goal positions
    robot_type: str = ROBOT_TYPE  # of the frames it was trained on (checked against the task)
    max_delay: int = REPLAN_EVERY  # delays 1..max_delay (R of the twin's nominal)
    hidden: int = 128  # FutureRTC's corrector: 2 x 128 SiLU
    layers: int = 2

    @property
    def robot_features(self) -> int:
        """state, committed actions (max_delay x A), mask, proxy - state, delay."""
        return 2 * self.state_dim + self.max_delay * (self.action_dim + 1) + 1

    @property
    def object_features(self) -> int:
        return self.robot_features + 3 + 1  # + object - grasp point, stage is place
