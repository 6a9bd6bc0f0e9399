"""Residual sources: what proposes the correction delta to the nominal action.

Until FRR is trained (cerevla_models), the twin uses `NoisyExpertResidual`, which is honest
about what it is: the privileged expert's correction (expert action - nominal action) plus a
seeded per-episode bias and per-tick noise, so some corrections help and some harm.
FRR implements the same `ResidualSource` interface.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from cerevla_data.sim.twin import Observation


class ResidualSource(Protocol):
    def reset(self, seed: int) -> None: ...

    def propose(self, obs: Observation, nominal_chunk: np.ndarray, plan_age: int, expert_chunk: np.ndarray) -> tuple[np.ndarray, float]:
        """(delta for this tick's action, shape (6,), alpha in [0, 1]) in follower units."""


@dataclass
class NoisyExpertResidual:
    bias_std: float = 0.5  # follower units, per episode and joint
    noise_std: float = 0.5  # follower units, per tick and joint
    max_delta: float = 15.0  # residual clip, follower units
    alpha: float = 0.7  # the fixed modulation this stand-in reports (no learned alpha head)

    def reset(self, seed: int) -> None:
        self.rng = np.random.default_rng([seed, 0x524553])
        self.bias = self.rng.normal(0.0, self.bias_std, 6)

    def propose(self, obs: Observation, nominal_chunk: np.ndarray, plan_age: int, expert_chunk: np.ndarray) -> tuple[np.ndarray, float]:
        correction = expert_chunk[0] - nominal_chunk[plan_age]
        delta = np.clip(correction, -self.max_delta, self.max_delta) + self.bias + self.rng.normal(0.0, self.noise_std, 6)
        return delta, self.alpha
