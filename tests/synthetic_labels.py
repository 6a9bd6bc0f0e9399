"""A realistic synthetic labels table (the `cerevla-data label` schema) for H5 / governor tests.

Episodes differ in anchor count; beneficial anchors outnumber harmful ones; a band of small
|delta_u| gives neutral rows; delta_u depends on a few features (h1_score most), plus an
episode effect and noise, so a linear model finds signal but not a perfect split.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl

from cerevla_data.tables import FEATURE_NAMES, LABEL_KEYS, STAGES, WINDOWS

EPS = 0.02


def synthetic_labels(n_episodes: int = 12, anchors: tuple[int, int] = (8, 80), seed: int = 0) -> pl.DataFrame:
    rng = np.random.default_rng(seed)
    counts = rng.integers(anchors[0], anchors[1], size=n_episodes)
    episode = np.repeat(np.arange(n_episodes), counts)
    n = episode.size
    length = rng.integers(300, 600, size=n_episodes)[episode]
    frame = (rng.random(n) * length).astype(np.int64)
    progress = frame / length
    stage = np.digitize(progress, [0.45, 0.8]).astype(np.int8)  # approach -> place -> closure
    residual = rng.lognormal(np.log(0.03), 0.5, size=(n, len(WINDOWS)))
    cos = np.clip(0.9 + 0.08 * rng.standard_normal((n, len(WINDOWS))), -1, 1)
    alpha = rng.uniform(0.2, 1.0, size=(n, len(WINDOWS)))
    h1_true = rng.standard_normal(n) * 0.05
    cols = {
        "h1_score": h1_true + 0.03 * rng.standard_normal(n),
        "log_cf_relation_norm": rng.normal(-4.0, 1.0, n),
        "dist_obj_eef": np.abs(rng.normal(0.08, 0.05, n)) * (stage == 0) + 0.01,
        "dist_obj_goal": np.abs(rng.normal(0.2, 0.08, n)),
        "closure_error": np.abs(rng.normal(0.3, 0.2, n)) * (stage == 2),
        "episode_progress": progress,
        **{f"stage_progress_{w}": rng.uniform(0, 1, n) for w in WINDOWS},
        **{f"residual_norm_mean_{w}": residual[:, i] for i, w in enumerate(WINDOWS)},
        **{f"cos_nominal_native_mean_{w}": cos[:, i] for i, w in enumerate(WINDOWS)},
        **{f"alpha_mean_{w}": alpha[:, i] for i, w in enumerate(WINDOWS)},
        **{f"stage_onehot_{s}": (stage == i).astype(np.float64) for i, s in enumerate(STAGES)},
    }
    episode_effect = rng.normal(0.0, 0.02, n_episodes)[episode]
    delta_u = (
        0.03  # residuals help more often than they hurt: class imbalance
        + 1.0 * h1_true
        + 0.3 * (cos[:, 0] - 0.9)
        - 0.6 * (residual[:, 1] - 0.03)
        + 0.02 * (stage == 2)
        + episode_effect
        + 0.03 * rng.standard_normal(n)
    )
    u_nominal = -cols["dist_obj_goal"]
    keys = {
        "episode_index": episode.astype(np.int64),
        "frame_index": frame,
        "stage": stage,
        "k": np.full(n, 5, dtype=np.int32),
        "u_native": u_nominal + delta_u,
        "u_nominal": u_nominal,
        "delta_u": delta_u,
        "label": (np.sign(delta_u) * (np.abs(delta_u) > EPS)).astype(np.int8),
    }
    table = pl.DataFrame({**keys, **{name: cols[name] for name in FEATURE_NAMES}})
    assert list(table.columns) == [*LABEL_KEYS, *FEATURE_NAMES]
    return table.with_columns(pl.lit("synthetic").alias("source_fingerprint"))


def write_labels(table: pl.DataFrame, path: Path) -> Path:
    table.write_parquet(path)
    return path
