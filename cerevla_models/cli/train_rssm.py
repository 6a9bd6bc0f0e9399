"""`cerevla-models train-rssm frames.parquet --out DIR`: train the RSSM behind H1 (eq:belief).

Writes DIR/model.safetensors, DIR/config.json and DIR/normalization.json (no pickle); the
folder is then an H1 provider: `cerevla-data label ... --h1 rssm:DIR`. A `perception` column
(the orange estimator's 9 values per tick) becomes the RSSM's visual input; the recorded
`env_state` and `stage` are training targets only. Same input and seed -> identical weights.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path


from cerevla_data.atomic import write_json
from cerevla_data.cli.runner import add_common
from cerevla_data.errors import InputError
from cerevla_data.seeds import frames_seeds
from cerevla_data.tables_io import read_table
from cerevla_models.rssm.configuration_rssm import RSSMConfig, RSSMTrainConfig
from cerevla_models.rssm.training import count_params, prepare, train, visual_config


def handle(args: argparse.Namespace) -> dict:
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


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train-rssm", help="train the RSSM H1 provider on a frames table", description=__doc__)
    p.add_argument("frames", type=Path, help="frames.parquet (state, eef_pos, env_state, action, action_nominal, stage, ...)")
    p.add_argument("--out", type=Path, required=True, help="checkpoint folder (model.safetensors, config.json, normalization.json)")
    p.add_argument("--steps", type=int, default=RSSMTrainConfig.steps)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch_size", type=int, default=RSSMTrainConfig.batch_size, help="windows per step")
    p.add_argument("--window", type=int, default=RSSMTrainConfig.window, help="ticks per training window")
    p.add_argument("--lr", type=float, default=RSSMTrainConfig.lr)
    p.add_argument("--hidden_dim", type=int, default=RSSMConfig.hidden_dim)
    p.add_argument("--latent_dim", type=int, default=RSSMConfig.latent_dim)
    add_common(p)
    p.set_defaults(func=handle)
