"""Small LeRobot datasets written by hand (v2.1 and v3.0 layouts), and a writable copy of the real fixture.

LeRobot 0.6 writes only v3.0, so v2.1 is built here the way LeRobot 2.x laid it out on disk.
The v3.0 writer also serves the benchmark (it is vectorized, so a million frames is quick).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from cerevla_data.cli import main

if TYPE_CHECKING:  # the benchmark imports this module without pytest
    import pytest

FIXTURE = Path(__file__).resolve().parents[1].parent / "shared/fixtures/lerobot/so101_orange_record_v30"
TASKS = ("Grab the orange to basket", "Put the orange back")
FPS = 30


def copy_dataset(src: Path, dst: Path) -> Path:
    """A writable copy (the shared fixture is read-only, and copytree would keep that)."""
    shutil.copytree(src, dst, copy_function=shutil.copyfile)
    for folder, _, _ in os.walk(dst):
        os.chmod(folder, 0o755)
    return dst


def _feature(dtype: str, dim: int) -> dict:
    return {"dtype": dtype, "shape": [dim], "names": None}


def _features(dim: int, extra: dict[str, dict]) -> dict[str, dict]:
    return {
        "observation.state": _feature("float32", dim),
        "action": _feature("float32", dim),
        **extra,
        **{k: _feature("int64", 1) for k in ("frame_index", "episode_index", "index", "task_index")},
        "timestamp": _feature("float32", 1),
    }


def frames(lengths: list[int], dim: int = 6, seed: int = 0) -> dict[str, np.ndarray]:
    """Columns of a dataset with episodes of the given lengths; success in every odd episode's last frame."""
    lengths_a = np.asarray(lengths)
    total = int(lengths_a.sum())
    starts = np.concatenate([[0], np.cumsum(lengths_a)[:-1]])
    ep = np.repeat(np.arange(len(lengths)), lengths_a)
    fi = np.arange(total) - np.repeat(starts, lengths_a)
    rng = np.random.default_rng(seed)
    last = fi == np.repeat(lengths_a, lengths_a) - 1
    return {
        "observation.state": rng.standard_normal((total, dim)).astype(np.float32),
        "action": rng.standard_normal((total, dim)).astype(np.float32),
        "next.success": last & (ep % 2 == 1),
        "timestamp": (fi / FPS).astype(np.float32),
        "frame_index": fi,
        "episode_index": ep,
        "index": np.arange(total),
        "task_index": ep % len(TASKS),
    }


def _table(cols: dict[str, np.ndarray], rows: slice, fixed: bool) -> pa.Table:
    out = {}
    for name, values in cols.items():
        part = values[rows]
        if part.ndim == 2:
            flat = pa.array(part.reshape(-1))
            dim = part.shape[1]
            offsets = pa.array(np.arange(0, len(flat) + 1, dim, dtype=np.int32))
            out[name] = pa.FixedSizeListArray.from_arrays(flat, dim) if fixed else pa.ListArray.from_arrays(offsets, flat)
        else:
            out[name] = pa.array(part)
    return pa.table(out)


def write_v30(root: Path, lengths: list[int], n_files: int = 1, files_per_chunk: int = 1000, dim: int = 6,
              seed: int = 0, row_group_rows: int | None = None) -> Path:
    """v3.0 layout: episodes concatenated into `n_files` data files, `files_per_chunk` files per chunk folder."""
    cols = frames(lengths, dim, seed)
    groups = np.array_split(np.arange(len(lengths)), n_files)
    bounds = np.concatenate([[0], np.cumsum(lengths)])
    episodes = {k: [] for k in ("episode_index", "tasks", "length", "data/chunk_index", "data/file_index",
                                "dataset_from_index", "dataset_to_index")}
    for n, group in enumerate(groups):
        chunk, file = divmod(n, files_per_chunk)
        path = root / f"data/chunk-{chunk:03d}/file-{file:03d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(_table(cols, slice(bounds[group[0]], bounds[group[-1] + 1]), fixed=True), path,
                       row_group_size=row_group_rows)
        for ep in group.tolist():
            for key, value in (("episode_index", ep), ("tasks", [TASKS[ep % len(TASKS)]]), ("length", lengths[ep]),
                               ("data/chunk_index", chunk), ("data/file_index", file),
                               ("dataset_from_index", int(bounds[ep])), ("dataset_to_index", int(bounds[ep + 1]))):
                episodes[key].append(value)
    (root / "meta/episodes/chunk-000").mkdir(parents=True)
    pq.write_table(pa.table(episodes), root / "meta/episodes/chunk-000/file-000.parquet")
    # LeRobot keeps the task string in the pandas index, which pyarrow sees as __index_level_0__.
    pq.write_table(pa.table({"task_index": range(len(TASKS)), "__index_level_0__": TASKS}), root / "meta/tasks.parquet")
    info = {
        "codebase_version": "v3.0", "robot_type": "so101_follower", "fps": FPS,
        "total_episodes": len(lengths), "total_frames": int(bounds[-1]), "total_tasks": len(TASKS),
        "chunks_size": files_per_chunk, "data_files_size_in_mb": 100, "video_files_size_in_mb": 500,
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": None,
        "features": _features(dim, {"next.success": _feature("bool", 1)}),
    }
    (root / "meta/info.json").write_text(json.dumps(info, indent=2))
    return root


def write_v21(root: Path, lengths: list[int], chunks_size: int = 1000, dim: int = 6, seed: int = 0) -> Path:
    """v2.1 layout: one Parquet file per episode (variable-length lists, as HF datasets wrote them), jsonl meta."""
    cols = frames(lengths, dim, seed)
    bounds = np.concatenate([[0], np.cumsum(lengths)])
    for ep in range(len(lengths)):
        path = root / f"data/chunk-{ep // chunks_size:03d}/episode_{ep:06d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(_table(cols, slice(bounds[ep], bounds[ep + 1]), fixed=False), path)
    (root / "meta").mkdir()
    (root / "meta/episodes.jsonl").write_text("".join(
        json.dumps({"episode_index": ep, "tasks": [TASKS[ep % len(TASKS)]], "length": n}) + "\n"
        for ep, n in enumerate(lengths)))
    (root / "meta/tasks.jsonl").write_text("".join(
        json.dumps({"task_index": i, "task": t}) + "\n" for i, t in enumerate(TASKS)))
    info = {
        "codebase_version": "v2.1", "robot_type": "so101_follower", "fps": FPS,
        "total_episodes": len(lengths), "total_frames": int(bounds[-1]), "total_tasks": len(TASKS),
        "total_videos": len(lengths), "total_chunks": (len(lengths) - 1) // chunks_size + 1,
        "chunks_size": chunks_size, "splits": {"train": f"0:{len(lengths)}"},
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        "features": _features(dim, {
            "next.success": _feature("bool", 1),
            "observation.images.wrist": {"dtype": "video", "shape": [96, 128, 3], "names": ["h", "w", "c"]},
        }),
    }
    (root / "meta/info.json").write_text(json.dumps(info, indent=2))
    return root


def run_cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    """`cerevla-data ARGV` in-process: (exit code, stdout, stderr)."""
    rc = main(argv)
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


def last_json(stdout: str) -> dict:
    return json.loads(stdout.strip().splitlines()[-1])
