"""frames table -> RSSM training arrays, normalization stats, and the seeded training loop.

Inputs (`build_inputs`, shared with the H1 provider's batch path) are what the real arm has:
joints, grasp point, actions, the nominal plan and, when the table has it, the `perception`
column; they never read `env_state` or `stage`. Training targets (`prepare`) read the recorded
`env_state` (the perceived object, or the truth where a table names that stand-in): per tick t
(where the episode has t + 1, and the object is known at t and t + 1) the robot-state change
s_{t+1} - s_t (joints and grasp point) and the relation change r_{t+1} - r_t (metres, r from
`env_state`) for the executed action a_t.
Predicates: stage (the frames column) and grasp := stage == place and |obj - eef| <
cfg.grasp_distance (the twin's stage is "place" when the jaws hold the orange or the orange is
in the basket; the distance test drops the in-basket-released ticks).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import polars as pl
import torch
from torch.nn import functional as F
from tqdm import tqdm

from cerevla_data.errors import InputError
from cerevla_data.labels.h1 import relations
from cerevla_data.sim.tasks.base import PLACE
from cerevla_data.tables_io import column_matrix
from cerevla_models.perception import PERCEPTION_COLUMN, PERCEPTION_DIM
from cerevla_models.pretrained import reproducible
from cerevla_models.rssm.configuration_rssm import RSSMConfig, RSSMTrainConfig
from cerevla_models.rssm.modeling_rssm import STAT_KEYS, RSSMModel, expand, observation, plan_window

INPUTS = ("episode_index", "frame_index", "state", "eef_pos", "action", "action_nominal")
TARGETS = ("env_state", "stage")  # recorded truth: training targets only
VECTOR_DIMS = {"state": None, "eef_pos": 3, "env_state": 6, "action": None, "action_nominal": None,
               PERCEPTION_COLUMN: PERCEPTION_DIM}


def visual_config(frames: pl.DataFrame) -> dict:
    """RSSMConfig visual fields for a table: the `perception` column if it has one, else none."""
    if PERCEPTION_COLUMN in frames.columns:
        return {"visual_column": PERCEPTION_COLUMN, "visual_dim": PERCEPTION_DIM}
    return {"visual_column": None, "visual_dim": 0}


@dataclass
class RSSMData:
    obs: np.ndarray  # (N, raw_obs_dim) raw x_t
    joints: np.ndarray  # (N, action_dim) q_t, follower units
    action: np.ndarray  # (N, action_dim) executed a_t
    d_robot: np.ndarray  # (N, robot_dim)
    d_rel: np.ndarray  # (N, relation_dim), metres
    has_next: np.ndarray  # (N,) bool
    stage: np.ndarray  # (N,) int
    grasp: np.ndarray  # (N,) float 0/1
    starts: np.ndarray  # (E,) first row of each episode
    lengths: np.ndarray  # (E,)
    episode: np.ndarray  # (N,) episode_index

    def __len__(self) -> int:
        return len(self.obs)


def _episode_shift(x: np.ndarray, starts: np.ndarray, first: np.ndarray) -> np.ndarray:
    """x_{t-1} within each episode; the first tick of an episode takes `first`'s row."""
    prev = np.empty_like(x)
    prev[1:] = x[:-1]
    prev[starts] = first[starts]
    return prev


def _vectors(frames: pl.DataFrame, names: tuple[str, ...], path: str | None,
             finite: bool = True) -> dict[str, np.ndarray]:
    cols = {}
    for c in names:
        try:
            m = column_matrix(frames, c)
        except (pl.exceptions.PolarsError, TypeError, ValueError) as err:
            raise InputError(path, f"column {c!r} is not a numeric vector column ({err.__class__.__name__})") from None
        if finite and not np.isfinite(m).all():
            raise InputError(path, f"column {c!r} holds NaN or infinite values")
        expected = VECTOR_DIMS.get(c)
        if expected is not None and m.shape[1] != expected:
            raise InputError(path, f"column {c!r} has {m.shape[1]} components, expected {expected}")
        cols[c] = m
    return cols


