"""Where episodes run: this process vs a local process pool vs a local Ray, the same work each time.

    python benchmarks/bench_executors.py [--episodes 8] [--workers 2] [--modes base,frr]

Runs `cerevla-eval` (the paired table) and `cerevla-data collect` (a dataset) on the same seeds
with each executor, one after another in this run, checks that every executor wrote the same
table and dataset, and prints episodes/s and the ratio of each to the single process. Ray's time
includes starting its local cluster (what a user running one command on a laptop pays); the pool's
includes spawning its workers. The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import tempfile
import time
from pathlib import Path

import polars as pl
import pyarrow.parquet as pq

from cerevla_data.cli import main as data_main
from cerevla_deploy.evaluation.cli import main as eval_main

TIMING = ("overhead_ms", "overhead_p50_ms")
RUNS = {"process": ("--workers", "1"), "pool": ("--workers", "{w}"), "ray": ("--workers", "{w}", "--executor", "ray")}


def _quiet(fn, argv: list[str]) -> None:
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        if fn(argv) != 0:
            raise SystemExit(f"failed: {' '.join(argv)}")


def _timed(fn, argv: list[str]) -> float:
    t = time.perf_counter()
    _quiet(fn, argv)
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--modes", default="base,frr")
    ap.add_argument("--seed", type=int, default=100)
    args = ap.parse_args()
    common = ["--perception.source", "truth", "--residual.type=noisy_expert", "--seed", str(args.seed)]
    out: dict = {"episodes": args.episodes, "workers": args.workers, "modes": args.modes}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        tables, datasets = {}, {}
        for job, fn in (("eval", eval_main), ("collect", data_main)):
            for name, flags in RUNS.items():
                flags = [f.format(w=args.workers) for f in flags]
                dest = root / f"{job}-{name}"
                if job == "eval":
                    argv = ["--modes", args.modes, "--episodes", str(args.episodes), "--out", str(dest), *common, *flags]
                    n = args.episodes * len(args.modes.split(","))
                else:
                    argv = ["collect", "--mode", "frr", "--episodes", str(args.episodes), "--out", str(dest), *common,
                            *flags]
                    n = args.episodes
                seconds = _timed(fn, argv)
                out[f"{job}_{name}_episodes_per_s"] = round(n / seconds, 3)
                if job == "eval":
                    tables[name] = pl.read_parquet(dest / "episodes.parquet").drop(TIMING)
                else:
                    datasets[name] = pq.read_table(sorted(dest.glob("data/chunk-*/file-*.parquet"))[0])
            for name in ("pool", "ray"):
                out[f"{job}_{name}_vs_process"] = round(out[f"{job}_{name}_episodes_per_s"] /
                                                        out[f"{job}_process_episodes_per_s"], 3)
        out["eval_tables_identical"] = all(t.equals(tables["process"]) for t in tables.values())
        out["collect_datasets_identical"] = all(d.equals(datasets["process"]) for d in datasets.values())
    for job in ("eval", "collect"):
        print(f"{job:8s} episodes/s: process {out[f'{job}_process_episodes_per_s']}, pool {out[f'{job}_pool_episodes_per_s']} "
              f"(x{out[f'{job}_pool_vs_process']}), ray {out[f'{job}_ray_episodes_per_s']} (x{out[f'{job}_ray_vs_process']})")
    print(f"identical output: eval {out['eval_tables_identical']}, collect {out['collect_datasets_identical']}")
    print(json.dumps(out, sort_keys=True))


if __name__ == "__main__":
    main()
