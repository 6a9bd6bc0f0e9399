"""Throughput of the 21-d feature table, with and without the geometric H1 provider.

    .venv/bin/python benchmarks/bench_features.py [--rows 300000] [--repeat 3]

Builds a synthetic frames table (600-tick episodes, all twin columns as Array[f32]), then prints
the best of `--repeat` runs as seconds per 100k rows for: compute_features without H1,
compute_features with GeometricH1, the provider alone, the same FK as one MuJoCo call per row
(the per-row alternative the vectorized chain replaces), and the per-tick call the deploy loop uses.
The model is built before timing (about 5 s once per process; not feature cost).
"""

from __future__ import annotations

import argparse
import time
from typing import Callable

import numpy as np
import polars as pl

from cerevla_data.labels.features import compute_features
from cerevla_data.labels.h1 import GeometricH1
from cerevla_data.sim.kinematics import Kinematics
from cerevla_data.sim.scene import build_model
from cerevla_data.sim.units import JointUnits

EPISODE_TICKS = 600


def synthetic_frames(rows: int, seed: int = 0) -> pl.DataFrame:
    rng = np.random.default_rng(seed)
    idx = np.arange(rows)

    def vec(dim: int, scale: float) -> pl.Series:
        return pl.Series(rng.normal(0.0, scale, (rows, dim)).astype(np.float32))

    return pl.DataFrame(
        {
            "episode_index": idx // EPISODE_TICKS,
            "frame_index": idx % EPISODE_TICKS,
            "state": vec(6, 30.0), "action": vec(6, 30.0),
            "action_nominal": vec(6, 30.0), "action_native": vec(6, 30.0),
            "alpha": rng.uniform(0, 1, rows).astype(np.float32),
            "stage": ((idx % EPISODE_TICKS) * 3 // EPISODE_TICKS).astype(np.int8),
            "eef_pos": vec(3, 0.2), "env_state": vec(6, 0.2),
        }
    )


def best(fn: Callable[[], object], repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=300_000)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()

    frames = synthetic_frames(args.rows)
    model = build_model()
    h1 = GeometricH1(model)
    h1.relation_change(frames.head(10))  # builds the FK chain

    per_100k = 1e5 / args.rows
    no_h1 = best(lambda: compute_features(frames, None), args.repeat)
    with_h1 = best(lambda: compute_features(frames, h1), args.repeat)
    provider = best(lambda: h1.relation_change(frames), args.repeat)

    kin, units = Kinematics(model), JointUnits.from_model(model)
    sample = units.to_radians(frames["state"].to_numpy()[:20_000])
    mujoco_row = best(lambda: [kin.grasp_point(q) for q in sample], 1) / len(sample) * 3  # 3 postures per row

    row = {c: frames[c].to_numpy()[0] for c in h1.requires}
    ticks = 2_000
    tick = best(lambda: [h1.relation_change_tick(row) for _ in range(ticks)], 1) / ticks

    print(f"frames: {args.rows} rows ({args.rows // EPISODE_TICKS} episodes x {EPISODE_TICKS} ticks), best of {args.repeat}")
    print(f"compute_features, no H1        : {no_h1 * per_100k:7.3f} s / 100k rows ({args.rows / no_h1:,.0f} rows/s)")
    print(f"compute_features, geometric H1 : {with_h1 * per_100k:7.3f} s / 100k rows ({args.rows / with_h1:,.0f} rows/s)")
    print(f"GeometricH1.relation_change    : {provider * per_100k:7.3f} s / 100k rows ({args.rows / provider:,.0f} rows/s)")
    print(f"same FK, one MuJoCo call a row : {mujoco_row * 1e5:7.3f} s / 100k rows ({1 / mujoco_row:,.0f} rows/s)")
    print(f"relation_change_tick (deploy)  : {tick * 1e3:7.3f} ms / tick")


if __name__ == "__main__":
    main()
