"""Run a long `cerevla-eval` in seed chunks that survive an interruption, then write one report.

    python scripts/eval_in_chunks.py --out EVAL_DIR --episodes 200 --chunk 20 -- <cerevla-eval flags without
        --episodes/--seed/--out>

Chunk S..S+C-1 runs as `cerevla-eval ... --seed S --episodes C --out EVAL_DIR/chunks/S` and is skipped
when its summary.json exists (rerun the same command to resume). Episodes are seeded and
independent, so the concatenated table is the table one 200-seed run gives; the combined
report.md is written by `cerevla_deploy.report.write_report` from it, with the last chunk's setup
lines (seed range corrected) and local metrics (they do not depend on the seeds).
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
from pathlib import Path

import polars as pl

from cerevla_data.atomic import write_parquet
from cerevla_data.execution.modes import get_mode
from cerevla_deploy.report import GOVERNED, write_report
from cerevla_models.metrics import LocalMetrics


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--episodes", type=int, required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--chunk", type=int, default=20)
    p.add_argument("eval_args", nargs=argparse.REMAINDER)
    args = p.parse_args()
    flags = [a for a in args.eval_args if a != "--"]
    chunks = args.out / "chunks"
    summary = None
    for start in range(args.seed, args.seed + args.episodes, args.chunk):
        n = min(args.chunk, args.seed + args.episodes - start)
        folder = chunks / str(start)
        if not (folder / "summary.json").exists():  # written last: the chunk is complete
            cmd = [sys.executable, "-m", "cerevla_deploy.evaluate", *flags, "--seed", str(start), "--episodes", str(n),
                   "--out", str(folder), "--json"]
            done = subprocess.run(cmd, stdout=subprocess.PIPE, text=True)
            if done.returncode:  # cerevla-eval printed its one-line error
                return done.returncode
            (folder / "summary.json").write_text(done.stdout.strip().splitlines()[-1] + "\n")
        summary = json.loads((folder / "summary.json").read_text())
        print(f"seeds {start}..{start + n - 1} done", flush=True)
    episodes = pl.concat([pl.read_parquet(f / "episodes.parquet") for f in sorted(chunks.iterdir(), key=lambda f: int(f.name))
                          if int(f.name) < args.seed + args.episodes]).sort("mode", "seed")
    modes = [get_mode(m.strip()).name for m in flags[flags.index("--modes") + 1].split(",") if m.strip()]
    header = (folder / "report.md").read_text().split("\n## ")[0].splitlines()
    setup = [line[2:] for line in header if line.startswith("- ")]
    first, last = episodes["seed"].min(), episodes["seed"].max()
    setup[0] = re.sub(r"seeds \d+\.\.\d+ \(\d+ paired", f"seeds {first}..{last} ({last - first + 1} paired", setup[0])
    local = {m: LocalMetrics(**v) for m, v in (summary.get("local_by_mode") or {}).items()}
    row = next((line for line in (folder / "report.md").read_text().splitlines() if line.startswith("| CereVLA (")), None)
    evaluator = row.split("(", 1)[1].split(")")[0] if row else "H1 + H5"
    write_parquet(episodes.to_arrow(), args.out / "episodes.parquet")
    out = write_report(args.out, setup[0].split("`")[1], episodes, modes, setup, local.get(GOVERNED), evaluator,
                       local_by_mode=local)
    print((args.out / "report.md").read_text())
    print(json.dumps({"report": out["report"], "episodes": episodes.height, "seeds": [first, last]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
