"""The RSSM behind H1 (paper, "Task Relations and One-Step Consequences").

x_t = [robot state (joints, grasp point), previous executed action, nominal action a_N,
nominal-plan window, visual context, plan age, plan phase (one-hot), task code (one-hot)]. The
visual context is the perception vector (cerevla_models/perception.py) plus the inputs derived
from it (the orange relative to the grasp point), in place of the true relation r_t: nothing
x_t holds is simulator truth. r_t is a training target only (its change), never an input.
e_t = E(x_t); posterior q(z | h, e) and prior p(z | h) are diagonal Gaussians; the belief
advances as h_{t+1} = GRU([e_t, z_t, a_t], h_t) (eq:belief; filtering uses z_t = mu_q).
For a candidate action a the one-step consequence is decoded from the imagined next belief:
h' = GRU([e_t, z_t, a], h_t), z' ~ p(z | h'), heads(h', z') -> (robot-state change, relation
change). H1 evaluates a_N and a_S from the same h_t, e_t, z_t with the same fixed prior-noise
draws, and averages the relation changes in metres. The imagined h' of the branch that is then
executed is the filtered belief h_{t+1} itself (same GRU input), so a tick whose executed action
is a_N or a_S needs no further GRU step (`tick` / `advance`, what `cerevla-models export` traces).

Normalization statistics travel in `normalization.json`, weights (and the fixed noise draws)
in `model.safetensors`, the config in `config.json`: no pickle.
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from cerevla_data.errors import InputError
from cerevla_models.perception import derived_features
from cerevla_models.pretrained import PretrainedModel
from cerevla_models.rssm.configuration_rssm import RSSMConfig

STAT_KEYS = ("obs_mean", "obs_std", "act_mean", "act_std", "inc_mean", "inc_std",
             "drobot_mean", "drobot_std", "drel_mean", "drel_std")


# ---------------------------------------------------------------------------------------------
# x_t in numpy (shared by training, the batch provider and the per-tick provider)

def plan_window(a_nominal: np.ndarray, chunk: np.ndarray | None, cfg: RSSMConfig) -> np.ndarray:
    """(n, W * action_dim): nominal_chunk[:W] if given (shorter rows padded with their last action), else a_N repeated."""
    n, d = a_nominal.shape
    if chunk is None:
        return np.tile(a_nominal, (1, cfg.plan_window))
    chunk = np.asarray(chunk, np.float64).reshape(n, -1, d)
    if chunk.shape[1] >= cfg.plan_window:
        return chunk[:, : cfg.plan_window].reshape(n, -1)
    pad = np.repeat(chunk[:, -1:], cfg.plan_window - chunk.shape[1], axis=1)
    return np.concatenate([chunk, pad], axis=1).reshape(n, -1)


def observation(cfg: RSSMConfig, state, eef_pos, a_prev, a_nominal, plan, plan_age, task_index,
                visual=None) -> np.ndarray:
    """Raw x_t (n, raw_obs_dim) float64: continuous block (normalized later) + age + phase + task;
    the model adds the inputs derived from the perception vector itself (`RSSMModel.expand`)."""
    n = len(state)
    parts = [state, eef_pos, a_prev, a_nominal, plan]
    if cfg.visual_dim:
        if visual is None:
            raise InputError(None, f"this RSSM reads the visual context {cfg.visual_column!r} ({cfg.visual_dim} values)")
        parts.append(np.asarray(visual, np.float64).reshape(n, cfg.visual_dim))
    age = np.asarray(plan_age, np.float64).reshape(n, 1)
    phase = np.zeros((n, cfg.phase_dim))
    phase[np.arange(n), np.mod(age[:, 0].astype(np.int64), cfg.phase_dim)] = 1.0
    task = np.zeros((n, cfg.n_tasks))
    task[np.arange(n), np.clip(np.asarray(task_index, np.int64), 0, cfg.n_tasks - 1)] = 1.0
    return np.concatenate([*[np.asarray(p, np.float64) for p in parts], age / max(cfg.replan_every - 1, 1), phase, task], axis=1)


def expand(cfg: RSSMConfig, obs: torch.Tensor) -> torch.Tensor:
    """Raw x_t (..., raw_obs_dim) -> (..., obs_dim): with a perception vector, the inputs derived
    from it and the grasp point (cerevla_models/perception.py) follow it. Inside the model, so
    the exported graph computes them too."""
    if not cfg.perception:
        return obs
    k = cfg.raw_continuous_dim
    eef = obs[..., cfg.robot_dim - 3 : cfg.robot_dim]
    derived = derived_features(obs[..., k - cfg.visual_dim : k], eef)
    return torch.cat([obs[..., :k], derived, obs[..., k:]], dim=-1)


# ---------------------------------------------------------------------------------------------

def _mlp(d_in: int, d_hidden: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, d_hidden), nn.SiLU(), nn.Linear(d_hidden, d_hidden), nn.SiLU(), nn.Linear(d_hidden, d_out))


class RSSMModel(PretrainedModel, nn.Module):
    config_class = RSSMConfig
    stat_keys = STAT_KEYS
    def __init__(self, cfg: RSSMConfig):
        super().__init__()
        self.cfg = cfg
        c = cfg
        self.encoder = _mlp(c.obs_dim, c.mlp_dim, c.embed_dim)
        self.gru = nn.GRUCell(c.embed_dim + c.latent_dim + c.action_feat_dim, c.hidden_dim)
        self.posterior = _mlp(c.hidden_dim + c.embed_dim, c.mlp_dim, 2 * c.latent_dim)
        self.prior = _mlp(c.hidden_dim, c.mlp_dim, 2 * c.latent_dim)
        self.decoder = _mlp(c.hidden_dim + c.latent_dim, c.mlp_dim, c.continuous_dim)
        self.change = _mlp(c.hidden_dim + c.latent_dim, c.mlp_dim, c.robot_dim + c.relation_dim)
        self.predicates = _mlp(c.hidden_dim + c.latent_dim, c.mlp_dim // 2, 3 + 1)  # stage logits, grasp logit
        g = torch.Generator().manual_seed(c.noise_seed)
        self.register_buffer("noise", torch.randn(c.n_samples, c.latent_dim, generator=g))
        self.stats: dict[str, torch.Tensor] = {}

    # -- normalization ------------------------------------------------------------------------
    def set_stats(self, stats: Mapping[str, np.ndarray]) -> None:
        self.stats = {k: torch.as_tensor(np.asarray(stats[k], np.float32)) for k in STAT_KEYS}

    def get_stats(self) -> Mapping[str, torch.Tensor]:
        return self.stats

    def norm_obs(self, obs: torch.Tensor) -> torch.Tensor:
        """Raw x_t -> the encoder's input: derived inputs added, continuous block normalized."""
        obs = expand(self.cfg, obs)
        k = self.cfg.continuous_dim
        s = self.stats
        return torch.cat([(obs[..., :k] - s["obs_mean"]) / s["obs_std"], obs[..., k:]], dim=-1)

    def action_features(self, action: torch.Tensor, joints: torch.Tensor) -> torch.Tensor:
        s = self.stats
        return torch.cat([(action - s["act_mean"]) / s["act_std"], (action - joints - s["inc_mean"]) / s["inc_std"]], dim=-1)

    # -- pieces ---------------------------------------------------------------------------------
    def _gauss(self, out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mu, raw = out.chunk(2, dim=-1)
        return mu, F.softplus(raw) + self.cfg.min_std

    def post(self, h: torch.Tensor, e: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self._gauss(self.posterior(torch.cat([h, e], dim=-1)))

    def prior_dist(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self._gauss(self.prior(h))

    def step(self, h: torch.Tensor, e: torch.Tensor, z: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return self.gru(torch.cat([e, z, act], dim=-1), h)

    def initial(self, batch: int) -> torch.Tensor:
        return torch.zeros(batch, self.cfg.hidden_dim)

    # -- inference ------------------------------------------------------------------------------
    @torch.no_grad()
    def filter_and_predict(self, h: torch.Tensor, e: torch.Tensor, act_n: torch.Tensor, act_s: torch.Tensor):
        """One tick for a batch of beliefs: (z_bar, d_r^N, d_r^S, h'^N, h'^S) with d_r in metres.

        Both branches share h, e, z_bar and the fixed noise draws; the prediction is the mean of
        the denormalized relation changes over the draws. h'^B is the belief after action B.
        """
        b, k = h.shape[0], self.cfg.n_samples
        z_bar, _ = self.post(h, e)
        h2 = self.step(torch.cat([h, h]), torch.cat([e, e]), torch.cat([z_bar, z_bar]), torch.cat([act_n, act_s]))
        mu, std = self.prior_dist(h2)  # (2b, Z)
        z2 = mu[:, None] + std[:, None] * self.noise[None]  # (2b, k, Z)
        out = self.change(torch.cat([h2[:, None].expand(-1, k, -1), z2], dim=-1))
        rel = out[..., self.cfg.robot_dim :] * self.stats["drel_std"] + self.stats["drel_mean"]
        rel = rel.mean(dim=1)
        return z_bar, rel[:b], rel[b:], h2[:b], h2[b:]

    def tick(self, obs: torch.Tensor, h: torch.Tensor, q: torch.Tensor, a_n: torch.Tensor, a_s: torch.Tensor):
        """One scored tick from raw inputs: (e_t, z_t, d_r^N, d_r^S, h'^N, h'^S) for raw x_t `obs`,
        belief h_t, joints q_t and the two candidate actions (follower units)."""
        e = self.encoder(self.norm_obs(obs))
        return (e, *self.filter_and_predict(h, e, self.action_features(a_n, q), self.action_features(a_s, q)))

    def advance(self, h: torch.Tensor, e: torch.Tensor, z: torch.Tensor, q: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """h_{t+1} = GRU([e_t, z_t, a_t^exec], h_t) (eq:belief) for an executed action a (follower units)."""
        return self.step(h, e, z, self.action_features(a, q))


def row_observation(cfg: RSSMConfig, row: Mapping[str, Any], a_prev: np.ndarray | None) -> np.ndarray:
    """Raw x_t (1, raw_obs_dim) for one tick of the deploy loop (`row` as in H1Provider.relation_change_tick;
    a visual RSSM reads `row[cfg.visual_column]`, the perception vector the caller hands in)."""
    vec = lambda name: np.asarray(row[name], np.float64).reshape(1, -1)  # noqa: E731
    state = vec("state")
    a_nom = vec("action_nominal")
    chunk = vec("nominal_chunk") if row.get("nominal_chunk") is not None else None
    visual = vec(cfg.visual_column) if cfg.visual_dim and row.get(cfg.visual_column) is not None else None
    return observation(cfg, state, vec("eef_pos"), state if a_prev is None else a_prev.reshape(1, -1),
                       a_nom, plan_window(a_nom, chunk, cfg), [row.get("plan_age", 0) or 0], [row.get("task_index", 0) or 0],
                       visual)
