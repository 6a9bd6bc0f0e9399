"""`cerevla-data label DIR|frames.parquet --out labels.parquet`: the product's main job."""

from __future__ import annotations

import os
from pathlib import Path

from cerevla_data.cli.anchors import add_anchor_flags, anchor_config
from cerevla_data.cli.runner import add_common
from cerevla_data.errors import InputError
from cerevla_data.labels.job import JobConfig, run as run_job
from cerevla_data.labels.replay import LabelConfig


def register(sub) -> None:
    p = sub.add_parser(
        "label", help="anchors -> state-restore replays -> signed H5 labels + 21-d features",
        description="Label anchors by replaying the recorded native and nominal K-prefixes from the restored "
        "sim state (eq:h5_oracle) and join the 21-d features.",
    )
    p.add_argument("source", type=Path, metavar="DIR|frames.parquet", help="a LeRobot dataset dir or a frames table")
    p.add_argument("--out", type=Path, required=True, help="labels.parquet (written atomically)")
    add_anchor_flags(p)
    p.add_argument("--eps", type=float, default=LabelConfig().eps, help="dead band on delta_u, metres (default 1 mm)")
    p.add_argument("--task", default=LabelConfig().task, help="twin task the snapshots come from")
    p.add_argument("--h1", default="geometric", help="H1 provider: geometric | rssm:DIR")
    p.add_argument("--threads", type=int, default=None,
                   help="replay threads per process (default: the cores available to this process / workers)")
    p.add_argument("--workers", type=int, default=1,
                   help="processes (or Ray tasks in flight); threads already use one machine's cores")
    p.add_argument("--executor", choices=("local", "ray"), default="local")
    p.add_argument("--address", default=None, help="Ray cluster address (default: start a local Ray)")
    p.add_argument("--resume", action="store_true", help="keep finished shards of an interrupted run")
    p.add_argument("--audit", type=int, default=0, metavar="N",
                   help="also replay N random anchors from their episode start and check X_t bit-exactly")
    p.add_argument("--features_only", action="store_true",
                   help="no replays: write the 21-d features for every frame (e.g. a real-robot recording)")
    add_common(p)
    p.set_defaults(func=run)


def available_cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def run(args) -> dict:
    if args.workers < 1 or (args.threads is not None and args.threads < 1):
        raise InputError(None, f"--workers and --threads must be >= 1, got --workers {args.workers} --threads {args.threads}")
    threads = args.threads or max(1, available_cores() // args.workers)
    cfg = JobConfig(
        label=LabelConfig(k=args.k, eps=args.eps, task=args.task), anchors=anchor_config(args), h1=args.h1,
        workers=args.workers, threads=threads, executor=args.executor, address=args.address, resume=args.resume,
        audit=args.audit, features_only=args.features_only,
    )
    s = run_job(args.source, args.out, cfg)
    if not args.json:
        if s.get("features_only"):
            print(f"wrote {s['out']}: features for {s['rows']} frames (no labels)")
        else:
            audit = "" if not s["audit"] else f"; audit {s['audit']['anchors']} anchors exact={s['audit']['exact']}"
            print(f"wrote {s['out']}: {s['anchors']} anchors in {s['episodes']} episodes, labels {s['labels']}, "
                  f"{s['anchors_per_s']} anchors/s on {s['threads']} thread(s) x {s['workers']} worker(s){audit}")
    return s
