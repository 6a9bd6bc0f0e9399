"""The twin: a Task on a Physics, ticked at 30 Hz with LeRobot SO-101 follower actions.

`Twin.step(action)` takes goal positions in the follower's units (arm [-100, 100], gripper
[0, 100], names `shoulder_pan.pos` ... `gripper.pos`), clipped to range like the real arm.
`snapshot()` / `restore()` give exact save and restore.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cerevla_data.sim.physics import Physics
from cerevla_data.sim.scene import build_model
from cerevla_data.sim.task_env import TaskEnv
from cerevla_data.sim.tasks import DEFAULT_TASK, Task, make_task
from cerevla_data.sim.units import ACTION_NAMES, JointUnits, clip_units


@dataclass(frozen=True)
class Observation:
    joints: np.ndarray  # (6,) follower units, the `*.pos` features
    eef_pos: np.ndarray  # (3,) grasp point between the jaws, m
    env_state: np.ndarray  # (6,) orange xyz, basket goal xyz, m
    stage: int
    grasped: bool
    closure_error: float = 0.0  # articulated-joint error of the task's relation map (0: none)

    def as_dict(self) -> dict[str, float]:
        """LeRobot-style flat observation: `<motor>.pos` keys plus the twin's extras."""
        out = dict(zip(ACTION_NAMES, self.joints.tolist()))
        out.update({f"eef.{a}": v for a, v in zip("xyz", self.eef_pos.tolist())})
        return out


class Twin(TaskEnv):
    def __init__(self, task: Task | str = DEFAULT_TASK):
        self.task = make_task(task) if isinstance(task, str) else task
        self.model = build_model(self.task.scene)
        self.physics = Physics(self.model, self.task.scene.substeps)
        self.units = JointUnits.from_model(self.model)
        self.tick = 0
        self.control_dt = 1.0 / self.task.scene.control_hz

    def reset(self, seed: int) -> Observation:
        self.task.initialize_episode(self.physics, np.random.default_rng(seed))
        self.tick = 0
        return self.observe()

    def step(self, action: np.ndarray) -> Observation:
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (6,) or not np.all(np.isfinite(action)):
            raise ValueError(f"action must be 6 finite goal positions, got {action!r}")
        self.physics.step(self.units.to_radians(clip_units(action)))
        self.tick += 1
        return self.observe()

    def observe(self) -> Observation:
        p = self.physics
        return Observation(
            joints=self.units.from_radians(p.joint_positions()),
            eef_pos=self.task.eef_position(p),
            env_state=self.task.environment_state(p),
            stage=self.task.stage(p),
            grasped=self.task.is_grasped(p),
        )
