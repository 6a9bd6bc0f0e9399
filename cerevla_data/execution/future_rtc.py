"""FutureRTC (Jiang et al. 2026; `JianghaiSCU/FutureRTC`, branch `sim/libero`) as a planning strategy.

Under an inference delay d the query for the chunk that starts at the handoff tick t can only
see the observation of t - d, while the actions of t - d .. t - 1 are committed (the current
chunk's rows [age - d, age)). FutureRTC estimates the observation at the handoff and queries
the policy on that estimate; the fresh chunk runs from index 0 (no stale suffix, no RTC
guidance). At d = 0, or for the first chunk, the fresh observation is the handoff observation,
so the strategy is the plain policy, bit for bit.

The estimate, as in the original's corrector + predictor, comes from a learned handoff model
(`cerevla-models train-handoff`, spec `handoff:DIR`):
- robot state: an analytic proxy of the committed actions (position servos settle on their goal,
  so the proxy is the last committed goal position) plus an MLP residual; the grasp point moves
  by a learned change (no forward kinematics needed, so any backend with joints and a grasp point
  works);
- object: the stale perceived position plus a learned change (it moves when carried or pushed).
`handoff_inputs` builds the model inputs from arrays; training and inference share it.

`future_rtc_oracle` takes the object from the fresh perception at the handoff instead: a ceiling
for the object predictor that a delayed robot would not have (labelled as an oracle). Forward
simulation of the committed actions from a copy of the simulator state was not built: on the
deterministic twin it reproduces the fresh observation, i.e. the base policy at d = 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cerevla_data.execution.observation import RobotObs
from cerevla_data.execution.planning import SchedulePlanner


@dataclass(frozen=True)
class FutureRTCConfig:
    handoff: str | None = None  # folder of `cerevla-models train-handoff`


def handoff_inputs(state: np.ndarray, committed: np.ndarray, delay: np.ndarray, max_delay: int,
                   eef: np.ndarray | None = None, obj: np.ndarray | None = None,
                   place: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """(robot features, object features or None, proxy state) for a batch.

    state (N, J) stale joints; committed (N, max_delay, J) the committed goal positions
    right-aligned (rows before the last `delay` are ignored); delay (N,) in 0..max_delay;
    eef, obj (N, 3) stale grasp point and perceived object, place (N,) the stale stage is place.
    Joint quantities enter relative to the stale joints; the proxy is the last committed goal
    (the stale joints at d = 0).
    """
    state = np.asarray(state, dtype=np.float64)
    committed = np.asarray(committed, dtype=np.float64)
    delay = np.asarray(delay, dtype=np.int64)
    n, j = state.shape
    mask = (np.arange(max_delay)[None, :] >= (max_delay - delay)[:, None]).astype(np.float64)  # (N, max_delay)
    rel = np.where(mask[..., None] > 0, committed - state[:, None, :], 0.0)
    proxy = np.where((delay > 0)[:, None], committed[:, -1, :], state)
    robot = np.concatenate([state, rel.reshape(n, -1), mask, proxy - state, (delay / max_delay)[:, None]], axis=1)
    objects = None
    if eef is not None and obj is not None and place is not None:
        objects = np.concatenate([robot, np.asarray(obj) - np.asarray(eef), np.asarray(place, np.float64)[:, None]], axis=1)
    return robot, objects, proxy


def right_aligned(actions: np.ndarray, max_delay: int, joints: int) -> np.ndarray:
    """(max_delay, J) buffer with `actions` (d, J) in its last d rows, zeros before."""
    out = np.zeros((max_delay, joints))
    if len(actions):
        out[-len(actions):] = actions
    return out


class FutureRTCPlanner(SchedulePlanner):
    """`model.predict(stale, committed, delay) -> (state, eef or None, object or None)` with
    `model.max_delay` >= the delay."""

    name = "future_rtc"

    def __init__(self, nominal, replan_every: int, delay: int, model, oracle: bool = False):
        super().__init__(nominal, replan_every, delay)
        if delay > int(model.max_delay):
            raise ValueError(f"delay {delay} exceeds the handoff model's max_delay {model.max_delay}")
        self.model, self.oracle = model, oracle

    def _delayed(self, obs: RobotObs, stale: RobotObs, chunk: np.ndarray, age: int) -> np.ndarray:
        return self._query(self.handoff(obs, stale, chunk[age - self.delay: age]))

    def handoff(self, obs: RobotObs, stale: RobotObs, committed: np.ndarray) -> RobotObs:
        """The estimated observation at the handoff tick."""
        state, eef, obj = self.model.predict(stale, committed, self.delay)
        env = None
        if stale.env_state is not None:
            env = np.array(stale.env_state, dtype=np.float64)
            if self.oracle and obs.env_state is not None:
                env[:3] = obs.env_state[:3]
            elif obj is not None:
                env[:3] = obj
        return RobotObs(np.asarray(state, dtype=np.float64), stale.raw, eef, env, stale.stage, stale.held,
                        stale.perception)

    def describe(self) -> dict:
        return {**super().describe(), "strategy": self.name, "handoff": getattr(self.model, "path", None),
                "object": "oracle (fresh perception at the handoff)" if self.oracle else "learned"}
