"""`cerevla-models train-frr frames.parquet --out DIR`: train FRR -> DIR/model.safetensors + config.json.

The frames table needs the `expert_chunk` and `nominal_chunk` columns (`cerevla-data collect`
writes them). A `perception` column (the orange estimator's 9 values per tick) becomes the
visual context z_vis. Seeded: the same table, seed, device and threads give identical weights.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

from cerevla_data.atomic import write_json
from cerevla_data.config.parse import CommandConfig
from cerevla_data.errors import InputError
from cerevla_data.seeds import frames_seeds
from cerevla_data.tables_io import read_table, table_metadata
from cerevla_models.frr.configuration_frr import FRRTrainConfig

_T = FRRTrainConfig()  # the defaults, read once (the configuration module needs no torch)


@dataclass(kw_only=True)
class TrainFRRConfig(CommandConfig):
    frames: Path  # frames.parquet from `cerevla-data convert` (with chunk columns)
    out: Path  # output folder: model.safetensors, config.json, training.json
    steps: int = _T.steps  # optimizer steps
    batch_size: int = _T.batch_size  # ticks per batch
    lr: float = _T.lr  # peak AdamW learning rate
    seed: int = _T.seed  # weight init, batch order and flow noise
    device: str = _T.device  # torch device (cpu, cuda, cuda:1)
    threads: int = _T.threads  # torch threads; bit-exact reruns need the same number
    # channels per flow token (default FRRConfig.flow_width = 64; 128 was a little closer to the expert
    # at 1.6x the latency on one core)
    flow_width: int | None = None
    # frames column read as the visual context z_vis: auto (`perception` if the table has it), none, or a name
    visual_column: str = "auto"
    quiet: bool = False  # no progress bar or closing line

    POSITIONAL = ("frames",)
    LEGACY = {"batch": lambda v: [f"--batch_size={v}"]}


CONFIG = TrainFRRConfig


def handle(args) -> dict:
    # torch loads here, not at import, so the other cerevla-models commands start fast
    import torch

    from cerevla_models.frr import FRRTrainConfig, PAPER_PARAMS, config_for_frames, frames_to_data, train

    for name in ("steps", "batch_size", "threads"):
        if getattr(args, name) < 1:
            raise InputError(None, f"--{name} must be at least 1, got {getattr(args, name)}")
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise InputError(None, f"--device {args.device}: no CUDA device here")
    frames = read_table(args.frames)
    visual = None if args.visual_column == "none" else args.visual_column
    if args.flow_width is not None and args.flow_width < 1:
        raise InputError(None, f"--flow_width must be at least 1, got {args.flow_width}")
    width = {"flow_width": args.flow_width} if args.flow_width else {}
    robot = table_metadata(args.frames).get("robot_type")  # the frames' robot (LIBERO's acts in deltas)
    cfg = config_for_frames(frames, args.frames, visual_column=visual, **width, **({"robot_type": robot} if robot else {}))
    data = frames_to_data(frames, cfg, args.frames)
    tcfg = FRRTrainConfig(steps=args.steps, batch_size=args.batch_size, lr=args.lr, seed=args.seed,
                          device=args.device, threads=args.threads)
    result = train(data, cfg, tcfg, progress=not args.quiet)
    result.model.save_pretrained(args.out)
    summary = {
        "out": str(args.out),
        "source": str(args.frames),
        "seeds": frames_seeds(frames),  # episode seed ranges of the training frames (evaluation refuses them)
        "rows": len(data),
        "visual_column": cfg.visual_column, "visual_dim": cfg.visual_dim,
        "episodes": int(len(set(data.episode.tolist()))),
        "params": result.params,
        "paper_params": PAPER_PARAMS,
        "final_loss": result.final_loss,
        "loss_parts": result.parts,
        "seconds": round(result.seconds, 2),
        "train": dataclasses.asdict(tcfg),
    }
    write_json(summary, Path(args.out) / "training.json")
    if not args.quiet:
        print(f"FRR: {result.params / 1e6:.2f} M parameters (paper's CereVLA layer: {PAPER_PARAMS / 1e6:.2f} M); "
              f"final loss {result.final_loss:.4f}; {result.seconds:.0f} s; wrote {args.out}")
    return summary


_T = FRRTrainConfig()  # the defaults, read once (the configuration module needs no torch)

