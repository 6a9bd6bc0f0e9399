"""`cerevla-data label DIR|frames.parquet --out labels.parquet`: anchors -> state-restore replays ->
signed H5 labels + the 21-d features, the product's main job.

Labels anchors by replaying the recorded native and nominal K-prefixes from the restored sim state
(eq:h5_oracle) and joins the 21-d features; `--governor.h1` is the H1 provider the features carry
(geometric, or rssm:DIR).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from cerevla_data.cli.anchors import AnchorFlags
from cerevla_data.config.parse import CommandConfig
from cerevla_data.config.sections import LEGACY, Executor, GovernorSection
from cerevla_data.errors import InputError
from cerevla_data.labels.job import JobConfig, run as run_job
from cerevla_data.labels.replay import LabelConfig

_L = LabelConfig()


@dataclass(kw_only=True)
class LabelCommandConfig(AnchorFlags, Executor, CommandConfig):
    source: Path  # a LeRobot dataset dir or a frames table
    out: Path  # labels.parquet (written atomically)
    eps: float = _L.eps  # dead band on delta_u, metres (default 1 mm)
    task: str = _L.task  # task the snapshots come from
    governor: GovernorSection = field(default_factory=lambda: GovernorSection(h1="geometric"))  # only its h1 is read
    threads: int | None = None  # replay threads per process (default: the cores available to this process / workers)
    resume: bool = False  # keep finished shards of an interrupted run
    audit: int = 0  # also replay N random anchors from their episode start and check X_t bit-exactly
    features_only: bool = False  # no replays: the 21-d features for every frame (e.g. a real-robot recording)

    POSITIONAL = ("source",)
    LEGACY = LEGACY["governor"]

    def validate(self) -> "LabelCommandConfig":
        self.check_executor()
        if self.threads is not None and self.threads < 1:
            raise InputError(None, f"--threads must be >= 1, got {self.threads}")
        return self


CONFIG = LabelCommandConfig


def available_cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def handle(args: LabelCommandConfig) -> dict:
    threads = args.threads or max(1, available_cores() // args.workers)
    cfg = JobConfig(
        label=LabelConfig(k=args.k, eps=args.eps, task=args.task), anchors=args.anchor_config(args.task),
        h1=args.governor.h1 or "geometric",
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
