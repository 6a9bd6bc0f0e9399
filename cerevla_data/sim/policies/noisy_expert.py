"""The twin's stand-in for FRR, `NoisyExpertResidual` (residual spec `noisy_expert`).

It is honest about what it is: the privileged expert's correction (expert action - nominal
action) plus a seeded per-episode bias and per-tick noise, so some corrections help and some
harm. It reads the twin's true state through the expert, so every dataset and table that uses
it names it (`stand_in = True`). The learned FRR (`frr:DIR`) implements the same
`cerevla_data.runtime.tick.ResidualSource` protocol.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from cerevla_data.runtime.observation import RobotObs
from cerevla_data.sim.policies import Expert


@dataclass(frozen=True)
class NoisyExpertConfig:
    bias_std: float = 0.5  # follower units, per episode and joint
    noise_std: float = 0.5  # follower units, per tick and joint
    max_delta: float = 15.0  # residual clip, follower units
    alpha: float = 0.7  # the fixed modulation this stand-in reports (no learned alpha head)


class NoisyExpertResidual:
    name = "noisy_expert"
    spec = "noisy_expert"
    stand_in = True

    def __init__(self, expert: Expert, cfg: NoisyExpertConfig | None = None):
        # Noise is in the expert's action units: a backend's expert may carry its own scale.
        self.expert = expert
        self.cfg = cfg or getattr(expert, "stand_in", NoisyExpertConfig())
        self.reset(0)

    def describe(self) -> dict:
        return {"source": self.spec, "stand_in": True, "params": asdict(self.cfg)}

    def reset(self, seed: int) -> None:
        self.rng = np.random.default_rng([seed, 0x524553])
        self.bias = None  # drawn at the first proposal, in the action's dimension (the stream order is unchanged)

    def propose(self, obs: RobotObs, chunk: np.ndarray, plan_age: int) -> tuple[np.ndarray, float]:
        correction = self.expert.chunk(obs)[0] - chunk[plan_age]
        c, dim = self.cfg, len(correction)
        if self.bias is None:
            self.bias = self.rng.normal(0.0, c.bias_std, dim)
        delta = np.clip(correction, -c.max_delta, c.max_delta) + self.bias + self.rng.normal(0.0, c.noise_std, dim)
        return delta, c.alpha