def _missing(frames: pl.DataFrame, names, path: str | None) -> None:
    missing = [c for c in names if c not in frames.columns]
    if missing:
        raise InputError(path, f"RSSM needs frames column(s) {', '.join(missing)}")
    if frames.height == 0:
        raise InputError(path, "frames table is empty")


def build_inputs(frames: pl.DataFrame, cfg: RSSMConfig, path: str | None = None) -> dict[str, np.ndarray]:
    """Raw per-tick inputs from whole episodes sorted by (episode_index, frame_index); reads no
    simulator truth (no `env_state`, no `stage`)."""
    visual = (cfg.visual_column,) if cfg.visual_dim else ()
    _missing(frames, INPUTS + visual, path)
    frames = frames.sort("episode_index", "frame_index")
    cols = _vectors(frames, ("state", "eef_pos", "action", "action_nominal") + visual, path)
    d = cfg.action_dim
    for c in ("state", "action", "action_nominal"):
        if cols[c].shape[1] != d:
            raise InputError(path, f"column {c!r} has {cols[c].shape[1]} components, expected {d}")
    if cfg.visual_dim and cols[cfg.visual_column].shape[1] != cfg.visual_dim:
        raise InputError(path, f"column {cfg.visual_column!r} has {cols[cfg.visual_column].shape[1]} components, "
                               f"expected {cfg.visual_dim}")
    ep = frames.get_column("episode_index").to_numpy()
    starts = np.flatnonzero(np.r_[True, ep[1:] != ep[:-1]])
    chunk = column_matrix(frames, "nominal_chunk") if "nominal_chunk" in frames.columns else None
    age = frames.get_column("plan_age").to_numpy() if "plan_age" in frames.columns else np.zeros(frames.height)
    task = frames.get_column("task_index").to_numpy() if "task_index" in frames.columns else np.zeros(frames.height, np.int64)
    a_prev = _episode_shift(cols["action"], starts, cols["state"])
    obs = observation(cfg, cols["state"], cols["eef_pos"], a_prev, cols["action_nominal"],
                      plan_window(cols["action_nominal"], chunk, cfg), age, task, cols.get(cfg.visual_column))
    return {**cols, "obs": obs, "starts": starts, "episode": ep}


def prepare(frames: pl.DataFrame, cfg: RSSMConfig, path: str | None = None) -> RSSMData:
    """Inputs plus the training targets, which read the recorded relation and stage."""
    _missing(frames, INPUTS + TARGETS, path)
    x = build_inputs(frames, cfg, path)
    frames = frames.sort("episode_index", "frame_index")
    # the perceived object: NaN on a tick where the robot's view had none
    env_state = _vectors(frames, ("env_state",), path, finite=False)["env_state"]
    stage = frames.get_column("stage").to_numpy().astype(np.int64)
    starts, n = x["starts"], len(x["obs"])
    lengths = np.diff(np.r_[starts, n])
    robot = np.concatenate([x["state"], x["eef_pos"]], axis=1)
    rel = relations(x["eef_pos"], env_state)
    has_next = np.ones(n, bool)
    has_next[starts + lengths - 1] = False
    nxt = np.minimum(np.arange(n) + 1, n - 1)
    # a change from or to a tick without the object in view is no target (its relation is unknown)
    known = np.isfinite(rel).all(axis=1)
    has_next &= known & known[nxt]
    d_robot = np.where(has_next[:, None], robot[nxt] - robot, 0.0)
    d_rel = np.where(has_next[:, None], rel[nxt] - rel, 0.0)
    if not has_next.any():
        raise InputError(path, "no episode has two or more ticks: nothing to learn a one-step change from")
    dist = np.linalg.norm(rel[:, 0:3], axis=1)
    grasp = ((stage == PLACE) & (dist < cfg.grasp_distance)).astype(np.float64)
    return RSSMData(x["obs"], x["state"], x["action"], d_robot, d_rel, has_next, np.clip(stage, 0, 2), grasp,
                    starts, lengths, x["episode"])


