"""Privileged expert: true orange position, closed loop (replans every tick)."""

from __future__ import annotations

import numpy as np

from cerevla_data.sim.policies.base import ChunkPolicy
from cerevla_data.sim.policies.planner import Planner, PlannerConfig
from cerevla_data.sim.twin import Observation, Twin


class Expert(ChunkPolicy):
    replan_every = 1

    def __init__(self, twin: Twin, cfg: PlannerConfig = PlannerConfig()):
        self.planner = Planner(twin, cfg)

    def reset(self, seed: int) -> None:
        self.planner.reset()

    def plan(self, obs: Observation) -> np.ndarray:
        return self.planner.chunk(obs, obs.env_state[:3], obs.grasped)
