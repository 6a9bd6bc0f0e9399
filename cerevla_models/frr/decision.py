"""FRR at run time: candidates, reference-based selection, modulation (eq:frr_residual_scale,
eq:frr_selection, eq:native_action), and the per-tick residual on top.

Per tick: encode the context once, draw `n_candidates` residual chunks with `heun_steps` Heun
steps (all candidates in one batched forward per velocity evaluation), scale them by s_Delta,
clip the corrected plans to the action bounds, add the zero-residual candidate, and keep the
candidate whose first action is closest to the reference head. `decide` is that whole
computation as one tensor function of the context and the sampling noise: the eager path calls
it, and `cerevla-models export` traces it into one ONNX graph (frr/export.py), so both paths run
the same operations on the same noise, drawn by the residual's seeded torch generator.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import torch

from cerevla_models.frr.configuration_frr import FRRConfig
from cerevla_models.frr.dataset import Context
from cerevla_models.frr.modeling_frr import FRRModel


@dataclass
class Proposal:
    delta: torch.Tensor  # (B, A) first-action residual, follower units (0 where non-finite)
    alpha: torch.Tensor  # (B,) sigmoid(f_alpha) (0 where non-finite)
    choice: torch.Tensor  # (B,) selected candidate; 0 = the zero residual
    a_ref: torch.Tensor  # (B, A) reference head, normalized action units
    mode: torch.Tensor  # (B,) generation mode m_t the heads chose


def draw_noise(cfg: FRRConfig, batch: int, generator: torch.Generator) -> torch.Tensor:
    """The Heun integration's starting point, (batch, n_candidates, chunk, A), float32."""
    return torch.randn((batch, cfg.n_candidates, cfg.chunk_len, cfg.action_dim), generator=generator,
                       device=generator.device)


def decide(model: FRRModel, ctx: Context, noise: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """(delta, alpha, choice, a_ref, mode) of `Proposal` from a context and its noise."""
    enc = model.encode(ctx)
    heads = model.head_outputs(enc.c, ctx, model.INFERENCE_HEADS)
    mode = model.generation_mode(heads)
    r_hat = model.sample(enc, mode, noise)  # (B, n, chunk, A)
    a_n = ctx.a_nominal[:, None]
    # eq:frr_residual_scale on the first row (the only one that executes or is compared), with
    # the corrected action clipped to the bounds as a clip of the residual itself: the same
    # action, but delta keeps the precision of the residual instead of the action's
    step = r_hat[:, :, 0].clamp(-1, 1) * model.residual_scale
    step = torch.minimum(torch.maximum(step, model.action_low - a_n), model.action_high - a_n)
    steps = torch.cat([torch.zeros_like(a_n), step], dim=1)  # (B, 1 + n, A), zero residual first
    dist = ((model.to_unit(a_n + steps) - heads["a_ref"][:, None]) ** 2).sum(-1)
    choice = dist.argmin(1)  # ties go to the zero residual; a NaN candidate that wins is caught below
    delta = torch.gather(steps, 1, choice[:, None, None].expand(-1, 1, steps.shape[-1]))[:, 0]
    alpha = torch.sigmoid(heads["alpha"][:, 0])
    ok = torch.isfinite(delta).all(1) & torch.isfinite(alpha)
    delta = torch.where(ok[:, None], delta, torch.zeros_like(delta))
    alpha = torch.where(ok, alpha, torch.zeros_like(alpha))
    return delta, alpha, choice, heads["a_ref"], mode


@torch.inference_mode()
def propose(model: FRRModel, ctx: Context, generator: torch.Generator) -> Proposal:
    """Eager proposal for a batch of contexts."""
    return Proposal(*decide(model, ctx, draw_noise(model.cfg, len(ctx.task), generator)))


class Backend(Protocol):
    name: str

    def __call__(self, ctx: Context, noise: torch.Tensor) -> Proposal: ...


class TorchBackend:
    name = "torch"

    def __init__(self, model: FRRModel):
        self.model = model.eval()

    @torch.inference_mode()
    def __call__(self, ctx: Context, noise: torch.Tensor) -> Proposal:
        return Proposal(*decide(self.model, ctx, noise))