def _std(x: np.ndarray) -> np.ndarray:
    s = x.std(axis=0)
    return np.where(s < 1e-6, 1.0, s)


def compute_stats(data: RSSMData, cfg: RSSMConfig) -> dict[str, np.ndarray]:
    k = cfg.continuous_dim
    obs = expand(cfg, torch.from_numpy(data.obs)).numpy()[:, :k]
    v = data.has_next
    inc = data.action - data.joints
    stats = {
        "obs_mean": obs.mean(0), "obs_std": _std(obs),
        "act_mean": data.action.mean(0), "act_std": _std(data.action),
        "inc_mean": inc.mean(0), "inc_std": _std(inc),
        "drobot_mean": data.d_robot[v].mean(0), "drobot_std": _std(data.d_robot[v]),
        "drel_mean": data.d_rel[v].mean(0), "drel_std": _std(data.d_rel[v]),
    }
    assert set(stats) == set(STAT_KEYS)
    return {k_: v_.astype(np.float32) for k_, v_ in stats.items()}


def count_params(model: torch.nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())



@dataclass
class TrainResult:
    model: RSSMModel
    losses: list[float] = field(default_factory=list)
    parts: dict[str, float] = field(default_factory=dict)  # last step's loss terms

    @property
    def initial_loss(self) -> float:
        return float(np.mean(self.losses[: max(1, len(self.losses) // 20)]))

    @property
    def final_loss(self) -> float:
        return float(np.mean(self.losses[-max(1, len(self.losses) // 20):]))


def _windows(data: RSSMData, tcfg: RSSMTrainConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(B, L) row indices and validity mask of random windows, episodes drawn by length."""
    L = tcfg.window
    e = rng.choice(len(data.starts), size=tcfg.batch_size, p=data.lengths / data.lengths.sum())
    span = np.maximum(data.lengths[e] - L, 0)
    off = np.floor(rng.random(tcfg.batch_size) * (span + 1)).astype(np.int64)
    first = data.starts[e] + off
    t = np.arange(L)
    valid = t[None] < (data.lengths[e] - off)[:, None]
    idx = np.where(valid, first[:, None] + t[None], first[:, None])
    return idx, valid


def sequence_loss(model: RSSMModel, data: dict[str, torch.Tensor], valid: torch.Tensor, generator: torch.Generator):
    """Loss over a (B, L) batch of windows; the belief starts at 0 in each window."""
    cfg, s = model.cfg, model.stats
    B, L = valid.shape
    e = model.encoder(model.norm_obs(data["obs"]))  # (B, L, E)
    act = model.action_features(data["action"], data["joints"])
    h = model.initial(B)
    hs, zs, post_mu, post_std = [h], [], [], []
    for t in range(L):
        mu, std = model.post(h, e[:, t])
        z = mu + std * torch.randn(mu.shape, generator=generator)
        h = model.step(h, e[:, t], z, act[:, t])
        hs.append(h)
        zs.append(z)
        post_mu.append(mu)
        post_std.append(std)
    H = torch.stack(hs, dim=1)  # (B, L + 1, hidden)
    Z, qm, qs = torch.stack(zs, 1), torch.stack(post_mu, 1), torch.stack(post_std, 1)
    pm, ps = model.prior_dist(H[:, :-1])
    kl = (torch.log(ps / qs) + (qs**2 + (qm - pm) ** 2) / (2 * ps**2) - 0.5).sum(-1)  # (B, L)
    m = valid.float()
    denom = m.sum().clamp_min(1.0)
    kl_loss = (torch.clamp(kl, min=cfg.free_nats) * m).sum() / denom
    hz = torch.cat([H[:, :-1], Z], dim=-1)
    target_obs = model.norm_obs(data["obs"])[..., : cfg.continuous_dim]
    recon = (((model.decoder(hz) - target_obs) ** 2).mean(-1) * m).sum() / denom
    # one-step consequence of the executed action, from the imagined next belief and a prior draw
    nm, ns = model.prior_dist(H[:, 1:])
    z_next = nm + ns * torch.randn(nm.shape, generator=generator)
    out = model.change(torch.cat([H[:, 1:], z_next], dim=-1))
    mn = (valid & data["has_next"]).float()
    dn = mn.sum().clamp_min(1.0)
    t_robot = (data["d_robot"] - s["drobot_mean"]) / s["drobot_std"]
    t_rel = (data["d_rel"] - s["drel_mean"]) / s["drel_std"]
    robot_loss = (((out[..., : cfg.robot_dim] - t_robot) ** 2).mean(-1) * mn).sum() / dn
    rel_loss = (((out[..., cfg.robot_dim :] - t_rel) ** 2).mean(-1) * mn).sum() / dn
    pred = model.predicates(hz)
    stage_loss = (F.cross_entropy(pred[..., :3].reshape(-1, 3), data["stage"].reshape(-1), reduction="none") * m.reshape(-1)).sum() / denom
    grasp_loss = (F.binary_cross_entropy_with_logits(pred[..., 3], data["grasp"], reduction="none") * m).sum() / denom
    total = (cfg.recon_weight * recon + cfg.kl_beta * kl_loss + cfg.robot_change_weight * robot_loss
             + cfg.relation_change_weight * rel_loss + cfg.predicate_weight * (stage_loss + grasp_loss))
    parts = {"recon": recon, "kl": kl_loss, "robot_change": robot_loss, "relation_change": rel_loss,
             "stage": stage_loss, "grasp": grasp_loss}
    return total, {k: float(v.detach()) for k, v in parts.items()}


def train(data: RSSMData, cfg: RSSMConfig, tcfg: RSSMTrainConfig, progress: bool = True) -> TrainResult:
    """Seeded: the same data, configs and seed give identical weights (single-threaded by default)."""
    if tcfg.steps < 1 or tcfg.batch_size < 1 or tcfg.window < 1:
        raise InputError(None, "steps, batch size and window must be >= 1")
    with reproducible(tcfg.threads):
        torch.manual_seed(tcfg.seed)
        model = RSSMModel(cfg)
        model.set_stats(compute_stats(data, cfg))
        model.train()
        rng = np.random.default_rng(tcfg.seed)
        gen = torch.Generator().manual_seed(tcfg.seed + 1)
        arrays = {
            "obs": torch.as_tensor(data.obs, dtype=torch.float32),
            "joints": torch.as_tensor(data.joints, dtype=torch.float32),
            "action": torch.as_tensor(data.action, dtype=torch.float32),
            "d_robot": torch.as_tensor(data.d_robot, dtype=torch.float32),
            "d_rel": torch.as_tensor(data.d_rel, dtype=torch.float32),
            "has_next": torch.as_tensor(data.has_next),
            "stage": torch.as_tensor(data.stage, dtype=torch.long),
            "grasp": torch.as_tensor(data.grasp, dtype=torch.float32),
        }
        opt = torch.optim.AdamW(model.parameters(), lr=tcfg.lr, weight_decay=tcfg.weight_decay)
        sched = torch.optim.lr_scheduler.LambdaLR(
            opt, lambda i: min(1.0, (i + 1) / 50) * (0.1 + 0.9 * 0.5 * (1 + np.cos(np.pi * min(i, tcfg.steps) / tcfg.steps))))
        result = TrainResult(model)
        bar = tqdm(range(tcfg.steps), desc="train-rssm", unit="step", disable=not progress or None)
        for _ in bar:
            idx, valid = _windows(data, tcfg, rng)
            idx_t = torch.as_tensor(idx)
            batch = {k: v[idx_t] for k, v in arrays.items()}
            loss, parts = sequence_loss(model, batch, torch.as_tensor(valid), gen)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), tcfg.grad_clip)
            opt.step()
            sched.step()
            result.losses.append(float(loss.detach()))
            result.parts = parts
            bar.set_postfix(loss=f"{result.losses[-1]:.3f}", rel=f"{parts['relation_change']:.3f}", refresh=False)
        model.eval()
    return result
