"""`cerevla-data anchors frames.parquet --out anchors.parquet`: the ticks worth labelling (a nontrivial
native correction)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from cerevla_data.atomic import write_parquet
from cerevla_data.config.parse import CommandConfig
from cerevla_data.labels.anchors import LIBERO_MIN_CORRECTION, AnchorConfig, select_anchors
from cerevla_data.sim.libero.suites import is_libero_name
from cerevla_data.tables_io import read_table


_A = AnchorConfig()


@dataclass(kw_only=True)
class AnchorFlags:
    """Which ticks become anchors (`cerevla_data.labels.anchors.AnchorConfig`)."""

    k: int = _A.k  # prefix length K (ticks)
    # smallest ||a_native - a_nominal||_2 that makes an anchor, in action units (default: 0.5 follower
    # units on the twin, LIBERO_MIN_CORRECTION on LIBERO's OSC actions)
    min_correction: float | None = None
    stride: int = _A.stride  # keep every n-th candidate
    per_episode: int | None = None  # at most this many anchors per episode (stratified by stage)
    seed: int = _A.seed  # seed of the per-episode sampling

    def anchor_config(self, task: str | None = None) -> AnchorConfig:
        default = LIBERO_MIN_CORRECTION if task and is_libero_name(task) else _A.min_correction
        return AnchorConfig(k=self.k, min_correction=default if self.min_correction is None else self.min_correction,
                            stride=self.stride, per_episode=self.per_episode, seed=self.seed)


@dataclass(kw_only=True)
class AnchorsConfig(AnchorFlags, CommandConfig):
    frames: Path  # frames.parquet
    out: Path  # anchors.parquet (written atomically)

    POSITIONAL = ("frames",)


CONFIG = AnchorsConfig


def handle(args: AnchorsConfig) -> dict:
    frames = read_table(args.frames)
    anchors = select_anchors(frames, args.anchor_config(), str(args.frames))
    write_parquet(anchors.to_arrow(), args.out)
    per_stage = {str(s): int(n) for s, n in anchors.group_by("stage").len().sort("stage").iter_rows()}
    if not args.json:
        print(f"wrote {args.out}: {anchors.height} anchors in {anchors['episode_index'].n_unique()} episodes; by stage {per_stage}")
    return {"out": str(args.out), "anchors": anchors.height, "by_stage": per_stage}
