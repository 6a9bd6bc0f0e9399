"""Scripted nominal "VLA" stand-in: good but imperfect in the ways a frozen VLA is.

It plans from what the robot perceives (`RobotObs.env_state`, `held`), never from the twin's
true state, and degrades it further:
- a stale, noisy estimate: the perceived position from `lag` ticks before the observation it
  plans from, plus a per-episode bias and fresh noise at every replan (a perception error that
  persists). The staleness is counted in ticks, not in calls: the tick step shows it every
  observation (`observe`), so replanning more or less often does not change how old it is;
- its 50-action chunks run open loop and it replans only every R = 5 ticks.
`imperfection` scales the bias and noise together (0 = the perception as is); it is seeded by
the episode seed, so an episode is reproducible. While the object is unseen (NaN) it keeps its
last estimate.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from cerevla_data.runtime.observation import RobotObs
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


class StaleEstimate:
    """The perceived object position `lag` ticks before a given observation.

    `observe` is called once per tick with that tick's observation (`TickStep.decide`); `at(obs)`
    finds `obs` among them (a delayed query plans from an older observation, so its estimate is
    older too) or takes it as the newest (the tick's own observation before `decide` sees it, or
    a predicted one), and returns the position seen `lag` ticks earlier: the oldest one kept
    early in an episode, `obs`'s own before any tick was observed. While the object is unseen
    (NaN) the last position seen stands in.
    """

    def __init__(self, lag: int, max_delay: int = REPLAN_EVERY):
        self.lag = int(lag)
        self._seen: deque[tuple[RobotObs, np.ndarray]] = deque(maxlen=self.lag + max_delay + 1)

    def clear(self) -> None:
        self._seen.clear()

    def _position(self, obs: RobotObs) -> np.ndarray:
        p = np.array(obs.env_state[:3], dtype=np.float64)
        return p if np.all(np.isfinite(p)) or not self._seen else self._seen[-1][1]

    def observe(self, obs: RobotObs) -> None:
        self._seen.append((obs, self._position(obs)))

    def at(self, obs: RobotObs) -> np.ndarray:
        if not self._seen:
            return self._position(obs)
        now = next((i for i in range(len(self._seen) - 1, -1, -1) if self._seen[i][0] is obs), len(self._seen))
        return self._seen[max(now - self.lag, 0)][1].copy()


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
        self.stale = StaleEstimate(self.cfg.lag)

    def observe(self, obs: RobotObs) -> None:
        self.stale.observe(obs)

    def estimate(self, obs: RobotObs) -> np.ndarray:
        noise = np.zeros(3)
        noise[:2] = self.rng.normal(0.0, self.cfg.noise_std * self.cfg.imperfection, 2)
        return self.stale.at(obs) + self.bias + noise

    def chunk(self, obs: RobotObs) -> np.ndarray:
        return self.planner.chunk(obs.state, obs.eef_pos, obs.env_state[3:6], self.estimate(obs), bool(obs.held))
