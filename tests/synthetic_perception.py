"""SYNTHETIC stand-in for the orange estimator's `perception` column (issue #10), for tests only.

Built from the twin's recorded truth (`env_state`, the grasp point, `stage`) plus seeded noise,
in the contract's layout (cerevla_models.perception.PERCEPTION_FIELDS): the front camera sees
the orange with 5 mm noise and drops out on 10 % of the ticks; the wrist camera sees it within
15 cm of the grasp point with 3 mm noise; held = place stage and the orange within 3 cm. A
camera that does not see it reports zeros with confidence 0. The real column comes from the
estimator; nothing outside the tests uses this.
"""

from __future__ import annotations

import numpy as np
import polars as pl

from cerevla_data.sim.tasks.base import PLACE
from cerevla_data.tables_io import column_matrix
from cerevla_models.perception import PERCEPTION_COLUMN, PERCEPTION_DIM


def synthetic_perception(frames: pl.DataFrame, seed: int = 0) -> pl.DataFrame:
    """`frames` with a SYNTHETIC `perception` column (list[float32], 9 values per row)."""
    rng = np.random.default_rng(seed)
    orange = column_matrix(frames, "env_state")[:, 0:3]
    eef = column_matrix(frames, "eef_pos")
    n = len(orange)
    dist = np.linalg.norm(orange - eef, axis=1)
    front_seen = rng.random(n) > 0.1
    wrist_seen = dist < 0.15
    out = np.zeros((n, PERCEPTION_DIM))
    out[:, 0:3] = np.where(front_seen[:, None], orange + rng.normal(0, 0.005, (n, 3)), 0.0)
    out[:, 3] = np.where(front_seen, rng.uniform(0.6, 1.0, n), 0.0)
    out[:, 4:7] = np.where(wrist_seen[:, None], orange + rng.normal(0, 0.003, (n, 3)), 0.0)
    out[:, 7] = np.where(wrist_seen, np.clip(1.0 - dist / 0.15, 0.05, 1.0), 0.0)
    out[:, 8] = (frames.get_column("stage").to_numpy() == PLACE) & (dist < 0.03)
    column = pl.Series(PERCEPTION_COLUMN, out.astype(np.float32)).cast(pl.List(pl.Float32))
    return frames.with_columns(column)
