"""`cerevla-data collect`: run the SO-101 twin under an execution mode and record a LeRobot v3.0 dataset."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from cerevla_data.cli.runner import add_common
from cerevla_data.rollout.pool import add_executor_flags
from cerevla_data.runtime.modes import COLLECT_MODES
from cerevla_data.sim.backends import describe_tasks
from cerevla_data.sim.layout import RECORD_IMAGE_SIZE
from cerevla_data.sim.tasks import DEFAULT_TASK
from cerevla_data.sim.view import PERCEPTION_DEFAULT


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "collect",
        help="run the twin and record a LeRobot v3.0 dataset (state-only, or with camera videos)",
        description="Run seeded twin episodes (episode i uses seed S+i) under one execution mode and record "
        "them with LeRobot's own writer; frr/frr_mod run the residual named by --residual (recorded in "
        "meta/cerevla.json). Needs the `deploy` extra.",
    )
    # Task and mode are checked by the handler, not argparse choices, so a bad value is one line.
    p.add_argument("--task", default=DEFAULT_TASK, help=f"task: {describe_tasks()}")
    p.add_argument("--mode", required=True, help=f"execution mode ({', '.join(COLLECT_MODES)}; the governed ones "
                                                 "need --h5)")
    p.add_argument("--residual", metavar="SPEC",
                   help="residual of the frr modes: frr:DIR (a `cerevla-models train-frr` checkpoint: native FRR "
                        "execution) or noisy_expert (the privileged stand-in, named in the metadata)")
    p.add_argument("--h5", metavar="FILE", help="a governed collection (--mode cerevla ...): h5.json (or its folder) "
                                                "of the round before; the dataset records the round")
    p.add_argument("--thresholds", metavar="FILE", help="the governed mode's thresholds (`choose-thresholds` or "
                                                        "`cerevla-eval tune`); default GovernorConfig's")
    p.add_argument("--episodes", type=int, required=True, metavar="N", help="episodes the dataset should hold")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="seed of episode 0 (default 0)")
    p.add_argument("--out", required=True, type=Path, metavar="DIR", help="dataset root to write")
    p.add_argument("--resume", action="store_true",
                   help="continue a dataset collected with the same task, mode and seed up to N episodes")
    p.add_argument("--commit_every", type=int, default=50, metavar="K",
                   help="finalize and commit the dataset every K episodes (what a killed run keeps; default 50)")
    p.add_argument("--perception", default=PERCEPTION_DEFAULT, metavar="SOURCE",
                   help="the robot's view of the orange, which the nominal, FRR and the recorded "
                        "observation.environment_state / observation.perception read: estimator (the twin's rendered "
                        "cameras, default), truth (the simulator's, a named stand-in) or error_model:FILE")
    p.add_argument("--cameras", type=_names, default=(), metavar="NAMES",
                   help="record these cameras as videos: the twin's front,wrist (rendered at --image_size); "
                        "LIBERO's agentview,eye_in_hand (default: none, state-only)")
    p.add_argument("--image_size", type=_size, default=RECORD_IMAGE_SIZE, metavar="WxH",
                   help="the twin's camera image size (default 640x480)")
    add_executor_flags(p)
    add_common(p)
    p.set_defaults(func=handle)


def _names(text: str) -> tuple[str, ...]:
    return tuple(n.strip() for n in text.split(",") if n.strip())


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, e.g. 640x480, got {text!r}") from None
    return w, h


def handle(args: argparse.Namespace) -> dict[str, Any]:
    from cerevla_data.collect import collect  # keeps `cerevla-data --help` free of the sim import cost

    s = collect(args.task, args.mode, args.episodes, args.seed, args.out, args.resume, args.commit_every, args.residual,
                args.cameras, args.image_size, args.perception, args.h5, args.thresholds, args.workers, args.executor,
                args.address)
    if not args.json:
        print(f"wrote {s['out']}: {s['episodes']} episodes ({s['new_episodes']} new), {s['frames']} frames, "
              f"success {s['success_rate']:.0%} ({s['mode']}, {s['seconds']:.1f} s, {s['frames_per_s']:.0f} frames/s)")
    return s
