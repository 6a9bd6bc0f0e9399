"""VLA-Corrector's dynamics model f(z_t, a_t) -> dz (the change k ticks later), as the original's
per-token residual MLP (`SiglipResidualMLP`) on a single low-dimensional token: the action is
embedded and concatenated to the token, projected, passed through pre-norm residual blocks
(LayerNorm -> Linear -> SiLU -> Linear, plus the input), normalized and projected out.

The action enters as the command's increment u (`command_increments`), the units a policy's
normalized action lives in. Inputs and output are standardized with the training statistics
(`normalization.json`): z and u by their mean and spread, dz by its spread (`dz_scale`), the
units the cosine is taken in.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from cerevla_models.dynamics.configuration_dynamics import DynamicsConfig
from cerevla_models.pretrained import PretrainedModel

STAT_KEYS = ("z_mean", "z_std", "u_mean", "u_std", "dz_scale")


def command_increments(action: np.ndarray, command: np.ndarray, delta_actions: bool) -> np.ndarray:
    """f's action input u: the action minus the command in force before it (goal positions), or
    the action itself where actions are increments already (LIBERO's OSC deltas)."""
    return np.asarray(action, np.float64) if delta_actions else np.asarray(action, np.float64) - command


class _Block(nn.Module):
    def __init__(self, width: int):
        super().__init__()
        self.norm, self.fc1, self.fc2 = nn.LayerNorm(width), nn.Linear(width, width), nn.Linear(width, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.fc2(nn.functional.silu(self.fc1(self.norm(x))))


class DynamicsModel(PretrainedModel, nn.Module):
    config_class = DynamicsConfig
    stat_keys = STAT_KEYS

    def __init__(self, cfg: DynamicsConfig):
        super().__init__()
        self.cfg = cfg
        self.stats: dict[str, np.ndarray] = {}  # the standardization (`normalization.json`)
        self.action_proj = nn.Linear(cfg.action_dim, cfg.action_embed_dim)
        self.in_proj = nn.Linear(cfg.z_dim + cfg.action_embed_dim, cfg.width)
        self.blocks = nn.ModuleList([_Block(cfg.width) for _ in range(cfg.blocks)])
        self.out_norm = nn.LayerNorm(cfg.width)
        self.out_proj = nn.Linear(cfg.width, cfg.z_dim)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Standardized z (B, z_dim) and u (B, action_dim) -> dz / dz_scale (B, z_dim)."""
        x = self.in_proj(torch.cat([z, self.action_proj(a)], dim=-1))
        for block in self.blocks:
            x = block(x)
        return self.out_proj(self.out_norm(x))

    def set_stats(self, stats) -> None:
        self.stats = {k: np.asarray(stats[k], dtype=np.float64) for k in self.stat_keys}

    def get_stats(self):
        return self.stats


def cosine_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    return 1.0 - nn.functional.cosine_similarity(pred, target, dim=-1).mean()
