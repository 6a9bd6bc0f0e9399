"""Twin speed: bare MuJoCo physics steps/s vs control ticks/s through the task API.

    python benchmarks/bench_twin.py [--seconds 3]

Both are measured in this run on the same state; the ratio is what the Python layer
(unit conversion, observation, contacts) costs per tick.
"""

from __future__ import annotations

import argparse
import json

from cerevla_data.rollout.runner import Runner
from cerevla_data.rollout.twin_check import rates
from cerevla_data.sim.twin import Twin


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=3.0)
    args = ap.parse_args()
    twin = Twin()
    actions = Runner(twin, "noisy_expert").run(0, "frr", record=True).log.arrays()["action"]
    twin.reset(0)
    r = rates(twin, actions, seconds=args.seconds)
    bare_ticks = r["physics_steps_per_s"] / r["substeps_per_tick"]
    print(f"bare physics: {r['physics_steps_per_s']:,} steps/s = {bare_ticks:,.0f} ticks/s at {r['substeps_per_tick']} substeps")
    print(f"task API    : {r['control_ticks_per_s']:,} ticks/s")
    print(f"ratio bare/task API: {r['python_overhead_ratio']:.3f}   restore: {r['restore_us']} us")
    print(json.dumps(r))


if __name__ == "__main__":
    main()
