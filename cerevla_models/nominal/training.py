"""Train LeRobot's ACT on a LeRobot dataset of expert episodes: a frozen nominal "VLA".

Inputs by robot: on the twin `observation.state` + `observation.environment_state` (the perceived
object and goal); on LIBERO `observation.state` + the recorded camera videos, under the feature
names LeRobot's LIBERO policies use (`observation.images.image` = agentview, `image2` = wrist), so
the policy runs as `lerobot-eval` would feed it (`LeRobotChunkPolicy.libero_batch`). Shapes come
from the dataset. Everything model-side is LeRobot's own: `ACTConfig`, `make_policy(cfg, ds_meta=...)`,
`make_pre_post_processors(cfg, dataset_stats=meta.stats)`, `LeRobotDataset` with
`delta_timestamps` for the action chunk (and its `action_is_pad` mask). The loop is a plain
seeded torch loop (AdamW, ACT's loss = masked L1 + kl_weight * KL), so it runs offline in minutes.
The folder it writes (`policy.save_pretrained` + both processors) reloads with
`ACTPolicy.from_pretrained(DIR)` / `make_pre_post_processors(cfg, pretrained_path=DIR)`.
"""

from __future__ import annotations

import copy
import json
import math
import random
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import logging

import numpy as np

from cerevla_data.errors import InputError
from cerevla_data.runtime.sources import POLICY_CAMERAS
from cerevla_data.sim.libero.suites import ROBOT_TYPE as LIBERO_ROBOT_TYPE
from cerevla_data.sim.policies.base import CHUNK
from cerevla_data.tables import image_key

# lerobot logs a multi-line traceback when torchcodec's FFmpeg libs are absent; we never decode video.
logging.getLogger("lerobot.utils.import_utils").setLevel(logging.ERROR)

STATE = "observation.state"
ENV_STATE = "observation.environment_state"
ACTION = "action"
TWIN_INPUTS = (STATE, ENV_STATE)


@dataclass
class NominalTrainConfig:
    steps: int = 1500  # on 40 expert episodes: 68 % on the twin (500 steps: 16 %)
    batch_size: int = 32
    chunk_size: int = CHUNK
    n_action_steps: int = CHUNK
    lr: float = 1e-4
    weight_decay: float = 1e-4
    seed: int = 0
    # ACT architecture (small: state-only inputs, CPU training in minutes)
    dim_model: int = 128
    n_heads: int = 4
    dim_feedforward: int = 512
    n_encoder_layers: int = 2
    n_decoder_layers: int = 1
    n_vae_encoder_layers: int = 2
    latent_dim: int = 32
    use_vae: bool = True
    kl_weight: float = 10.0
    dropout: float = 0.1
    backbone: str = "resnet18"  # ACT's image encoder (randomly initialised: nothing is downloaded)
    threads: int = 1  # torch CPU threads (1 is fastest on a busy 2-core box)
    episodes: list[int] | None = field(default=None)  # subset of episode indices (None = all)


@dataclass
class NominalTrainResult:
    policy: object
    preprocessor: object
    postprocessor: object
    losses: list[float]
    frames: int
    episodes: int
    params: int
    seconds: float


def seed_everything(seed: int) -> None:
    import torch

    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def inputs_of(info: dict, path: Path) -> dict[str, str]:
    """Dataset feature -> policy feature of what ACT reads on this dataset's robot."""
    feats = info.get("features", {})
    if info.get("robot_type") != LIBERO_ROBOT_TYPE:
        return {k: k for k in TWIN_INPUTS}
    cams = {image_key(cam): key for key, cam in POLICY_CAMERAS.items() if image_key(cam) in feats}
    if not cams:
        raise InputError(path, "a LIBERO policy reads the cameras: record them (collect --cameras agentview,eye_in_hand)")
    return {STATE: STATE, **cams}


