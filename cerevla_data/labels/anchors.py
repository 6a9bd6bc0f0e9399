"""Anchor selection: the ticks worth labelling (docs/architecture.md, "Data flow"; `cerevla-data anchors`).

An anchor is a tick with a nontrivial native correction (||a_native - a_nominal||_2 above a
threshold) that leaves K recorded ticks after it. Optionally every `stride`-th candidate, and
at most `per_episode` anchors per episode, split evenly over the stages present (stratified),
drawn with a seed. Pure polars; same inputs and seed give the same anchors.
"""

from __future__ import annotations

from dataclasses import dataclass

import polars as pl

from cerevla_data.errors import InputError


HORIZON = 5  # K: the ticks each branch of a label is replayed (the paper's K)
# LIBERO's OSC actions live in [-1, 1] (0.05 m per unit): a correction of 0.1 is ~5 mm of goal offset.
LIBERO_MIN_CORRECTION = 0.1


@dataclass(frozen=True)
class AnchorConfig:
    k: int = HORIZON
    min_correction: float = 0.5  # follower units (~0.5 % of a joint's range); LIBERO: LIBERO_MIN_CORRECTION
    stride: int = 1
    per_episode: int | None = None
    seed: int = 0


def correction_norm() -> pl.Expr:
    diff = pl.col("action_native").list.eval(pl.element()) - pl.col("action_nominal").list.eval(pl.element())
    return diff.list.eval(pl.element().pow(2)).list.sum().sqrt()


def select_anchors(frames: pl.DataFrame, cfg: AnchorConfig = AnchorConfig(), path: str | None = None) -> pl.DataFrame:
    """Table of anchors: episode_index, frame_index, stage, correction_norm (sorted)."""
    missing = [c for c in ("action_native", "action_nominal") if c not in frames.columns]
    if missing:
        raise InputError(path, f"no {', '.join(missing)} column: anchors need native and nominal actions")
    if cfg.k < 1 or cfg.stride < 1:
        raise InputError(path, "k and stride must be >= 1")
    stage = pl.col("stage").cast(pl.Int8) if "stage" in frames.columns else pl.lit(0, pl.Int8)
    cand = (
        frames.lazy()
        .select(
            "episode_index", "frame_index", stage.alias("stage"),
            correction_norm().alias("correction_norm"),
            (pl.col("frame_index").max().over("episode_index") - pl.col("frame_index")).alias("_left"),
        )
        # The state after K actions must exist: t + K <= last frame + 1.
        .filter((pl.col("correction_norm") > cfg.min_correction) & (pl.col("_left") >= cfg.k - 1))
        .sort("episode_index", "frame_index")
        .filter(pl.int_range(pl.len()).over("episode_index") % cfg.stride == 0)
        .drop("_left")
        .collect()
    )
    if cfg.per_episode is not None:
        cand = _stratified_cap(cand, cfg.per_episode, cfg.seed)
    return cand.sort("episode_index", "frame_index")


def _stratified_cap(cand: pl.DataFrame, cap: int, seed: int) -> pl.DataFrame:
    """At most `cap` per episode, the same share for every stage present (leftover to the others)."""
    ranked = cand.with_columns(
        # A seeded random rank inside each (episode, stage): hash of the keys and the seed.
        pl.struct("episode_index", "frame_index").hash(seed).rank("ordinal").over("episode_index", "stage").alias("_r"),
    )
    # Round-robin over stages: the r-th pick of every stage comes before any (r+1)-th pick.
    ordered = ranked.sort("episode_index", "_r", "stage")
    return ordered.filter(pl.int_range(pl.len()).over("episode_index") < cap).drop("_r")
