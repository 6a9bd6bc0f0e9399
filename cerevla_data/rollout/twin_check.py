"""Exactness and speed check of the twin (what `cerevla-data twin-check` runs).

Record a seeded episode with its snapshots; at random anchors t, (1) restore X_t and apply the
recorded actions t..t+K-1, after first running a different branch from X_t, and (2) replay the
episode from its start; both must land bit-exactly on the recorded X_{t+K}.
"""

from __future__ import annotations

import time

import mujoco
import numpy as np

from cerevla_data.labels.anchors import HORIZON
from cerevla_data.rollout.runner import Runner
from cerevla_data.sim.physics import Snapshot
from cerevla_data.sim.tasks import DEFAULT_TASK
from cerevla_data.sim.twin import Twin


def replay(twin: Twin, start: Snapshot, actions: np.ndarray) -> np.ndarray:
    twin.restore(start)
    for a in actions:
        twin.step(a)
    return twin.physics.get_state()


def twin_check(seed: int = 0, anchors: int = 8, k: int = HORIZON, mode: str = "frr", task: str = DEFAULT_TASK) -> dict:
    twin = Twin(task)
    log = Runner(twin, "noisy_expert").run(seed, mode, record=True).log.arrays()
    states, actions = log["sim_state"], log["action"]
    n = len(actions)
    rng = np.random.default_rng(seed)
    ts = np.sort(rng.choice(n - k, size=min(anchors, n - k), replace=False))
    snaps = [Snapshot(states[t], t) for t in range(n)]
    max_restore = max_replay = 0.0
    for t in ts:
        # A different branch first: the restore must not remember it.
        replay(twin, snaps[t], actions[t : t + k][::-1] + rng.normal(0, 5, (k, 6)))
        target = states[t + k]
        max_restore = max(max_restore, float(np.abs(replay(twin, snaps[t], actions[t : t + k]) - target).max()))
        twin.reset(seed)
        max_replay = max(max_replay, float(np.abs(replay(twin, twin.snapshot(), actions[: t + k]) - target).max()))
    return {
        "task": task, "seed": seed, "mode": mode, "episode_ticks": n, "anchors": len(ts), "k": k,
        "max_abs_diff_restore": max_restore, "max_abs_diff_replay_from_start": max_replay,
        "exact": max_restore == 0.0 and max_replay == 0.0,
        **rates(twin, actions),
    }


def rates(twin: Twin, actions: np.ndarray, seconds: float = 0.5) -> dict:
    """Bare MuJoCo vs the task API on the same episode's actions, measured side by side.

    Bare: write the precomputed radian targets into ctrl and `mj_step` the substeps.
    Task API: `Twin.step` (unit conversion, clipping, forward, observation, contacts).
    """
    m, d = twin.model, twin.physics.data
    start, n, ids, sub = twin.snapshot(), len(actions), twin.physics.ctrl_ids, twin.physics.substeps
    ctrl = twin.units.to_radians(actions)

    def timed(tick) -> float:
        done, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            twin.restore(start)
            for i in range(n):
                tick(i)
            done += n
        return done / (time.perf_counter() - t0)

    def bare(i: int) -> None:
        d.ctrl[ids] = ctrl[i]
        mujoco.mj_step(m, d, sub)

    bare_ticks = timed(bare)
    api_ticks = timed(lambda i: twin.step(actions[i]))
    reps = 2000
    t0 = time.perf_counter()
    for _ in range(reps):
        twin.restore(start)
    restore_us = (time.perf_counter() - t0) / reps * 1e6
    return {
        "physics_steps_per_s": round(bare_ticks * sub), "control_ticks_per_s": round(api_ticks, 1),
        "substeps_per_tick": sub, "restore_us": round(restore_us, 2),
        "python_overhead_ratio": round(bare_ticks / api_ticks, 3),
    }
