"""Gymnasium view of the twin: `gymnasium.make("cerevla/SO101OrangeBasket-v0")`.

Observation follows LeRobot's gym conventions: `agent_pos` (6 joint positions in follower
units) and `environment_state` (grasp point, orange, basket goal: 9 floats, metres).
Action: 6 goal positions in follower units. Reward is sparse: 1 on success.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from cerevla_data.sim.tasks import DEFAULT_TASK
from cerevla_data.sim.twin import Observation, Twin
from cerevla_data.sim.units import UNIT_HIGH, UNIT_LOW

ENV_ID = "cerevla/SO101OrangeBasket-v0"


class OrangeBasketEnv(gym.Env):
    metadata = {"render_modes": [], "render_fps": 30}

    def __init__(self, task: str = DEFAULT_TASK):
        self.twin = Twin(task)
        self.action_space = spaces.Box(UNIT_LOW.astype(np.float32), UNIT_HIGH.astype(np.float32), dtype=np.float32)
        self.observation_space = spaces.Dict(
            {
                "agent_pos": spaces.Box(UNIT_LOW.astype(np.float32), UNIT_HIGH.astype(np.float32), dtype=np.float32),
                "environment_state": spaces.Box(-np.inf, np.inf, (9,), dtype=np.float32),
            }
        )

    @staticmethod
    def _obs(o: Observation) -> dict[str, np.ndarray]:
        return {
            "agent_pos": o.joints.astype(np.float32),
            "environment_state": np.concatenate([o.eef_pos, o.env_state]).astype(np.float32),
        }

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        episode_seed = int(self.np_random.integers(2**31)) if seed is None else seed
        o = self.twin.reset(episode_seed)
        return self._obs(o), {"seed": episode_seed, "stage": o.stage}

    def step(self, action):
        o = self.twin.step(np.asarray(action, dtype=np.float64))
        success = self.twin.is_success()
        info = {"is_success": success, "stage": o.stage, "grasped": o.grasped}
        return self._obs(o), float(success), success, self.twin.time_up() and not success, info


def register() -> None:
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point=OrangeBasketEnv, max_episode_steps=None)


register()
