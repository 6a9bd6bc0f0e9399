"""`cerevla-models train-nominal DATASET_DIR --out DIR`: train LeRobot's ACT as the twin's frozen nominal VLA.

DATASET_DIR is a local LeRobot v3.0 dataset (e.g. `cerevla-data collect --mode expert`). ACT sees
`observation.state` + `observation.environment_state` (no images, no downloads:
`pretrained_backbone_weights=None`) and predicts 50-action chunks of `action`. DIR gets
`policy.save_pretrained` (config.json + model.safetensors), both processors
(policy_preprocessor.json / policy_postprocessor.json + safetensors stats) and training.json; it
reloads with `ACTPolicy.from_pretrained(DIR)` and drives the twin through
`cerevla_models.nominal.LeRobotChunkPolicy.from_pretrained(DIR)`. Same data and seed -> same weights.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from cerevla_data.cli.runner import add_common
from cerevla_data.errors import InputError
from cerevla_models.nominal.training import NominalTrainConfig, load_metadata


def _parse_episodes(text: str | None) -> list[int] | None:
    if text is None:
        return None
    try:
        eps = sorted({int(x) for x in text.split(",") if x.strip()})
    except ValueError:
        raise InputError(None, f"--episodes must be comma-separated integers, got {text!r}") from None
    if not eps or eps[0] < 0:
        raise InputError(None, f"--episodes must list episode indices >= 0, got {text!r}")
    return eps


def handle(args: argparse.Namespace) -> dict:
    for name in ("steps", "batch", "chunk", "dim_model"):
        if getattr(args, name) < 1:
            raise InputError(None, f"--{name} must be >= 1, got {getattr(args, name)}")
    if not args.lr > 0:
        raise InputError(None, f"--lr must be > 0, got {args.lr}")
    tcfg = NominalTrainConfig(
        steps=args.steps, batch_size=args.batch, chunk_size=args.chunk, n_action_steps=args.chunk, lr=args.lr,
        seed=args.seed, dim_model=args.dim_model, dim_feedforward=args.dim_feedforward, kl_weight=args.kl_weight,
        threads=args.threads, episodes=_parse_episodes(args.episodes),
    )
    meta = load_metadata(args.dataset)  # fail fast, before the heavy imports below
    if tcfg.episodes is not None and tcfg.episodes[-1] >= meta.total_episodes:
        raise InputError(args.dataset, f"--episodes lists {tcfg.episodes[-1]} but the dataset has {meta.total_episodes}")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from cerevla_models.nominal.training import save, train

    result = train(args.dataset, tcfg, progress=not args.json)
    k = max(1, min(50, len(result.losses) // 10))
    initial = sum(result.losses[:k]) / k
    final = sum(result.losses[-k:]) / k
    summary = {
        "out": str(args.out), "dataset": str(args.dataset), "policy": "act", "frames": result.frames,
        "episodes": result.episodes, "steps": tcfg.steps, "batch": tcfg.batch_size, "chunk": tcfg.chunk_size,
        "seed": tcfg.seed, "params": result.params, "initial_loss": round(initial, 4), "final_loss": round(final, 4),
        "seconds": round(result.seconds, 2),
    }
    save(result, args.out, tcfg, summary)
    if not args.json:
        print(f"wrote {args.out}: ACT {result.params} parameters, loss {initial:.3f} -> {final:.3f} over "
              f"{tcfg.steps} steps on {result.frames} frames ({result.episodes} episodes), {result.seconds:.0f} s")
    return summary


def register(sub: argparse._SubParsersAction) -> None:
    d = NominalTrainConfig()
    p = sub.add_parser("train-nominal", help="train LeRobot ACT (state-only) as the twin's nominal chunk policy",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dataset", type=Path, help="local LeRobot v3.0 dataset folder")
    p.add_argument("--out", type=Path, required=True, help="policy folder (LeRobot save_pretrained layout)")
    p.add_argument("--steps", type=int, default=d.steps, help=f"optimizer steps (default {d.steps})")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--chunk", type=int, default=d.chunk_size, help="ACT chunk_size = n_action_steps (default 50)")
    p.add_argument("--batch", type=int, default=d.batch_size, help=f"frames per step (default {d.batch_size})")
    p.add_argument("--lr", type=float, default=d.lr)
    p.add_argument("--dim_model", type=int, default=d.dim_model)
    p.add_argument("--dim_feedforward", type=int, default=d.dim_feedforward)
    p.add_argument("--kl_weight", type=float, default=d.kl_weight)
    p.add_argument("--episodes", default=None, help="train on these episode indices only, e.g. 0,1,2 (default all)")
    p.add_argument("--threads", type=int, default=d.threads, help="torch CPU threads (0 = torch default)")
    add_common(p)
    p.set_defaults(func=handle)
