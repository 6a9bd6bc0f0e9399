"""`cerevla-models train-dynamics frames.parquet --out DIR`: VLA-Corrector's dynamics model f.

f(z_t, a_t) predicts z_{t+k} - z_t for the robot's consequence state z (grasp point, gripper,
perceived object), trained with the cosine loss on nominal rollouts (`cerevla-data collect --mode
base ...` then `cerevla-data convert`). Writes DIR/model.safetensors, DIR/config.json,
DIR/normalization.json and DIR/training.json; then `cerevla-eval --modes vla_corrector
--vla_corrector.dynamics DIR`. Same input and seed -> identical weights.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path

from cerevla_data.config.parse import CommandConfig
from cerevla_data.errors import InputError
from cerevla_data.tables_io import read_table, table_metadata
from cerevla_models.cli.peer_training import FitFlags, finish
from cerevla_models.dynamics import DynamicsConfig, DynamicsPredictor
from cerevla_models.dynamics.training import prepare, train


_D = DynamicsConfig()


@dataclass(kw_only=True)
class TrainDynamicsConfig(FitFlags, CommandConfig):
    frames: Path  # frames.parquet of nominal rollouts (state, eef_pos, env_state, action)
    out: Path  # checkpoint folder
    k: int = _D.k  # ticks ahead the prediction is due
    width: int = _D.width
    blocks: int = _D.blocks
    loss: str = _D.loss  # cosine, or both (MSE + cosine)

    POSITIONAL = ("frames",)

    def validate(self) -> "TrainDynamicsConfig":
        if self.loss not in ("cosine", "both"):
            raise InputError(None, f"--loss must be cosine or both, got {self.loss!r}")
        return self


CONFIG = TrainDynamicsConfig


def handle(args) -> dict:
    t0 = time.perf_counter()
    if args.k < 1:
        raise InputError(None, f"--k must be >= 1, got {args.k}")
    fit_cfg = args.fit_config()
    cfg = DynamicsConfig(k=args.k, width=args.width, blocks=args.blocks, loss=args.loss)
    cfg = replace(cfg, robot_type=table_metadata(args.frames).get("robot_type") or cfg.robot_type)
    data = prepare(read_table(args.frames), cfg, args.frames)  # the robot says what an action is
    cfg = replace(cfg, action_dim=data["a"].shape[1])
    model, stats, result = train(data, cfg, fit_cfg, progress=not args.json)
    return finish(args, DynamicsPredictor(model, stats), len(data["z"]), fit_cfg, result, t0, f"k = {cfg.k}")
