"""Read a local LeRobot dataset's metadata (codebase v2.1 and v3.0) with pyarrow only.

No lerobot, torch or hub: a user's recording directory is read as it is on disk.
Every problem becomes an `InputError` naming the file, so the CLI prints one line.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from cerevla_data.errors import InputError

LFS_MAGIC = b"version https://git-lfs.github.com/spec/v1"
# v2.0 and v2.1 share the per-episode layout (they differ only in how stats are stored).
LAYOUTS = {"v2.0": "v2", "v2.1": "v2", "v3.0": "v3"}
# Columns every LeRobot data file has besides the features a user recorded.
CORE_FEATURES = ("timestamp", "frame_index", "episode_index", "index", "task_index")
V3_EPISODE_COLUMNS = ("episode_index", "length", "data/chunk_index", "data/file_index")


@dataclass(frozen=True)
class Episode:
    length: int
    data_file: Path


@dataclass(frozen=True)
class DatasetMeta:
    root: Path
    version: str
    info: dict[str, Any]
    tasks: dict[int, str]
    tasks_path: Path
    episodes: dict[int, Episode]  # by episode_index, ascending
    episodes_path: Path
    data_files: tuple[Path, ...]  # in episode order
    videos: dict[str, tuple[int, int]]  # video key -> (files present, files expected)

    @property
    def info_path(self) -> Path:
        return self.root / "meta" / "info.json"

    @property
    def features(self) -> dict[str, dict[str, Any]]:
        return self.info["features"]

    @property
    def fps(self) -> float:
        return self.info.get("fps")

    @property
    def total_frames(self) -> int:
        return sum(e.length for e in self.episodes.values())


def one_line(text: object) -> str:
    """Arrow messages can span lines; the CLI promises one."""
    return " ".join(str(text).split())


def check_file(path: Path, what: str) -> Path:
    """A file we are about to read exists and is real content, not a Git LFS pointer."""
    if not path.is_file():
        raise InputError(path, f"missing {what}")
    with open(path, "rb") as f:
        if f.read(len(LFS_MAGIC)) == LFS_MAGIC:
            raise InputError(path, "Git LFS pointer file, not the real content (run `git lfs pull` in the dataset)")
    return path


def feature_size(feature: dict[str, Any]) -> int:
    """Values per frame of a feature: the product of its info.json shape."""
    return math.prod(int(d) for d in feature.get("shape") or [1])


def read_parquet(path: Path, what: str, columns: list[str] | None = None) -> pa.Table:
    check_file(path, what)
    try:
        return pq.read_table(path, columns=columns)
    except (pa.ArrowException, OSError) as err:
        raise InputError(path, f"unreadable Parquet ({one_line(err)})") from None


def _read_json(path: Path) -> Any:
    check_file(path, "info.json (is this a LeRobot dataset directory?)")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise InputError(path, f"not valid JSON ({one_line(err)})") from None


def _read_jsonl(path: Path, what: str, keys: tuple[str, ...]) -> list[dict[str, Any]]:
    check_file(path, what)
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as err:
            raise InputError(path, f"line {n}: not valid JSON ({one_line(err)})") from None
        missing = [k for k in keys if k not in row]
        if missing:
            raise InputError(path, f"line {n}: missing {', '.join(missing)}")
        rows.append(row)
    return rows


def _format(template: str, info_path: Path, **fields: Any) -> str:
    try:
        return template.format(**fields)
    except (KeyError, IndexError, ValueError) as err:
        raise InputError(info_path, f"path template {template!r} does not fit this layout ({one_line(err)})") from None


def _v3_tasks(path: Path) -> dict[int, str]:
    table = read_parquet(path, "task list")
    # LeRobot writes the task string as the pandas index; older writers as a plain column.
    pandas_index = json.loads((table.schema.metadata or {}).get(b"pandas", b"{}")).get("index_columns", [])
    candidates = ["task", "__index_level_0__", *(c for c in pandas_index if isinstance(c, str))]
    name = next((c for c in candidates if c in table.column_names), None)
    if "task_index" not in table.column_names or name is None:
        raise InputError(path, f"expected columns task_index and task, found {', '.join(table.column_names)}")
    return dict(zip(table["task_index"].to_pylist(), table[name].to_pylist()))


def _v3_episodes(root: Path, info: dict[str, Any]) -> tuple[dict[int, Episode], dict[str, list[tuple[int, int]]]]:
    """Episode lengths and data files from meta/episodes, plus each video key's (chunk, file) per episode."""
    files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    if not files:
        raise InputError(root / "meta" / "episodes", "missing episode metadata (chunk-*/file-*.parquet)")
    video_keys = [k for k, f in info["features"].items() if f.get("dtype") == "video"]
    video_cols = [f"videos/{k}/{x}" for k in video_keys for x in ("chunk_index", "file_index")]
    episodes: dict[int, Episode] = {}
    video_files: dict[str, list[tuple[int, int]]] = {k: [] for k in video_keys}
    for path in files:
        check_file(path, "episode metadata")
        try:
            names = pq.read_schema(path).names
        except (pa.ArrowException, OSError) as err:
            raise InputError(path, f"unreadable Parquet ({one_line(err)})") from None
        missing = [c for c in V3_EPISODE_COLUMNS if c not in names]
        if missing:
            raise InputError(path, f"missing column(s) {', '.join(missing)}")
        # Only the few columns we need: the per-episode stats columns can be large.
        table = read_parquet(path, "episode metadata", [*V3_EPISODE_COLUMNS, *(c for c in video_cols if c in names)])
        cols = {c: table[c].to_pylist() for c in table.column_names}
        for i, ep in enumerate(cols["episode_index"]):
            if ep in episodes:
                raise InputError(path, f"episode {ep} listed twice")
            data_file = _format(info["data_path"], root / "meta" / "info.json",
                                chunk_index=cols["data/chunk_index"][i], file_index=cols["data/file_index"][i])
            episodes[ep] = Episode(cols["length"][i], root / data_file)
        zeros = [0] * len(table)  # an old writer without video offsets: one file per key
        for k in video_keys:
            video_files[k] += zip(cols.get(f"videos/{k}/chunk_index", zeros), cols.get(f"videos/{k}/file_index", zeros))
    return episodes, video_files


