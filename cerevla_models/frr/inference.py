"""FRR at run time: candidates, reference-based selection, modulation (eq:frr_residual_scale,
eq:frr_selection, eq:native_action), and the twin's residual-source protocol on top.

Per tick: encode the context once, draw `n_candidates` residual chunks with `heun_steps` Heun
steps (all candidates in one batched forward per velocity evaluation), scale them by s_Delta,
clip the corrected plans to the action bounds, add the zero-residual candidate, and keep the
candidate whose first action is closest to the reference head. The expert chunk the twin passes
to every residual source is never read here.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from cerevla_data.execution.observation import RobotObs
from cerevla_data.execution.tick import shifted_plan
from cerevla_models.frr.dataset import Context
from cerevla_models.frr.modeling_frr import FRRModel

VARIANTS = ("frr", "frr_mod")


@dataclass
class Proposal:
    delta: torch.Tensor  # (B, A) first-action residual, follower units (0 where non-finite)
    alpha: torch.Tensor  # (B,) sigmoid(f_alpha) (0 where non-finite)
    choice: torch.Tensor  # (B,) selected candidate; 0 = the zero residual
    a_ref: torch.Tensor  # (B, A) reference head, normalized action units
    mode: torch.Tensor  # (B,) generation mode m_t the heads chose


@torch.inference_mode()
def propose(model: FRRModel, ctx: Context, generator: torch.Generator) -> Proposal:
    enc = model.encode(ctx)
    heads = model.head_outputs(enc.c, ctx)
    mode = model.generation_mode(heads)
    r_hat = model.sample(enc, mode, generator)  # (B, n, chunk, A)
    plan = ctx.plan[:, None]
    delta_plans = r_hat.clamp(-1, 1) * model.residual_scale  # eq:frr_residual_scale
    corrected = torch.minimum(torch.maximum(plan + delta_plans, model.action_low), model.action_high)
    firsts = torch.cat([plan[:, :, 0], corrected[:, :, 0]], dim=1)  # (B, 1 + n, A), zero residual first
    dist = ((model.to_unit(firsts) - heads["a_ref"][:, None]) ** 2).sum(-1)
    choice = dist.argmin(1)  # ties go to the zero residual; a NaN candidate that wins is caught below
    delta = firsts[torch.arange(len(choice)), choice] - ctx.a_nominal
    alpha = torch.sigmoid(heads["alpha"][:, 0])
    ok = torch.isfinite(delta).all(1) & torch.isfinite(alpha)
    delta = torch.where(ok[:, None], delta, torch.zeros_like(delta))
    alpha = torch.where(ok, alpha, torch.zeros_like(alpha))
    return Proposal(delta, alpha, choice, heads["a_ref"], mode)


class FRRResidual:
    """`cerevla_data.sim.residual.ResidualSource` backed by a trained FRR.

    Keeps its own state history (s_{t-H+1:t}, the first frame repeated at episode start) and its
    own noise generator, reseeded by `reset(seed)`, so an episode is reproducible.
    """

    def __init__(self, model: FRRModel, variant: str = "frr_mod", task_index: int = 0, device: str = "cpu"):
        if variant not in VARIANTS:
            raise ValueError(f"unknown FRR variant {variant!r}; known: {', '.join(VARIANTS)}")
        self.model = model.to(device).eval()
        self.cfg = model.cfg
        self.variant = variant
        self.device = torch.device(device)
        self.task = torch.tensor([task_index], device=self.device)
        self.generator = torch.Generator(device=self.device)
        self.history: deque[np.ndarray] = deque(maxlen=self.cfg.history)
        self.last: Proposal | None = None
        self.reset(0)

    @classmethod
    def load(cls, path: str | Path, variant: str = "frr_mod", task_index: int = 0, device: str = "cpu") -> "FRRResidual":
        return cls(FRRModel.from_pretrained(Path(path), device), variant, task_index, device)

    def reset(self, seed: int) -> None:
        self.generator.manual_seed(seed)
        self.history.clear()
        self.last = None

    def context(self, obs: RobotObs, nominal_chunk: np.ndarray, plan_age: int) -> Context:
        cfg = self.cfg
        s = np.concatenate([obs.state, obs.eef_pos]).astype(np.float32)
        while len(self.history) < cfg.history - 1:  # episode start: repeat the first frame
            self.history.append(s)
        self.history.append(s)
        t = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float32), device=self.device)[None]  # noqa: E731
        visual = getattr(obs, cfg.visual_column) if cfg.visual_column else np.zeros(0)
        return Context(
            history=t(np.stack(self.history)),
            plan=t(shifted_plan(np.asarray(nominal_chunk, dtype=np.float32), plan_age)),
            valid=(torch.arange(cfg.chunk_len, device=self.device) < cfg.chunk_len - plan_age)[None],
            task=self.task,
            age=t(plan_age / max(cfg.replan_every - 1, 1)),
            visual=t(visual),
        )

    def propose(self, obs: RobotObs, nominal_chunk: np.ndarray, plan_age: int) -> tuple[np.ndarray, float]:
        """(delta, alpha) for this tick; `nominal_chunk` is the whole cached chunk, shifted here by
        `plan_age`."""
        self.last = propose(self.model, self.context(obs, nominal_chunk, plan_age), self.generator)
        alpha = 1.0 if self.variant == "frr" else float(self.last.alpha[0])
        return self.last.delta[0].double().cpu().numpy(), alpha
