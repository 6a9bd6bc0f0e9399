"""frames table -> (z_t, u_t, z_{t+k} - z_t) pairs within episodes -> a seeded fit of f.

z comes from the frames columns the robot has (`eef_pos`, the gripper of `state`, the perceived
object of `env_state`: on the twin's `truth` perception that is the simulator's position, a
stand-in the dataset's metadata names). u_t is the executed `action` as the command's increment
(`command_increments`): what a policy's normalized action is, so OGG's guidance step on it has
the original's scale. Pairs with a non-finite z (object unseen) are dropped.
"""

from __future__ import annotations

import numpy as np
import polars as pl
import torch

from cerevla_data.errors import InputError
from cerevla_data.runtime.vla_corrector import consequence_states
from cerevla_data.sim.backends import delta_actions_of_robot
from cerevla_data.tables_io import column_matrix
from cerevla_models.dynamics.configuration_dynamics import DynamicsConfig
from cerevla_models.dynamics.modeling_dynamics import DynamicsModel, command_increments, cosine_loss
from cerevla_models.pretrained import TrainConfig
from cerevla_models.small_models import FitResult, fit, spread, standardize

REQUIRED = ("episode_index", "frame_index", "state", "eef_pos", "env_state", "action")


def episode_pairs(episode: np.ndarray, offset: int) -> tuple[np.ndarray, np.ndarray]:
    """Row indices (i, i + offset) that lie in the same episode (rows sorted by episode, frame)."""
    i = np.arange(len(episode) - offset)
    keep = episode[i] == episode[i + offset]
    return i[keep], i[keep] + offset


def matrices(frames: pl.DataFrame, columns: tuple[str, ...], path) -> dict[str, np.ndarray]:
    missing = [c for c in REQUIRED if c not in frames.columns]
    if missing:
        raise InputError(path, f"needs frames column(s) {', '.join(missing)}")
    out = {}
    for c in columns:
        try:
            out[c] = column_matrix(frames, c)
        except (pl.exceptions.PolarsError, TypeError, ValueError) as err:
            raise InputError(path, f"column {c!r} is not a numeric vector column ({type(err).__name__})") from None
    if out["eef_pos"].shape[1] != 3 or out["env_state"].shape[1] < 3:
        raise InputError(path, "eef_pos needs 3 components and env_state at least 3 (the object first)")
    return out


def present_commands(episode: np.ndarray, state: np.ndarray, action: np.ndarray) -> np.ndarray:
    """The command in force when each row's action is chosen: the previous row's action, or at an
    episode's first row the present position (a servo at rest holds its position)."""
    first = np.r_[True, episode[1:] != episode[:-1]]
    return np.where(first[:, None], state, np.roll(action, 1, axis=0))


def prepare(frames: pl.DataFrame, cfg: DynamicsConfig, path=None) -> dict[str, np.ndarray]:
    """Raw training arrays: z (N, 7), the executed action a (N, A), the command in force before
    it c (N, A; zeros where actions are increments), dz (N, 7)."""
    frames = frames.sort("episode_index", "frame_index")
    m = matrices(frames, ("state", "eef_pos", "env_state", "action"), path)
    z = consequence_states(m["eef_pos"], m["state"], m["env_state"])
    episode = frames.get_column("episode_index").to_numpy()
    # increments need no command where actions are increments already (and LIBERO's state is not one)
    c = np.zeros_like(m["action"]) if delta_actions_of_robot(cfg.robot_type) else present_commands(episode, m["state"], m["action"])
    i, j = episode_pairs(episode, cfg.k)
    dz = z[j] - z[i]
    keep = np.isfinite(z[i]).all(1) & np.isfinite(dz).all(1) & np.isfinite(m["action"][i]).all(1) & np.isfinite(c[i]).all(1)
    if not keep.any():
        raise InputError(path, f"no pair of finite ticks {cfg.k} apart within an episode")
    return {"z": z[i][keep], "a": m["action"][i][keep], "c": c[i][keep], "dz": dz[keep]}


def stats_of(data: dict[str, np.ndarray], u: np.ndarray) -> dict[str, np.ndarray]:
    return {"z_mean": data["z"].mean(0), "z_std": spread(data["z"]), "u_mean": u.mean(0),
            "u_std": spread(u), "dz_scale": spread(data["dz"])}


def train(data: dict[str, np.ndarray], cfg: DynamicsConfig, fit_cfg: TrainConfig,
          progress: bool = True) -> tuple[DynamicsModel, dict[str, np.ndarray], FitResult]:
    if cfg.loss not in ("cosine", "both"):
        raise InputError(None, f"--loss must be cosine or both, got {cfg.loss!r}")
    u = command_increments(data["a"], data["c"], delta_actions_of_robot(cfg.robot_type))
    stats = stats_of(data, u)
    arrays = {"z": standardize(data["z"], stats["z_mean"], stats["z_std"]),
              "a": standardize(u, stats["u_mean"], stats["u_std"]),
              "dz": data["dz"] / stats["dz_scale"]}

    def loss(model: DynamicsModel, b: dict[str, torch.Tensor]) -> torch.Tensor:
        pred = model(b["z"], b["a"])
        cos = cosine_loss(pred, b["dz"])
        return cos if cfg.loss == "cosine" else torch.nn.functional.mse_loss(pred, b["dz"]) + cfg.cosine_weight * cos

    model, result = fit(lambda: DynamicsModel(cfg), arrays, loss, fit_cfg, "train-dynamics", progress)
    return model, stats, result
