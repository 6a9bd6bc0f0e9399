"""Configuration of FutureRTC's handoff predictor (a typed dataclass, `config.json`)."""

from __future__ import annotations

from dataclasses import dataclass

from cerevla_data.sim.policies.base import REPLAN_EVERY


@dataclass(frozen=True)
class HandoffConfig:
    joints: int = 6
    max_delay: int = REPLAN_EVERY  # delays 1..max_delay (R of the twin's nominal)
    hidden: int = 128  # FutureRTC's corrector: 2 x 128 SiLU
    layers: int = 2

    @property
    def robot_features(self) -> int:
        """state, committed goals relative to it (max_delay x J), mask, proxy - state, delay."""
        return self.joints * (2 + self.max_delay) + self.max_delay + 1

    @property
    def object_features(self) -> int:
        return self.robot_features + 3 + 1  # + object - grasp point, stage is place
