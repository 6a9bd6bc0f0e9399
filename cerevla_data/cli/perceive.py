"""`cerevla-data perceive DATASET --out frames.parquet`: the orange perceived from a dataset's videos.

Decodes a LeRobot v3.0 dataset's camera videos (LeRobot's decoder), runs the orange estimator on
every frame and writes the frames table with env_state, eef_pos, stage and perception from the
images and joints alone. Needs the `deploy` and `perception` extras.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cerevla_data.config.parse import CommandConfig
from cerevla_data.config.sections import PerceptionSection


@dataclass(kw_only=True)
class PerceiveConfig(CommandConfig):
    dataset: Path  # dataset root with camera videos (holds meta/info.json)
    out: Path  # frames Parquet file to write (atomically)
    # perception.config: camera calibrations + scene (`cerevla-deploy calibrate-camera`); default for a
    # twin dataset: the twin's own cameras
    perception: PerceptionSection = field(default_factory=PerceptionSection)

    POSITIONAL = ("dataset",)
    LEGACY = {"perception": lambda v: [f"--perception.config={v}"]}


CONFIG = PerceiveConfig


def handle(args: PerceiveConfig) -> dict[str, Any]:
    from cerevla_data.perception.job import perceive  # LeRobot's video decoder (the deploy extra): only here

    s = perceive(args.dataset, args.out, args.perception.config)
    if not args.json:
        line = (f"wrote {s['out']}: {s['episodes']} episodes, {s['frames']} frames, orange seen on "
                f"{s['seen_rate']:.0%} ({', '.join(s['cameras'])}; {s['frames_per_s']:.0f} frames/s)")
        if s.get("truth_median_err_mm") is not None:
            line += f"; vs recorded truth: median {s['truth_median_err_mm']} mm, p95 {s['truth_p95_err_mm']} mm"
        print(line)
    return s
