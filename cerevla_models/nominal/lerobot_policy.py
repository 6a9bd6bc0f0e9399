"""Any LeRobot policy folder as the frozen nominal policy of the tick step
(`cerevla_data.runtime.tick.ChunkSource`), on the twin and on the arm.

`LeRobotChunkPolicy.from_pretrained(DIR)` loads the policy class named in DIR/config.json
(`PreTrainedConfig.from_pretrained` -> `get_policy_class(cfg.type).from_pretrained`) and the saved
pre/post processors (`make_pre_post_processors(cfg, pretrained_path=DIR)`). `chunk(obs)` builds the
LeRobot frame of a `RobotObs`, runs LeRobot's `prepare_observation_for_inference` -> preprocessor
-> `predict_action_chunk` (or, for a policy without one, R pops of its `select_action` queue) ->
postprocessor, and returns a (50, 6) chunk of goal positions (a shorter horizon holds its last
action).

Inputs: `observation.state` <- joints, `observation.environment_state` <- the perceived object and
goal (`RobotObs.env_state`), `observation.eef_pos` <- forward kinematics, and
`observation.images.<cam>` <- the camera frame `<cam>` of the robot's raw observation (LeRobot's
camera keys). A policy input with no source is an error naming it.

On LIBERO (a raw observation in the layout of LeRobot's `LiberoEnv`: `pixels` + `robot_state`)
the batch is built by LeRobot's own LIBERO path, as `lerobot-eval` builds it:
`lerobot.envs.utils.preprocess_observation` then `lerobot.processor.env_processor.LiberoProcessorStep`
(images turned 180 degrees, state = EEF position + axis-angle + fingers), so a policy trained on
LeRobot's LIBERO datasets (SmolVLA, pi0.5) sees what it was trained on; its action is LIBERO's
7-d OSC command.
"""

from __future__ import annotations

import logging
from contextlib import nullcontext
from pathlib import Path

import numpy as np

from cerevla_data.errors import InputError
from cerevla_data.runtime.observation import RobotObs
from cerevla_data.sim.libero.suites import ROBOT_TYPE as LIBERO_ROBOT_TYPE
from cerevla_data.sim.policies.base import CHUNK, REPLAN_EVERY, ChunkPolicy
from cerevla_data.sim.units import ROBOT_TYPE

# lerobot logs a multi-line traceback when torchcodec's FFmpeg libs are absent; we never decode video here.
logging.getLogger("lerobot.utils.import_utils").setLevel(logging.ERROR)

OBS_STATE = "observation.state"
OBS_ENV_STATE = "observation.environment_state"
OBS_EEF = "observation.eef_pos"
OBS_IMAGE_PREFIX = "observation.images."


def _batched(tree):
    return {k: _batched(v) for k, v in tree.items()} if isinstance(tree, dict) else np.asarray(tree)[None]


