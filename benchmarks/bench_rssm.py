"""Per-tick latency of the RSSM H1 provider (batch 1, 4 shared prior-noise samples, both branches).

    .venv/bin/python benchmarks/bench_rssm.py [--ckpt DIR] [--ticks 600] [--threads 1] [--json]

One tick = `relation_change_tick(row)` (x_t from the row, z_t = mu_q, nominal and native
branches with the 4 draws, average) + `record_executed(a)` (one GRU step), as the deploy loop
calls them. Without --ckpt a default-size model is trained for a few steps on twin frames
(latency does not depend on the weights' values). Reports median / p90 in ms after warm-up,
the parameter count, and the batch path's rate over the same episode.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from cerevla_data.rollout.frames import frames_from_runs
from cerevla_data.sim.twin import Twin
from cerevla_models.rssm import RSSMConfig, RSSMH1, RSSMModel, RSSMTrainConfig
from cerevla_models.rssm.training import count_params, prepare, train


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ckpt", help="RSSM checkpoint folder (default: train a default-size model for 5 steps)")
    ap.add_argument("--ticks", type=int, default=600)
    ap.add_argument("--warmup", type=int, default=50)
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads (deploy: 1)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    frames = frames_from_runs(Twin(), [1], mode="frr", chunks=True)
    if args.ckpt:
        model = RSSMModel.from_pretrained(args.ckpt)
    else:
        cfg = RSSMConfig()
        model = train(prepare(frames, cfg), cfg, RSSMTrainConfig(steps=5, threads=args.threads), progress=False).model
    provider = RSSMH1(model)
    rows = list(frames.iter_rows(named=True))
    actions = [np.asarray(r["action"]) for r in rows]
    times = []
    provider.reset()
    for i in range(args.warmup + args.ticks):
        j = i % len(rows)
        if j == 0:
            provider.reset()
        t0 = time.perf_counter()
        provider.relation_change_tick(rows[j])
        provider.record_executed(actions[j])
        times.append(time.perf_counter() - t0)
    ms = np.array(times[args.warmup :]) * 1e3
    t0 = time.perf_counter()
    provider.relation_change(frames)
    batch_s = time.perf_counter() - t0
    out = {
        "params": count_params(model), "samples": model.cfg.n_samples, "threads": args.threads, "ticks": args.ticks,
        "tick_ms_median": round(float(np.median(ms)), 3), "tick_ms_p90": round(float(np.percentile(ms, 90)), 3),
        "batch_ticks_per_s": round(frames.height / batch_s, 1),
    }
    if args.json:
        print(json.dumps(out, sort_keys=True))
    else:
        print(f"RSSM H1 per tick (batch 1, {out['samples']} samples, both branches, {args.threads} thread): "
              f"median {out['tick_ms_median']} ms, p90 {out['tick_ms_p90']} ms; {out['params']} parameters; "
              f"batch path {out['batch_ticks_per_s']} ticks/s (one episode)")


if __name__ == "__main__":
    main()
