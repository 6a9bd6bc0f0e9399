"""What every twin policy is: given an observation, a chunk of CHUNK goal-position actions."""

from __future__ import annotations

import abc

import numpy as np

from cerevla_data.runtime.observation import RobotObs

CHUNK = 50  # actions per chunk, as the paper's VLAs
REPLAN_EVERY = 5  # R: ticks between nominal queries (the paper's replan interval)


class ChunkPolicy(abc.ABC):
    """A `cerevla_data.runtime.tick.ChunkSource` on the twin."""

    name: str
    replan_every: int  # R: ticks between chunks (1 = closed loop)

    def reset(self, seed: int) -> None:
        """Start a new episode (re-seed any noise)."""

    def observe(self, obs: RobotObs) -> None:
        """This tick's observation, every tick (`TickStep.decide`), whether or not a chunk is due."""

    @abc.abstractmethod
    def chunk(self, obs: RobotObs) -> np.ndarray:
        """(CHUNK, 6) actions in follower units, the first one for this tick."""
