"""`cerevla-models train-rssm frames.parquet --out DIR`: train the RSSM behind H1 (eq:belief).

Writes DIR/model.safetensors, DIR/config.json and DIR/normalization.json (no pickle); the
folder is then an H1 provider: `cerevla-data label ... --governor.h1 rssm:DIR`. A `perception` column
(the orange estimator's 9 values per tick) becomes the RSSM's visual input; the recorded
`env_state` and `stage` are training targets only. Same input and seed -> identical weights.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from cerevla_data.atomic import write_json
from cerevla_data.config.parse import CommandConfig
from cerevla_data.errors import InputError
from cerevla_data.seeds import frames_seeds
from cerevla_data.tables_io import read_table
from cerevla_models.rssm.configuration_rssm import RSSMConfig, RSSMTrainConfig
from cerevla_models.rssm.training import count_params, prepare, train, visual_config


_R, _T = RSSMConfig(), RSSMTrainConfig()


@dataclass(kw_only=True)
class TrainRSSMConfig(CommandConfig):
    frames: Path  # frames.parquet (state, eef_pos, env_state, action, action_nominal, stage, ...)
    out: Path  # checkpoint folder (model.safetensors, config.json, normalization.json)
    steps: int = _T.steps
    seed: int = _T.seed
    batch_size: int = _T.batch_size  # windows per step
    window: int = _T.window  # ticks per training window
    lr: float = _T.lr
    hidden_dim: int = _R.hidden_dim
    latent_dim: int = _R.latent_dim

    POSITIONAL = ("frames",)


CONFIG = TrainRSSMConfig


def handle(args) -> dict:
    for name in ("steps", "batch_size", "window"):
        if getattr(args, name) < 1:
            raise InputError(None, f"--{name} must be >= 1, got {getattr(args, name)}")
    t0 = time.perf_counter()
    frames = read_table(args.frames)
    n_tasks = int(frames.get_column("task_index").max()) + 1 if "task_index" in frames.columns and frames.height else 1
    cfg = RSSMConfig(n_tasks=max(n_tasks, 1), hidden_dim=args.hidden_dim, latent_dim=args.latent_dim,
                     **visual_config(frames))
    data = prepare(frames, cfg, str(args.frames))
    tcfg = RSSMTrainConfig(steps=args.steps, batch_size=args.batch_size, window=args.window, lr=args.lr, seed=args.seed)
    result = train(data, cfg, tcfg, progress=not args.json)
    result.model.save_pretrained(args.out)
    summary = {
        "out": str(args.out), "rows": len(data), "episodes": int(len(data.starts)), "steps": tcfg.steps, "seed": tcfg.seed,
        "seeds": frames_seeds(frames),  # episode seed ranges of the training frames (evaluation refuses them)
        "visual_column": cfg.visual_column, "visual_dim": cfg.visual_dim,
        "params": count_params(result.model), "initial_loss": round(result.initial_loss, 4),
        "final_loss": round(result.final_loss, 4), "final_parts": {k: round(v, 4) for k, v in result.parts.items()},
        "seconds": round(time.perf_counter() - t0, 2),
    }
    write_json(summary, Path(args.out) / "training.json")
    if not args.json:
        print(f"wrote {args.out}: {summary['params']} parameters, loss {summary['initial_loss']:.3f} -> "
              f"{summary['final_loss']:.3f} over {tcfg.steps} steps on {len(data)} ticks")
    return summary
