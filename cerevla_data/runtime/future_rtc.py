"""FutureRTC (Jiang et al. 2026; `JianghaiSCU/FutureRTC`, branch `sim/libero`) as a planning strategy.

Under an inference delay d the query for the chunk that starts at the handoff tick t can only
see the observation of t - d, while the actions of t - d .. t - 1 are committed (the current
chunk's rows [age - d, age)). FutureRTC estimates the observation at the handoff and queries
the policy on that estimate; the fresh chunk runs from index 0 (no stale suffix, no RTC
guidance). At d = 0, or for the first chunk, the fresh observation is the handoff observation,
so the strategy is the plain policy, bit for bit.

The estimate, as in the original's corrector + predictor, comes from a learned handoff model
(`cerevla-models train-handoff`, spec `handoff:DIR`):
- robot state: an analytic proxy of the committed actions plus an MLP residual. Goal-position
  actions (the SO-101: servos settle on their goal) give the last committed goal; OSC deltas
  (LIBERO's Panda) move the EEF pose by the OSC's steady-state rate per tick, rotations composed
  in SO(3) as the controller composes them, the fingers held (`proxy_state`). The grasp point
  moves by a learned change (no forward kinematics needed);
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
from scipy.spatial.transform import Rotation

from cerevla_data.runtime.observation import RobotObs
from cerevla_data.runtime.planning import SchedulePlanner


@dataclass(frozen=True)
class FutureRTCConfig:
    handoff: str | None = None  # folder of `cerevla-models train-handoff`


def _rotations(rotvec: np.ndarray) -> Rotation:
    return Rotation.from_rotvec(np.asarray(rotvec, dtype=np.float64))


def nearest_branch(rotvec: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """The axis-angle of each rotation on the branch (angle + 2 pi k) nearest `reference`, so a
    pose near the angle pi (the Panda's EEF points down) does not flip between +pi and -pi."""
    rotvec, reference = np.atleast_2d(rotvec), np.atleast_2d(reference)
    theta = np.linalg.norm(rotvec, axis=1, keepdims=True)
    axis = np.divide(rotvec, theta, out=np.zeros_like(rotvec), where=theta > 1e-12)
    candidates = rotvec[:, None] + 2.0 * np.pi * np.arange(-2, 3)[None, :, None] * axis[:, None]
    best = np.linalg.norm(candidates - reference[:, None], axis=2).argmin(1)
    return candidates[np.arange(len(rotvec)), best]


def proxy_state(state: np.ndarray, committed: np.ndarray, delay: np.ndarray, delta_actions: bool) -> np.ndarray:
    """Where the committed actions take the state (N, S): goal positions settle on the last goal
    (the stale state at d = 0); OSC deltas integrate from the stale EEF pose at the OSC's
    steady-state rate (zero rows, the uncommitted part of the buffer, do not move it)."""
    if not delta_actions:
        return np.where((delay > 0)[:, None], committed[:, -1, :], state)
    from cerevla_data.sim.libero.physics import POS_RATE, ROT_RATE  # LIBERO's OSC rates: only its delta actions

    arm = np.clip(committed[..., :6], -1.0, 1.0)
    out = state.copy()
    out[:, :3] += POS_RATE * arm[..., :3].sum(1)
    rot = _rotations(state[:, 3:6])
    for j in range(arm.shape[1]):  # the controller's goal: R(delta) @ current, tick after tick
        rot = _rotations(ROT_RATE * arm[:, j, 3:6]) * rot
    out[:, 3:6] = nearest_branch(rot.as_rotvec(), state[:, 3:6])
    return np.where((delay > 0)[:, None], out, state)  # d = 0: the stale state exactly


def state_residual(truth: np.ndarray, proxy: np.ndarray, delta_actions: bool) -> np.ndarray:
    """What the MLP learns, truth (-) proxy; for an EEF pose the rotation is R_truth R_proxy^T."""
    res = truth - proxy
    if delta_actions:
        res[:, 3:6] = (_rotations(truth[:, 3:6]) * _rotations(proxy[:, 3:6]).inv()).as_rotvec()
    return res


def apply_residual(proxy: np.ndarray, residual: np.ndarray, delta_actions: bool) -> np.ndarray:
    """proxy (+) residual, the inverse of `state_residual` (rotations on the proxy's branch)."""
    out = proxy + residual
    if delta_actions:
        rot = _rotations(residual[:, 3:6]) * _rotations(proxy[:, 3:6])
        out[:, 3:6] = nearest_branch(rot.as_rotvec(), proxy[:, 3:6])
    return out


def handoff_inputs(state: np.ndarray, committed: np.ndarray, delay: np.ndarray, max_delay: int,
                   eef: np.ndarray | None = None, obj: np.ndarray | None = None,
                   place: np.ndarray | None = None, delta_actions: bool = False
                   ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """(robot features, object features or None, proxy state) for a batch.

    state (N, S) the stale state; committed (N, max_delay, A) the committed actions right-aligned
    (rows before the last `delay` are ignored); delay (N,) in 0..max_delay; eef, obj (N, 3) stale
    grasp point and perceived object, place (N,) the stale stage is place. Goal positions enter
    relative to the stale state, deltas as they are (`proxy_state` for the proxy).
    """
    state = np.asarray(state, dtype=np.float64)
    delay = np.asarray(delay, dtype=np.int64)
    n = len(state)
    mask = (np.arange(max_delay)[None, :] >= (max_delay - delay)[:, None]).astype(np.float64)  # (N, max_delay)
    committed = np.where(mask[..., None] > 0, np.asarray(committed, dtype=np.float64), 0.0)
    rel = committed if delta_actions else np.where(mask[..., None] > 0, committed - state[:, None, :], 0.0)
    proxy = proxy_state(state, committed, delay, delta_actions)
    robot = np.concatenate([state, rel.reshape(n, -1), mask, proxy - state, (delay / max_delay)[:, None]], axis=1)
    objects = None
    if eef is not None and obj is not None and place is not None:
        objects = np.concatenate([robot, np.asarray(obj) - np.asarray(eef), np.asarray(place, np.float64)[:, None]], axis=1)
    return robot, objects, proxy


def right_aligned(actions: np.ndarray, max_delay: int, dim: int) -> np.ndarray:
    """(max_delay, A) buffer with `actions` (d, A) in its last d rows, zeros before."""
    out = np.zeros((max_delay, dim))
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
