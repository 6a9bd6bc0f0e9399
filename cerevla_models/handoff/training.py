"""frames table -> (stale tick t - d, committed actions t - d .. t - 1, handoff tick t) samples for
every d in 1..max_delay within episodes -> a seeded fit of the handoff predictor.

The committed actions are the executed `action` rows (the previous chunk's rows up to the
safety layer's clipping); stale state, grasp point and perceived object come from the same
columns the robot has. Whether the actions are goal positions or OSC deltas follows from the
robot that recorded the frames (the table's `cerevla.robot_type`). Samples whose object is
non-finite (unseen) are dropped.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import polars as pl
import torch

from cerevla_data.errors import InputError
from cerevla_data.runtime.future_rtc import handoff_inputs, state_residual
from cerevla_data.sim.backends import delta_actions_of_robot
from cerevla_data.sim.tasks.base import PLACE
from cerevla_models.dynamics.training import episode_pairs, matrices
from cerevla_models.handoff.configuration_handoff import HandoffConfig
from cerevla_models.handoff.modeling_handoff import HandoffModel
from cerevla_models.pretrained import TrainConfig
from cerevla_models.small_models import FitResult, fit, spread, standardize


def state_groups(cfg: HandoffConfig) -> list[range]:
    """The state's scale groups: EEF position, rotation, fingers (OSC); arm joints, gripper."""
    n = cfg.state_dim
    return [range(3), range(3, 6), range(6, n)] if cfg.delta_actions else [range(n - 1), range(n - 1, n)]


def group_scale(target: np.ndarray, cfg: HandoffConfig) -> np.ndarray:
    """One spread per group: the state's groups, grasp point (3), object (3)."""
    n = cfg.state_dim
    scale = np.empty(target.shape[1])
    for g in [*state_groups(cfg), range(n, n + 3), range(n + 3, n + 6)]:
        scale[list(g)] = max(float(target[:, list(g)].std()), 1e-6)
    return scale


def config_for(m: dict[str, np.ndarray], robot_type: str | None, cfg: HandoffConfig, path=None) -> HandoffConfig:
    """`cfg` with the frames' state and action sizes and action kind (from the robot)."""
    delta = delta_actions_of_robot(robot_type)
    state_dim, action_dim = m["state"].shape[1], m["action"].shape[1]
    if not delta and state_dim != action_dim:
        raise InputError(path, f"state has {state_dim} components, action {action_dim}: goal-position actions "
                               f"need one per state component (robot_type {robot_type!r})")
    if delta and (state_dim < 6 or action_dim < 6):
        raise InputError(path, f"OSC deltas need a state with EEF position and axis-angle first and 6 arm "
                               f"components per action, got {state_dim} and {action_dim}")
    return replace(cfg, state_dim=state_dim, action_dim=action_dim, delta_actions=delta,
                   robot_type=robot_type or cfg.robot_type)


def prepare(frames: pl.DataFrame, cfg: HandoffConfig, path=None,
            robot_type: str | None = None) -> tuple[HandoffConfig, dict[str, np.ndarray]]:
    """`cfg` sized for the frames (`config_for`) and the raw training arrays (robot, objects, target)."""
    if "stage" not in frames.columns:
        raise InputError(path, "needs the frames column 'stage'")
    frames = frames.sort("episode_index", "frame_index")
    m = matrices(frames, ("state", "eef_pos", "env_state", "action"), path)
    cfg = config_for(m, robot_type, cfg, path)
    episode = frames.get_column("episode_index").to_numpy()
    place = frames.get_column("stage").to_numpy() == PLACE
    parts: dict[str, list[np.ndarray]] = {"robot": [], "objects": [], "target": []}
    for d in range(1, cfg.max_delay + 1):
        s, t = episode_pairs(episode, d)
        committed = np.zeros((len(s), cfg.max_delay, cfg.action_dim))
        for j in range(d):  # committed rows s .. s + d - 1, right-aligned
            committed[:, cfg.max_delay - d + j] = m["action"][s + j]
        robot, objects, proxy = handoff_inputs(m["state"][s], committed, np.full(len(s), d), cfg.max_delay,
                                               m["eef_pos"][s], m["env_state"][s, :3], place[s], cfg.delta_actions)
        target = np.concatenate([state_residual(m["state"][t], proxy, cfg.delta_actions),
                                 m["eef_pos"][t] - m["eef_pos"][s], m["env_state"][t, :3] - m["env_state"][s, :3]],
                                axis=1)
        keep = np.isfinite(objects).all(1) & np.isfinite(target).all(1)
        for name, value in (("robot", robot), ("objects", objects), ("target", target)):
            parts[name].append(value[keep])
    data = {k: np.concatenate(v) for k, v in parts.items()}
    if len(data["target"]) == 0:
        raise InputError(path, "no finite (stale, handoff) pair within an episode")
    return cfg, data


def train(data: dict[str, np.ndarray], cfg: HandoffConfig, fit_cfg: TrainConfig,
          progress: bool = True) -> tuple[HandoffModel, dict[str, np.ndarray], FitResult]:
    stats = {"robot_mean": data["robot"].mean(0), "robot_std": spread(data["robot"]),
             "object_mean": data["objects"].mean(0), "object_std": spread(data["objects"]),
             "target_scale": group_scale(data["target"], cfg)}
    target = data["target"] / stats["target_scale"]
    # The scaled targets' range: a prediction is kept inside what the rollouts ever showed.
    stats.update(target_low=target.min(0), target_high=target.max(0))
    arrays = {"robot": standardize(data["robot"], stats["robot_mean"], stats["robot_std"]),
              "objects": standardize(data["objects"], stats["object_mean"], stats["object_std"]),
              "target": target}

    def loss(model: HandoffModel, b: dict[str, torch.Tensor]) -> torch.Tensor:
        return torch.nn.functional.mse_loss(model(b["robot"], b["objects"]), b["target"])

    model, result = fit(lambda: HandoffModel(cfg), arrays, loss, fit_cfg, "train-handoff", progress)
    return model, stats, result
