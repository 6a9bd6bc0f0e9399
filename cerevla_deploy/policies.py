"""Model sources of the deploy loop: the nominal chunk (every R ticks) and the residual proposal.

Nominal chunk sources (`chunk(obs) -> (T, 6)` follower units, the first row for this tick):
- `ScriptedChunkSource`: the twin's `ScriptedNominal` (needs the twin's observation);
- `LeRobotChunkSource`: any LeRobot policy folder, loaded with LeRobot's own
  `get_policy_class(type).from_pretrained` and `make_pre_post_processors(pretrained_path=...)`,
  asked for a whole chunk with `predict_action_chunk` (or, for a policy without one, R pops of
  its `select_action` queue).

Residual sources (`propose(obs, chunk, plan_age) -> (delta (6,), alpha)`):
- `StandInResidual`: `cerevla_data.sim.residual.NoisyExpertResidual` around the twin's
  privileged expert (sim only);
- `FRRResidualSource`: `cerevla_models.frr.inference.FRRResidual.load(DIR)` (imported lazily).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from cerevla_data.errors import InputError
from cerevla_deploy.robots import RobotObs

OBS_STATE = "observation.state"
OBS_ENV_STATE = "observation.environment_state"
OBS_IMAGE_PREFIX = "observation.images."


# ------------------------------------------------------------------------------ nominal chunk
class ScriptedChunkSource:
    """`ScriptedNominal` of the twin: the good-but-imperfect chunked "VLA" stand-in."""

    name = "scripted"

    def __init__(self, twin, replan_every: int = 5, imperfection: float = 1.0):
        from cerevla_data.sim.policies import NominalConfig, ScriptedNominal

        self.policy = ScriptedNominal(twin, NominalConfig(replan_every=replan_every, imperfection=imperfection))
        self.replan_every = replan_every

    def reset(self, seed: int) -> None:
        self.policy.reset(seed)

    def chunk(self, obs: RobotObs) -> np.ndarray:
        if obs.sim is None:
            raise RuntimeError("the scripted nominal needs the twin's observation")
        return np.asarray(self.policy.plan(obs.sim), dtype=np.float64)


class LeRobotChunkSource:
    """A LeRobot `PreTrainedPolicy` checkpoint, with its own saved pre/post-processors."""

    name = "lerobot"

    def __init__(self, path: str | Path, device: str = "cpu", task: str = "", robot_type: str = "so101_follower",
                 replan_every: int = 5, use_amp: bool = False):
        import torch
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors

        path = str(path)
        try:
            cfg = PreTrainedConfig.from_pretrained(path)
            cfg.pretrained_path = path
            cfg.device = device
            self.policy = get_policy_class(cfg.type).from_pretrained(path, config=cfg)
            self.pre, self.post = make_pre_post_processors(
                cfg, pretrained_path=path, preprocessor_overrides={"device_processor": {"device": device}})
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise InputError(path, f"cannot load LeRobot policy ({type(err).__name__}: {' '.join(str(err).split())[:300]})") from None
        self.policy.eval()
        self.cfg = cfg
        self.torch = torch
        self.device = torch.device(device)
        self.task, self.robot_type = task, robot_type
        self.replan_every = replan_every
        self.use_amp = use_amp
        self.use_chunk = True
        self.inputs = dict(cfg.input_features)
        action = cfg.output_features.get("action")
        if action is None or tuple(action.shape) != (6,):
            raise InputError(path, f"policy action feature must have shape (6,), got {None if action is None else action.shape}")

    def reset(self, seed: int) -> None:
        self.policy.reset()
        self.pre.reset()
        self.post.reset()

    def frame(self, obs: RobotObs) -> dict[str, np.ndarray]:
        """The LeRobot dataset frame of an observation (what `build_dataset_frame` gives)."""
        out: dict[str, np.ndarray] = {}
        for key, feat in self.inputs.items():
            if key == OBS_STATE:
                out[key] = np.asarray(obs.state, dtype=np.float32)
            elif key == OBS_ENV_STATE:
                if obs.env_state is None:
                    raise RuntimeError(f"policy needs {key} and the robot gives none")
                out[key] = np.asarray(obs.env_state, dtype=np.float32)
            elif key.startswith(OBS_IMAGE_PREFIX):
                cam = key[len(OBS_IMAGE_PREFIX):]
                if cam not in obs.raw:
                    raise RuntimeError(f"policy needs camera {cam!r} (feature {key}); configure --robot.cameras")
                out[key] = np.asarray(obs.raw[cam])
            else:
                raise RuntimeError(f"policy input {key} has no source on this robot")
        return out

    def chunk(self, obs: RobotObs) -> np.ndarray:
        from contextlib import nullcontext

        from lerobot.policies.utils import prepare_observation_for_inference

        torch = self.torch
        amp = torch.autocast(device_type=self.device.type) if self.device.type == "cuda" and self.use_amp else nullcontext()
        with torch.inference_mode(), amp:
            batch = self.pre(prepare_observation_for_inference(self.frame(obs), self.device, self.task, self.robot_type))
            if self.use_chunk:
                try:
                    actions = self.post(self.policy.predict_action_chunk(batch))  # (1, T, 6)
                    return actions.reshape(-1, 6).float().cpu().numpy().astype(np.float64)
                except NotImplementedError:
                    self.use_chunk = False
            rows = [self.post(self.policy.select_action(batch)).reshape(-1).float().cpu().numpy()
                    for _ in range(self.replan_every)]
            return np.stack(rows).astype(np.float64)


# ----------------------------------------------------------------------------------- residual
class StandInResidual:
    """The twin's honest stand-in for FRR: privileged expert correction + bias + noise."""

    name = "stand_in"

    def __init__(self, twin, cfg):
        from cerevla_data.sim.policies import Expert
        from cerevla_data.sim.residual import NoisyExpertResidual

        self.expert = Expert(twin)
        self.residual = NoisyExpertResidual(cfg.bias_std, cfg.noise_std, cfg.max_delta, cfg.alpha)

    def reset(self, seed: int) -> None:
        self.expert.reset(seed)
        self.residual.reset(seed)

    def propose(self, obs: RobotObs, chunk: np.ndarray, plan_age: int) -> tuple[np.ndarray, float]:
        if obs.sim is None:
            raise RuntimeError("the stand-in residual needs the twin's observation")
        expert_chunk = self.expert.plan(obs.sim)
        delta, alpha = self.residual.propose(obs.sim, chunk, plan_age, expert_chunk)
        return np.asarray(delta, dtype=np.float64), float(alpha)


