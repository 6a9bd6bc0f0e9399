"""`cerevla-models train-handoff frames.parquet --out DIR`: FutureRTC's handoff predictor.

From the observation of tick t - d and the d committed actions it predicts the state (proxy:
the last committed goal position, or LIBERO's OSC deltas integrated, plus an MLP residual), the
grasp point and the perceived object at tick t, for d in 1..--max_delay, trained on nominal
rollouts (`cerevla-data collect --mode base ...` then `cerevla-data convert`). Writes
DIR/model.safetensors, config.json, normalization.json, training.json; then `cerevla-eval
--modes future_rtc@2 --future_rtc.handoff DIR`. Same input and seed -> identical weights.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from cerevla_data.config.parse import CommandConfig
from cerevla_data.errors import InputError
from cerevla_data.tables_io import read_table, table_metadata
from cerevla_models.cli.peer_training import FitFlags, finish
from cerevla_models.handoff import HandoffConfig, HandoffPredictor
from cerevla_models.handoff.training import prepare, train


_H = HandoffConfig()


@dataclass(kw_only=True)
class TrainHandoffConfig(FitFlags, CommandConfig):
    frames: Path  # frames.parquet of nominal rollouts (state, eef_pos, env_state, action, stage)
    out: Path  # checkpoint folder
    max_delay: int = _H.max_delay  # largest delay, ticks
    hidden: int = _H.hidden
    steps: int = 3000

    POSITIONAL = ("frames",)


CONFIG = TrainHandoffConfig


def handle(args) -> dict:
    t0 = time.perf_counter()
    if args.max_delay < 1:
        raise InputError(None, f"--max_delay must be >= 1, got {args.max_delay}")
    fit_cfg = args.fit_config()
    cfg = HandoffConfig(max_delay=args.max_delay, hidden=args.hidden)
    cfg, data = prepare(read_table(args.frames), cfg, args.frames, table_metadata(args.frames).get("robot_type"))
    model, stats, result = train(data, cfg, fit_cfg, progress=not args.json)
    return finish(args, HandoffPredictor(model, stats), len(data["target"]), fit_cfg, result, t0,
                  f"delays 1..{cfg.max_delay}, {'OSC deltas' if cfg.delta_actions else 'goal positions'}")
