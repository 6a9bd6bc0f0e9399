"""Episodes -> a LeRobot v3.0 dataset, written by LeRobot's own writer.

lerobot (and with it torch) is imported only here, lazily: `cerevla_data` must import without
it, and only `collect` needs it. Feature names are the first candidates of
`tables.FEATURE_CANDIDATES`, so `cerevla-data convert` maps every column without `--map`.
"""

from __future__ import annotations

import json
from importlib.metadata import version
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from cerevla_data.atomic import write_json
from cerevla_data.errors import InputError
from cerevla_data.gl import gl_problem
from cerevla_data.perception.orange import PERCEPTION_NAMES
from cerevla_data.rollout.runner import EpisodeResult
from cerevla_data.sim.layout import Layout, XYZ
from cerevla_data.sim.render import CAMERAS, TwinCameras
from cerevla_data.tables import image_key


def features(sim_state_size: int, expert_chunk_size: int, layout: Layout = Layout()) -> dict[str, dict[str, Any]]:
    """The LeRobot features dict: shapes are tuples, as LeRobot compares them with `==`."""

    def f(dtype: str, size: int, names: list[str] | None = None) -> dict[str, Any]:
        return {"dtype": dtype, "shape": (size,), "names": names}

    actions, dim = list(layout.action_names), layout.action_dim
    feats = {
        "observation.state": f("float32", len(layout.state_names), list(layout.state_names)),
        "action": f("float32", dim, actions),
        "action_nominal": f("float32", dim, actions),
        "action_native": f("float32", dim, actions),
        "alpha": f("float32", 1),
        "plan_age": f("int64", 1),
        "chunk_id": f("int64", 1),
        "stage": f("int64", 1),
        "observation.eef_pos": f("float32", 3, XYZ),
        "observation.environment_state": f("float32", len(layout.env_state_names), list(layout.env_state_names)),
        # float64 on purpose: the labeller restores this exact mjSTATE_INTEGRATION vector.
        "sim_state": f("float64", sim_state_size),
        "expert_chunk": f("float32", expert_chunk_size),
        "nominal_chunk": f("float32", expert_chunk_size),
        "seed": f("int64", 1),
        "next.success": f("bool", 1),
    }
    if layout.perception:
        feats["observation.perception"] = f("float32", len(PERCEPTION_NAMES), list(PERCEPTION_NAMES))
    if layout.closure:
        feats["observation.closure_error"] = f("float32", 1)
    w, h = layout.image_size
    for cam in layout.cameras:
        feats[image_key(cam)] = {"dtype": "video", "shape": (h, w, 3), "names": ["height", "width", "channels"]}
    return feats


def episode_frames(result: EpisodeResult, instruction: str, layout: Layout = Layout(),
                   renderer=None) -> Iterator[dict[str, Any]]:
    """`add_frame` dicts of one recorded episode, in the dtypes and shapes of `features`. Camera
    frames come from the log when the backend rendered them (LIBERO), else `renderer` (the twin's
    `TwinCameras`) renders them from each frame's recorded sim_state."""
    cols = result.log.arrays()
    n = len(cols["action"])

    def vec(name: str, dtype: type) -> np.ndarray:
        return cols[name].astype(dtype)

    def one(name: str, dtype: type) -> np.ndarray:
        return cols[name].astype(dtype).reshape(n, 1)

    per_frame = {
        "observation.state": vec("state", np.float32),
        "action": vec("action", np.float32),
        "action_nominal": vec("action_nominal", np.float32),
        "action_native": vec("action_native", np.float32),
        "alpha": one("alpha", np.float32),
        "plan_age": one("plan_age", np.int64),
        "chunk_id": one("chunk_id", np.int64),
        "stage": one("stage", np.int64),
        "observation.eef_pos": vec("eef_pos", np.float32),
        "observation.environment_state": vec("env_state", np.float32),
        "sim_state": vec("sim_state", np.float64),
        "expert_chunk": vec("expert_chunk", np.float32),
        "nominal_chunk": vec("nominal_chunk", np.float32),
    }
    if layout.perception:
        per_frame["observation.perception"] = vec("perception", np.float32)
    if layout.closure:
        per_frame["observation.closure_error"] = one("closure_error", np.float32)
    logged = [cam for cam in layout.cameras if f"image.{cam}" in cols]
    for cam in logged:
        per_frame[image_key(cam)] = cols[f"image.{cam}"]
    rendered = renderer is not None and len(logged) < len(layout.cameras)
    seed = np.array([result.seed], np.int64)
    for t in range(n):
        frame = {k: v[t] for k, v in per_frame.items()}
        frame["seed"] = seed
        frame["next.success"] = np.array([result.success and t == n - 1])
        frame["task"] = instruction
        if rendered:
            for name, image in renderer.render(per_frame["sim_state"][t]).items():
                frame[image_key(name)] = image
        yield frame


def twin_cameras(cameras: Sequence[str], image_size: tuple[int, int]):
    """The twin's cameras to render, or None for a state-only dataset."""
    if not cameras:
        return None

    unknown = [c for c in cameras if c not in CAMERAS]
    if unknown or len(set(cameras)) != len(cameras):
        raise InputError(None, f"--cameras {','.join(cameras)}: the twin's cameras are {', '.join(CAMERAS)} (each once)")
    if min(image_size) < 16 or max(image_size) > 4096:
        raise InputError(None, f"--image_size {image_size[0]}x{image_size[1]} is out of range (16-4096 pixels)")

    problem = gl_problem()
    if problem:
        raise InputError(None, f"--cameras: {problem}")
    try:
        return TwinCameras(tuple(cameras), *image_size)
    except ModuleNotFoundError as err:
        raise InputError(None, f"--cameras: {err}") from None


def _lerobot_dataset() -> type:
    try:
        from lerobot.datasets import LeRobotDataset
    except ImportError as err:
        raise InputError(None, f"collect needs the `deploy` extra (cannot import {err.name or 'lerobot'}): "
                         "pip install -e .[deploy]") from None
    return LeRobotDataset


def lerobot_version() -> str:
    return version("lerobot")


class EpisodeWriter:
    """A write-mode LeRobotDataset: new (`create`) or appending to a finalized one (`resume`).
    Camera frames are stored as videos; `renderer` renders the twin's from the recorded states."""

    def __init__(self, root: Path, repo_id: str, feats: dict[str, dict[str, Any]] | None, layout: Layout = Layout(),
                 renderer=None):
        cls = _lerobot_dataset()
        self.layout, self.renderer = layout, renderer
        # Naming the video backend skips LeRobot's torchcodec probe (it does not load here).
        if feats is None:
            self.ds = cls.resume(repo_id, root=root, video_backend="pyav")
        else:
            self.ds = cls.create(repo_id, fps=layout.fps, root=root, robot_type=layout.robot_type, features=feats,
                                 use_videos=bool(layout.cameras), video_backend="pyav")
        # LeRobot's per-episode "Map" bars would clutter our episode bar; silenced after
        # construction, since loading metadata (resume) turns them back on.
        import datasets

        datasets.disable_progress_bars()

    def write(self, result: EpisodeResult, instruction: str) -> int:
        frames = 0
        for frame in episode_frames(result, instruction, self.layout, self.renderer):
            self.ds.add_frame(frame)
            frames += 1
        self.ds.save_episode()
        return frames

    def finalize(self) -> None:
        self.ds.finalize()
        # LeRobot orders stats.json by set iteration (varies with the hash seed); sorted keys make
        # reruns byte-identical.
        path = self.ds.root / "meta/stats.json"
        write_json(json.loads(path.read_text()), path)
