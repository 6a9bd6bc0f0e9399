"""State-restore replays and signed labels (eq:h5_oracle).

For an anchor t: restore X_t, apply the recorded native prefix a_native[t..t+K-1], read
r^S_{t+K}; restore X_t again, apply the recorded nominal prefix, read r^N_{t+K}. With the stage
frozen at t, delta_u = U_t(r^S) - U_t(r^N) and y = sign(delta_u) outside the dead band eps.
No replanning inside a branch: the prefixes are the recorded ones.

The loop is bare MuJoCo (mj_setState, ctrl write, mj_step over the substeps) with one
mj_forward before the relation is read: `Twin.step` adds only derived quantities, which
mj_step recomputes itself, so the states are bit-identical (tests/test_replay.py checks it).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from cerevla_data.sim.physics import STATE_SPEC
from cerevla_data.sim.tasks.base import utility
from cerevla_data.sim.twin import Twin
from cerevla_data.sim.units import clip_units


@dataclass(frozen=True)
class LabelConfig:
    k: int = 5
    eps: float = 1e-3  # m of utility: the dead band (see README, "Labels")
    task: str = "so101_orange_basket"


class Replayer:
    """One MuJoCo model and data per process; replays prefixes from recorded snapshots."""

    def __init__(self, task: str):
        self.twin = Twin(task)
        p = self.twin.physics
        self.model, self.data, self.ids, self.substeps = p.model, p.data, p.ctrl_ids, p.substeps
        self.state_size = p.state_size

    def to_ctrl(self, actions: np.ndarray) -> np.ndarray:
        """Follower units -> radian targets, exactly as `Twin.step` converts them."""
        return self.twin.units.to_radians(clip_units(np.asarray(actions, dtype=np.float64)))

    def _apply(self, state: np.ndarray, ctrl: np.ndarray) -> None:
        m, d = self.model, self.data
        mujoco.mj_setState(m, d, state, STATE_SPEC)
        for c in ctrl:
            d.ctrl[self.ids] = c
            mujoco.mj_step(m, d, self.substeps)

    def branch(self, state: np.ndarray, ctrl: np.ndarray) -> np.ndarray:
        """Relation r after applying the radian targets `ctrl` (K, 6) from `state`."""
        self._apply(state, ctrl)
        mujoco.mj_forward(self.model, self.data)
        return self.twin.relation()

    def replay_from(self, state: np.ndarray, ctrl: np.ndarray) -> np.ndarray:
        """Full state after applying `ctrl` from `state` (used by the audit)."""
        self._apply(state, ctrl)
        out = np.empty(self.state_size)
        mujoco.mj_getState(self.model, self.data, out, STATE_SPEC)
        return out


class EnvReplayer:
    """The replay path through a backend env's own restore and control tick, for backends whose
    controllers run in Python (LIBERO's OSC): same interface as `Replayer`."""

    def __init__(self, task: str):
        from cerevla_data.sim.backends import make_env

        self.env = make_env(task)
        self.state_size = self.env.physics.state_size

    def to_ctrl(self, actions: np.ndarray) -> np.ndarray:
        """Actions as recorded (the env clips them as it did when they ran)."""
        return np.asarray(actions, dtype=np.float64)

    def _apply(self, state: np.ndarray, actions: np.ndarray) -> None:
        self.env.physics.set_state(state)
        for a in actions:
            self.env.step(a)

    def branch(self, state: np.ndarray, actions: np.ndarray) -> np.ndarray:
        self._apply(state, actions)
        return self.env.relation()

    def replay_from(self, state: np.ndarray, actions: np.ndarray) -> np.ndarray:
        self._apply(state, actions)
        return self.env.physics.get_state()


def make_replayer(task: str) -> Replayer | EnvReplayer:
    """The twin's bare-MuJoCo replayer, or the env replayer of another backend (LIBERO)."""
    from cerevla_data.sim.libero.suites import is_libero_name

    return EnvReplayer(task) if is_libero_name(task) else Replayer(task)


def label_episode(rep: Replayer | EnvReplayer, ep: dict[str, np.ndarray], anchors: np.ndarray, stages: np.ndarray, cfg: LabelConfig) -> dict[str, np.ndarray]:
    """Labels for `anchors` (row positions within the episode arrays `ep`)."""
    k = cfg.k
    native, nominal, states = rep.to_ctrl(ep["action_native"]), rep.to_ctrl(ep["action_nominal"]), ep["sim_state"]
    r_s = np.empty((len(anchors), 7))
    r_n = np.empty((len(anchors), 7))
    for i, t in enumerate(anchors):
        r_s[i] = rep.branch(states[t], native[t : t + k])
        r_n[i] = rep.branch(states[t], nominal[t : t + k])
    u_s = np.array([utility(r, s) for r, s in zip(r_s, stages)])
    u_n = np.array([utility(r, s) for r, s in zip(r_n, stages)])
    delta = u_s - u_n
    label = np.where(delta > cfg.eps, 1, np.where(delta < -cfg.eps, -1, 0)).astype(np.int8)
    return {"u_native": u_s, "u_nominal": u_n, "delta_u": delta, "label": label}
