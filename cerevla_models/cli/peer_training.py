"""What `train-dynamics` and `train-handoff` share: the optimizer flags of the peers' small models
and the closing step (checkpoint, training.json, the one-line report)."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from cerevla_data.atomic import write_json
from cerevla_data.errors import InputError
from cerevla_data.seeds import frames_seeds
from cerevla_models.pretrained import TrainConfig


@dataclass(kw_only=True)
class FitFlags:
    """The optimizer flags the peers' small models share (`cerevla_models.pretrained.TrainConfig`)."""

    steps: int = 2000
    batch_size: int = TrainConfig.batch_size
    lr: float = TrainConfig.lr
    seed: int = TrainConfig.seed

    def fit_config(self) -> TrainConfig:
        for name in ("steps", "batch_size"):
            if getattr(self, name) < 1:
                raise InputError(None, f"--{name} must be >= 1, got {getattr(self, name)}")
        if not self.lr > 0:
            raise InputError(None, f"--lr must be positive, got {self.lr}")
        return TrainConfig(steps=self.steps, batch_size=self.batch_size, lr=self.lr, seed=self.seed)


def finish(args, predictor, data_rows: int, fit_cfg: TrainConfig, result, t0: float, what: str) -> dict:
    predictor.save(args.out)
    params = sum(p.numel() for p in predictor.model.parameters())
    summary = {"out": str(args.out), "samples": data_rows, "steps": fit_cfg.steps, "seed": fit_cfg.seed,
               "seeds": frames_seeds(args.frames),  # episode seed ranges of the training frames
               "params": params, "initial_loss": round(result.initial_loss, 4),
               "final_loss": round(result.final_loss, 4), "seconds": round(time.perf_counter() - t0, 2)}
    write_json(summary, Path(args.out) / "training.json")
    if not args.json:
        print(f"wrote {args.out}: {what}, {params} parameters, loss {summary['initial_loss']:.3f} -> "
              f"{summary['final_loss']:.3f} over {fit_cfg.steps} steps on {data_rows} samples")
    return summary
