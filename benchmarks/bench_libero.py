"""LIBERO backend speed, measured side by side in one run (needs .venv-libero).

    .venv-libero/bin/python benchmarks/bench_libero.py [--task libero_goal/put_the_bowl_on_the_plate]

1. Env steps/s on the same recorded actions from the same state: this backend's control tick
   (`LiberoPhysics.step`: robosuite's robot control and mj_step, no observation work) vs
   robosuite's own `env.step` (what LIBERO and LeRobot's LIBERO env call). Both are bit-identical.
2. Labelling: anchors/s of `label_episode` through the env replayer (restore X_t, K native ticks,
   relation; again for the nominal prefix) vs the floor of the same restores and steps alone.
The last line is a one-line JSON summary.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from cerevla_data.labels.replay import EnvReplayer, LabelConfig, label_episode
from cerevla_data.rollout.libero_check import rates
from cerevla_data.rollout.runner import Runner


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--task", default="libero_goal/put_the_bowl_on_the_plate")
    ap.add_argument("--ticks", type=int, default=80, help="length of the recorded frr episode")
    ap.add_argument("--anchors", type=int, default=20)
    ap.add_argument("--seconds", type=float, default=3.0)
    args = ap.parse_args()

    rep = EnvReplayer(args.task)
    env = rep.env
    log = Runner(env, "noisy_expert").run(0, "frr", record=True, record_expert=False, max_ticks=args.ticks).log.arrays()
    step_rates = rates(env, log["sim_state"][0], log["action"], args.seconds)

    cfg = LabelConfig(task=args.task)
    k = cfg.k
    anchors = np.linspace(0, len(log["action"]) - k - 1, args.anchors).astype(int)
    arrays = {c: log[c].astype(np.float64) for c in ("sim_state", "action_native", "action_nominal")}
    t0 = time.perf_counter()
    label_episode(rep, arrays, anchors, log["stage"][anchors], cfg)
    label_s = time.perf_counter() - t0

    t0 = time.perf_counter()
    for t in anchors:  # the floor: the same restores and ticks, nothing else
        for branch in ("action_native", "action_nominal"):
            env.physics.set_state(arrays["sim_state"][t])
            for a in arrays[branch][t : t + k]:
                env.physics.step(a)
    floor_s = time.perf_counter() - t0

    out = {
        "task": args.task, **step_rates,
        "label_anchors_per_s": round(len(anchors) / label_s, 2),
        "floor_anchors_per_s": round(len(anchors) / floor_s, 2),
        "label_vs_floor": round(floor_s / label_s, 3), "k": k, "anchors": len(anchors),
    }
    print(f"env steps/s: ours {out['env_steps_per_s']}, robosuite env.step {out['robosuite_steps_per_s']} "
          f"(x{out['speedup_vs_robosuite']})")
    print(f"labelling: {out['label_anchors_per_s']} anchors/s vs restore-and-step floor "
          f"{out['floor_anchors_per_s']} anchors/s ({out['label_vs_floor']:.0%} of the floor)")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
