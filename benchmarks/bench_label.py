"""Labeller throughput (the project's main performance figure), all measured in this run.

    python benchmarks/bench_label.py [--episodes 6] [--naive-anchors 40]

On 300-tick twin episodes, every tick with a nontrivial correction is an anchor.
- ours: `label_episode` (restore, K native ticks, restore, K nominal ticks, relation, utility)
  in this process, one core;
- limit: bare MuJoCo for the same work (2 x mj_setState + 2 x K x (ctrl write + mj_step));
- naive: re-simulate from the episode start for each branch (t + K ticks, twice), on a
  sample of anchors spread over the episode;
- scaling: the same shards through the process pool with 1 and 2 warm workers.
"""

from __future__ import annotations

import argparse
import multiprocessing
import time
from concurrent.futures import ProcessPoolExecutor

import mujoco
import numpy as np
import polars as pl

from cerevla_data.labels.anchors import select_anchors
from cerevla_data.labels.executors import _replayer, run_shard
from cerevla_data.labels.job import _episode_arrays
from cerevla_data.labels.replay import LabelConfig, Replayer, label_episode
from cerevla_data.sim.frames import frames_from_runs
from cerevla_data.sim.physics import STATE_SPEC
from cerevla_data.sim.twin import Twin

T = 300


def episodes_of_length(twin: Twin, n: int) -> pl.DataFrame:
    """n episodes of exactly T ticks (runs that last at least T, cut at T)."""
    parts, seed = [], 0
    while len(parts) < n:
        f = frames_from_runs(twin, [seed], max_ticks=T)
        if f.height == T:
            parts.append(f.with_columns(pl.lit(len(parts), pl.Int64).alias("episode_index")))
        seed += 1
    return pl.concat(parts)


def jobs_for(frames: pl.DataFrame, cfg: LabelConfig) -> list[dict]:
    anchors = select_anchors(frames)
    jobs = []
    for (e,), rows in anchors.group_by("episode_index", maintain_order=True):
        ep = frames.filter(pl.col("episode_index") == e).sort("frame_index")
        jobs.append({"episode_index": e, "arrays": _episode_arrays(ep), "rows": rows["frame_index"].to_numpy(),
                     "stages": rows["stage"].to_numpy(), "cfg": cfg})
    return jobs


def bare(rep: Replayer, job: dict, k: int) -> None:
    m, d, ids, sub = rep.model, rep.data, rep.ids, rep.substeps
    a = job["arrays"]
    nat, nom, states = rep.to_ctrl(a["action_native"]), rep.to_ctrl(a["action_nominal"]), a["sim_state"]
    for t in job["rows"]:
        for ctrl in (nat, nom):
            mujoco.mj_setState(m, d, states[t], STATE_SPEC)
            for c in ctrl[t : t + k]:
                d.ctrl[ids] = c
                mujoco.mj_step(m, d, sub)


def naive(rep: Replayer, job: dict, k: int, picks: np.ndarray) -> None:
    m, d, ids, sub = rep.model, rep.data, rep.ids, rep.substeps
    a = job["arrays"]
    executed, nat, nom = rep.to_ctrl(a["action"]), rep.to_ctrl(a["action_native"]), rep.to_ctrl(a["action_nominal"])
    for t in picks:
        for ctrl in (nat, nom):
            mujoco.mj_setState(m, d, a["sim_state"][0], STATE_SPEC)
            for c in np.concatenate([executed[:t], ctrl[t : t + k]]):
                d.ctrl[ids] = c
                mujoco.mj_step(m, d, sub)
            mujoco.mj_forward(m, d)
            rep.twin.relation()


def pool_rate(jobs: list[dict], workers: int, task: str) -> float:
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_replayer, initargs=(task,)) as pool:
        list(pool.map(time.sleep, [0.5] * workers))  # every worker initialized (model built)
        t0 = time.perf_counter()
        n = sum(len(out["label"]) for _, out in pool.map(run_shard, jobs))
        return n / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--naive-anchors", type=int, default=40)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    cfg = LabelConfig()
    rep = Replayer(cfg.task)
    frames = episodes_of_length(rep.twin, args.episodes)
    jobs = jobs_for(frames, cfg)
    n = sum(len(j["rows"]) for j in jobs)
    print(f"{args.episodes} episodes x {T} ticks, {n} anchors, K = {cfg.k}")

    def ours_pass() -> None:
        for j in jobs:
            label_episode(rep, j["arrays"], j["rows"], j["stages"], cfg)

    def limit_pass() -> None:
        for j in jobs:
            bare(rep, j, cfg.k)

    # Interleaved repeats, best of each: the machine is shared and noisy.
    best = {"ours": np.inf, "limit": np.inf}
    for _ in range(args.repeats):
        for name, fn in (("ours", ours_pass), ("limit", limit_pass)):
            t0 = time.perf_counter()
            fn()
            best[name] = min(best[name], time.perf_counter() - t0)
    ours, limit = n / best["ours"], n / best["limit"]
    rng = np.random.default_rng(0)
    per_job = max(1, args.naive_anchors // len(jobs))
    t0, m = time.perf_counter(), 0
    for j in jobs:  # a uniform sample of anchor times, so the mean t matches the full set
        picks = rng.choice(j["rows"], size=min(per_job, len(j["rows"])), replace=False)
        naive(rep, j, cfg.k, picks)
        m += len(picks)
    slow = m / (time.perf_counter() - t0)
    mean_t = np.mean(np.concatenate([j["rows"] for j in jobs]))
    print(f"mean anchor time {mean_t:.0f}: naive does {2 * (mean_t + cfg.k):.0f} ticks per anchor, ours {2 * cfg.k} "
          f"(ceiling {(mean_t + cfg.k) / cfg.k:.1f}x)")
    one = pool_rate(jobs, 1, cfg.task)
    two = pool_rate(jobs, 2, cfg.task)
    print(f"ours (1 core)      : {ours:8.1f} anchors/s")
    print(f"physical limit     : {limit:8.1f} anchors/s   ours/limit = {ours / limit:.2f}  (goal >= 0.80)")
    print(f"naive re-simulation: {slow:8.1f} anchors/s   ours/naive = {ours / slow:.1f}x (goal >= 25x)")
    print(f"pool, 1 worker     : {one:8.1f} anchors/s")
    print(f"pool, 2 workers    : {two:8.1f} anchors/s   2/1 = {two / one:.2f}x (goal >= 1.8x)")


if __name__ == "__main__":
    main()
