"""`cerevla-data perceive DATASET --out frames.parquet`: the orange perceived from a dataset's videos."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from cerevla_data.cli.runner import add_common


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "perceive",
        help="LeRobot dataset with camera videos -> frames.parquet with the perceived orange",
        description="Decode a LeRobot v3.0 dataset's camera videos (LeRobot's decoder), run the orange estimator "
        "on every frame and write the frames table with env_state, eef_pos, stage and perception from the "
        "images and joints alone. Needs the `deploy` and `perception` extras.",
    )
    p.add_argument("dataset", metavar="DIR", type=Path, help="dataset root (holds meta/info.json)")
    p.add_argument("--out", required=True, type=Path, help="frames Parquet file to write (atomically)")
    p.add_argument("--perception", type=Path, metavar="CONFIG.json",
                   help="camera calibrations + scene (from `cerevla-deploy calibrate-camera`); "
                   "default for a twin dataset: the twin's own cameras")
    add_common(p)
    p.set_defaults(func=handle)


def handle(args: argparse.Namespace) -> dict[str, Any]:
    from cerevla_data.perception.job import perceive

    s = perceive(args.dataset, args.out, args.perception)
    if not args.json:
        line = (f"wrote {s['out']}: {s['episodes']} episodes, {s['frames']} frames, orange seen on "
                f"{s['seen_rate']:.0%} ({', '.join(s['cameras'])}; {s['frames_per_s']:.0f} frames/s)")
        if s.get("truth_median_err_mm") is not None:
            line += f"; vs recorded truth: median {s['truth_median_err_mm']} mm, p95 {s['truth_p95_err_mm']} mm"
        print(line)
    return s