class FRRResidualSource:
    """`cerevla_models.frr.inference.FRRResidual` (the trained flow-matching residual), imported lazily.

    FRR reads the joints and the grasp point (eef_pos): the twin's observation as is; on a real
    arm a twin-style observation built from the joint reading and forward kinematics (no object
    state: FRR never reads it). The expert chunk of the twin's protocol is never read by FRR.
    """

    name = "frr"

    def __init__(self, path: str | Path, device: str = "cpu", variant: str = "frr_mod"):
        try:
            from cerevla_models.frr.inference import FRRResidual
        except ImportError as err:
            raise InputError(path, f"FRR inference is not available ({err})") from None
        try:
            self.model = FRRResidual.load(path, variant=variant, device=device)
        except (OSError, ValueError, KeyError) as err:
            raise InputError(path, f"cannot load FRR checkpoint ({type(err).__name__}: {' '.join(str(err).split())[:300]})") from None

    def reset(self, seed: int) -> None:
        self.model.reset(seed)

    def propose(self, obs: RobotObs, chunk: np.ndarray, plan_age: int) -> tuple[np.ndarray, float]:
        target = obs.sim if obs.sim is not None else _twin_observation(obs)
        delta, alpha = self.model.propose(target, chunk, plan_age, None)
        return np.asarray(delta, dtype=np.float64), float(alpha)


def _twin_observation(obs: RobotObs):
    from cerevla_data.sim.twin import Observation

    eef = obs.eef_pos if obs.eef_pos is not None else np.full(3, np.nan)
    env = obs.env_state if obs.env_state is not None else np.full(6, np.nan)
    return Observation(joints=obs.state, eef_pos=eef, env_state=env, stage=-1 if obs.stage is None else obs.stage,
                       grasped=False)


# ------------------------------------------------------------------------------------ factory
def make_nominal(cfg, robot) -> Any:
    p = cfg.policy
    if p.type == "scripted":
        if not getattr(robot, "is_sim", False):
            raise InputError(None, "--policy.type=scripted drives the twin only")
        return ScriptedChunkSource(robot.twin, p.replan_every, p.imperfection)
    task = p.task
    if task is None:
        task = robot.twin.task.instruction if getattr(robot, "is_sim", False) else ""
    return LeRobotChunkSource(p.path, p.device, task, "so101_follower", p.replan_every, p.use_amp)


def make_residual(cfg, robot) -> Any | None:
    if not cfg.uses_residual:
        return None
    r = cfg.residual
    if r.type == "stand_in":
        if not getattr(robot, "is_sim", False):
            raise InputError(None, "--residual.type=stand_in needs the twin")
        return StandInResidual(robot.twin, r)
    if r.type == "frr":
        return FRRResidualSource(r.path, r.device, variant="frr" if cfg.mode == "frr" else "frr_mod")
    return None
