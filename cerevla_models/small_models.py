"""What the small learned models of the planning strategies share: clipped standardization and a
seeded minibatch regression loop (same data, config and seed -> identical weights on the CPU).
Their checkpoints are `cerevla_models.pretrained` folders.

Used by `cerevla_models.dynamics` (VLA-Corrector's f) and `cerevla_models.handoff` (FutureRTC's
handoff predictor).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch
from tqdm import tqdm

from cerevla_data.errors import InputError
from cerevla_models.pretrained import TrainConfig, reproducible

# Standardized inputs are clipped here: a feature nearly constant in the training rollouts (the
# wrist roll of nominal episodes) would otherwise turn a small deviation at run time into hundreds
# of standard deviations, and the MLP's extrapolation into predictions metres away.
CLIP_STD = 6.0


def standardize(x, mean, std):
    """(x - mean) / std, clipped to +-CLIP_STD (numpy arrays or torch tensors)."""
    z = (x - mean) / std
    return z.clip(-CLIP_STD, CLIP_STD)


def spread(x: np.ndarray) -> np.ndarray:
    """Per-column standard deviation, 1 where a column is (nearly) constant."""
    s = x.std(axis=0)
    return np.where(s < 1e-8, 1.0, s)


@dataclass
class FitResult:
    losses: list[float] = field(default_factory=list)

    def _mean(self, part: slice) -> float:
        return float(np.mean(self.losses[part])) if self.losses else float("nan")

    @property
    def initial_loss(self) -> float:
        return self._mean(slice(0, max(1, len(self.losses) // 20)))

    @property
    def final_loss(self) -> float:
        return self._mean(slice(-max(1, len(self.losses) // 20), None))


def fit(build: Callable[[], torch.nn.Module], arrays: dict[str, np.ndarray],
        loss: Callable[[torch.nn.Module, dict[str, torch.Tensor]], torch.Tensor], cfg: TrainConfig,
        desc: str, progress: bool = True) -> tuple[torch.nn.Module, FitResult]:
    """Minibatch AdamW on rows drawn with a seeded numpy generator; the module is built inside
    the seeded context, so its initialization is part of the determinism."""
    n = len(next(iter(arrays.values())))
    if n == 0:
        raise InputError(None, f"{desc}: no training samples")
    if cfg.steps < 1 or cfg.batch_size < 1:
        raise InputError(None, f"{desc}: steps and batch size must be >= 1")
    with reproducible(cfg.threads):
        torch.manual_seed(cfg.seed)
        model = build()
        model.train()
        tensors = {k: torch.as_tensor(v, dtype=torch.float32) for k, v in arrays.items()}
        opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg.steps, eta_min=0.1 * cfg.lr)
        rng = np.random.default_rng(cfg.seed)
        result = FitResult()
        for _ in tqdm(range(cfg.steps), desc=desc, unit="step", disable=not progress or None):
            idx = torch.as_tensor(rng.integers(0, n, size=min(cfg.batch_size, n)))
            value = loss(model, {k: v[idx] for k, v in tensors.items()})
            opt.zero_grad(set_to_none=True)
            value.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            opt.step()
            sched.step()
            result.losses.append(float(value.detach()))
        model.eval()
    return model, result
