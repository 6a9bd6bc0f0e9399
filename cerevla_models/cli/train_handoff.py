"""`cerevla-models train-handoff frames.parquet --out DIR`: FutureRTC's handoff predictor.

From the observation of tick t - d and the d committed actions it predicts the state (proxy:
the last committed goal position, or LIBERO's OSC deltas integrated, plus an MLP residual), the
grasp point and the perceived object at tick t, for d in 1..--max_delay, trained on nominal
rollouts (`cerevla-data collect --mode base ...` then `cerevla-data convert`). Writes
DIR/model.safetensors, config.json, normalization.json, training.json; then `cerevla-eval
--modes future_rtc@2 --future_rtc.handoff DIR`. Same input and seed -> identical weights.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from cerevla_data.cli.runner import add_common
from cerevla_data.errors import InputError
from cerevla_data.tables_io import read_table, table_metadata
from cerevla_models.cli.train_dynamics import add_fit_flags, finish, fit_config
from cerevla_models.handoff import HandoffConfig, HandoffPredictor
from cerevla_models.handoff.training import prepare, train


def handle(args: argparse.Namespace) -> dict:
    t0 = time.perf_counter()
    if args.max_delay < 1:
        raise InputError(None, f"--max_delay must be >= 1, got {args.max_delay}")
    fit_cfg = fit_config(args)
    cfg = HandoffConfig(max_delay=args.max_delay, hidden=args.hidden)
    cfg, data = prepare(read_table(args.frames), cfg, args.frames, table_metadata(args.frames).get("robot_type"))
    model, stats, result = train(data, cfg, fit_cfg, progress=not args.json)
    return finish(args, HandoffPredictor(model, stats), len(data["target"]), fit_cfg, result, t0,
                  f"delays 1..{cfg.max_delay}, {'OSC deltas' if cfg.delta_actions else 'goal positions'}")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train-handoff", help="train FutureRTC's handoff predictor on a frames table",
                       description=__doc__)
    p.add_argument("frames", type=Path, help="frames.parquet of nominal rollouts (state, eef_pos, env_state, action, stage)")
    p.add_argument("--out", type=Path, required=True, help="checkpoint folder")
    d = HandoffConfig()
    p.add_argument("--max_delay", type=int, default=d.max_delay, help=f"largest delay, ticks (default {d.max_delay})")
    p.add_argument("--hidden", type=int, default=d.hidden)
    add_fit_flags(p, steps=3000)
    add_common(p)
    p.set_defaults(func=handle)
