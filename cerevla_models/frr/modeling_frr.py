"""FRR network: context encoder, conditional flow-matching velocity field, auxiliary heads.

eq:flow_loss: R* = clip((A^E - Abar^N) / s_Delta, -1, 1), R_u = (1-u) eps + u R*,
L = MSE_M(v(R_u, u, c, m), R* - eps), M = chunk validity x correction supervision (`targets`),
plus a flow-velocity regulariser (`flow_losses`). The normalization stats and s_Delta are
buffers, so they travel inside `model.safetensors`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from cerevla_models.frr.configuration_frr import FRRConfig
from cerevla_models.frr.dataset import Context, FRRData, visual_block
from cerevla_models.pretrained import PretrainedModel

STATS = ("state_mean", "state_std", "delta_std", "action_mean", "action_std", "plan_rel_std",
         "visual_mean", "visual_std", "residual_scale")


def _mlp(d_in: int, d_hidden: int, d_out: int, zero_out: bool = False) -> nn.Sequential:
    out = nn.Linear(d_hidden, d_out)
    if zero_out:  # start at the "no change" output (zero velocity, a_ref = a_N)
        nn.init.zeros_(out.weight)
        nn.init.zeros_(out.bias)
    return nn.Sequential(nn.Linear(d_in, d_hidden), nn.GELU(), out)


class Encoded(NamedTuple):
    c: torch.Tensor  # (B, hidden) context embedding c_t
    rows: torch.Tensor  # (B, chunk, A + 1) per-row plan features (plan - s_t, validity) for the tokens


class MixerBlock(nn.Module):
    """MLP-Mixer block over tokens (groups of chunk rows) and channels, each half FiLM-conditioned.
    Tokens wider than their rows keep every residual value addressable: a flat MLP narrower than
    chunk x A cannot even pass its noise input through, which the velocity field needs.

    The FiLM parameters come in from the model (one product for every block and flow time), and
    the token mixing multiplies by its weights from the left, so a block has no transposes."""

    def __init__(self, width: int, n_tokens: int):
        super().__init__()
        self.width = width
        self.token_in = nn.Linear(n_tokens, n_tokens)
        self.token_out = nn.Linear(n_tokens, n_tokens)
        self.channel_mix = _mlp(width, 2 * width, width)

    def forward(self, x: torch.Tensor, film: torch.Tensor) -> torch.Tensor:
        """x (..., tokens, width); film (..., 1, 4 * width): scale and shift of each half."""
        scale_t, shift_t, scale_c, shift_c = film.chunk(4, dim=-1)
        h = F.layer_norm(x, (self.width,)) * scale_t + shift_t
        h = F.gelu(self.token_in.weight @ h + self.token_in.bias[:, None])
        x = x + self.token_out.weight @ h + self.token_out.bias[:, None]
        return x + self.channel_mix(F.layer_norm(x, (self.width,)) * scale_c + shift_c)


class FRRModel(PretrainedModel, nn.Module):
    config_class = FRRConfig
    weights_metadata = {"format": "cerevla.frr"}
    HEADS = ("ref", "alpha", "dynamics", "risk", "recovery", "progress", "value")
    INFERENCE_HEADS = ("ref", "alpha", "risk", "recovery")  # what propose reads

    def __init__(self, cfg: FRRConfig):
        super().__init__()
        self.cfg = cfg
        A, S, V = cfg.action_dim, cfg.state_dim, cfg.visual_features
        for name, dim in zip(STATS, (S, S, S, A, A, A, V, V, A)):
            init = torch.ones(dim) if name.endswith(("std", "scale")) else torch.zeros(dim)
            self.register_buffer(name, init)
        low, high = torch.tensor(cfg.action_low), torch.tensor(cfg.action_high)
        self.register_buffer("action_low", low, persistent=False)
        self.register_buffer("action_high", high, persistent=False)
        flat = cfg.chunk_len * A
        d_ctx = S * cfg.history + 2 * flat + A + cfg.n_tasks + 1 + V
        H, W = cfg.hidden_dim, cfg.flow_width
        self.encoder = nn.Sequential(nn.Linear(d_ctx, H), nn.GELU(), nn.Linear(H, H), nn.GELU(), nn.Linear(H, H), nn.LayerNorm(H))
        self.time_mlp = _mlp(cfg.time_embed_dim, H, H)
        self.mode_embed = nn.Embedding(2, H)
        g = cfg.rows_per_token
        if cfg.chunk_len % g:
            raise ValueError(f"chunk_len {cfg.chunk_len} is not a multiple of rows_per_token {g}")
        self.n_tokens = cfg.chunk_len // g
        self.flow_in = nn.Linear(g * (2 * A + 1), W)  # a token = g rows of (R_u, plan row features)
        self.token_embed = nn.Parameter(torch.randn(self.n_tokens, W) * 0.02)
        # FiLM of every block from the condition; starts at the identity (scale 1, shift 0)
        self.film = nn.Linear(H, cfg.flow_blocks * 4 * W)
        nn.init.zeros_(self.film.weight)
        nn.init.zeros_(self.film.bias)
        offset = torch.zeros(cfg.flow_blocks, 4, W)
        offset[:, 0::2] = 1.0  # the scales are 1 + (learned part)
        self.register_buffer("film_offset", offset.flatten(), persistent=False)
        self.blocks = nn.ModuleList(MixerBlock(W, self.n_tokens) for _ in range(cfg.flow_blocks))
        self.flow_out = nn.Sequential(nn.LayerNorm(W), nn.Linear(W, g * A))
        nn.init.zeros_(self.flow_out[1].weight)
        nn.init.zeros_(self.flow_out[1].bias)
        dims = {"ref": A, "dynamics": S}
        self.heads = nn.ModuleDict({h: _mlp(H, H, dims.get(h, 1), zero_out=h == "ref") for h in self.HEADS})

    # -- units -----------------------------------------------------------------------------
    def set_stats(self, stats: dict[str, torch.Tensor]) -> None:
        for name in STATS:
            getattr(self, name).copy_(stats[name])

    def to_unit(self, a: torch.Tensor) -> torch.Tensor:
        """Follower units -> normalized action units [-1, 1] (the reference head's range)."""
        return 2 * (a - self.action_low) / (self.action_high - self.action_low) - 1

    @property
    def unit_scale(self) -> torch.Tensor:
        """s_Delta in normalized action units."""
        return 2 * self.residual_scale / (self.action_high - self.action_low)

    # -- context ---------------------------------------------------------------------------
    def encode(self, ctx: Context) -> Encoded:
        s_t = ctx.history[:, -1]
        # Past states relative to now, in units of a typical one-tick change: the motion since
        # the replan is what makes the shifted plan stale.
        past = (ctx.history[:, :-1] - s_t[:, None]) / self.delta_std
        valid = ctx.valid[..., None].to(ctx.plan.dtype)
        plan = (ctx.plan - self.action_mean) / self.action_std * valid
        plan_rel = (ctx.plan - ctx.joints[:, None]) / self.plan_rel_std * valid
        parts = [
            (s_t - self.state_mean) / self.state_std, past.flatten(1), plan.flatten(1), plan_rel.flatten(1),
            (ctx.a_nominal - self.action_mean) / self.action_std,
            F.one_hot(ctx.task, self.cfg.n_tasks).to(s_t.dtype), ctx.age[:, None],
            (visual_block(ctx, self.cfg) - self.visual_mean) / self.visual_std,
        ]
        rows = torch.cat([plan_rel, valid], dim=-1)
        return Encoded(self.encoder(torch.cat(parts, dim=1)), rows)

    def head_outputs(self, c: torch.Tensor, ctx: Context, names: tuple[str, ...] = HEADS) -> dict[str, torch.Tensor]:
        """Raw head outputs (logits) plus `a_ref` = tanh(f_ref(c)), with f_ref = atanh(a_N) + g(c)
        so an untrained head refers to the nominal action; tanh's addition theorem gives it as
        (a_N + tanh g) / (1 + a_N tanh g) without an atanh."""
        out = {h: self.heads[h](c) for h in names}
        a_n = self.to_unit(ctx.a_nominal).clamp(-0.999, 0.999)
        t = torch.tanh(out["ref"])
        out["a_ref"] = (a_n + t) / (1 + a_n * t)
        return out

    def generation_mode(self, heads: dict[str, torch.Tensor]) -> torch.Tensor:
        """m_t at inference: correct when the risk or the recovery head says so."""
        return ((heads["risk"][:, 0] > 0) | (heads["recovery"][:, 0] > 0)).long()

    # -- flow ------------------------------------------------------------------------------
    def _time_embedding(self, u: torch.Tensor) -> torch.Tensor:
        half = self.cfg.time_embed_dim // 2
        freqs = torch.exp(-math.log(1000.0) * torch.arange(half, dtype=u.dtype, device=u.device) / half)
        ang = u[..., None] * 1000.0 * freqs
        return torch.cat([ang.sin(), ang.cos()], dim=-1)

    def conditions(self, c: torch.Tensor, u: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
        """FiLM parameters of every block, (B, K, blocks * 4 * W), for flow times u (B, K) or
        (K,) and modes m (B,): one product for all the velocity evaluations of a tick."""
        cond = F.gelu(c[:, None] + self.time_mlp(self._time_embedding(u)) + self.mode_embed(m)[:, None])
        return self.film(cond) + self.film_offset

    def velocity(self, r_u: torch.Tensor, film: torch.Tensor, enc: Encoded) -> torch.Tensor:
        """v(R_u, u, c, m) for r_u of shape (B, n, chunk, A): n samples per context, film (B, F)
        the conditions of their flow time, broadcast over the samples."""
        B, n = r_u.shape[:2]
        rows = enc.rows[:, None].expand(B, n, -1, -1)
        tokens = torch.cat([r_u, rows], dim=-1).reshape(B, n, self.n_tokens, -1)
        x = self.flow_in(tokens) + self.token_embed
        film = film[:, None, None]
        w = 4 * self.cfg.flow_width
        for i, block in enumerate(self.blocks):
            x = block(x, film[..., i * w : (i + 1) * w])
        return self.flow_out(x).view_as(r_u)

    def sample(self, enc: Encoded, m: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """(B, n_candidates, chunk, A) normalized residuals by Heun's method from u = 0 to 1,
        starting from `noise` of that shape; all candidates of a tick go through one forward per
        velocity evaluation."""
        steps = self.cfg.heun_steps
        h = 1.0 / steps
        films = self.conditions(enc.c, torch.arange(steps + 1, dtype=noise.dtype, device=noise.device) * h, m)
        x = noise
        for k in range(steps):
            v0 = self.velocity(x, films[:, k], enc)
            v1 = self.velocity(x + h * v0, films[:, k + 1], enc)
            x = x + 0.5 * h * (v0 + v1)
        return x

    # -- training --------------------------------------------------------------------------
    def targets(self, batch: FRRData) -> dict[str, torch.Tensor]:
        """The flow target, its mask M, and the labels the heads learn (all functions of the
        recorded data).

        Correction supervision: the correction label m_t (risk or recovery below) conditions the
        velocity field (the generation mode; at inference the risk/recovery heads pick it) and
        weights the flow loss: M = chunk validity (padding rows after the shifted plan's end never
        count) x the tick's weight, 1 where a correction is needed (m_t = 1) and
        `no_correction_weight` where none is (m_t = 0), so capacity goes to the corrections that
        matter while the small residuals of m_t = 0 ticks are still learned. (Training m_t = 0
        ticks toward the zero residual instead, or dropping them, left the held-out corrections
        farther from the expert: benchmarks/README.md.)
        """
        cfg, ctx = self.cfg, batch.context
        valid = ctx.valid[..., None]
        r_star = ((batch.expert - ctx.plan) / self.residual_scale).clamp(-1, 1) * valid
        interval = ctx.valid[:, : cfg.replan_every]
        # risk: executing the cached plan as is drifts off the expert within this replan interval
        drift = r_star[:, : cfg.replan_every].abs().amax(-1)
        risk = ((drift > cfg.correction_threshold) & interval).any(1)
        # recovery: expert and plan disagree on the gripper phase (grasp / release / regrasp)
        grip = (batch.expert - ctx.plan)[:, : cfg.replan_every, -1].abs()
        recovery = ((grip > cfg.gripper_phase_units) & interval).any(1)
        mode = risk | recovery
        weight = torch.where(mode, 1.0, cfg.no_correction_weight).to(r_star.dtype)
        return {
            "r_star": r_star,
            "mask": (valid * weight[:, None, None]).expand_as(r_star).to(r_star.dtype),
            "risk": risk.to(r_star.dtype), "recovery": recovery.to(r_star.dtype), "mode": mode.long(),
            # alpha: full strength once the needed first-action correction reaches the
            # threshold; below it the residual is mostly sampling noise and is damped
            "alpha": (r_star[:, 0].abs().amax(-1) / cfg.correction_threshold).clamp(max=1.0),
            "a_ref": self.to_unit(batch.expert[:, 0]),
        }

    def flow_losses(self, target: torch.Tensor, mask: torch.Tensor, eps: torch.Tensor, u: torch.Tensor,
                    v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(MSE_M of eq:flow_loss, the flow-velocity regulariser) for a velocity v at R_u.

        Regulariser: the curvature along the chunk (second difference over consecutive rows) of
        the error of x1 = R_u + (1 - u) v, the residual the velocity points to at u = 1; that
        error is (1 - u) times the velocity's error. Its minimiser is still the conditional mean
        the flow loss targets (a positive-definite quadratic form of the same error), so it adds
        no bias; it weights row-to-row (jagged) velocity errors above smooth ones, and jagged
        errors are what make Heun-integrated residual chunks zig-zag from row to row. A row counts
        with its weight in M where its two neighbours are inside M too.
        """
        err = v - (target - eps)
        flow = (mask * err**2).sum() / mask.sum().clamp_min(1)
        e1 = (1 - u)[:, None, None] * err
        curv = e1[:, 2:] - 2 * e1[:, 1:-1] + e1[:, :-2]
        m3 = mask[:, 1:-1] * (mask[:, 2:] > 0) * (mask[:, :-2] > 0)
        return flow, (m3 * curv**2).sum() / m3.sum().clamp_min(1)

    def loss(self, batch: FRRData, generator: torch.Generator) -> tuple[torch.Tensor, dict[str, float]]:
        t = self.targets(batch)
        enc = self.encode(batch.context)
        target, mask = t["r_star"], t["mask"]
        eps = torch.randn(target.shape, generator=generator, dtype=target.dtype, device=target.device)
        u = torch.rand(len(target), generator=generator, dtype=target.dtype, device=target.device)
        r_u = (1 - u[:, None, None]) * eps + u[:, None, None] * target
        film = self.conditions(enc.c, u[:, None], t["mode"])[:, 0]
        v = self.velocity(r_u[:, None], film, enc)[:, 0]
        flow, smooth = self.flow_losses(target, mask, eps, u, v)
        heads = self.head_outputs(enc.c, batch.context)
        ref = (((heads["a_ref"] - t["a_ref"]) / self.unit_scale) ** 2).mean()  # error in units of s_Delta
        bce = lambda logit, y, w=None: F.binary_cross_entropy_with_logits(logit[:, 0], y, weight=w)  # noqa: E731
        has_next = batch.has_next.to(v.dtype)
        dyn_err = ((heads["dynamics"] - batch.next_delta / self.delta_std) ** 2).mean(1)
        dyn = (dyn_err * has_next).sum() / has_next.sum().clamp_min(1)
        success, outcome = batch.success.to(v.dtype), batch.has_outcome.to(v.dtype)
        aux = {
            "alpha": bce(heads["alpha"], t["alpha"]),
            "dynamics": dyn,
            "risk": bce(heads["risk"], t["risk"]),
            "recovery": bce(heads["recovery"], t["recovery"]),
            # sum / count of supervised rows, so a batch without any contributes zero
            "progress": bce(heads["progress"], batch.progress, success) * len(success) / success.sum().clamp_min(1),
            "value": bce(heads["value"], batch.value, outcome) * len(outcome) / outcome.sum().clamp_min(1),
        }
        total = flow + ref + self.cfg.smooth_weight * smooth + self.cfg.aux_weight * sum(aux.values())
        parts = {"flow": flow, "smooth": smooth, "ref": ref, **aux}
        return total, {k: float(v.detach()) for k, v in parts.items()}
