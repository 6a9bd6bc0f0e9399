"""State-restore replays and signed labels (eq:h5_oracle).

For an anchor t: restore X_t, apply the recorded native prefix a_native[t..t+K-1], read
r^S_{t+K}; restore X_t again, apply the recorded nominal prefix, read r^N_{t+K}. With the stage
frozen at t, delta_u = U_t(r^S) - U_t(r^N) and y = sign(delta_u) outside the dead band eps.
No replanning inside a branch: the prefixes are the recorded ones.

Two kernels compute the branches, with bit-identical results (tests/test_replay_labels.py):
- `Replayer`, the Python path: mj_setState, ctrl write, mj_step over the substeps, one
  mj_forward before the relation is read. `Twin.step` adds only derived quantities, which mj_step
  recomputes itself. It is the fallback for backends whose controllers run in Python.
- `RolloutReplayer`: the same physics in C through `mujoco.rollout`, all branches of a block in
  one call on N threads (docs/field-notes.md, "MuJoCo's rollout").
`make_replayer` picks the kernel registered for the task (`KERNELS`).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import mujoco.rollout
import numpy as np

from cerevla_data.labels.anchors import HORIZON
from cerevla_data.sim.backends import make_env
from cerevla_data.sim.libero.suites import is_libero_name
from cerevla_data.sim.physics import STATE_SPEC
from cerevla_data.sim.tasks import DEFAULT_TASK
from cerevla_data.sim.tasks.base import RELATION_DIM, utility
from cerevla_data.sim.twin import Twin
from cerevla_data.sim.units import clip_units

S = mujoco.mjtState
FULLPHYSICS = int(S.mjSTATE_FULLPHYSICS)


@dataclass(frozen=True)
class LabelConfig:
    k: int = HORIZON
    eps: float = 1e-3  # m of utility: the dead band (see README, "Labels")
    task: str = DEFAULT_TASK


def state_columns(model: mujoco.MjModel, spec: int, within: int = int(STATE_SPEC)) -> np.ndarray:
    """Positions of the `spec` components inside a `within` state vector.

    mj_getState lays the components out in the order of their mjtState bits.
    """
    cols, at = [], 0
    for i in range(int(S.mjNSTATE)):
        bit = 1 << i
        if not within & bit:
            continue
        size = mujoco.mj_stateSize(model, bit)
        if spec & bit:
            cols.append(np.arange(at, at + size))
        at += size
    return np.concatenate(cols) if cols else np.zeros(0, dtype=int)


class Replayer:
    """The Python kernel: one MuJoCo model and data, replays prefixes from recorded snapshots.

    The kernel interface the label job uses: `state_size`, `to_ctrl`, `relations`, `replay_from`.
    """

    kernel = "python"

    def __init__(self, task: str, threads: int = 1):
        self.twin = Twin(task)
        p = self.twin.physics
        self.model, self.data, self.ids, self.substeps = p.model, p.data, p.ctrl_ids, p.substeps
        self.state_size = p.state_size
        self.threads = 1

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

    def relations(self, states: np.ndarray, ctrl: np.ndarray) -> np.ndarray:
        """Relations (n, 7) after applying ctrl[i] (K, 6) from states[i], for n branches."""
        out = np.empty((len(states), RELATION_DIM))
        for i, (s, c) in enumerate(zip(states, ctrl)):
            out[i] = self.branch(s, c)
        return out

    def replay_from(self, state: np.ndarray, ctrl: np.ndarray) -> np.ndarray:
        """Full state after applying `ctrl` from `state` (used by the audit)."""
        self._apply(state, ctrl)
        out = np.empty(self.state_size)
        mujoco.mj_getState(self.model, self.data, out, STATE_SPEC)
        return out


class RolloutReplayer(Replayer):
    """The branches through `mujoco.rollout` on `threads` threads, in blocks of bounded memory.

    rollout starts from FULLPHYSICS states plus `qacc_warmstart` and takes the user inputs per
    physics step; inputs it would otherwise reset (mocap, eq_active, userdata) or zero (applied
    forces, when a snapshot has any) are passed on from the snapshot, the arm's ctrl from the prefix.
    """

    kernel = "rollout"
    MAX_STATE_BYTES = 64 << 20  # rollout returns every step's state: bound one call's output

    def __init__(self, task: str, threads: int = 1):
        super().__init__(task)
        self.threads = max(1, int(threads))
        m = self.model
        self._datas = [mujoco.MjData(m) for _ in range(self.threads)]
        self._pool = mujoco.rollout.Rollout(nthread=self.threads if self.threads > 1 else 0)
        self._full = state_columns(m, FULLPHYSICS)
        self._warm = state_columns(m, int(S.mjSTATE_WARMSTART))
        self._forces = {b: state_columns(m, b) for b in (int(S.mjSTATE_QFRC_APPLIED), int(S.mjSTATE_XFRC_APPLIED))}

    def _control_spec(self, states: np.ndarray) -> int:
        spec = int(S.mjSTATE_USER)
        for bit, cols in self._forces.items():
            if not states[:, cols].any():
                spec &= ~bit  # rollout zeroes these itself: no need to pass them per step
        return spec

    def relations(self, states: np.ndarray, ctrl: np.ndarray) -> np.ndarray:
        nstep = ctrl.shape[1] * self.substeps
        per_call = max(1, self.MAX_STATE_BYTES // (nstep * len(self._full) * 8))
        out = np.empty((len(states), RELATION_DIM))
        for lo in range(0, len(states), per_call):
            hi = lo + per_call
            out[lo:hi] = self._block(states[lo:hi], ctrl[lo:hi])
        return out

    def _block(self, states: np.ndarray, ctrl: np.ndarray) -> np.ndarray:
        m, d, n = self.model, self.data, len(states)
        spec = self._control_spec(states)
        user = states[:, state_columns(m, spec)]
        # The arm's ctrl inside the user-input layout (CTRL is its lowest bit, so it comes first).
        control = np.repeat(user[:, None, :], ctrl.shape[1], axis=1)
        control[:, :, self.ids] = ctrl
        control = np.repeat(control, self.substeps, axis=1)
        traj, _ = self._pool.rollout(
            m, self._datas, states[:, self._full], control, control_spec=spec,
            initial_warmstart=states[:, self._warm], chunk_size=max(1, n // (self.threads * 50)),
        )
        final = traj[:, -1]
        # rollout stops a branch at a MuJoCo warning and repeats its state (time stands still);
        # the Python path steps on, so such branches go through it.
        stopped = traj[:, -1, 0] == traj[:, -2, 0] if traj.shape[1] > 1 else np.zeros(n, bool)
        rel = np.empty((n, RELATION_DIM))
        for i in range(n):
            if stopped[i]:
                rel[i] = self.branch(states[i], ctrl[i])
                continue
            mujoco.mj_setState(m, d, final[i], FULLPHYSICS)
            mujoco.mj_setState(m, d, control[i, -1], spec)
            mujoco.mj_forward(m, d)
            rel[i] = self.twin.relation()
        return rel


class EnvReplayer(Replayer):
    """The Python path through a backend env's own restore and control tick, for backends whose
    controllers run in Python (LIBERO's OSC): the kernel interface of `Replayer`."""

    def __init__(self, task: str, threads: int = 1):
        self.env = make_env(task)
        self.state_size = self.env.physics.state_size
        self.threads = 1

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


# Kernel per task: MuJoCo twins use rollout; LIBERO (robosuite's controllers run in Python)
# replays through its env (`EnvReplayer`).
KERNELS: dict[str, type[Replayer]] = {DEFAULT_TASK: RolloutReplayer}


def make_replayer(task: str, threads: int = 1) -> Replayer:
    kernel = EnvReplayer if is_libero_name(task) else KERNELS.get(task, Replayer)
    if issubclass(kernel, RolloutReplayer) and not hasattr(mujoco.rollout, "Rollout"):
        kernel = Replayer  # MuJoCo before the threaded rollout API
    return kernel(task, threads)


def stage_utility(relations: np.ndarray, stages: np.ndarray) -> np.ndarray:
    """U_t per row, each with its own (frozen) stage."""
    out = np.empty(len(relations))
    for s in np.unique(stages):
        rows = stages == s
        out[rows] = utility(relations[rows], int(s))
    return out


def label_anchors(rep: Replayer, states: np.ndarray, native: np.ndarray, nominal: np.ndarray,
                  stages: np.ndarray, cfg: LabelConfig) -> dict[str, np.ndarray]:
    """Labels from snapshots X_t (n, S) and recorded prefixes in follower units (n, K, 6)."""
    n = len(states)
    rel = rep.relations(np.concatenate([states, states]), rep.to_ctrl(np.concatenate([native, nominal])))
    u_s, u_n = stage_utility(rel[:n], stages), stage_utility(rel[n:], stages)
    delta = u_s - u_n
    label = np.where(delta > cfg.eps, 1, np.where(delta < -cfg.eps, -1, 0)).astype(np.int8)
    return {"u_native": u_s, "u_nominal": u_n, "delta_u": delta, "label": label}


def anchor_inputs(ep: dict[str, np.ndarray], anchors: np.ndarray, k: int) -> tuple[np.ndarray, ...]:
    """(X_t, native prefix, nominal prefix) for `anchors` (row positions within the episode arrays)."""
    window = anchors[:, None] + np.arange(k)
    return ep["sim_state"][anchors], ep["action_native"][window], ep["action_nominal"][window]


def label_episode(rep: Replayer, ep: dict[str, np.ndarray], anchors: np.ndarray, stages: np.ndarray,
                  cfg: LabelConfig) -> dict[str, np.ndarray]:
    """Labels for `anchors` (row positions within the episode arrays `ep`)."""
    return label_anchors(rep, *anchor_inputs(ep, np.asarray(anchors), cfg.k), np.asarray(stages), cfg)
