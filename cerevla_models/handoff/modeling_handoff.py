"""FutureRTC's handoff predictor: two small MLPs (2 x 128, SiLU, as the original's
`FullStateResidualMLP`) on standardized `handoff_inputs`.

- robot head: the residual of the state at the handoff from the proxy (`proxy_state`: the last
  committed goal, or the integrated OSC deltas), and the change of the grasp point since the
  stale observation;
- object head: the change of the perceived object since the stale observation.
Targets are divided by one spread per group (`state_groups`, grasp point, object), as the
original divides by one std per position / rotation / gripper group.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from cerevla_models.handoff.configuration_handoff import HandoffConfig
from cerevla_models.pretrained import PretrainedModel

STAT_KEYS = ("robot_mean", "robot_std", "object_mean", "object_std", "target_scale", "target_low", "target_high")


def mlp(inputs: int, hidden: int, layers: int, outputs: int) -> nn.Sequential:
    parts: list[nn.Module] = []
    for i in range(layers):
        parts += [nn.Linear(inputs if i == 0 else hidden, hidden), nn.SiLU()]
    return nn.Sequential(*parts, nn.Linear(hidden, outputs))


class HandoffModel(PretrainedModel, nn.Module):
    config_class = HandoffConfig
    stat_keys = STAT_KEYS

    def __init__(self, cfg: HandoffConfig):
        super().__init__()
        self.cfg = cfg
        self.stats: dict[str, np.ndarray] = {}  # the standardization (`normalization.json`)
        self.robot = mlp(cfg.robot_features, cfg.hidden, cfg.layers, cfg.state_dim + 3)
        self.object = mlp(cfg.object_features, cfg.hidden, cfg.layers, 3)

    def forward(self, robot: torch.Tensor, objects: torch.Tensor) -> torch.Tensor:
        """Standardized features -> scaled (state residual, grasp-point change, object change)."""
        return torch.cat([self.robot(robot), self.object(objects)], dim=-1)

    def set_stats(self, stats) -> None:
        self.stats = {k: np.asarray(stats[k], dtype=np.float64) for k in self.stat_keys}

    def get_stats(self):
        return self.stats