def load_metadata(root: Path):
    """LeRobotDatasetMetadata for a local v3.0 folder, checked for what ACT needs; InputError otherwise."""
    root = Path(root)
    if not root.is_dir():
        raise InputError(root, "no such dataset folder")
    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        raise InputError(root, "not a LeRobot dataset (no meta/info.json)")
    try:
        info = json.loads(info_path.read_text())
    except (OSError, ValueError) as err:
        raise InputError(info_path, f"unreadable JSON ({err.__class__.__name__})") from None
    version = str(info.get("codebase_version", ""))
    if not version.startswith("v3"):
        raise InputError(info_path, f"LeRobot codebase_version {version or '?'!r}; train-nominal reads v3.0 "
                                    "(convert v2.1 with lerobot's convert_dataset_v21_to_v30)")
    feats = info.get("features", {})
    inputs = inputs_of(info, info_path)
    for key in (*inputs, ACTION):
        if key not in feats:
            raise InputError(info_path, f"feature {key!r} missing (ACT here needs {', '.join(inputs)} and {ACTION})")
        shape = list(feats[key].get("shape", []))
        if feats[key].get("dtype") != "video" and (len(shape) != 1 or shape[0] < 1):
            raise InputError(info_path, f"feature {key!r} has shape {shape}, expected a vector")
    if not (root / "meta" / "stats.json").is_file():
        raise InputError(root, "meta/stats.json missing (needed for ACT's normalization)")
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    try:
        meta = LeRobotDatasetMetadata(f"local/{root.name}", root=root)
    except Exception as err:  # noqa: BLE001 - any failure to read LeRobot metadata is bad input
        raise InputError(root, f"LeRobot could not read the metadata ({err.__class__.__name__}: {err})") from None
    for key in (*inputs, ACTION):
        st = (meta.stats or {}).get(key)
        if st is None or "mean" not in st or "std" not in st:
            raise InputError(root / "meta" / "stats.json", f"no mean/std stats for {key!r}")
    meta.policy_inputs = inputs
    return meta


def policy_metadata(meta):
    """A copy of the metadata that shows ACT only the features it should use, under the policy's
    names (its inputs and the action), with the stats to match.

    The collected datasets also hold `action_nominal`, `observation.eef_pos`, ...; LeRobot's factory would
    otherwise turn every `action*` key into an output and every `observation.*` key into an input.
    """
    rename = {**meta.policy_inputs, ACTION: ACTION}
    pmeta = copy.copy(meta)
    pmeta.info = copy.deepcopy(meta.info)
    feats = pmeta.info.features if hasattr(pmeta.info, "features") else pmeta.info["features"]
    kept = {rename[k]: feats[k] for k in rename}
    feats.clear()
    feats.update(kept)
    pmeta.stats = {rename[k]: v for k, v in meta.stats.items() if k in rename}
    return pmeta


def make_act_config(tcfg: NominalTrainConfig):
    from lerobot.configs.types import NormalizationMode
    from lerobot.policies.act.configuration_act import ACTConfig

    return ACTConfig(
        chunk_size=tcfg.chunk_size, n_action_steps=tcfg.n_action_steps, pretrained_backbone_weights=None,
        dim_model=tcfg.dim_model, n_heads=tcfg.n_heads, dim_feedforward=tcfg.dim_feedforward,
        n_encoder_layers=tcfg.n_encoder_layers, n_decoder_layers=tcfg.n_decoder_layers,
        n_vae_encoder_layers=tcfg.n_vae_encoder_layers, latent_dim=tcfg.latent_dim, use_vae=tcfg.use_vae,
        kl_weight=tcfg.kl_weight, dropout=tcfg.dropout, optimizer_lr=tcfg.lr,
        optimizer_weight_decay=tcfg.weight_decay, device="cpu", push_to_hub=False, vision_backbone=tcfg.backbone,
        normalization_mapping={"VISUAL": NormalizationMode.MEAN_STD, "STATE": NormalizationMode.MEAN_STD,
                               "ENV": NormalizationMode.MEAN_STD, "ACTION": NormalizationMode.MEAN_STD},
    )


