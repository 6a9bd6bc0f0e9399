"""`cerevla-data calibrate-error-model`: fit the estimator's error model on rendered twin episodes."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from cerevla_data.cli.collect import _names, _size
from cerevla_data.cli.runner import add_common
from cerevla_data.errors import InputError
from cerevla_data.rollout.error_calibration import DEFAULT_MODES, RESIDUAL, calibrate
from cerevla_data.rollout.pool import add_executor_flags
from cerevla_data.runtime.modes import COLLECT_MODES
from cerevla_data.sim.view import DEFAULT_IMAGE_SIZE


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "calibrate-error-model",
        help="measure the rendered orange estimator on twin episodes -> error_model.json "
             "(perception source error_model:FILE)",
        description="Run seeded twin episodes (seeds S..S+N-1 under each mode: by default expert, base and frr with "
        "the noisy_expert stand-in; name the modes the model will stand in for, e.g. --modes expert,base,frr_mod,cerevla "
        "--residual frr:DIR --h5 H5 --thresholds FILE) with the orange estimator on rendered front and wrist frames, "
        "record per tick its "
        "camera estimates beside their ray-cast emulation, and fit the error model (misses, errors, held-test "
        "disagreements per camera and situation class). Writes JSON atomically. Needs GL and the `perception` extra.",
    )
    p.add_argument("--episodes", type=int, default=10, metavar="N", help="episodes per mode (default 10)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="seed of the first episode (default 0)")
    p.add_argument("--out", required=True, type=Path, metavar="FILE", help="error model JSON to write")
    p.add_argument("--modes", type=_names, default=DEFAULT_MODES, metavar="MODES",
                   help=f"execution modes to run (default {','.join(DEFAULT_MODES)}; the governed ones need --h5)")
    p.add_argument("--residual", default=RESIDUAL, metavar="SPEC",
                   help=f"residual of the frr modes: frr:DIR (a trained FRR) or {RESIDUAL} (the stand-in, default)")
    p.add_argument("--h5", metavar="FILE", help="h5.json (or its folder) governing the governed modes")
    p.add_argument("--thresholds", metavar="FILE", help="the governed modes' thresholds (default GovernorConfig's)")
    p.add_argument("--image_size", type=_size, default=DEFAULT_IMAGE_SIZE, metavar="WxH",
                   help="camera image size the estimator sees (default 320x240, as TwinView renders)")
    p.add_argument("--records", type=Path, metavar="FILE",
                   help="also write the per-tick measurements (rendered beside emulated, Parquet)")
    p.add_argument("--resume", action="store_true", help="keep the episodes an interrupted run finished")
    add_executor_flags(p)
    add_common(p)
    p.set_defaults(func=handle)


def handle(args: argparse.Namespace) -> dict[str, Any]:
    unknown = [m for m in args.modes if m not in COLLECT_MODES]
    if unknown or not args.modes:
        raise InputError(None, f"unknown mode(s) {', '.join(unknown) or '(none)'}; known: {', '.join(COLLECT_MODES)}")
    s = calibrate(args.episodes, args.seed, args.out, args.modes, args.image_size, args.resume, args.records,
                  args.residual, args.h5, args.thresholds, args.workers, args.executor, args.address)
    if not args.json:
        print(f"wrote {s['out']}: {s['episodes']} episodes, {s['ticks']} ticks ({', '.join(s['modes'])}); rendered "
              f"estimator median {s['rendered_median_err_mm']} mm, p95 {s['rendered_p95_err_mm']} mm, miss "
              f"{s['rendered_miss_rate']:.1%}; emulation held agreement {s['emulation_held_agreement']:.1%} "
              f"({s['seconds']:.0f} s)")
    return s
