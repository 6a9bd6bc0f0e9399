"""`cerevla-models train-dynamics frames.parquet --out DIR`: VLA-Corrector's dynamics model f.

f(z_t, a_t) predicts z_{t+k} - z_t for the robot's consequence state z (grasp point, gripper,
perceived object), trained with the cosine loss on nominal rollouts (`cerevla-data collect --mode
base ...` then `cerevla-data convert`). Writes DIR/model.safetensors, DIR/config.json,
DIR/normalization.json and DIR/training.json; then `cerevla-eval --modes vla_corrector
--vla_corrector.dynamics DIR`. Same input and seed -> identical weights.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

from cerevla_data.atomic import write_json
from cerevla_data.cli.runner import add_common
from cerevla_data.errors import InputError
from cerevla_data.seeds import frames_seeds
from cerevla_data.tables_io import read_table, table_metadata
from cerevla_models.dynamics import DynamicsConfig, DynamicsPredictor
from cerevla_models.dynamics.training import prepare, train
from cerevla_models.pretrained import TrainConfig


def add_fit_flags(p: argparse.ArgumentParser, steps: int) -> None:
    d = TrainConfig()
    p.add_argument("--steps", type=int, default=steps)
    p.add_argument("--batch_size", type=int, default=d.batch_size)
    p.add_argument("--lr", type=float, default=d.lr)
    p.add_argument("--seed", type=int, default=d.seed)


def fit_config(args: argparse.Namespace) -> TrainConfig:
    for name in ("steps", "batch_size"):
        if getattr(args, name) < 1:
            raise InputError(None, f"--{name} must be >= 1, got {getattr(args, name)}")
    if not args.lr > 0:
        raise InputError(None, f"--lr must be positive, got {args.lr}")
    return TrainConfig(steps=args.steps, batch_size=args.batch_size, lr=args.lr, seed=args.seed)


def finish(args: argparse.Namespace, predictor, data_rows: int, fit_cfg: TrainConfig, result, t0: float, what: str) -> dict:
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


def handle(args: argparse.Namespace) -> dict:
    t0 = time.perf_counter()
    if args.k < 1:
        raise InputError(None, f"--k must be >= 1, got {args.k}")
    fit_cfg = fit_config(args)
    cfg = DynamicsConfig(k=args.k, width=args.width, blocks=args.blocks, loss=args.loss)
    data = prepare(read_table(args.frames), cfg, args.frames)
    cfg = replace(cfg, action_dim=data["a"].shape[1],
                  robot_type=table_metadata(args.frames).get("robot_type") or cfg.robot_type)
    model, stats, result = train(data, cfg, fit_cfg, progress=not args.json)
    return finish(args, DynamicsPredictor(model, stats), len(data["z"]), fit_cfg, result, t0, f"k = {cfg.k}")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train-dynamics", help="train VLA-Corrector's dynamics model f on a frames table",
                       description=__doc__)
    p.add_argument("frames", type=Path, help="frames.parquet of nominal rollouts (state, eef_pos, env_state, action)")
    p.add_argument("--out", type=Path, required=True, help="checkpoint folder")
    d = DynamicsConfig()
    p.add_argument("--k", type=int, default=d.k, help=f"ticks ahead the prediction is due (default {d.k})")
    p.add_argument("--width", type=int, default=d.width)
    p.add_argument("--blocks", type=int, default=d.blocks)
    p.add_argument("--loss", choices=("cosine", "both"), default=d.loss, help="cosine, or MSE + cosine")
    add_fit_flags(p, steps=2000)
    add_common(p)
    p.set_defaults(func=handle)
