"""The governed twin loop paced at 30 Hz with the full learned stack, over >= 3,000 ticks.

    python benchmarks/bench_realtime.py --frr FRR_DIR --h5 DIR/h5.json [--governor.h1 rssm:RSSM_DIR] \
        [--perception.source error_model:FILE] [--ticks 3000] [--seed 0] [--mode cerevla]

Runs `cerevla-deploy run --robot.type=sim --realtime=true` (the real command, in this process)
on consecutive seeds until the ticks add up to `--ticks`, then reports over all of them the
effective rate, the overrun rate (a tick that missed its 33.3 ms deadline), and the per-tick work
(observe + decide + send + log) median / p99 from each run's summary, and with the rendered
estimator the cameras' render time per tick. Beside it, the same episodes
unpaced (`--realtime=false`): the rate the loop could sustain, the headroom against 30 Hz. The
artifacts come from `scripts/paper_table.sh` (FRR exported to ONNX, H5 fitted with the H1 given).
Last line: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from cerevla_deploy.control.cli import main as deploy


def run(args: argparse.Namespace, realtime: bool, seed: int, max_ticks: int, log_dir: Path) -> dict:
    name = f"{'rt' if realtime else 'free'}_{seed}"
    argv = ["run", "--robot.type=sim", f"--seed={seed}", f"--perception.source={args.perception}",
            f"--mode={args.mode}", "--residual.type=frr", f"--residual.path={args.frr}", f"--h5={args.h5}",
            f"--realtime={'true' if realtime else 'false'}", f"--max_ticks={max_ticks}", f"--log.dir={log_dir}",
            f"--log.name={name}"]
    if args.h1:
        argv.append(f"--governor.h1={args.h1}")
    code = deploy(argv)
    summary = json.loads((log_dir / f"{name}.summary.json").read_text())
    if code != 0:
        raise SystemExit(f"cerevla-deploy run exited {code}: {summary.get('stop_reason')} {summary.get('stop_detail')}")
    return summary


def totals(runs: list[dict]) -> dict:
    ticks = sum(r["ticks"] for r in runs)
    spans = sum((r["ticks"] - 1) / r["effective_hz"] for r in runs)  # first to last tick start, per run
    return {
        "episodes": len(runs), "ticks": ticks, "seconds": round(spans, 2),
        "effective_hz": round(sum(r["ticks"] - 1 for r in runs) / spans, 2),
        "overruns": sum(r["overruns"] for r in runs), "overrun_rate": round(sum(r["overruns"] for r in runs) / ticks, 5),
        "tick_ms_p50_median": sorted(r["tick_ms"]["p50"] for r in runs)[len(runs) // 2],
        "tick_ms_p99_max": max(r["tick_ms"]["p99"] for r in runs),
        "success": sum(bool(r["success"]) for r in runs),
        "vetoes": sum(r["vetoes"] for r in runs),
        # the cameras' rendering per tick (rendered perception only): the median of the runs' medians
        "render_ms_median": (round(float(np.median([r["render_ms"]["p50"] for r in runs])), 3)
                             if all(r.get("render_ms") for r in runs) else None),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frr", required=True, help="FRR folder (exported: frr.onnx beside the weights)")
    p.add_argument("--h5", required=True, help="h5.json fitted with the H1 given")
    p.add_argument("--governor.h1", dest="h1", help="H1 provider (rssm:DIR); default: the H5 artifact's")
    p.add_argument("--perception.source", dest="perception", default="estimator",
                   help="estimator | error_model:FILE | truth")
    p.add_argument("--mode", default="cerevla")
    p.add_argument("--ticks", type=int, default=3000)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        paced, seed = [], args.seed
        while sum(r["ticks"] for r in paced) < args.ticks:
            left = args.ticks - sum(r["ticks"] for r in paced)
            paced.append(run(args, True, seed, left, Path(tmp)))
            seed += 1
        free = [run(args, False, args.seed + i, r["ticks"], Path(tmp)) for i, r in enumerate(paced)]
    rt, fr = totals(paced), totals(free)
    print(f"paced at 30 Hz: {rt['ticks']} ticks over {rt['episodes']} episodes, {rt['effective_hz']} Hz, "
          f"overruns {rt['overruns']} ({100 * rt['overrun_rate']:.2f} %), tick work p50 {rt['tick_ms_p50_median']} ms, "
          f"p99 max {rt['tick_ms_p99_max']} ms")
    print(f"unpaced, same episodes: {fr['effective_hz']} Hz = {fr['effective_hz'] / 30:.2f}x the 30 Hz budget")
    print(json.dumps({"hz": rt["effective_hz"], "overrun_rate": rt["overrun_rate"], "tick_p99_ms": rt["tick_ms_p99_max"],
                      "render_ms_median": rt["render_ms_median"], "perception": args.perception, "mode": args.mode,
                      "h1": args.h1, "frr": args.frr, "realtime": rt, "unpaced": fr,
                      "headroom": round(fr["effective_hz"] / 30, 3)}))


if __name__ == "__main__":
    main()
