"""FRR on this machine: per-tick latency of `propose`, and (optionally) closed-loop twin success.

    .venv/bin/python benchmarks/bench_frr.py [--checkpoint DIR] [--ticks 500] [--threads 1]
    .venv/bin/python benchmarks/bench_frr.py --checkpoint DIR --closed-loop 20 --seed 1000
    .venv/bin/python benchmarks/bench_frr.py --ablation

Ablation: the same small FRR (600 steps) trained on frr-mode twin episodes (seeds 0, 2, 3, 5)
with the default design and with one choice changed (the paper's 8-d s_t, no correction
weighting in M, no velocity regulariser), scored on a held-out episode (seed 4): how far the
corrected first action is from the expert's, against the uncorrected nominal one.

Latency: batch 1, encode + 4 candidates x 4 Heun steps + selection (torch eager; the exported
graph is timed beside it by bench_tick.py), timed after warm-up on the ticks of a twin episode. Without --checkpoint it times an untrained twin-sized model (same shapes
and cost). Closed loop: `base`, `frr` (alpha = 1) and `frr_mod` on the same seeds S..S+N-1, with
paired Recovery / Harm against `base`. Use seeds the checkpoint was not trained on.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import polars as pl
import torch

from cerevla_data.rollout.runner import Runner
from cerevla_data.sim.policies import ScriptedNominal
from cerevla_data.sim.twin import Twin
from cerevla_data.sim.units import clip_units
from cerevla_data.sim.view import TwinView
from cerevla_models.frr import FRRConfig, FRRModel, FRRResidual, PAPER_PARAMS, count_params
from cerevla_models.metrics import paired_recovery_harm, success_rate


def latency(source: FRRResidual, ticks: int, warmup: int, threads: int) -> None:
    twin = Twin()
    nominal, view = ScriptedNominal(twin), TwinView()
    obs = view(twin.reset(0))
    nominal.reset(0)
    source.reset(0)
    chunk, times = None, []
    for tick in range(warmup + ticks):
        age = tick % nominal.replan_every
        if age == 0:
            chunk = nominal.chunk(obs)
        t0 = time.perf_counter()
        delta, alpha = source.propose(obs, chunk, age)
        times.append(time.perf_counter() - t0)
        obs = view(twin.step(clip_units(chunk[age] + alpha * delta)))
    ms = np.array(times[warmup:]) * 1e3
    n = count_params(source.model)
    print(f"FRR parameters: {n:,} ({n / 1e6:.2f} M; paper's CereVLA layer {PAPER_PARAMS / 1e6:.2f} M)")
    print(f"propose, batch 1, {source.cfg.n_candidates} candidates x {source.cfg.heun_steps} Heun steps + selection, "
          f"{threads} thread(s), {len(ms)} ticks after {warmup} warm-up:")
    print(f"  median {statistics.median(ms):.2f} ms | p90 {np.percentile(ms, 90):.2f} ms | max {ms.max():.2f} ms")


def closed_loop(checkpoint: str, episodes: int, seed: int) -> None:
    twin = Twin()
    seeds = list(range(seed, seed + episodes))
    results = {}
    for mode in ("base", "frr", "frr_mod"):
        runner = Runner(twin, f"frr:{checkpoint}")
        t0 = time.perf_counter()
        results[mode] = pl.DataFrame({"seed": seeds, "success": [runner.run(s, mode).success for s in seeds]})
        sr = success_rate(results[mode].get_column("success").to_numpy())
        line = f"{mode:8s} success {sr.successes}/{sr.n} (Wilson 95 %: {100 * sr.low:.0f}-{100 * sr.high:.0f} %)"
        if mode != "base":
            p = paired_recovery_harm(results["base"], results[mode])
            line += f" | vs base: Recovery {p.recovery:.0f}, Harm {p.harm:.0f}, Net {p.net:+.0f}"
        print(f"{line} | {time.perf_counter() - t0:.0f} s", flush=True)


ABLATION = {"default": {}, "paper_state": {"state": "paper"}, "no_correction_weighting": {"no_correction_weight": 1.0},
            "no_regulariser": {"smooth_weight": 0.0}}


def ablation() -> None:
    from cerevla_models.frr import FRRTrainConfig, config_for_frames, frames_to_data, propose, train
    from cerevla_data.rollout.frames import frames_from_runs

    frames = frames_from_runs(Twin(), (0, 2, 3, 5, 4), mode="frr", chunks=True)
    held = pl.col("episode_index") == 4
    for name, change in ABLATION.items():
        cfg = config_for_frames(frames.filter(~held), hidden_dim=64, flow_width=64, flow_blocks=2, time_embed_dim=16, **change)
        model = train(frames_to_data(frames.filter(~held), cfg), cfg,
                      FRRTrainConfig(steps=600, batch_size=128, lr=2e-3, seed=0), progress=False).model
        data = frames_to_data(frames.filter(held), cfg)
        p = propose(model, data.context, torch.Generator().manual_seed(0))
        a_n, a_e = data.context.a_nominal, data.expert[:, 0]
        zero, frr = (a_n - a_e).norm(dim=1), (a_n + p.delta - a_e).norm(dim=1)
        changed = p.choice != 0
        print(f"{name:24s} corrected {float(changed.float().mean()):.2f} of {len(zero)} held-out ticks, closer to the "
              f"expert on {float((frr[changed] < zero[changed]).float().mean()):.2f} of those; mean distance to the "
              f"expert {float(zero.mean()):.2f} -> {float(frr.mean()):.2f} follower units", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default=None, help="a train-frr output folder")
    ap.add_argument("--ticks", type=int, default=500)
    ap.add_argument("--warmup", type=int, default=50)
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    ap.add_argument("--closed-loop", type=int, default=0, metavar="N", help="also run N paired episodes per mode")
    ap.add_argument("--seed", type=int, default=1000, help="first closed-loop seed")
    ap.add_argument("--ablation", action="store_true", help="train the design ablation instead (minutes)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.ablation:
        return ablation()
    # the eager checkpoint; benchmarks/bench_tick.py times it against the exported graph
    source = FRRResidual.load(args.checkpoint, backend="torch") if args.checkpoint else FRRResidual(FRRModel(FRRConfig()))
    latency(source, args.ticks, args.warmup, args.threads)
    if args.closed_loop:
        if not args.checkpoint:
            ap.error("--closed-loop needs --checkpoint")
        closed_loop(args.checkpoint, args.closed_loop, args.seed)


if __name__ == "__main__":
    main()
