"""LIBERO's robosuite environment as a Physics with exact snapshots.

The physics is LIBERO's own env (`OffScreenRenderEnv` on a BDDL file: robosuite 1.4, Panda,
OSC_POSE at 20 Hz, 25 substeps of 2 ms), built once per task with soft resets.

Exact state (`get_state`, one float64 vector, the `sim_state` column):
    [ mjSTATE_INTEGRATION | gripper current_action (2) | OSC goal_ori (9) | env timestep (1)
      | fixture root poses (7 per fixture) ]
- robosuite's Panda gripper integrates its command in Python (`current_action`, a rate-limited
  ramp), and the OSC controller keeps its orientation goal across ticks whenever an action's
  rotation part is exactly zero: both change what the next tick does.
- A reset samples the fixtures' placement into the *model* (`body_pos` / `body_quat` of their
  root bodies), so a snapshot of episode e carries episode e's fixture poses.
Restore writes all of it back and calls `mj_forward`, as the twin does.

`step(action)` is robosuite's `env.step` without the observation work: per substep the robot's
own `control` (OSC goal on the first substep, torques, gripper ramp) and `mj_step`. robosuite
also calls `mj_forward` before each substep and updates its observables after; the controller
runs its own `mj_forward` before reading the state, and observables only read, so the physics
is bit-identical (tests/test_libero.py checks it against `env.step`).
"""

from __future__ import annotations

import atexit
import logging
from dataclasses import dataclass

import mujoco
import numpy as np

from cerevla_data.sim.libero.assets import ensure_assets
from cerevla_data.sim.libero.suites import TaskFiles

STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION
ACTION_DIM = 7  # OSC_POSE deltas (x, y, z, ax, ay, az) in [-1, 1], gripper (-1 open, +1 close)
CAMERAS = ("agentview", "robot0_eye_in_hand")
SETTLE_ACTION = np.array([0.0] * 6 + [-1.0])  # LIBERO's dummy action: hold still, gripper open
# Steady-state response of robosuite's OSC (kp 150, critically damped, output scale 0.05 m / 0.5 rad)
# at 20 Hz: EEF motion per tick per unit action.
POS_RATE = 0.0153  # m (kp * 0.05 / kd * dt)
ROT_RATE = 0.153  # rad


def _quiet_imports() -> None:
    logging.getLogger("robosuite").setLevel(logging.ERROR)  # "no private macro file" on every import


@dataclass(frozen=True)
class StateLayout:
    """Offsets of the parts of the exact-state vector."""

    integration: int
    n_fixtures: int

    @property
    def size(self) -> int:
        return self.integration + 2 + 9 + 1 + 7 * self.n_fixtures

    def split(self, state: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, np.ndarray]:
        i = self.integration
        return state[:i], state[i : i + 2], state[i + 2 : i + 11], int(state[i + 11]), state[i + 12 :].reshape(-1, 7)


