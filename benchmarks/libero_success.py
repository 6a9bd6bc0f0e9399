"""Success of the LIBERO policies over LIBERO's shipped init states (Wilson 95 % intervals).

    .venv-libero/bin/python benchmarks/libero_success.py --tasks libero_goal/put_the_bowl_on_the_plate \
        --modes expert --episodes 50 --log out/libero_success.jsonl

Seed i is init state i (0..49); every mode sees the same initial conditions. Episodes go through
the project's Runner (the tick step collect and cerevla-eval use) with LIBERO's step caps. Each
finished episode is appended to --log, and a rerun skips the episodes already there, so a long
run can be stopped and continued. Deterministic.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from cerevla_data.rollout.runner import Runner
from cerevla_data.sim.backends import make_env
from cerevla_data.sim.libero.suites import task_names
from cerevla_models.metrics import success_rate


def _done(log: Path) -> dict[tuple[str, str, int], dict]:
    if not log.exists():
        return {}
    rows = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
    return {(r["task"], r["mode"], r["seed"]): r for r in rows}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--tasks", default="libero_goal", help="comma-separated task names, or a suite name")
    ap.add_argument("--modes", default="expert")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--log", type=Path, default=Path("out/libero_success.jsonl"))
    args = ap.parse_args()
    tasks = [t for part in args.tasks.split(",") for t in (task_names(part) if "/" not in part else [part])]
    modes = args.modes.split(",")
    args.log.parent.mkdir(parents=True, exist_ok=True)
    done = _done(args.log)
    t0 = time.perf_counter()
    for task in tasks:
        todo = [(m, s) for m in modes for s in range(args.episodes) if (task, m, s) not in done]
        if todo:
            runner = Runner(make_env(task), "noisy_expert")
            for mode, seed in todo:
                ep = runner.run(seed, mode)
                row = {"task": task, "mode": mode, "seed": seed, "success": ep.success, "ticks": ep.ticks}
                with args.log.open("a") as f:
                    f.write(json.dumps(row) + "\n")
                done[(task, mode, seed)] = row
                print(json.dumps(row), flush=True)
    summary = {}
    for task in tasks:
        for mode in modes:
            rows = [done[(task, mode, s)] for s in range(args.episodes) if (task, mode, s) in done]
            sr = success_rate([r["success"] for r in rows])
            summary[f"{task}:{mode}"] = {**sr.as_dict(), "mean_ticks": round(sum(r["ticks"] for r in rows) / len(rows), 1)}
            print(f"{task} {mode}: {sr.successes}/{sr.n} = {100 * sr.rate:.1f} % (Wilson 95 %: "
                  f"{100 * sr.low:.1f}-{100 * sr.high:.1f})")
    print(f"wall {time.perf_counter() - t0:.0f} s")
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
