"""frames table -> FRR training tensors (context c_t of eq:frr_context, targets, normalization stats).

One row per tick. s_t comes from the `state` joints and their forward kinematics
(frr/arm_state.py, layout `FRRConfig.state`); its history is built inside each episode with the first frame repeated at the
start; the next-state target exists only where the episode has a next frame. z_vis is the
`perception` column when the table has one (cerevla_models/perception.py), else empty. Nothing here reads
`env_state` or `eef_pos`: what the real arm has (joints, FK, perception) is all FRR sees.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import polars as pl
import torch

from cerevla_data.errors import InputError
from cerevla_data.sim.backends import delta_actions_of_robot
from cerevla_models.frr.arm_state import ArmState, layout
from cerevla_models.frr.configuration_frr import DELTA_ACTION_BOUND, DELTA_GRIPPER_PHASE, FRRConfig
from cerevla_models.perception import PERCEPTION_COLUMN, derived_features

REQUIRED = ("episode_index", "frame_index", "state", "plan_age", "expert_chunk", "nominal_chunk")
AUTO = "auto"  # visual_column: the `perception` column if the table has one


class Context(NamedTuple):
    """Raw (unnormalized) FRR context; the model normalizes with the stats in its checkpoint."""

    history: torch.Tensor  # (B, H, state_dim) s_{t-H+1:t}
    joints: torch.Tensor  # (B, action_dim) what the plan is taken relative to: q_t (follower units); zero for deltas
    plan: torch.Tensor  # (B, chunk, action_dim) shifted, zero-padded nominal plan
    valid: torch.Tensor  # (B, chunk) bool: rows of the plan that are not padding
    task: torch.Tensor  # (B,) long
    age: torch.Tensor  # (B,) plan age / (R - 1)
    visual: torch.Tensor  # (B, visual_dim) z_vis

    @property
    def a_nominal(self) -> torch.Tensor:
        return self.plan[:, 0]

    def index(self, idx: torch.Tensor) -> "Context":
        return Context(*(t[idx] for t in self))

    def to(self, device: torch.device | str) -> "Context":
        return Context(*(t.to(device) for t in self))


@dataclass
class FRRData:
    context: Context
    expert: torch.Tensor  # (N, chunk, action_dim) A^E
    next_delta: torch.Tensor  # (N, state_dim) s_{t+1} - s_t
    has_next: torch.Tensor  # (N,) bool
    progress: torch.Tensor  # (N,) t / (T - 1); a target on successful episodes only
    value: torch.Tensor  # (N,) discounted success return
    success: torch.Tensor  # (N,) bool: the episode succeeded
    has_outcome: torch.Tensor  # (N,) bool: the table says whether the episode succeeded
    episode: np.ndarray  # (N,) episode_index, to split by episode

    def __len__(self) -> int:
        return len(self.episode)

    def _map(self, fn) -> "FRRData":
        return FRRData(fn(self.context), *(fn(getattr(self, f)) for f in _TENSOR_FIELDS), self.episode)

    def index(self, idx: torch.Tensor) -> "FRRData":
        out = self._map(lambda t: t.index(idx) if isinstance(t, Context) else t[idx])
        out.episode = self.episode[idx.cpu().numpy()]
        return out

    def to(self, device: torch.device | str) -> "FRRData":
        return self._map(lambda t: t.to(device))


_TENSOR_FIELDS = ("expert", "next_delta", "has_next", "progress", "value", "success", "has_outcome")


def _list_column(frames: pl.DataFrame, col: str, path: Path | None) -> pl.Series:
    """A vector column as a List series (tables store fixed-size Arrays; plain lists are fine too)."""
    s = frames.get_column(col)
    if isinstance(s.dtype, pl.Array):
        s = s.cast(pl.List(s.dtype.inner))
    if not isinstance(s.dtype, pl.List) or not s.dtype.inner.is_numeric():
        raise InputError(path, f"column {col!r} must be a list of numbers, got {s.dtype}")
    return s


def _matrix(frames: pl.DataFrame, col: str, path: Path | None) -> np.ndarray:
    """A vector column as a dense (n, width) float32 array; ragged, null or non-finite -> InputError."""
    s = _list_column(frames, col, path)
    if s.null_count():
        raise InputError(path, f"column {col!r} has {s.null_count()} null rows")
    lengths = s.list.len()
    width = int(lengths.min())
    if width != int(lengths.max()) or width == 0:
        raise InputError(path, f"column {col!r} has rows of different or zero length")
    values = s.explode().cast(pl.Float32).to_numpy()
    if len(values) != len(s) * width or not np.all(np.isfinite(values)):
        raise InputError(path, f"column {col!r} has non-finite or null values")
    return values.reshape(len(s), width)


def _require(frames: pl.DataFrame, columns: tuple[str, ...], path: Path | None) -> None:
    missing = [c for c in columns if c not in frames.columns]
    if missing:
        raise InputError(path, f"missing column(s): {', '.join(missing)}")
    if frames.height == 0:
        raise InputError(path, "no rows")
    nulls = [c for c in ("episode_index", "frame_index", "plan_age") if frames.get_column(c).null_count()]
    if nulls:
        raise InputError(path, f"null values in column(s): {', '.join(nulls)}")


def plan_anchor(joints: np.ndarray, cfg: FRRConfig) -> np.ndarray:
    """What the plan is taken relative to: the joint reading for goal actions, zero for increments."""
    if cfg.delta_actions:
        return np.zeros((*np.shape(joints)[:-1], cfg.action_dim), dtype=np.float32)
    return joints


def visual_block(ctx: Context, cfg: FRRConfig) -> torch.Tensor:
    """The visual inputs the encoder reads: z_vis, plus the inputs derived from it when z_vis is
    the perception vector (the orange relative to the grasp point of s_t)."""
    if not cfg.perception:
        return ctx.visual
    eef = layout(cfg.state)[1]
    return torch.cat([ctx.visual, derived_features(ctx.visual, ctx.history[:, -1, eef])], dim=-1)


def config_for_frames(frames: pl.DataFrame, path: Path | None = None, visual_column: str | None = AUTO,
                      **overrides) -> FRRConfig:
    """An FRRConfig whose shapes match the table: action = joint-position targets (the width of
    `state`), or for a delta-action `robot_type` (LIBERO's) the width of `action` with s_t the
    state as observed; chunk length from `expert_chunk`, tasks from `task_index`, z_vis from
    `visual_column` ("auto": `perception` if the table has it; None: no visual context)."""
    _require(frames, REQUIRED, path)
    if visual_column == AUTO:
        visual_column = PERCEPTION_COLUMN if PERCEPTION_COLUMN in frames.columns else None
    if visual_column and visual_column not in frames.columns:
        raise InputError(path, f"missing column(s): {visual_column}")

    def width(col: str) -> int:
        return int(_list_column(frames, col, path).list.len().max() or 0)

    robot = overrides.get("robot_type", FRRConfig.robot_type)
    cfg = {}
    if delta_actions_of_robot(robot):  # increments in [-1, 1]; s_t is the robot's own reading
        if "action" not in frames.columns:
            raise InputError(path, "missing column(s): action (a delta-action robot's width)")
        action_dim = width("action")
        cfg = dict(state="observed", state_dim=width("state"), action_low=(-DELTA_ACTION_BOUND,) * action_dim,
                   action_high=(DELTA_ACTION_BOUND,) * action_dim, gripper_phase_units=DELTA_GRIPPER_PHASE)
    else:  # joint-position goals: one per joint of `state`
        action_dim = width("state")
        if "action" in frames.columns and width("action") != action_dim:
            raise InputError(path, f"actions have {width('action')} values and the state {action_dim}: FRR corrects "
                                   f"joint-position goals on {robot} frames (a delta-action table needs "
                                   "its robot_type, which `convert` records)")
        cfg["state_dim"] = layout(overrides.get("state", FRRConfig.state))[0]
    chunk_values = width("expert_chunk")
    if chunk_values % action_dim:
        raise InputError(path, f"expert_chunk has {chunk_values} values, not a multiple of the action size {action_dim}")
    cfg.update(action_dim=action_dim, chunk_len=chunk_values // action_dim, visual_column=visual_column or None,
               visual_dim=width(visual_column) if visual_column else 0)
    if "task_index" in frames.columns:
        cfg["n_tasks"] = int(frames.get_column("task_index").max()) + 1
        if "task" in frames.columns:  # a multi-task FRR finds its task by the instruction at run time
            named = frames.select("task_index", "task").unique().sort("task_index")
            if named.height != named.get_column("task_index").n_unique() or named.height != cfg["n_tasks"]:
                raise InputError(path, "task_index and task do not pair one to one over 0..n_tasks - 1")
            cfg["tasks"] = tuple(named.get_column("task").to_list())
    return FRRConfig(**{**cfg, **overrides})


def frames_to_data(frames: pl.DataFrame, cfg: FRRConfig, path: Path | None = None) -> FRRData:
    """Check a frames table and build the tensors; `cfg` supplies history, R and the chunk shape."""
    _require(frames, REQUIRED + ((cfg.visual_column,) if cfg.visual_column else ()), path)
    frames = frames.sort("episode_index", "frame_index")
    joints = _matrix(frames, "state", path)
    expected = cfg.state_dim if cfg.delta_actions else cfg.action_dim
    if joints.shape[1] != expected or cfg.state_dim != layout(cfg.state)[0]:
        raise InputError(path, f"state has {joints.shape[1]} values, config expects {expected}")
    state = ArmState().state(joints, cfg.state).astype(np.float32)
    shape = (frames.height, cfg.chunk_len, cfg.action_dim)
    chunks = {}
    for col in ("expert_chunk", "nominal_chunk"):
        m = _matrix(frames, col, path)
        if m.shape[1] != cfg.chunk_len * cfg.action_dim:
            raise InputError(path, f"column {col!r} has {m.shape[1]} values per row, expected "
                                   f"{cfg.chunk_len} x {cfg.action_dim}")
        chunks[col] = m.reshape(shape)
    age = frames.get_column("plan_age").to_numpy().astype(np.int64)
    if age.min() < 0 or age.max() >= cfg.replan_every:
        raise InputError(path, f"plan_age outside 0..{cfg.replan_every - 1} (R = {cfg.replan_every})")
    task = frames.get_column("task_index").to_numpy() if "task_index" in frames.columns else np.zeros(frames.height, np.int64)
    if task.min() < 0 or task.max() >= cfg.n_tasks:
        raise InputError(path, f"task_index outside 0..{cfg.n_tasks - 1}")
    visual = _matrix(frames, cfg.visual_column, path) if cfg.visual_column else np.zeros((frames.height, 0), np.float32)
    if visual.shape[1] != cfg.visual_dim:
        raise InputError(path, f"visual context has {visual.shape[1]} values, config expects {cfg.visual_dim}")

    episode = frames.get_column("episode_index").to_numpy()
    frame = frames.get_column("frame_index").to_numpy()
    start = np.r_[0, np.flatnonzero(np.diff(episode)) + 1]  # first row of each episode
    first = np.repeat(start, np.diff(np.r_[start, len(episode)]))
    rows = np.arange(len(episode))
    hist_idx = np.maximum(rows[:, None] - np.arange(cfg.history - 1, -1, -1)[None, :], first[:, None])
    nxt = np.minimum(rows + 1, len(episode) - 1)
    has_next = (episode[nxt] == episode) & (frame[nxt] == frame + 1)
    length = np.repeat(np.diff(np.r_[start, len(episode)]), np.diff(np.r_[start, len(episode)]))
    t = rows - first
    if "success" in frames.columns and frames.get_column("success").null_count() == 0:
        success = frames.get_column("success").to_numpy().astype(bool)
        has_outcome = np.ones(len(rows), bool)
    else:  # no outcome recorded: progress and value stay unsupervised
        success, has_outcome = np.zeros(len(rows), bool), np.zeros(len(rows), bool)
    progress = np.where(success, t / np.maximum(length - 1, 1), 0.0)
    value = success * cfg.value_discount ** (length - 1 - t)

    f32 = lambda a: torch.tensor(a, dtype=torch.float32)  # noqa: E731
    ctx = Context(
        history=f32(state[hist_idx]),
        joints=f32(plan_anchor(joints, cfg)),
        plan=f32(chunks["nominal_chunk"]),
        valid=torch.from_numpy(np.arange(cfg.chunk_len)[None, :] < (cfg.chunk_len - age)[:, None]),
        task=torch.from_numpy(task.astype(np.int64)),
        age=f32(age / max(cfg.replan_every - 1, 1)),
        visual=f32(visual),
    )
    return FRRData(ctx, f32(chunks["expert_chunk"]), f32(state[nxt] - state), torch.from_numpy(has_next),
                   f32(progress), f32(value), torch.from_numpy(success), torch.from_numpy(has_outcome), episode)


def _std(x: torch.Tensor, floor: float) -> torch.Tensor:
    if len(x) < 2 or x.shape[1] == 0:
        return torch.ones(x.shape[1])
    return x.std(0, unbiased=False).clamp_min(floor)


def compute_stats(data: FRRData, cfg: FRRConfig) -> dict[str, torch.Tensor]:
    """Normalization statistics and the residual scales s_Delta, from the training rows only."""
    ctx = data.context
    state = ctx.history[:, -1]
    valid = ctx.valid
    plan = ctx.plan[valid]  # (n_valid, action_dim)
    rel = (ctx.plan - ctx.joints[:, None])[valid]
    visual = visual_block(ctx, cfg)
    # s_Delta from the replan interval's rows: only row 0 ever executes, and the far rows, where
    # expert and plan trajectories drift apart, would inflate the scale and drown the near-term
    # residual in it.
    near = valid[:, : cfg.replan_every]
    residual = (data.expert - ctx.plan)[:, : cfg.replan_every][near].abs().numpy()
    delta = data.next_delta[data.has_next] if data.has_next.any() else torch.zeros(1, cfg.state_dim)
    return {
        "state_mean": state.mean(0), "state_std": _std(state, 1e-3),
        "delta_std": _std(delta, 1e-4),
        "action_mean": plan.mean(0), "action_std": _std(plan, 1e-3),
        "plan_rel_std": _std(rel, 1e-3),
        "visual_mean": visual.mean(0), "visual_std": _std(visual, 1e-3),
        # numpy: torch.quantile refuses inputs over 2^24 values
        "residual_scale": torch.from_numpy(np.percentile(residual, cfg.residual_percentile, axis=0)).float().clamp_min(0.1),
    }
