"""Scripted nominal "VLA" stand-in: good but imperfect in the ways a frozen VLA is.

It plans from what the robot perceives (`RobotObs.env_state`, `held`), never from the twin's
true state, and degrades it further:
- a stale, noisy estimate: the perceived position from `lag` ticks ago, plus a per-episode bias
  and fresh noise at every replan (a perception error that persists);
- its 50-action chunks run open loop and it replans only every R = 5 ticks.
`imperfection` scales the bias and noise together (0 = the perception as is); it is seeded by
the episode seed, so an episode is reproducible. While the object is unseen (NaN) it keeps its
last estimate.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from cerevla_data.execution.observation import RobotObs
from cerevla_data.sim.policies.base import REPLAN_EVERY, ChunkPolicy
from cerevla_data.sim.policies.planner import Planner, PlannerConfig
from cerevla_data.sim.twin import Twin


@dataclass(frozen=True)
class NominalConfig:
    replan_every: int = REPLAN_EVERY
    imperfection: float = 1.0
    bias_std: float = 0.010  # m, per episode, x and y
    noise_std: float = 0.004  # m, per replan, x and y
    lag: int = 6  # ticks of staleness of the object estimate


class ScriptedNominal(ChunkPolicy):
    name = "scripted"

    def __init__(self, twin: Twin, cfg: NominalConfig = NominalConfig(), planner: PlannerConfig = PlannerConfig()):
        self.cfg = cfg
        self.replan_every = cfg.replan_every
        self.planner = Planner(twin, planner)
        self.reset(0)

    def reset(self, seed: int) -> None:
        self.planner.reset()
        # A stream of its own: the nominal's noise must not depend on how the twin was seeded.
        self.rng = np.random.default_rng([seed, 0x4E4F4D])
        self.bias = np.zeros(3)
        self.bias[:2] = self.rng.normal(0.0, self.cfg.bias_std * self.cfg.imperfection, 2)
        self.history: deque[np.ndarray] = deque(maxlen=self.cfg.lag + 1)

    def estimate(self, obs: RobotObs) -> np.ndarray:
        seen = obs.env_state[:3]
        if np.all(np.isfinite(seen)) or not self.history:
            self.history.append(seen.copy())
        else:  # unseen this tick: the last estimate stands in
            self.history.append(self.history[-1].copy())
        noise = np.zeros(3)
        noise[:2] = self.rng.normal(0.0, self.cfg.noise_std * self.cfg.imperfection, 2)
        return self.history[0] + self.bias + noise

    def chunk(self, obs: RobotObs) -> np.ndarray:
        return self.planner.chunk(obs.state, obs.eef_pos, obs.env_state[3:6], self.estimate(obs), bool(obs.held))
