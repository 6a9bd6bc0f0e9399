"""The first ticks of a base twin episode, as a per-tick model sees them (test helper)."""

from __future__ import annotations

from cerevla_data.sim.policies import ScriptedNominal
from cerevla_data.sim.twin import Twin
from cerevla_data.sim.view import TwinView


def base_ticks(twin: Twin, n: int, seed: int = 0) -> list[tuple]:
    """(obs, chunk, plan_age) of the first n ticks of a base episode under the truth view."""
    nominal, view = ScriptedNominal(twin), TwinView()
    obs = view(twin.reset(seed))
    nominal.reset(seed)
    out, chunk = [], None
    for t in range(n):
        age = t % nominal.replan_every
        if age == 0:
            chunk = nominal.chunk(obs)
        out.append((obs, chunk, age))
        obs = view(twin.step(chunk[age]))
    return out
