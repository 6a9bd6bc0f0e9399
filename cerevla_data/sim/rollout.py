"""Run one twin episode under a chunked policy, replanning every R ticks, open loop in between."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cerevla_data.sim.policies.base import ChunkPolicy
from cerevla_data.sim.twin import Twin


@dataclass
class Episode:
    seed: int
    success: bool = False
    ticks: int = 0
    actions: list[np.ndarray] = field(default_factory=list)


def run_episode(twin: Twin, policy: ChunkPolicy, seed: int, record: bool = False) -> Episode:
    obs = twin.reset(seed)
    policy.reset(seed)
    ep = Episode(seed)
    chunk, age = None, policy.replan_every
    while not twin.time_up():
        if age >= policy.replan_every:
            chunk, age = policy.plan(obs), 0
        action = chunk[age]
        age += 1
        obs = twin.step(action)
        if record:
            ep.actions.append(action)
        if twin.is_success():
            ep.success = True
            break
    ep.ticks = twin.tick
    return ep