class LiberoPhysics:
    """One LIBERO task's robosuite env; exact get/set state and a control tick."""

    def __init__(self, files: TaskFiles, cameras: tuple[str, ...] = (), image_size: int = 128):
        _quiet_imports()
        ensure_assets()
        from libero.libero.envs.env_wrapper import ControlEnv

        self.files = files
        self.cameras = tuple(cameras)
        # LIBERO's ControlEnv (OffScreenRenderEnv without forcing a GL context): state-only needs none.
        wrapper = ControlEnv(
            bddl_file_name=str(files.bddl), use_camera_obs=False, has_renderer=False, has_offscreen_renderer=bool(cameras),
            camera_names=list(self.cameras or CAMERAS), camera_heights=image_size, camera_widths=image_size,
            hard_reset=False, ignore_done=True, control_freq=20,
        )
        if cameras:  # free the GL context before robosuite's exit hook terminates the EGL display
            atexit.register(self._free_renderer)
        self.wrapper = wrapper
        self.env = wrapper.env  # the robosuite / LIBERO BDDL domain
        self.robot = self.env.robots[0]
        self.sim = self.env.sim
        self.image_size = image_size
        self._frames: dict[str, np.ndarray] = {}
        self._frame_key: dict[str, tuple] = {}
        self.substeps = int(round(self.env.control_timestep / self.env.model_timestep))
        self.control_dt = float(self.env.control_timestep)
        self._fixture_bodies = np.array(
            [self.sim.model.body_name2id(self.env.get_object(n).root_body) for n in self.env.fixtures_dict], dtype=int)
        self.reset_scene(0)
        # A soft reset keeps the gripper's command ramp and the OSC orientation goal of the last
        # episode; a fresh env (LIBERO's hard reset) starts from these. `load_init_state` restores them.
        self._goal_ori0 = np.array(self.robot.controller.goal_ori, dtype=np.float64)
        self.layout = StateLayout(mujoco.mj_stateSize(self.model, STATE_SPEC), len(self._fixture_bodies))
        self.state_size = self.layout.size
        self._buf = np.empty(self.layout.integration)

    # MjModel / MjData of the current scene (robosuite keeps them across soft resets).
    @property
    def model(self) -> mujoco.MjModel:
        return self.sim.model._model

    @property
    def data(self) -> mujoco.MjData:
        return self.sim.data._data

    def reset_scene(self, seed: int) -> None:
        """LIBERO's reset with numpy seeded as LIBERO's `env.seed` does (it samples the fixtures' placement)."""
        self.wrapper.seed(seed)
        self.wrapper.reset()

    def load_init_state(self, init_state: np.ndarray) -> None:
        """LIBERO's `set_init_state` (a flattened robosuite state: time, qpos, qvel). It sets only
        those, so the rest of the state (solver warm start, controls, the gripper's ramp, the OSC
        goal) is reset first, as a fresh env has it: an episode must not depend on the one before."""
        mujoco.mj_resetData(self.model, self.data)
        self.wrapper.set_init_state(init_state)
        self.robot.gripper.current_action = np.zeros(2)
        self.robot.controller.goal_ori = self._goal_ori0.copy()
        self.robot.controller.new_update = True
        mujoco.mj_forward(self.model, self.data)

    # -- exact state ---------------------------------------------------------------------
    def get_state(self) -> np.ndarray:
        mujoco.mj_getState(self.model, self.data, self._buf, STATE_SPEC)
        ctrl = self.robot.controller
        return np.concatenate([
            # The gripper starts with a 1-vector that its first command broadcasts to 2 (same values).
            self._buf, np.broadcast_to(self.robot.gripper.current_action, 2), np.asarray(ctrl.goal_ori, dtype=np.float64).reshape(9),
            [float(self.env.timestep)], self._fixture_pose().ravel(),
        ])

    def _fixture_pose(self) -> np.ndarray:
        m = self.model
        return np.concatenate([m.body_pos[self._fixture_bodies], m.body_quat[self._fixture_bodies]], axis=1)

    def set_state(self, state: np.ndarray) -> None:
        state = np.array(state, dtype=np.float64)  # a writeable copy: the MuJoCo LIBERO pins wants one
        if state.shape != (self.state_size,):
            raise ValueError(f"state has shape {state.shape}, this LIBERO task needs ({self.state_size},)")
        integration, gripper, goal_ori, timestep, fixtures = self.layout.split(state)
        m, d = self.model, self.data
        m.body_pos[self._fixture_bodies] = fixtures[:, :3]
        m.body_quat[self._fixture_bodies] = fixtures[:, 3:]
        mujoco.mj_setState(m, d, integration, STATE_SPEC)
        self.robot.gripper.current_action = gripper.copy()
        ctrl = self.robot.controller
        ctrl.goal_ori = goal_ori.reshape(3, 3).copy()
        ctrl.new_update = True  # the controller re-reads the restored state before it acts
        self.env.timestep = timestep
        self.env.cur_time = timestep * self.control_dt
        mujoco.mj_forward(m, d)
        self.env._post_process()  # LIBERO's state-tracking objects (the stove's burner flag)

    # -- control -------------------------------------------------------------------------
    def step(self, action: np.ndarray) -> None:
        """One 20 Hz control tick with a 7-d OSC action (robosuite's `env.step` minus observations)."""
        env, sim = self.env, self.sim
        env.timestep += 1
        for i in range(self.substeps):
            env._pre_action(action, policy_step=i == 0)
            sim.step()
        env.cur_time += env.control_timestep
        env._post_process()
        mujoco.mj_forward(self.model, self.data)

    def robosuite_step(self, action: np.ndarray) -> None:
        """robosuite's own `env.step` (observations and all), for the equivalence test and benchmarks."""
        self.env.step(action)
        mujoco.mj_forward(self.model, self.data)

    def _free_renderer(self) -> None:
        ctx = getattr(self.sim, "_render_context_offscreen", None)
        if ctx is not None:
            ctx.gl_ctx.free()

    def render(self, camera: str) -> np.ndarray:
        """(H, W, 3) uint8 image of a camera, upright (robosuite's offscreen buffer is bottom-up).
        Rendered once per camera and tick (the view and the recorder both ask)."""
        if camera not in self.cameras:
            raise RuntimeError(f"built without camera {camera!r}; pass cameras=... to render")
        key = (camera, self.env.timestep, float(self.data.time))
        if self._frame_key.get(camera) != key:
            img = self.sim.render(camera_name=camera, height=self.image_size, width=self.image_size)
            self._frames[camera] = np.ascontiguousarray(img[::-1])
            self._frame_key[camera] = key
        return self._frames[camera]
