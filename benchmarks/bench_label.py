"""Labeller throughput against `mujoco.rollout` called directly, and the whole `label` job's scaling.

    python benchmarks/bench_label.py [--dataset DIR] [--kernel-anchors 2000] [--repeats 3]

Without --dataset it collects the 24-episode set once (`cerevla-data collect --task
so101_orange_basket --mode frr --episodes 24 --seed 0`, a minute or two) into a cache folder.
All figures come from this run, interleaved, so machine load hits every side alike.

1. Kernel, on the first --kernel-anchors anchors, 1 and 2 threads (best of --repeats):
   - ours: `label_anchors` from the recorded X_t and unit prefixes (controls, rollout, relations,
     utilities, labels), all timed;
   - limit: what a user would write with MuJoCo's own batch API: `mujoco.rollout.rollout` on the
     same branches and threads, then mj_forward + relation per final state. Its inputs
     (FULLPHYSICS states, warmstarts, per-step controls) are prepared outside the timing;
   - the Python fallback kernel (mj_setState / mj_step loop), one core, once.
2. The whole job (`cerevla-data label DIR --out X --json`: convert, anchors, replays, features,
   I/O, interpreter start) as whole processes pinned to 1 and to 2 cores (default threads =
   the cores it may use), and 2 worker processes x 1 thread; median of --repeats.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cerevla_data  # noqa: F401, I001  (first: it picks the GL backend before mujoco loads)
import mujoco
import mujoco.rollout
import numpy as np

from cerevla_data.labels.anchors import select_anchors
from cerevla_data.labels.job import anchor_batch, anchor_groups, load_frames, partition_episodes
from cerevla_data.labels.replay import FULLPHYSICS, LabelConfig, Replayer, RolloutReplayer, label_anchors, stage_utility
from cerevla_data.sim.physics import STATE_SPEC

CACHE = Path(tempfile.gettempdir()) / "cerevla-bench" / "frr24"
COLLECT = ["collect", "--task", "so101_orange_basket", "--mode", "frr", "--residual.type=noisy_expert", "--perception.source", "truth",
           "--episodes", "24", "--seed", "0"]  # a kernel benchmark: the fast state-only stand-ins, named


def dataset(path: Path | None) -> Path:
    if path is not None:
        return path
    if not (CACHE / "meta" / "info.json").exists():
        print(f"collecting the 24-episode dataset into {CACHE} ...", flush=True)
        subprocess.run([sys.executable, "-m", "cerevla_data.cli", *COLLECT, "--out", str(CACHE)], check=True,
                       stdout=subprocess.DEVNULL)
    return CACHE


def direct_inputs(rep: Replayer, states: np.ndarray, prefixes: np.ndarray) -> tuple[np.ndarray, ...]:
    """rollout's inputs the plain way (docs/field-notes.md): set the INTEGRATION snapshot, read FULLPHYSICS."""
    m, d = rep.model, rep.data
    x0 = np.empty((len(states), mujoco.mj_stateSize(m, FULLPHYSICS)))
    warm = np.empty((len(states), m.nv))
    for i, s in enumerate(states):
        mujoco.mj_setState(m, d, s, STATE_SPEC)
        mujoco.mj_getState(m, d, x0[i], FULLPHYSICS)
        warm[i] = d.qacc_warmstart
    control = np.repeat(rep.to_ctrl(prefixes), rep.substeps, axis=1)
    return x0, warm, control


def direct(rep: Replayer, datas: list, x0: np.ndarray, warm: np.ndarray, control: np.ndarray) -> np.ndarray:
    traj, _ = mujoco.rollout.rollout(rep.model, datas, x0, control, initial_warmstart=warm, persistent_pool=True)
    m, d = rep.model, rep.data
    rel = np.empty((len(x0), 7))
    for i, x in enumerate(traj[:, -1]):
        mujoco.mj_setState(m, d, x, FULLPHYSICS)
        mujoco.mj_forward(m, d)
        rel[i] = rep.twin.relation()
    return rel


