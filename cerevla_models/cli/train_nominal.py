"""`cerevla-models train-nominal DATASET_DIR --out DIR`: train LeRobot's ACT as a frozen nominal VLA.

DATASET_DIR is a local LeRobot v3.0 dataset (e.g. `cerevla-data collect --mode expert`, on LIBERO
with `--cameras agentview,eye_in_hand`). ACT sees, on the twin, `observation.state` +
`observation.environment_state`; on LIBERO the 8-d state and the recorded cameras as
`observation.images.image` / `image2` (LeRobot's LIBERO policy names). Nothing is downloaded
(`pretrained_backbone_weights=None`); it predicts 50-action chunks of `action`. DIR gets
`policy.save_pretrained` (config.json + model.safetensors), both processors
(policy_preprocessor.json / policy_postprocessor.json + safetensors stats) and training.json; it
reloads with `ACTPolicy.from_pretrained(DIR)` and drives the twin through
`cerevla_models.nominal.LeRobotChunkPolicy.from_pretrained(DIR)`. Same data and seed -> same weights.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from cerevla_data.config.parse import CommandConfig
from cerevla_data.errors import InputError
from cerevla_models.nominal.training import NominalTrainConfig, load_metadata


def _parse_episodes(text: str | None) -> list[int] | None:
    if text is None:
        return None
    try:
        eps = sorted({int(x) for x in text.split(",") if x.strip()})
    except ValueError:
        raise InputError(None, f"--episode_indices must be comma-separated integers, got {text!r}") from None
    if not eps or eps[0] < 0:
        raise InputError(None, f"--episode_indices must list episode indices >= 0, got {text!r}")
    return eps


_N = NominalTrainConfig()


@dataclass(kw_only=True)
class TrainNominalConfig(CommandConfig):
    dataset: Path  # local LeRobot v3.0 dataset folder
    out: Path  # policy folder (LeRobot save_pretrained layout)
    steps: int = _N.steps  # optimizer steps
    seed: int = _N.seed
    chunk: int = _N.chunk_size  # ACT chunk_size = n_action_steps
    batch_size: int = _N.batch_size  # frames per step
    lr: float = _N.lr
    dim_model: int = _N.dim_model
    dim_feedforward: int = _N.dim_feedforward
    kl_weight: float = _N.kl_weight
    episode_indices: str | None = None  # train on these episode indices only, e.g. 0,1,2 (default all)
    threads: int = _N.threads  # torch CPU threads (0 = torch default)

    POSITIONAL = ("dataset",)
    LEGACY = {"batch": lambda v: [f"--batch_size={v}"], "episodes": lambda v: [f"--episode_indices={v}"]}


CONFIG = TrainNominalConfig


def handle(args) -> dict:
    for name in ("steps", "batch_size", "chunk", "dim_model"):
        if getattr(args, name) < 1:
            raise InputError(None, f"--{name} must be >= 1, got {getattr(args, name)}")
    if not args.lr > 0:
        raise InputError(None, f"--lr must be > 0, got {args.lr}")
    tcfg = NominalTrainConfig(
        steps=args.steps, batch_size=args.batch_size, chunk_size=args.chunk, n_action_steps=args.chunk, lr=args.lr,
        seed=args.seed, dim_model=args.dim_model, dim_feedforward=args.dim_feedforward, kl_weight=args.kl_weight,
        threads=args.threads, episodes=_parse_episodes(args.episode_indices),
    )
    meta = load_metadata(args.dataset)  # fail fast, before the heavy imports below
    if tcfg.episodes is not None and tcfg.episodes[-1] >= meta.total_episodes:
        raise InputError(args.dataset, f"--episode_indices lists {tcfg.episodes[-1]} but the dataset has {meta.total_episodes}")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from cerevla_models.nominal.training import save, train  # LeRobot and torch: after the flags are checked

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
