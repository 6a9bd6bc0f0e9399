"""Seeded FRR training on CPU or GPU: same data + seed + device + threads -> identical weights."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import torch
from tqdm import tqdm

from cerevla_models.frr.configuration_frr import FRRConfig, FRRTrainConfig
from cerevla_models.frr.dataset import FRRData, compute_stats
from cerevla_models.frr.modeling_frr import FRRModel
from cerevla_models.pretrained import reproducible

PAPER_PARAMS = 8.06e6  # the paper's whole CereVLA execution layer, for scale


@dataclass
class TrainResult:
    model: FRRModel
    losses: list[float]  # total loss per step
    parts: dict[str, float]  # each loss term, mean over the last 10 % of steps
    seconds: float

    @property
    def final_loss(self) -> float:
        tail = self.losses[-max(1, len(self.losses) // 10):]
        return sum(tail) / len(tail)

    @property
    def params(self) -> int:
        return count_params(self.model)


def count_params(model: torch.nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())



def _lr_factor(step: int, tcfg: FRRTrainConfig) -> float:
    """Linear warm-up, then cosine decay to 10 %."""
    if step < tcfg.warmup_steps:
        return (step + 1) / tcfg.warmup_steps
    frac = (step - tcfg.warmup_steps) / max(1, tcfg.steps - tcfg.warmup_steps)
    return 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * frac))


def train(data: FRRData, cfg: FRRConfig, tcfg: FRRTrainConfig, progress: bool = True) -> TrainResult:
    device = torch.device(tcfg.device)
    t0 = time.perf_counter()
    with reproducible(tcfg.threads):
        with torch.random.fork_rng(devices=[]):  # seeded init without touching the caller's RNG
            torch.manual_seed(tcfg.seed)
            model = FRRModel(cfg)
        model.set_stats(compute_stats(data, cfg))
        model.to(device).train()
        data = data.to(device)
        index_gen = torch.Generator().manual_seed(tcfg.seed)
        noise_gen = torch.Generator(device=device).manual_seed(tcfg.seed + 1)
        opt = torch.optim.AdamW(model.parameters(), lr=tcfg.lr, weight_decay=tcfg.weight_decay)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: _lr_factor(s, tcfg))
        losses: list[float] = []
        tail: list[dict[str, float]] = []
        bar = tqdm(range(tcfg.steps), desc="train-frr", disable=not progress, dynamic_ncols=True)
        for step in bar:
            idx = torch.randint(len(data), (min(tcfg.batch_size, len(data)),), generator=index_gen)
            loss, parts = model.loss(data.index(idx.to(device)), noise_gen)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), tcfg.grad_clip)
            opt.step()
            sched.step()
            losses.append(float(loss.detach()))
            if step >= tcfg.steps - max(1, tcfg.steps // 10):
                tail.append(parts)
            if step % 25 == 0:
                bar.set_postfix(loss=f"{losses[-1]:.3f}", flow=f"{parts['flow']:.3f}", ref=f"{parts['ref']:.3f}")
        model.eval()
    mean_parts = {k: sum(p[k] for p in tail) / len(tail) for k in tail[0]} if tail else {}
    return TrainResult(model, losses, mean_parts, time.perf_counter() - t0)
