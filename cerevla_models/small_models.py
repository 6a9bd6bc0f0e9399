"""What the small learned models of the planning strategies share: a folder checkpoint
(`model.safetensors`, `config.json` from a typed dataclass, `normalization.json`; no pickle) and a
seeded minibatch regression loop (same data, config and seed -> identical weights on the CPU).

Used by `cerevla_models.dynamics` (VLA-Corrector's f) and `cerevla_models.handoff` (FutureRTC's
handoff predictor).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from tqdm import tqdm

from cerevla_data.atomic import atomic_path, write_json
from cerevla_data.errors import InputError
from cerevla_models.rssm.training import reproducible

WEIGHTS_NAME = "model.safetensors"
CONFIG_NAME = "config.json"
STATS_NAME = "normalization.json"


def config_from_dict(cls, d: dict, what: str):
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = set(d) - known
    if unknown:
        raise ValueError(f"unknown {what} config keys: {', '.join(sorted(unknown))}")
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


def save_pretrained(out: Path, module: torch.nn.Module, config, stats: dict[str, np.ndarray]) -> None:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with atomic_path(out / WEIGHTS_NAME) as tmp:
        save_file({k: v.contiguous() for k, v in module.state_dict().items()}, str(tmp))
    write_json(dataclasses.asdict(config), out / CONFIG_NAME)
    write_json({k: [float(x) for x in np.ravel(v)] for k, v in stats.items()}, out / STATS_NAME)


def load_pretrained(path: str | Path, config_cls, build: Callable, stat_keys: tuple[str, ...], what: str):
    """(module, config, stats) of a checkpoint folder; InputError naming it when it is not one."""
    path = Path(path)
    if not path.is_dir():
        raise InputError(path, f"no such {what} checkpoint folder")
    for name in (WEIGHTS_NAME, CONFIG_NAME, STATS_NAME):
        if not (path / name).is_file():
            raise InputError(path, f"not a {what} checkpoint: missing {name}")
    try:
        cfg = config_from_dict(config_cls, json.loads((path / CONFIG_NAME).read_text()), what)
        raw = json.loads((path / STATS_NAME).read_text())
        missing = [k for k in stat_keys if k not in raw]
        if missing:
            raise KeyError(f"normalization lacks {', '.join(missing)}")
        stats = {k: np.asarray(raw[k], dtype=np.float64) for k in stat_keys}
        module = build(cfg)
        module.load_state_dict(load_file(str(path / WEIGHTS_NAME)))
    except (ValueError, KeyError, RuntimeError, TypeError, OSError, json.JSONDecodeError) as err:
        raise InputError(path, f"unreadable {what} checkpoint ({type(err).__name__}: "
                               f"{' '.join(str(err).split())[:160]})") from None
    return module.eval(), cfg, stats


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
class FitConfig:
    steps: int = 2000
    batch_size: int = 512
    lr: float = 1e-3
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    seed: int = 0
    threads: int | None = 1  # torch intra-op threads while training (None: leave as is)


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
        loss: Callable[[torch.nn.Module, dict[str, torch.Tensor]], torch.Tensor], cfg: FitConfig,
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
