"""A frames table straight from twin rollouts, without the LeRobot round trip.

Same columns and dtypes as `cerevla-data convert` gives for a `collect`ed dataset (with the
two chunk columns only when `chunks=True`); used by evaluation, benchmarks and tests.
"""

from __future__ import annotations

import numpy as np
import polars as pl

from cerevla_data.rollout.runner import Runner
from cerevla_data.sim.twin import Twin

VECTOR_COLUMNS = ("state", "action", "action_nominal", "action_native", "eef_pos", "env_state", "perception", "sim_state")
CHUNK_COLUMNS = ("expert_chunk", "nominal_chunk")


def frames_from_runs(twin: Twin, seeds, mode: str = "frr", max_ticks: int | None = None,
                     runner: Runner | None = None, chunks: bool = False) -> pl.DataFrame:
    """One episode per seed (episode_index 0, 1, ...), cut at `max_ticks` if given."""
    runner = runner or Runner(twin, "noisy_expert")
    parts = []
    for e, seed in enumerate(seeds):
        res = runner.run(seed, mode, record=True)
        log = res.log.arrays()
        n = len(log["action"]) if max_ticks is None else min(max_ticks, len(log["action"]))
        cols = {
            "episode_index": np.full(n, e, np.int64),
            "frame_index": np.arange(n, dtype=np.int64),
            "timestamp": np.arange(n) / twin.task.scene.control_hz,
            "task_index": np.zeros(n, np.int64),
            "task": [twin.task.instruction] * n,
            "alpha": log["alpha"][:n].astype(np.float32),
            "plan_age": log["plan_age"][:n].astype(np.int32),
            "chunk_id": log["chunk_id"][:n].astype(np.int32),
            "stage": log["stage"][:n].astype(np.int8),
            "seed": np.full(n, seed, np.int64),
            "success": np.full(n, res.success),
        }
        for c in VECTOR_COLUMNS + (CHUNK_COLUMNS if chunks else ()):
            dtype = pl.Float64 if c == "sim_state" else pl.Float32
            cols[c] = pl.Series(c, log[c][:n]).cast(pl.Array(dtype, log[c].shape[1])).cast(pl.List(dtype))
        parts.append(pl.DataFrame(cols))
    return pl.concat(parts)