def kernel_figures(src: Path, n: int, repeats: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        frames, _ = load_frames(src, Path(tmp))
    cfg = LabelConfig()
    states, native, nominal, stages = anchor_batch(partition_episodes(frames), anchor_groups(select_anchors(frames)), cfg.k)
    states, native, nominal, stages = states[:n], native[:n], nominal[:n], stages[:n]
    n = len(states)
    python = Replayer(cfg.task)
    inputs = direct_inputs(python, np.concatenate([states, states]), np.concatenate([native, nominal]))
    kernels = {t: RolloutReplayer(cfg.task, t) for t in (1, 2)}
    datas = {t: [mujoco.MjData(python.model) for _ in range(t)] for t in (1, 2)}
    best: dict[str, float] = {}
    same = True
    for _ in range(repeats):
        for t in (1, 2):
            t0 = time.perf_counter()
            ours = label_anchors(kernels[t], states, native, nominal, stages, cfg)
            best[f"ours_{t}"] = min(best.get(f"ours_{t}", np.inf), time.perf_counter() - t0)
            t0 = time.perf_counter()
            rel = direct(python, datas[t] if t > 1 else datas[t][0], *inputs)
            best[f"limit_{t}"] = min(best.get(f"limit_{t}", np.inf), time.perf_counter() - t0)
            same &= bool(np.array_equal(stage_utility(rel[:n], stages) - stage_utility(rel[n:], stages), ours["delta_u"]))
    t0 = time.perf_counter()
    fallback = label_anchors(python, states, native, nominal, stages, cfg)
    python_s = time.perf_counter() - t0
    same &= all(np.array_equal(fallback[k], ours[k]) for k in ours)
    rate = {k: n / v for k, v in best.items()}
    return {"anchors": n, "branches": 2 * n, **{f"{k}_anchors_per_s": round(v, 1) for k, v in rate.items()},
            "python_1_anchors_per_s": round(n / python_s, 1), "identical": same,
            "ours_over_limit_1": round(rate["ours_1"] / rate["limit_1"], 3),
            "ours_over_limit_2": round(rate["ours_2"] / rate["limit_2"], 3),
            "ours_2_over_1": round(rate["ours_2"] / rate["ours_1"], 3),
            "limit_2_over_1": round(rate["limit_2"] / rate["limit_1"], 3),
            "ours_1_over_python_1": round(rate["ours_1"] * python_s / n, 3)}


def job_seconds(src: Path, out: Path, cores: set[int], extra: list[str]) -> tuple[float, dict]:
    cmd = [sys.executable, "-m", "cerevla_data.cli", "label", str(src), "--out", str(out), "--json", *extra]
    t0 = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True, check=True, preexec_fn=lambda: os.sched_setaffinity(0, cores))
    return time.perf_counter() - t0, json.loads(done.stdout.strip().splitlines()[-1])


def job_figures(src: Path, repeats: int) -> dict:
    cores = sorted(os.sched_getaffinity(0))
    if len(cores) < 2:
        raise SystemExit("the job scaling needs 2 cores")
    sides = {"1_core": ({cores[0]}, []), "2_cores": (set(cores[:2]), []),
             "2_workers_x_1_thread": (set(cores[:2]), ["--workers", "2", "--threads", "1"])}
    wall: dict[str, list[float]] = {k: [] for k in sides}
    outputs: dict[str, bytes] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(repeats):  # interleaved
            for name, (pin, extra) in sides.items():
                out = Path(tmp) / f"{name}.parquet"
                seconds, summary = job_seconds(src, out, pin, extra)
                wall[name].append(seconds)
                outputs[name] = out.read_bytes()
    med = {k: statistics.median(v) for k, v in wall.items()}
    return {"anchors": summary["anchors"], "episodes": summary["episodes"],
            **{f"{k}_s": round(v, 2) for k, v in med.items()},
            "speedup_2_cores": round(med["1_core"] / med["2_cores"], 3),
            "speedup_2_workers": round(med["1_core"] / med["2_workers_x_1_thread"], 3),
            "identical": len(set(outputs.values())) == 1}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", type=Path, default=None, help="a collected LeRobot dataset (default: 24 episodes, cached)")
    ap.add_argument("--kernel-anchors", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    src = dataset(args.dataset)
    load = os.getloadavg()[0]
    k = kernel_figures(src, args.kernel_anchors, args.repeats)
    print(f"kernel, {k['anchors']} anchors ({k['branches']} branches), best of {args.repeats}; identical results: {k['identical']}")
    for t in (1, 2):
        print(f"  {t} thread(s): ours {k[f'ours_{t}_anchors_per_s']:8.1f} anchors/s | mujoco.rollout direct "
              f"{k[f'limit_{t}_anchors_per_s']:8.1f} | ours/limit {k[f'ours_over_limit_{t}']:.3f}")
    print(f"  2 threads / 1: ours {k['ours_2_over_1']:.2f}x, rollout direct {k['limit_2_over_1']:.2f}x (goal >= 1.8x)")
    print(f"  Python fallback kernel, 1 core: {k['python_1_anchors_per_s']:.1f} anchors/s; "
          f"ours (1 thread) / fallback = {k['ours_1_over_python_1']:.2f}")
    j = job_figures(src, args.repeats)
    print(f"whole `cerevla-data label` job, {j['episodes']} episodes, {j['anchors']} anchors, median of {args.repeats} "
          f"processes; identical outputs: {j['identical']}")
    print(f"  1 core {j['1_core_s']:.2f} s | 2 cores {j['2_cores_s']:.2f} s = {j['speedup_2_cores']:.2f}x (goal >= 1.7x) | "
          f"2 workers x 1 thread {j['2_workers_x_1_thread_s']:.2f} s = {j['speedup_2_workers']:.2f}x")
    print(f"  load average before / after: {load:.2f} / {os.getloadavg()[0]:.2f}")
    print(json.dumps({"kernel": k, "job": j, "loadavg_before": round(load, 2), "loadavg_after": round(os.getloadavg()[0], 2)}))


if __name__ == "__main__":
    main()
