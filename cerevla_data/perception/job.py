"""`cerevla-data perceive`: a LeRobot dataset with camera videos -> a frames table with the
orange perceived from its images (no simulator truth).

The frames come from `convert` (same columns, same checks); the videos are decoded with LeRobot's
own decoder in blocks, and the estimator runs on every frame with the recorded joint state.
Written columns: `env_state` (perceived orange xyz, NaN when unseen, + the basket goal),
`eef_pos` (forward kinematics of the joints), `stage` (perceived) and `perception` (the 9
features of PERCEPTION_NAMES). A twin dataset's own `env_state`/`eef_pos`/`stage` are its
simulator truth: they are replaced, and only compared against in the summary.
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pyarrow.parquet as pq
from tqdm import tqdm

from cerevla_data.atomic import write_parquet
from cerevla_data.errors import InputError
from cerevla_data.labels.h1 import GraspPointFK
from cerevla_data.lerobot_io.convert import convert
from cerevla_data.lerobot_io.meta import one_line, read_meta
from cerevla_data.perception.config import PerceptionConfig, read_config
from cerevla_data.perception.orange import OrangeEstimator, PERCEPTION_NAMES
from cerevla_data.perception.tracking import OrangeTracker
from cerevla_data.perception.twin import twin_perception_config
from cerevla_data.sim.render import TwinCameras
from cerevla_data.sim.scene import build_model
from cerevla_data.sim.units import JointUnits
from cerevla_data.tables import image_key

PERCEPTION_SOURCE = "estimator"  # vs "truth" (the twin's recorded env_state)
BLOCK = 64  # frames decoded per call (bounded memory: 64 x 640x480x3 bytes = 59 MB per camera)
TWIN_SIDECAR = "meta/cerevla.json"


def _twin_config(root: Path) -> PerceptionConfig | None:
    """A `cerevla-data collect --cameras` dataset: the twin's own cameras at its recorded size."""
    path = root / TWIN_SIDECAR
    if not path.is_file():
        return None
    try:
        cams = json.loads(path.read_text()).get("cameras")
    except (OSError, ValueError):
        return None
    if not cams:
        return None

    return twin_perception_config(TwinCameras(tuple(cams["names"]), cams["width"], cams["height"]))


def _video_meta(root: Path):
    try:
        from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
        from lerobot.datasets.video_utils import decode_video_frames
    except ImportError as err:
        raise InputError(None, f"perceive decodes videos with LeRobot (cannot import {err.name}): pip install -e .[deploy]") from None
    try:
        meta = LeRobotDatasetMetadata("local/perceive", root=root)
    except Exception as err:  # LeRobot's own checks of the metadata
        raise InputError(root, f"LeRobot cannot read this dataset's metadata ({type(err).__name__}: {one_line(err)[:200]})") from None
    return meta, decode_video_frames


class _Decoder:
    """One camera's frames of one episode, block by block, as HWC uint8."""

    def __init__(self, meta, decode, root: Path, key: str):
        self.meta, self.decode, self.root, self.key = meta, decode, root, key

    def frames(self, episode: int, timestamps: np.ndarray):
        ep = self.meta.episodes[episode]
        path = self.root / self.meta.get_video_file_path(episode, self.key)
        if not path.is_file():
            raise InputError(path, f"missing video file of {self.key} (episode {episode})")
        start = float(ep[f"videos/{self.key}/from_timestamp"])
        tolerance = 0.5 / self.meta.fps
        for i in range(0, len(timestamps), BLOCK):
            ts = (start + timestamps[i : i + BLOCK]).tolist()
            try:
                block = self.decode(path, ts, tolerance, backend="pyav", return_uint8=True)
            except Exception as err:  # PyAV errors, LeRobot's timestamp assertion
                raise InputError(path, f"cannot decode {self.key} frames of episode {episode} "
                                 f"({type(err).__name__}: {one_line(err)[:200]})") from None
            yield from block.permute(0, 2, 3, 1).numpy()