def _episode_frames(ds, key: str, episode: np.ndarray, timestamp: np.ndarray):
    """(N, 3, H, W) uint8 frames of a video feature for the rows (episode, timestamp), one decode
    per episode and camera with LeRobot's own decoder (ds[i] opens the video once per frame)."""
    import torch
    from lerobot.datasets.video_utils import decode_video_frames

    out = torch.empty((len(episode), *ds.meta.features[key]["shape"]), dtype=torch.uint8).permute(0, 3, 1, 2)
    for e in np.unique(episode):
        rows = np.flatnonzero(episode == e)
        ep = ds.meta.episodes[int(e)]
        path = ds.root / ds.meta.get_video_file_path(int(e), key)
        frames = decode_video_frames(path, [ep[f"videos/{key}/from_timestamp"] + float(t) for t in timestamp[rows]],
                                     ds.tolerance_s, backend="pyav", return_uint8=True)
        out[torch.from_numpy(rows)] = frames
    return out


def as_float(frames):
    """uint8 frames as LeRobot's decoder serves them: float32 in [0, 1]."""
    import torch

    return frames.type(torch.float32) / 255


def load_samples(root: Path, meta, tcfg: NominalTrainConfig) -> dict:
    """Every frame of the dataset as LeRobot serves it (the inputs, the 50-action chunk + pad
    mask), under the policy's feature names; camera frames kept as uint8 (`as_float` per batch)."""
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    delta = {ACTION: [i / meta.fps for i in range(tcfg.chunk_size)]}
    try:
        ds = LeRobotDataset(f"local/{Path(root).name}", root=root, episodes=tcfg.episodes, delta_timestamps=delta,
                            download_videos=False, video_backend="pyav")
    except InputError:
        raise
    except Exception as err:  # noqa: BLE001
        raise InputError(root, f"LeRobot could not open the dataset ({err.__class__.__name__}: {err})") from None
    if len(ds) == 0:
        raise InputError(root, "dataset has no frames")
    inputs = meta.policy_inputs
    vectors = [k for k in (*inputs, ACTION) if meta.features[k]["dtype"] != "video"]
    videos = [k for k in inputs if meta.features[k]["dtype"] == "video"]
    # LeRobot's per-item path (ds[i]) costs tens of ms a frame here; gather the same thing in one go
    # (its own rule: query index clamped to the episode, `action_is_pad` where it ran off the end) and
    # check a few frames against ds[i] so the two cannot drift apart.
    cols = ds.hf_dataset.select_columns([*vectors, "index", "episode_index", "timestamp"]).with_format("numpy")[:]
    arr = {k: np.stack([np.asarray(v, dtype=np.float32) for v in cols[k]]) if cols[k].dtype == object
           else np.asarray(cols[k], dtype=np.float32) for k in vectors}
    absolute = np.asarray(cols["index"], dtype=np.int64).reshape(-1)
    episode = np.asarray(cols["episode_index"], dtype=np.int64).reshape(-1)
    row_of = {int(a): r for r, a in enumerate(absolute)}
    bounds = {int(e): (int(ds.meta.episodes[int(e)]["dataset_from_index"]), int(ds.meta.episodes[int(e)]["dataset_to_index"]))
              for e in np.unique(episode)}
    lo = np.array([bounds[int(e)][0] for e in episode]); hi = np.array([bounds[int(e)][1] for e in episode])
    from lerobot.datasets.feature_utils import get_delta_indices

    offsets = get_delta_indices(delta, meta.fps)[ACTION]
    want = absolute[:, None] + np.asarray(offsets, dtype=np.int64)[None, :]
    query = np.clip(want, lo[:, None], hi[:, None] - 1)
    try:
        rows = np.vectorize(row_of.__getitem__)(query)
    except KeyError:
        raise InputError(root, "frame `index` column does not match meta/episodes dataset_from/to_index") from None
    out = {inputs[k]: torch.from_numpy(arr[k].reshape(len(absolute), -1)) for k in vectors if k != ACTION}
    out[ACTION] = torch.from_numpy(arr[ACTION].reshape(len(absolute), -1)[rows])
    out["action_is_pad"] = torch.from_numpy((want < lo[:, None]) | (want >= hi[:, None]))
    timestamp = np.asarray(cols["timestamp"], dtype=np.float64).reshape(-1)
    for k in videos:
        try:
            out[inputs[k]] = _episode_frames(ds, k, episode, timestamp)
        except Exception as err:  # noqa: BLE001 - a missing or undecodable video is bad input
            raise InputError(root, f"cannot decode {k} ({err.__class__.__name__}: {' '.join(str(err).split())[:200]})"
                             ) from None
    for i in sorted({0, len(ds) // 2, len(ds) - 1}):
        item = ds[i]
        for k, name in (*inputs.items(), (ACTION, ACTION), ("action_is_pad", "action_is_pad")):
            mine = as_float(out[name][i]) if k in videos else out[name][i]
            if not torch.equal(item[k].to(mine.dtype), mine):
                raise RuntimeError(f"bulk load disagrees with LeRobotDataset[{i}][{k!r}]")
    for k in vectors:
        name = inputs.get(k, k)
        if not torch.isfinite(out[name]).all():
            raise InputError(root, f"feature {k!r} has non-finite values")
    out["_episodes"] = int(ds.num_episodes)
    return out


def count_params(model) -> int:
    return int(sum(p.numel() for p in model.parameters()))


def train(root: Path, tcfg: NominalTrainConfig, progress: bool = True) -> NominalTrainResult:
    import torch
    from lerobot.policies.factory import make_policy, make_pre_post_processors
    from tqdm.auto import tqdm

    t0 = time.perf_counter()
    if tcfg.threads > 0:
        torch.set_num_threads(tcfg.threads)
    root = Path(root)
    meta = load_metadata(root)
    seed_everything(tcfg.seed)
    data = load_samples(root, meta, tcfg)
    n = int(data[ACTION].shape[0])

    cfg = make_act_config(tcfg)
    cfg.input_features = {}  # filled by make_policy from the filtered metadata
    seed_everything(tcfg.seed)
    pmeta = policy_metadata(meta)
    policy = make_policy(cfg, ds_meta=pmeta)
    preprocessor, postprocessor = make_pre_post_processors(cfg, dataset_stats=pmeta.stats)
    images = [k for k in data if k.startswith("observation.images.")]
    policy.train()
    optim = torch.optim.AdamW(policy.parameters(), lr=tcfg.lr, weight_decay=tcfg.weight_decay)
    gen = torch.Generator().manual_seed(tcfg.seed)

    losses: list[float] = []
    bar = tqdm(range(tcfg.steps), desc="train-nominal (ACT)", disable=not progress, unit="step")
    for _ in bar:
        idx = torch.randint(0, n, (tcfg.batch_size,), generator=gen)
        batch = {k: as_float(v[idx]) if k in images else v[idx] for k, v in data.items() if k != "_episodes"}
        batch = preprocessor(batch)
        loss, parts = policy.forward(batch)
        optim.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 10.0)
        optim.step()
        value = float(loss.detach())
        if not math.isfinite(value):
            raise RuntimeError(f"ACT loss became non-finite at step {len(losses)}")
        losses.append(value)
        if progress and len(losses) % 10 == 0:
            bar.set_postfix(loss=f"{np.mean(losses[-10:]):.3f}", l1=f"{parts.get('l1_loss', float('nan')):.3f}")
    policy.eval()
    return NominalTrainResult(policy, preprocessor, postprocessor, losses, n, data["_episodes"],
                              count_params(policy), time.perf_counter() - t0)


def save(result: NominalTrainResult, out: Path, tcfg: NominalTrainConfig, summary: dict) -> None:
    """policy.save_pretrained + both processors' save_pretrained + training.json, written to a temp folder
    and renamed into place (a killed run leaves no half-written checkpoint)."""
    import shutil

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    result.policy.save_pretrained(tmp)
    result.preprocessor.save_pretrained(tmp)
    result.postprocessor.save_pretrained(tmp)
    (tmp / "training.json").write_text(json.dumps({**summary, "train_config": asdict(tcfg)}, indent=1,
                                                  sort_keys=True, default=str) + "\n")
    if out.exists():
        shutil.rmtree(out)
    tmp.rename(out)