def _video_counts(root: Path, info: dict[str, Any], layout: str, episodes: dict[int, Episode],
                  v3_files: dict[str, list[tuple[int, int]]]) -> dict[str, tuple[int, int]]:
    template = info.get("video_path")
    keys = [k for k, f in info["features"].items() if f.get("dtype") == "video"]
    if not template or not keys:
        return {}
    info_path = root / "meta" / "info.json"
    counts = {}
    for key in keys:
        if layout == "v3":
            paths = {_format(template, info_path, video_key=key, chunk_index=c, file_index=f) for c, f in v3_files[key]}
        else:
            size = info.get("chunks_size", 1000)
            paths = {_format(template, info_path, video_key=key, episode_chunk=ep // size, episode_index=ep)
                     for ep in episodes}
        counts[key] = (sum((root / p).is_file() for p in paths), len(paths))
    return counts


def read_meta(root: str | Path) -> DatasetMeta:
    """Read and check info.json, the task list and the episode list; data files are only located."""
    root = Path(root)
    if not root.is_dir():
        raise InputError(root, "not a directory")
    info_path = root / "meta" / "info.json"
    info = _read_json(info_path)
    if not isinstance(info, dict):
        raise InputError(info_path, "expected a JSON object")
    version = info.get("codebase_version")
    layout = LAYOUTS.get(version)
    if layout is None:
        raise InputError(info_path, f"unknown codebase_version {version!r} (supported: {', '.join(LAYOUTS)})")
    for key in ("features", "data_path"):
        if key not in info:
            raise InputError(info_path, f"missing key {key!r}")

    if layout == "v3":
        tasks_path = root / "meta" / "tasks.parquet"
        tasks = _v3_tasks(tasks_path)
        episodes_path = root / "meta" / "episodes"
        episodes, v3_videos = _v3_episodes(root, info)
    else:
        tasks_path = root / "meta" / "tasks.jsonl"
        tasks = {r["task_index"]: r["task"] for r in _read_jsonl(tasks_path, "task list", ("task_index", "task"))}
        episodes_path = root / "meta" / "episodes.jsonl"
        size = info.get("chunks_size", 1000)
        episodes = {}
        for row in _read_jsonl(episodes_path, "episode list", ("episode_index", "length")):
            ep = row["episode_index"]
            if ep in episodes:
                raise InputError(episodes_path, f"episode {ep} listed twice")
            data_file = _format(info["data_path"], info_path, episode_chunk=ep // size, episode_index=ep)
            episodes[ep] = Episode(row["length"], root / data_file)
        v3_videos = {}
    if not episodes:
        raise InputError(episodes_path, "no episodes")
    episodes = dict(sorted(episodes.items()))
    data_files = tuple(dict.fromkeys(e.data_file for e in episodes.values()))
    videos = _video_counts(root, info, layout, episodes, v3_videos)
    return DatasetMeta(root, version, info, tasks, tasks_path, episodes, episodes_path, data_files, videos)


def fingerprint(meta: DatasetMeta) -> str:
    """sha256 over info.json and the data files' names and sizes: cheap, and changes when the data does."""
    h = hashlib.sha256(meta.info_path.read_bytes())
    for path in meta.data_files:
        h.update(f"{path.relative_to(meta.root).as_posix()}\0{path.stat().st_size}\n".encode())
    return h.hexdigest()
