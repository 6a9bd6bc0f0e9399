"""Success rates of the twin's policies over seeded episodes (Wilson 95 % intervals).

    python benchmarks/twin_success.py --episodes 50 --modes expert,base [--workers 2]

Seeds 0..N-1; every mode sees the same initial conditions. Deterministic.
"""

from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor
from functools import lru_cache

from cerevla_data.rollout.runner import Runner
from cerevla_data.sim.twin import Twin
from cerevla_models.metrics import success_rate


@lru_cache(maxsize=1)
def _runner() -> Runner:
    return Runner(Twin(), "noisy_expert")


def _episode(job: tuple[str, int]) -> tuple[str, int, bool, int]:
    mode, seed = job
    ep = _runner().run(seed, mode)
    return mode, seed, ep.success, ep.ticks


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--modes", default="expert,base")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    modes = args.modes.split(",")
    jobs = [(m, s) for m in modes for s in range(args.episodes)]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(args.workers) as pool:
        results = list(pool.map(_episode, jobs, chunksize=4))
    summary = {}
    for m in modes:
        rows = [r for r in results if r[0] == m]
        sr = success_rate([r[2] for r in rows])
        ticks = sum(r[3] for r in rows) / len(rows)
        summary[m] = {**sr.as_dict(), "mean_ticks": round(ticks, 1)}
        print(f"{m:9s} success {sr.successes}/{sr.n} = {100 * sr.rate:.1f} % "
              f"(Wilson 95 %: {100 * sr.low:.1f}-{100 * sr.high:.1f}), mean ticks {ticks:.0f}")
    print(f"wall {time.perf_counter() - t0:.0f} s")
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
