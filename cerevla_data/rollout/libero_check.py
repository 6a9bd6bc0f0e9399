"""Exactness and speed check of a LIBERO task (what `cerevla-data twin-check --task libero_...` runs).

Record a seeded episode with its snapshots (the Runner, as `collect` does); at random anchors t,
(1) restore X_t after running a different branch from it and apply the recorded actions
t..t+K-1, (2) replay the episode from its start (reset with the same seed), (3) apply the same
actions from X_t with robosuite's own `env.step`: all three must land bit-exactly on the
recorded X_{t+K}. Then the step rates: this backend's tick vs robosuite's `env.step` on the same
actions from the same state, measured side by side.
"""

from __future__ import annotations

import time

import numpy as np

from cerevla_data.labels.anchors import HORIZON
from cerevla_data.rollout.runner import Runner
from cerevla_data.sim.libero.env import LiberoEnv


def _apply(env: LiberoEnv, state: np.ndarray, actions: np.ndarray, robosuite: bool = False) -> np.ndarray:
    env.physics.set_state(state)
    for a in actions:
        env.physics.robosuite_step(a) if robosuite else env.step(a)
    return env.physics.get_state()


def libero_check(task: str, seed: int = 0, anchors: int = 4, k: int = HORIZON, mode: str = "frr",
                 max_ticks: int = 60, seconds: float = 2.0) -> dict:
    env = LiberoEnv(task)
    runner = Runner(env, "noisy_expert" if mode in ("frr", "frr_mod") else None)
    log = runner.run(seed, mode, record=True, record_expert=False, max_ticks=max_ticks).log.arrays()
    states, actions = log["sim_state"], log["action"]
    n = len(actions)
    rng = np.random.default_rng(seed)
    ts = np.sort(rng.choice(n - k, size=min(anchors, n - k), replace=False))
    worst = {"restore": 0.0, "replay_from_start": 0.0, "vs_robosuite_step": 0.0}
    for t in ts:
        target = states[t + k] if t + k < n else None
        _apply(env, states[t], np.clip(actions[t : t + k][::-1] + rng.normal(0, 0.5, (k, 7)), -1, 1))  # another branch first
        got = _apply(env, states[t], actions[t : t + k])
        if target is None:
            target = got
        worst["restore"] = max(worst["restore"], float(np.abs(got - target).max()))
        worst["vs_robosuite_step"] = max(worst["vs_robosuite_step"],
                                         float(np.abs(_apply(env, states[t], actions[t : t + k], robosuite=True) - target).max()))
        env.reset(seed)
        replayed = _apply(env, env.physics.get_state(), actions[: t + k])
        worst["replay_from_start"] = max(worst["replay_from_start"], float(np.abs(replayed - target).max()))
    return {
        "task": task, "seed": seed, "mode": mode, "episode_ticks": n, "anchors": len(ts), "k": k,
        **{f"max_abs_diff_{key}": v for key, v in worst.items()},
        "exact": all(v == 0.0 for v in worst.values()),
        "state_size": env.physics.state_size,
        **rates(env, states[0], actions, seconds),
    }


def rates(env: LiberoEnv, start: np.ndarray, actions: np.ndarray, seconds: float = 2.0) -> dict:
    """Env steps/s: this backend's tick vs robosuite's `env.step`, same actions, same start, side by side."""

    def timed(step) -> float:
        done, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            env.physics.set_state(start)
            for a in actions:
                step(a)
            done += len(actions)
        return done / (time.perf_counter() - t0)

    ours = timed(env.step)
    theirs = timed(env.physics.robosuite_step)
    reps = 200
    t0 = time.perf_counter()
    for _ in range(reps):
        env.physics.set_state(start)
    return {"env_steps_per_s": round(ours, 1), "robosuite_steps_per_s": round(theirs, 1),
            "speedup_vs_robosuite": round(ours / theirs, 3), "substeps_per_tick": env.physics.substeps,
            "restore_us": round((time.perf_counter() - t0) / reps * 1e6, 1)}
