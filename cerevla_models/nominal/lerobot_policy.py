"""Any LeRobot policy folder as the twin's chunk policy (`cerevla_data.sim.policies.base.ChunkPolicy`).

`LeRobotChunkPolicy.from_pretrained(DIR)` loads the policy class named in DIR/config.json
(`PreTrainedConfig.from_pretrained` -> `get_policy_class(cfg.type).from_pretrained`) and the saved
pre/post processors (`make_pre_post_processors(cfg, pretrained_path=DIR)`). `plan(obs)` builds the
LeRobot observation batch, runs preprocessor -> `policy.predict_action_chunk` -> postprocessor and
returns a (50, 6) chunk of goal positions in follower units.

Inputs are filled from the twin's `Observation` through `obs_map` (LeRobot feature -> Observation
field). The default covers state-only policies such as the ACT that `train-nominal` writes:
`observation.state <- joints`, `observation.environment_state <- env_state`,
`observation.eef_pos <- eef_pos`. A VLA (SmolVLA, pi0.5) also needs its camera features
(`observation.images.*`, rendered from the twin and mapped here) and the task string (`task=`);
a policy whose action is not the 6 follower goal positions needs its own action mapping.
"""

from __future__ import annotations

from pathlib import Path

import logging

import numpy as np

from cerevla_data.sim.policies.base import CHUNK, ChunkPolicy
from cerevla_data.sim.twin import Observation
from cerevla_data.sim.units import clip_units

# lerobot logs a multi-line traceback when torchcodec's FFmpeg libs are absent; we never decode video.
logging.getLogger("lerobot.utils.import_utils").setLevel(logging.ERROR)

DEFAULT_OBS_MAP = {
    "observation.state": "joints",
    "observation.environment_state": "env_state",
    "observation.eef_pos": "eef_pos",
}
TASK = "Grab the orange to basket"


class LeRobotChunkPolicy(ChunkPolicy):
    """A frozen LeRobot policy that plans a CHUNK-action chunk every `replan_every` ticks."""

    def __init__(self, policy, preprocessor, postprocessor, replan_every: int = 5,
                 obs_map: dict[str, str] | None = None, task: str | None = None):
        import torch

        self.policy = policy.eval()
        self.preprocessor = preprocessor
        self.postprocessor = postprocessor
        self.replan_every = int(replan_every)
        self.obs_map = dict(DEFAULT_OBS_MAP if obs_map is None else obs_map)
        self.task = task
        self.device = torch.device(getattr(policy.config, "device", None) or "cpu")
        missing = [k for k in policy.config.input_features if k not in self.obs_map]
        if missing:
            raise ValueError(f"policy inputs {missing} have no source in the twin observation; pass obs_map "
                             f"(LeRobot feature -> Observation field, e.g. rendered camera images)")
        if tuple(policy.config.action_feature.shape) != (6,):
            raise ValueError(f"policy action shape {tuple(policy.config.action_feature.shape)} is not the "
                             "6 follower goal positions")

    @classmethod
    def from_pretrained(cls, path: str | Path, replan_every: int = 5, obs_map: dict[str, str] | None = None,
                        task: str | None = None, device: str = "cpu") -> LeRobotChunkPolicy:
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors

        path = Path(path)
        cfg = PreTrainedConfig.from_pretrained(path)
        cfg.device = device
        policy = get_policy_class(cfg.type).from_pretrained(path, config=cfg)
        overrides = {"device_processor": {"device": device}}
        pre, post = make_pre_post_processors(cfg, pretrained_path=str(path), preprocessor_overrides=overrides)
        if task is None and cfg.type not in ("act", "diffusion", "vqbet", "tdmpc"):
            task = TASK  # language-conditioned policies need the instruction
        return cls(policy, pre, post, replan_every=replan_every, obs_map=obs_map, task=task)

    def reset(self, seed: int) -> None:
        import torch

        torch.manual_seed(int(seed))
        self.policy.eval()
        self.policy.reset()

    def batch(self, obs: Observation) -> dict:
        import torch

        out = {}
        for key in self.policy.config.input_features:
            value = getattr(obs, self.obs_map[key])
            out[key] = torch.as_tensor(np.asarray(value, dtype=np.float32))
        if self.task is not None:
            out["task"] = self.task
        return out

    def plan(self, obs: Observation) -> np.ndarray:
        import torch

        with torch.inference_mode():
            batch = self.preprocessor(self.batch(obs))
            actions = self.policy.predict_action_chunk(batch)
            actions = self.postprocessor(actions)
        chunk = np.asarray(actions.detach().cpu().numpy(), dtype=np.float64).reshape(-1, 6)
        if len(chunk) < CHUNK:  # a shorter-horizon policy holds its last action
            chunk = np.concatenate([chunk, np.repeat(chunk[-1:], CHUNK - len(chunk), axis=0)])
        return clip_units(chunk[:CHUNK])
