"""A LIBERO task as an environment with the twin's surface (`cerevla_data.sim.twin.Twin`).

`LiberoEnv("libero_goal/put_the_bowl_on_the_plate")`: `reset(seed)`, `step(action)` with LIBERO's
7-d OSC action (position and axis-angle deltas in [-1, 1], gripper -1 open / +1 close),
`observe()`, `snapshot()` / `restore()` (exact), `relation()`, `is_success()` (LIBERO's checker),
`time_up()` (LIBERO's evaluation step cap: 300 for LIBERO-GOAL, 520 for LIBERO-10).

Observations use the twin's `Observation`: `joints` holds LIBERO's robot state as LeRobot's
LIBERO processor builds it (EEF position, EEF axis-angle, the two finger joints: 8 values),
`env_state` the active subgoal's object and goal points, `closure_error` its joint error.
"""

from __future__ import annotations

import numpy as np

from cerevla_data.sim.layout import Layout
from cerevla_data.sim.libero.physics import ACTION_DIM, LiberoPhysics
from cerevla_data.sim.libero.suites import ROBOT_TYPE
from cerevla_data.sim.libero.task import LiberoTask
from cerevla_data.sim.task_env import TaskEnv
from cerevla_data.sim.twin import Observation

ACTION_NAMES = ("x", "y", "z", "ax", "ay", "az", "gripper")  # OSC_POSE deltas + gripper
STATE_NAMES = ("eef.x", "eef.y", "eef.z", "eef.ax", "eef.ay", "eef.az", "gripper.left", "gripper.right")
# Recorded camera name -> robosuite camera (the names LIBERO's datasets use, without the robot prefix).
CAMERA_NAMES = {"agentview": "agentview", "eye_in_hand": "robot0_eye_in_hand"}


def quat_to_axisangle(q_xyzw: np.ndarray) -> np.ndarray:
    """robosuite's `quat2axisangle` (what LeRobot's LIBERO processor applies to `robot0_eef_quat`)."""
    w = float(np.clip(q_xyzw[3], -1.0, 1.0))
    den = np.sqrt(1.0 - w * w)
    if np.isclose(den, 0.0):
        return np.zeros(3)
    return q_xyzw[:3] * 2.0 * np.arccos(w) / den


class LiberoEnv(TaskEnv):
    action_dim = ACTION_DIM
    action_names = ACTION_NAMES
    state_names = STATE_NAMES
    robot_type = ROBOT_TYPE
    action_low, action_high = -1.0, 1.0

    def __init__(self, task: LiberoTask | str, cameras: tuple[str, ...] = (), image_size: int = 128,
                 record: tuple[str, ...] | None = None):
        """`cameras` are rendered (for a policy's view), `record` of them (default all) recorded."""
        self.task = LiberoTask(task) if isinstance(task, str) else task
        unknown = [c for c in (*cameras, *(record or ())) if c not in CAMERA_NAMES]
        if unknown:
            raise ValueError(f"unknown camera(s) {', '.join(unknown)}; LIBERO has {', '.join(CAMERA_NAMES)}")
        self.cameras = tuple(cameras)
        self.recorded = self.cameras if record is None else tuple(c for c in self.cameras if c in record)
        self.physics = LiberoPhysics(self.task.files, cameras=tuple(CAMERA_NAMES[c] for c in cameras),
                                     image_size=image_size)
        self.task.bind(self.physics)
        self.control_dt = self.physics.control_dt
        self.fps = round(1.0 / self.control_dt)

    @property
    def tick(self) -> int:
        return int(self.physics.env.timestep)

    @staticmethod
    def clip_action(action: np.ndarray) -> np.ndarray:
        return np.clip(action, LiberoEnv.action_low, LiberoEnv.action_high)

    def reset(self, seed: int) -> Observation:
        self.task.initialize_episode(self.physics, seed)
        return self.observe()

    def step(self, action: np.ndarray) -> Observation:
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (ACTION_DIM,) or not np.all(np.isfinite(action)):
            raise ValueError(f"action must be {ACTION_DIM} finite OSC values, got {action!r}")
        self.physics.step(self.clip_action(action))
        return self.observe()

    def robot_state(self) -> np.ndarray:
        p = self.physics
        d, robot = p.data, p.robot
        quat_wxyz = d.xquat[p.model.body(robot.robot_model.eef_name).id]
        quat_xyzw = np.array([quat_wxyz[1], quat_wxyz[2], quat_wxyz[3], quat_wxyz[0]])
        fingers = d.qpos[robot._ref_gripper_joint_pos_indexes]
        return np.concatenate([d.site_xpos[robot.eef_site_id], quat_to_axisangle(quat_xyzw), fingers])

    def observe(self) -> Observation:
        p, t = self.physics, self.task
        obj, eef, goal, closure = t.positions(p)
        return Observation(joints=self.robot_state(), eef_pos=eef, env_state=np.concatenate([obj, goal]),
                           stage=t.stage(p), grasped=t.is_grasped(p), closure_error=closure)

    def dataset_layout(self):
        """What `collect` records for LIBERO (`cerevla_data.sim.layout.Layout`)."""
        return Layout(fps=self.fps, robot_type=ROBOT_TYPE, action_names=ACTION_NAMES, state_names=STATE_NAMES,
                      env_state_names=("object.x", "object.y", "object.z", "goal.x", "goal.y", "goal.z"),
                      closure=True, perception=False, cameras=self.recorded,
                      image_size=(self.physics.image_size, self.physics.image_size))

    def recorded_images(self) -> dict[str, np.ndarray]:
        """This tick's frames as LIBERO's LeRobot datasets store them: robosuite's bottom-up buffer
        turned 180 degrees (what LeRobot's `LiberoProcessorStep` hands a policy)."""
        return {cam: self.physics.render(CAMERA_NAMES[cam])[:, ::-1].copy() for cam in self.recorded}
