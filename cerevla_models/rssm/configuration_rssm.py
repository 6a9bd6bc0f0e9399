"""RSSM configuration (a typed dataclass stored as `config.json` next to the weights)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from cerevla_data.sim.policies.base import REPLAN_EVERY
from cerevla_models.perception import VisualContext
from cerevla_models.pretrained import PretrainedConfig, TrainConfig


@dataclass
class RSSMConfig(VisualContext, PretrainedConfig):
    type: ClassVar[str] = "rssm"
    title: ClassVar[str] = "RSSM"
    # -- shapes (set from the frames table at training time) -------------------------------
    action_dim: int = 6  # SO-101: 5 arm joints + gripper, follower units
    robot_dim: int = 9  # robot state: joint positions (6) + grasp point (3, m)
    relation_dim: int = 7  # dr_t predicted (eq:h1_score), metres; r_t itself is never an input
    plan_window: int = 5  # nominal-plan window (nominal_chunk[:5], else a_N repeated)
    replan_every: int = REPLAN_EVERY  # R: plan phase = plan_age mod R (one-hot), age = plan_age / (R - 1)
    n_tasks: int = 1
    visual_dim: int = 0  # visual context width: 9 for the `perception` column, 0 without it
    visual_column: str | None = None  # frames column / tick field read as visual context
    # -- network ---------------------------------------------------------------------------
    embed_dim: int = 64  # e_t = E(x_t)
    hidden_dim: int = 128  # GRU belief h_t
    latent_dim: int = 16  # z_t, diagonal Gaussian
    mlp_dim: int = 128
    min_std: float = 0.1
    # -- losses ----------------------------------------------------------------------------
    free_nats: float = 1.0  # KL per tick is clamped from below at this value
    kl_beta: float = 1.0
    recon_weight: float = 1.0
    robot_change_weight: float = 1.0
    relation_change_weight: float = 2.0
    predicate_weight: float = 0.1  # stage (3-way CE) and grasp (BCE)
    grasp_distance: float = 0.03  # m: grasp := stage == place and |obj - eef| < this
    # -- inference -------------------------------------------------------------------------
    n_samples: int = 4  # shared prior-noise samples per tick, both branches
    noise_seed: int = 0  # the fixed prior-noise draws stored in the checkpoint

    @property
    def phase_dim(self) -> int:
        return self.replan_every

    @property
    def raw_continuous_dim(self) -> int:
        """Continuous part of the raw x_t: robot state, a_prev, a_N, plan window, visual."""
        return self.robot_dim + self.action_dim * (2 + self.plan_window) + self.visual_dim

    @property
    def continuous_dim(self) -> int:
        """Normalized part of x_t as the encoder reads it: the raw one plus the derived visual inputs."""
        return self.raw_continuous_dim + self.visual_features - self.visual_dim

    @property
    def raw_obs_dim(self) -> int:
        """Raw x_t as built from a row (`modeling_rssm.observation`)."""
        return self.raw_continuous_dim + 1 + self.phase_dim + self.n_tasks

    @property
    def obs_dim(self) -> int:
        """x_t as the encoder reads it (`RSSMModel.expand`)."""
        return self.continuous_dim + 1 + self.phase_dim + self.n_tasks

    @property
    def action_feat_dim(self) -> int:
        return 2 * self.action_dim  # normalized target and normalized increment (a - q)


@dataclass
class RSSMTrainConfig(TrainConfig):
    steps: int = 1500
    batch_size: int = 32  # windows per step
    window: int = 32  # ticks per window (truncated BPTT; the belief starts at 0 in each window)
    weight_decay: float = 1e-5
    grad_clip: float = 10.0
