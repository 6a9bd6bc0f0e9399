"""LIBERO backend speed, measured side by side in one run (needs .venv-libero).

    .venv-libero/bin/python benchmarks/bench_libero.py [--task libero_goal/put_the_bowl_on_the_plate]

1. Env steps/s on the same recorded actions from the same state: this backend's control tick
   (`LiberoPhysics.step`: robosuite's robot control and mj_step, no observation work) vs
   robosuite's own `env.step` (what LIBERO and LeRobot's LIBERO env call). Both are bit-identical.
2. Labelling: anchors/s of `label_episode` through the env replayer (restore X_t, K native ticks,
   relation; again for the nominal prefix) vs the floor of the same restores and steps alone.
3. A camera policy's ticks (both cameras at --image-size): the view's frames rendered every tick
   (what LeRobot's `LiberoEnv` does: every step returns its pixels) vs rendered when read, on the
   one tick in R a chunked policy plans (`sim/libero/view.py: Pixels`); the same ticks, alternated.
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
from cerevla_data.sim.backends import make_env
from cerevla_data.sim.libero.view import LiberoView
from cerevla_data.sim.policies.base import REPLAN_EVERY


def camera_ticks_per_s(task: str, image_size: int, ticks: int, rounds: int = 2) -> tuple[float, float]:
    """(every tick, on read) ticks/s of observe + view + step with both cameras, best of `rounds`."""
    env = make_env(task, cameras=("agentview", "eye_in_hand"), image_size=image_size)
    view, action = LiberoView(env), np.array([0.2, 0.0, 0.1, 0.0, 0.0, 0.0, -1.0])
    best = {1: 0.0, REPLAN_EVERY: 0.0}
    for _ in range(rounds):
        for every in best:
            env.reset(0)
            t0 = time.perf_counter()
            for t in range(ticks):
                obs = view(env.observe())
                if t % every == 0:  # the policy plans: it reads both frames
                    obs.raw["pixels"].values()
                env.step(action)
            best[every] = max(best[every], ticks / (time.perf_counter() - t0))
    return best[1], best[REPLAN_EVERY]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--task", default="libero_goal/put_the_bowl_on_the_plate")
    ap.add_argument("--ticks", type=int, default=80, help="length of the recorded frr episode")
    ap.add_argument("--anchors", type=int, default=20)
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--image-size", type=int, default=128, help="camera frames (the env's default)")
    ap.add_argument("--camera-ticks", type=int, default=40)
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
    every, on_read = camera_ticks_per_s(args.task, args.image_size, args.camera_ticks)

    out = {
        "task": args.task, **step_rates,
        "label_anchors_per_s": round(len(anchors) / label_s, 2),
        "floor_anchors_per_s": round(len(anchors) / floor_s, 2),
        "label_vs_floor": round(floor_s / label_s, 3), "k": k, "anchors": len(anchors),
        "image_size": args.image_size, "camera_ticks_per_s_every_tick": round(every, 2),
        "camera_ticks_per_s_on_read": round(on_read, 2), "camera_on_read_speedup": round(on_read / every, 2),
    }
    print(f"env steps/s: ours {out['env_steps_per_s']}, robosuite env.step {out['robosuite_steps_per_s']} "
          f"(x{out['speedup_vs_robosuite']})")
    print(f"labelling: {out['label_anchors_per_s']} anchors/s vs restore-and-step floor "
          f"{out['floor_anchors_per_s']} anchors/s ({out['label_vs_floor']:.0%} of the floor)")
    print(f"camera policy ticks/s ({args.image_size} px, both cameras): rendered every tick {out['camera_ticks_per_s_every_tick']}, "
          f"when read (1 in {REPLAN_EVERY}) {out['camera_ticks_per_s_on_read']} (x{out['camera_on_read_speedup']})")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
