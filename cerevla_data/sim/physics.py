"""MuJoCo physics for the twin, with exact snapshots.

Exact state is MuJoCo's `mjSTATE_INTEGRATION` vector (time, qpos, qvel, act, warmstart, ctrl,
...): restoring it and stepping is bit-identical to the original run (docs/field-notes.md), where
`mjSTATE_FULLPHYSICS` is not. We call `mj_forward` at the start of every control tick, recorded
or replayed (at the end of `step` and in `set_state`), so what a tick observes never lags the
state and a restored snapshot is indistinguishable from the recorded one.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from cerevla_data.sim.scene import ARM_JOINTS

STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION


@dataclass(frozen=True)
class Snapshot:
    """Everything needed to continue an episode exactly: physics state + Python-side tick."""

    physics: np.ndarray  # float64, mjSTATE_INTEGRATION
    tick: int


class Physics:
    def __init__(self, model: mujoco.MjModel, substeps: int):
        self.model = model
        self.data = mujoco.MjData(model)
        self.substeps = substeps
        self.state_size = mujoco.mj_stateSize(model, STATE_SPEC)
        self.ctrl_ids = np.array([model.actuator(j).id for j in ARM_JOINTS])
        self.qpos_ids = np.array([model.joint(j).qposadr[0] for j in ARM_JOINTS])
        self._buf = np.empty(self.state_size)

    def get_state(self) -> np.ndarray:
        mujoco.mj_getState(self.model, self.data, self._buf, STATE_SPEC)
        return self._buf.copy()

    def set_state(self, state: np.ndarray) -> None:
        if state.shape != (self.state_size,):
            raise ValueError(f"state has shape {state.shape}, this scene needs ({self.state_size},)")
        mujoco.mj_setState(self.model, self.data, state, STATE_SPEC)
        mujoco.mj_forward(self.model, self.data)

    def step(self, ctrl_rad: np.ndarray) -> None:
        """One control tick: hold `ctrl_rad` (position targets) for `substeps` physics steps."""
        self.data.ctrl[self.ctrl_ids] = ctrl_rad
        mujoco.mj_step(self.model, self.data, self.substeps)
        mujoco.mj_forward(self.model, self.data)

    def joint_positions(self) -> np.ndarray:
        return self.data.qpos[self.qpos_ids].copy()