class LeRobotChunkPolicy(ChunkPolicy):
    """A frozen LeRobot policy that plans a CHUNK-action chunk every `replan_every` ticks."""

    name = "lerobot"

    def __init__(self, policy, preprocessor, postprocessor, replan_every: int = REPLAN_EVERY, task: str = "",
                 use_amp: bool = False, action_dim: int = 6):
        import torch

        self.torch = torch
        self.policy = policy.eval()
        self.pre, self.post = preprocessor, postprocessor
        self.replan_every = int(replan_every)
        self.task = task
        self.device = torch.device(getattr(policy.config, "device", None) or "cpu")
        self.use_amp = use_amp
        self._use_chunk = True
        action = policy.config.output_features.get("action")
        if action is None or tuple(action.shape) != (action_dim,):
            raise ValueError(f"policy action shape {None if action is None else tuple(action.shape)} is not this "
                             f"robot's ({action_dim},) action")
        self.action_dim = action_dim

    @classmethod
    def from_pretrained(cls, path: str | Path, replan_every: int = REPLAN_EVERY, task: str = "", device: str = "cpu",
                        use_amp: bool = False, action_dim: int = 6) -> "LeRobotChunkPolicy":
        """InputError naming the folder when it is not a loadable LeRobot policy."""
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors

        path = str(path)
        try:
            cfg = PreTrainedConfig.from_pretrained(path)
            cfg.pretrained_path, cfg.device = path, device
            policy = get_policy_class(cfg.type).from_pretrained(path, config=cfg)
            pre, post = make_pre_post_processors(
                cfg, pretrained_path=path, preprocessor_overrides={"device_processor": {"device": device}})
            return cls(policy, pre, post, replan_every, task, use_amp, action_dim)
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise InputError(path, f"cannot load LeRobot policy ({type(err).__name__}: "
                                   f"{' '.join(str(err).split())[:300]})") from None

    def reset(self, seed: int) -> None:
        self.torch.manual_seed(int(seed))
        self.policy.reset()
        self.pre.reset()
        self.post.reset()

    def frame(self, obs: RobotObs) -> dict[str, np.ndarray]:
        """The LeRobot dataset frame of an observation (what `build_dataset_frame` gives)."""
        out: dict[str, np.ndarray] = {}
        for key in self.policy.config.input_features:
            if key == OBS_STATE:
                value = obs.state
            elif key in (OBS_ENV_STATE, OBS_EEF):
                value = obs.env_state if key == OBS_ENV_STATE else obs.eef_pos
                if value is None:
                    raise RuntimeError(f"policy needs {key} and the robot gives none")
            elif key.startswith(OBS_IMAGE_PREFIX):
                cam = key[len(OBS_IMAGE_PREFIX):]
                value = obs.raw.get(cam, obs.raw.get(key))
                if value is None:
                    raise RuntimeError(f"policy needs camera {cam!r} (feature {key}); configure the robot's cameras")
                out[key] = np.asarray(value)
                continue
            else:
                raise RuntimeError(f"policy input {key} has no source on this robot")
            out[key] = np.asarray(value, dtype=np.float32)
        return out

    def libero_batch(self, raw: dict) -> dict:
        """The policy input of a LIBERO observation, by LeRobot's own LIBERO env processing."""
        from lerobot.envs.utils import preprocess_observation
        from lerobot.processor.env_processor import LiberoProcessorStep

        # LeRobot's LIBERO envs run vectorized: state arrays carry a batch axis (images get one there).
        raw = {**raw, "robot_state": _batched(raw["robot_state"])}
        batch = LiberoProcessorStep().observation(preprocess_observation(raw))
        batch = {k: v.to(self.device) if hasattr(v, "to") else v for k, v in batch.items()}
        return {**batch, "task": [self.task], "robot_type": LIBERO_ROBOT_TYPE}

    def chunk(self, obs: RobotObs) -> np.ndarray:
        from lerobot.policies.utils import prepare_observation_for_inference

        torch = self.torch
        cuda_amp = self.device.type == "cuda" and self.use_amp
        with torch.inference_mode(), torch.autocast(device_type="cuda") if cuda_amp else nullcontext():
            if "robot_state" in obs.raw:
                batch = self.pre(self.libero_batch(obs.raw))
            else:
                batch = self.pre(prepare_observation_for_inference(self.frame(obs), self.device, self.task, ROBOT_TYPE))
            rows = None
            if self._use_chunk:
                try:
                    rows = self.post(self.policy.predict_action_chunk(batch)).reshape(-1, self.action_dim)
                except NotImplementedError:
                    self._use_chunk = False
            if rows is None:
                rows = torch.stack([self.post(self.policy.select_action(batch)).reshape(-1)
                                    for _ in range(self.replan_every)])
        chunk = rows.float().cpu().numpy().astype(np.float64)
        if len(chunk) < CHUNK:  # a shorter-horizon policy holds its last action
            chunk = np.concatenate([chunk, np.repeat(chunk[-1:], CHUNK - len(chunk), axis=0)])
        return chunk[:CHUNK]
