"""Planning strategies: when the tick step queries the nominal policy and what it gives it.

`TickStep` asks its strategy once per tick (`propose`, no state change, so the deploy loop may
call it on a worker thread and repeat it during warm-up), installs the tick's outcome in
`decide` (`commit`) and reports what was sent (`executed`). The schedule below is what base,
frequent, the FRR and the governed modes do; the comparison rows of Table I replace it
(`cerevla_data.runtime.vla_corrector`, `.future_rtc`, `.rtc`; registered in
`cerevla_data.runtime.planners`).

Simulated inference delay d (ticks). The nominal's query for the chunk that starts at tick t
begins d ticks earlier, so it can only see the observation of tick t - d, and the actions of
t - d .. t - 1 are already committed (the previous chunk's). An uncompensated policy plans from
that stale observation and its chunk, whose index 0 belongs to tick t - d, runs from index d.
The first chunk of an episode is planned from the fresh observation (the arm waits at rest for
it), as FutureRTC's driver does for its window 0.

Learned models of the strategies load by spec (`dynamics:DIR`, `handoff:DIR`) from factories
that other packages register (`register_model`) or declare as entry points (group
`cerevla.planning_models`; cerevla_models declares both), so this package never imports them.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from functools import lru_cache
from importlib.metadata import entry_points
from typing import Any, Callable

import numpy as np

from cerevla_data.errors import InputError
from cerevla_data.runtime.observation import RobotObs

MODEL_GROUP = "cerevla.planning_models"
_MODEL_FACTORIES: dict[str, Callable[[str], Any]] = {}

SCHEDULE, FIRST, TRIGGER = "schedule", "first", "trigger"  # why a chunk was planned


@dataclass
class Plan:
    """One tick's planning outcome: a new chunk that runs from this tick (None: keep the current
    one), why, and the strategy's state after the tick (installed by `commit`)."""

    chunk: np.ndarray | None
    reason: str | None = None
    memo: Any = None


def advance(chunk: np.ndarray, n: int) -> np.ndarray:
    """chunk[n:], holding its last action to keep the chunk length (index 0 belongs to a tick n
    ticks ago)."""
    if n <= 0:
        return chunk
    return np.concatenate([chunk[n:], np.repeat(chunk[-1:], min(n, len(chunk)), axis=0)])[: len(chunk)]


class DelayLine:
    """The observations of the last d ticks (pushed by `commit`): the stale one a delayed query sees."""

    __slots__ = ("delay", "_past")

    def __init__(self, delay: int):
        self.delay = int(delay)
        self._past: deque[RobotObs] = deque(maxlen=max(self.delay, 1))

    def reset(self) -> None:
        self._past.clear()

    def push(self, obs: RobotObs) -> None:
        if self.delay > 0:
            pixels = obs.raw.get("pixels") if isinstance(obs.raw, dict) else None
            if hasattr(pixels, "keep"):  # LIBERO renders on read: the frames of this tick, not of the later query
                pixels.keep()
            self._past.append(obs)

    def stale(self) -> RobotObs | None:
        """The observation of d ticks ago, or None at d = 0 or before d ticks have passed."""
        if self.delay == 0 or len(self._past) < self.delay:
            return None
        return self._past[0]


class SchedulePlanner:
    """Replan every R ticks (or when no chunk is left); with a delay d > 0 (`base@D`), the
    uncompensated delayed policy: the stale observation, the chunk run from index d."""

    name = "schedule"

    def __init__(self, nominal, replan_every: int, delay: int = 0):
        if delay < 0 or delay > replan_every:
            raise InputError(None, f"the inference delay must lie in 0..R = {replan_every} ticks, got {delay}")
        self.nominal, self.replan_every, self.delay = nominal, int(replan_every), int(delay)
        self.line = DelayLine(self.delay)

    def reset(self, seed: int) -> None:
        self.line.reset()

    def due(self, chunk: np.ndarray | None, age: int) -> bool:
        return chunk is None or age >= min(self.replan_every, len(chunk))

    def propose(self, obs: RobotObs, chunk: np.ndarray | None, age: int) -> Plan:
        if not self.due(chunk, age):
            return Plan(None)
        stale = None if chunk is None else self.line.stale()
        if stale is None:
            return Plan(self.nominal.chunk(obs), FIRST if chunk is None else SCHEDULE)
        return Plan(self._delayed(obs, stale, chunk, age), SCHEDULE)

    def _delayed(self, obs: RobotObs, stale: RobotObs, chunk: np.ndarray, age: int) -> np.ndarray:
        """The chunk that runs from this tick when the query saw only `stale` (uncompensated:
        plan on it, run from index d)."""
        return advance(self._query(stale), self.delay)

    def _query(self, obs: RobotObs) -> np.ndarray:
        return np.asarray(self.nominal.chunk(obs), dtype=np.float64)

    def commit(self, plan: Plan, obs: RobotObs) -> None:
        self.line.push(obs)

    def executed(self, action: np.ndarray) -> None:
        """The action sent this tick."""

    def describe(self) -> dict:
        return {"strategy": self.name, "replan_every": self.replan_every, "delay": self.delay}


# ----------------------------------------------------------------------------- learned models
def register_model(kind: str, factory: Callable[[str], Any]) -> None:
    _MODEL_FACTORIES[kind] = factory


@lru_cache(maxsize=None)
def load_model(spec: str) -> Any:
    """A learned model of a strategy from its spec (`dynamics:DIR`, `handoff:DIR`), loaded once
    per process (models are stateless; the strategies hold the state)."""
    kind, _, arg = spec.partition(":")
    factory = _MODEL_FACTORIES.get(kind)
    if factory is None:
        try:
            for ep in entry_points(group=MODEL_GROUP, name=kind):
                factory = ep.load()
                break
        except ImportError as err:  # a core install without torch
            raise InputError(None, f"model {spec!r} needs the models extra (pip install -e .[models]): {err}") from None
    if factory is None:
        raise InputError(None, f"unknown model kind in {spec!r}; known: dynamics:DIR, handoff:DIR")
    if not arg:
        raise InputError(None, f"model {spec!r} needs a checkpoint folder ({kind}:DIR)")
    return factory(arg)