def perceive(root: str | Path, out: str | Path, config_path: str | Path | None = None) -> dict[str, Any]:
    started = time.perf_counter()
    root, out = Path(root), Path(out)
    if out.is_dir():
        raise InputError(out, "is a directory; --out takes a .parquet file path")
    info = read_meta(root)
    if info.version != "v3.0":
        raise InputError(info.info_path, f"perceive reads LeRobot v3.0 datasets (this is {info.version}); "
                         "convert it with LeRobot's v2.1 -> v3.0 converter first")
    config = read_config(config_path) if config_path else _twin_config(root)
    if config is None:
        raise InputError(root, "not a twin dataset with cameras: pass --perception=CONFIG.json "
                         "(written by `cerevla-deploy calibrate-camera`)")
    for name, calib in config.cameras.items():
        feat = info.features.get(image_key(name))
        if feat is None or feat.get("dtype") != "video":
            have = [k for k, f in info.features.items() if f.get("dtype") == "video"]
            raise InputError(info.info_path, f"no video feature {image_key(name)!r}, which the perception config "
                             f"calibrates (videos here: {', '.join(have) or 'none'})")
        shape = tuple(feat.get("shape") or ())
        if shape[:2] != (calib.height, calib.width):
            raise InputError(info.info_path, f"{image_key(name)} is {shape[1]}x{shape[0]}, its calibration "
                             f"{calib.width}x{calib.height}: calibrate at the recorded resolution")
    meta, decode = _video_meta(root)
    with tempfile.TemporaryDirectory(prefix=".perceive.", dir=out.parent if out.parent.exists() else None) as tmp:
        converted = convert(root, Path(tmp) / "frames.parquet")
        frames = pl.read_parquet(converted["out"])
        provenance = {k.decode(): v.decode() for k, v in (pq.read_schema(converted["out"]).metadata or {}).items()}
    estimator = OrangeEstimator(config)
    tracker = OrangeTracker(estimator)  # an episode's frames in order, as a run sees them
    decoders = {n: _Decoder(meta, decode, root, image_key(n)) for n in config.cameras}
    per_episode = frames.partition_by("episode_index", maintain_order=True)
    feats, stages, env = [], [], []
    with tqdm(total=frames.height, unit="frame", desc="perceive", disable=None, leave=False) as bar:
        for ep_frames in per_episode:
            episode = int(ep_frames["episode_index"][0])
            ts = ep_frames["timestamp"].to_numpy()
            streams = {n: d.frames(episode, ts) for n, d in decoders.items()}
            tracker.reset()
            for i, joints in enumerate(ep_frames["state"].to_numpy()):
                images = {n: next(s, None) for n, s in streams.items()}
                short = [n for n, img in images.items() if img is None]
                if short:
                    raise InputError(root, f"{image_key(short[0])} of episode {episode} has {i} frames, the data {len(ts)}")
                est = tracker.estimate(images, joints)
                feats.append(est.features())
                stages.append(estimator.stage(est))
                env.append(estimator.env_state(est))
                bar.update()
    env = np.array(env)
    truth = _truth_errors(frames, env)
    table = _with_perception(frames, env, np.array(stages, np.int8), np.array(feats, np.float32))
    # `cerevla.perception` names the source of env_state (H5's feature contract compares it).
    write_parquet(table.to_arrow(), out, {**provenance, "cerevla.perception": PERCEPTION_SOURCE,
                                          "cerevla.perception_config": json.dumps(config.to_dict(), sort_keys=True)})
    seen = np.isfinite(env[:, 0])
    seconds = time.perf_counter() - started
    return {"out": str(out), "source": str(root.resolve()), "episodes": len(per_episode), "frames": frames.height,
            "cameras": list(config.cameras), "seen_rate": round(float(seen.mean()), 4),
            "held_frames": int(np.array(feats)[:, PERCEPTION_NAMES.index("held")].sum()),
            "seconds": round(seconds, 3), "frames_per_s": round(frames.height / seconds, 1), **truth}


def _truth_errors(frames: pl.DataFrame, env: np.ndarray) -> dict[str, Any]:
    """Perceived vs recorded orange position, when the dataset records one (the twin's truth)."""
    if "env_state" not in frames.columns:
        return {}
    truth = np.stack(frames["env_state"].to_numpy())[:, :3].astype(np.float64)
    err = np.linalg.norm(env[:, :3] - truth, axis=1) * 1000
    err = err[np.isfinite(err)]
    if not len(err):
        return {"truth_median_err_mm": None, "truth_p95_err_mm": None}
    return {"truth_median_err_mm": round(float(np.median(err)), 2), "truth_p95_err_mm": round(float(np.percentile(err, 95)), 2)}


def _with_perception(frames: pl.DataFrame, env: np.ndarray, stages: np.ndarray, feats: np.ndarray) -> pl.DataFrame:
    model = build_model()
    joints = np.stack(frames["state"].to_numpy()).astype(np.float64)
    eef = GraspPointFK(model)(JointUnits.from_model(model).to_radians(joints))

    def vec(values: np.ndarray) -> pl.Series:
        return pl.Series(values.astype(np.float32)).cast(pl.List(pl.Float32))

    return frames.drop([c for c in ("env_state", "eef_pos", "stage") if c in frames.columns]).with_columns(
        env_state=vec(env), eef_pos=vec(eef), stage=pl.Series(stages, dtype=pl.Int8), perception=vec(feats))
