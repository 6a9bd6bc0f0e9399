"""Privileged expert: the twin's true state (`RobotObs.sim`), closed loop (replans every tick)."""

from __future__ import annotations

import numpy as np

from cerevla_data.runtime.observation import RobotObs
from cerevla_data.sim.policies.base import ChunkPolicy
from cerevla_data.sim.policies.planner import Planner, PlannerConfig
from cerevla_data.sim.twin import Twin


class Expert(ChunkPolicy):
    name = "expert"
    replan_every = 1

    def __init__(self, twin: Twin, cfg: PlannerConfig = PlannerConfig()):
        self.planner = Planner(twin, cfg)
        self._last: tuple[object, np.ndarray] | None = None

    def reset(self, seed: int) -> None:
        self.planner.reset()
        self._last = None

    def chunk(self, obs: RobotObs) -> np.ndarray:
        """The expert's chunk for the twin's true state. The recorder and a stand-in residual ask
        for the same tick's chunk: it is planned once per true observation."""
        truth = obs.sim
        if truth is None:
            raise RuntimeError("the expert reads the twin's true state; this observation has none")
        if self._last is None or self._last[0] is not truth:
            orange = truth.env_state[:3]
            self._last = (truth, self.planner.chunk(truth.joints, truth.eef_pos, truth.env_state[3:6], orange, truth.grasped))
        return self._last[1]
