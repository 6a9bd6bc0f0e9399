"""The robot's view of a LIBERO env, as `RobotObs` (`cerevla_data.runtime.observation`).

`state` is LIBERO's robot state as LeRobot's LIBERO processor builds it (EEF position, EEF
axis-angle, finger joints: 8 values); `env_state` the active subgoal's object and goal points
(the simulator's: the `truth` perception stand-in, named wherever it is used). `raw` holds the
observation in the layout of LeRobot's `LiberoEnv` (`pixels` of the env's cameras as robosuite
renders them, `robot_state` with the EEF pose and the gripper), which LeRobot's own
`preprocess_observation` and `LiberoProcessorStep` turn into a LIBERO policy's inputs, plus
`scene`: what the scripted nominal reads of the scene at this tick (`policies.view`; LeRobot's
processing ignores the key), so that a nominal planning from a stale observation plans from the
stale scene too.
"""

from __future__ import annotations

import numpy as np

from cerevla_data.runtime.observation import RobotObs
from cerevla_data.sim.libero.policies import view
from cerevla_data.sim.twin import Observation

# LeRobot's names of LIBERO's two cameras (lerobot.envs.libero: camera_name_mapping).
LEROBOT_CAMERAS = {"agentview": "image", "robot0_eye_in_hand": "image2"}


class Pixels(dict):
    """LeRobot's `pixels` of the env's cameras, each rendered when first read: a policy reads them
    on the ticks it plans (one in R), and rendering is most of a tick's cost on a CPU. A dict
    subclass because LeRobot's `preprocess_observation` asks `isinstance(pixels, dict)`."""

    def __init__(self, physics):
        super().__init__()
        self.physics = physics
        self.names = {LEROBOT_CAMERAS[c]: c for c in physics.cameras}
        self.tick = (physics.env.timestep, float(physics.data.time))

    def __getitem__(self, name: str) -> np.ndarray:
        if not dict.__contains__(self, name):
            if (self.physics.env.timestep, float(self.physics.data.time)) != self.tick:
                raise RuntimeError("camera frames read after the scene moved on: keep() an observation held for later")
            # robosuite's frames are bottom-up; LeRobot's LIBERO processor flips them
            dict.__setitem__(self, name, self.physics.render(self.names[name])[::-1].copy())
        return dict.__getitem__(self, name)

    def keep(self) -> None:
        """Render every frame now (an observation a delayed query reads ticks later)."""
        self.values()

    def __iter__(self):
        return iter(self.names)

    def __len__(self) -> int:
        return len(self.names)

    def __contains__(self, name) -> bool:
        return name in self.names

    def get(self, name: str, default=None):
        return self[name] if name in self.names else default

    def keys(self):
        return self.names.keys()

    def items(self):
        return [(k, self[k]) for k in self.names]

    def values(self):
        return [self[k] for k in self.names]


class LiberoView:
    def __init__(self, env):
        self.env = env

    def reset(self, seed: int) -> None:
        """Stateless."""

    def raw(self) -> dict:
        p = self.env.physics
        d, robot = p.data, p.robot
        q = d.xquat[p.model.body(robot.robot_model.eef_name).id]
        fingers = robot._ref_gripper_joint_pos_indexes
        out = {"robot_state": {
            "eef": {"pos": d.site_xpos[robot.eef_site_id].copy(), "quat": np.array([q[1], q[2], q[3], q[0]]),
                    "mat": d.site_xmat[robot.eef_site_id].reshape(3, 3).copy()},
            "gripper": {"qpos": d.qpos[fingers].copy(), "qvel": d.qvel[robot._ref_gripper_joint_vel_indexes].copy()},
            "joints": {"pos": d.qpos[robot._ref_joint_pos_indexes].copy(), "vel": d.qvel[robot._ref_joint_vel_indexes].copy()},
        }, "scene": view(self.env)}
        if p.cameras:
            out["pixels"] = Pixels(p)
        return out

    def __call__(self, o: Observation) -> RobotObs:
        return RobotObs(o.joints.copy(), self.raw(), o.eef_pos.copy(), o.env_state.copy(), int(o.stage),
                        bool(o.grasped), None, o)
