"""Stream a LeRobot dataset's data files into one `frames` Parquet table.

Memory stays bounded: record batches are read, transformed column-wise and written as they come.
Rows are held back only until their episode is complete (success and the non-finite check are
per episode), so the peak is about one batch plus the longest episode. Output goes to a temp
file that is renamed only after every check passed: bad input never leaves a table behind.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from tqdm import tqdm

from cerevla_data.atomic import atomic_path
from cerevla_data.errors import InputError
from cerevla_data.lerobot_io.mapping import REQUIRED_FEATURES, Mapping, detect, frames_schema, require
from cerevla_data.lerobot_io.meta import DatasetMeta, check_file, feature_size, fingerprint, one_line, read_meta
from cerevla_data.tables import FRAMES_REQUIRED

BATCH_ROWS = 65_536  # rows per read batch and (at least) per written row group
INDEX_COLUMNS = ("episode_index", "frame_index", "timestamp", "task_index")


def _is_list(dtype: pa.DataType) -> bool:
    return pa.types.is_list(dtype) or pa.types.is_large_list(dtype) or pa.types.is_fixed_size_list(dtype)


def _fixed_size(dtype: pa.DataType) -> int | None:
    """Values per row if every list level is fixed-size (1 for a scalar), else None."""
    size = 1
    while _is_list(dtype):
        if not pa.types.is_fixed_size_list(dtype):
            return None
        size *= dtype.list_size
        dtype = dtype.value_type
    return size


def _flatten(arr: pa.Array) -> tuple[pa.Array, np.ndarray | None]:
    """Primitive values of a (nested) list column, and per-row value counts if some level is variable."""
    rows = len(arr)
    row_of = None if _fixed_size(arr.type) is not None else np.arange(rows)
    while _is_list(arr.type):
        if row_of is not None:
            row_of = row_of[pc.list_parent_indices(arr).to_numpy()]
        arr = arr.flatten()
    return arr, None if row_of is None else np.bincount(row_of, minlength=rows)


def _read(path: Path, columns: list[str], meta: DatasetMeta, mapping: Mapping) -> Iterator[pa.RecordBatch]:
    """Record batches of one data file, after checking its columns against info.json."""
    check_file(path, "data file")
    try:
        pf = pq.ParquetFile(path)
        schema = pf.schema_arrow
        for name in columns:
            if name not in schema.names:
                raise InputError(path, f"column {name!r} missing (columns: {', '.join(schema.names)})")
        for name in mapping.columns.values():
            size, expected = _fixed_size(schema.field(name).type), feature_size(meta.features[name])
            if size is not None and size != expected:
                raise InputError(path, f"{name!r} has {size} values per frame, but meta/info.json says shape "
                                 f"{meta.features[name].get('shape')}")
        yield from pf.iter_batches(batch_size=BATCH_ROWS, columns=columns)
    except (pa.ArrowException, OSError) as err:
        raise InputError(path, f"corrupt or truncated Parquet file ({one_line(err)})") from None


def _concat(batches: list[pa.RecordBatch]) -> pa.RecordBatch:
    if len(batches) == 1:
        return batches[0]
    return pa.Table.from_batches(batches).combine_chunks().to_batches()[0]


class _Stream:
    """Checks order, holds rows back until their episode is complete, transforms and writes them."""

    def __init__(self, meta: DatasetMeta, mapping: Mapping, schema: pa.Schema, writer: pq.ParquetWriter,
                 drop_nonfinite: bool):
        self.meta, self.mapping, self.schema, self.writer = meta, mapping, schema, writer
        self.drop_nonfinite = drop_nonfinite
        self.task_keys = pa.array(list(meta.tasks), pa.int64())
        self.task_values = pa.array(list(meta.tasks.values()), pa.string())
        self.prev = (-1, -1)  # (episode_index, frame_index) of the last row seen
        self.pending: list[tuple[Path, pa.RecordBatch]] = []  # rows of the episode still open
        self.open_episode = -1
        self.out: list[pa.RecordBatch] = []
        self.out_rows = 0
        self.seen: set[int] = set()
        self.dropped: list[dict[str, Any]] = []
        self.frames = self.episodes = 0

    def feed(self, path: Path, batch: pa.RecordBatch) -> None:
        if not batch.num_rows:
            return
        for name, col in zip(batch.schema.names, batch.columns):
            if col.null_count:
                row = int(np.flatnonzero(col.is_null().to_numpy(zero_copy_only=False))[0])
                raise InputError(path, f"{name!r} is null at {self._where(batch, row)}")
        ep = batch["episode_index"].to_numpy()
        self._check_order(path, ep, batch["frame_index"].to_numpy())
        # Rows before the last episode that starts in this batch complete every held-back episode.
        earlier = np.flatnonzero(ep != ep[-1])
        start = int(earlier[-1]) + 1 if len(earlier) else 0
        if start or ep[0] != self.open_episode:
            ready = self.pending + ([(path, batch.slice(0, start))] if start else [])
            if ready:
                self._emit(ready)
            self.pending = []
        self.pending.append((path, batch.slice(start)))
        self.open_episode = int(ep[-1])

    def finish(self) -> None:
        if self.pending:
            self._emit(self.pending)
        self._flush()
        missing = [e for e in self.meta.episodes if e not in self.seen]
        if missing:
            ep = self.meta.episodes[missing[0]]
            raise InputError(ep.data_file, f"episode {missing[0]} is listed in {self._rel(self.meta.episodes_path)} "
                             f"but has no rows here ({len(missing)} episode(s) missing: {missing[:10]})")

    def _rel(self, path: Path) -> str:
        return path.relative_to(self.meta.root).as_posix()

    @staticmethod
    def _where(batch: pa.RecordBatch, row: int) -> str:
        return f"episode {batch['episode_index'][row]} frame {batch['frame_index'][row]}"

    def _check_order(self, path: Path, ep: np.ndarray, fi: np.ndarray) -> None:
        prev_ep = np.concatenate([[self.prev[0]], ep[:-1]])
        prev_fi = np.concatenate([[self.prev[1]], fi[:-1]])
        same = ep == prev_ep
        ok = np.where(same, fi == prev_fi + 1, (ep > prev_ep) & (fi == 0))
        self.prev = (int(ep[-1]), int(fi[-1]))
        if ok.all():
            return
        r = int(np.argmin(ok))
        if ep[r] < prev_ep[r]:
            problem = f"episode {ep[r]} follows episode {prev_ep[r]}: rows must be grouped by increasing episode"
        elif same[r]:
            problem = f"frames out of order in episode {ep[r]}: frame_index {fi[r]} follows {prev_fi[r]}"
        else:
            problem = f"episode {ep[r]} starts at frame_index {fi[r]}, expected 0"
        raise InputError(path, problem)

    def _emit(self, ready: list[tuple[Path, pa.RecordBatch]]) -> None:
        """Transform rows that hold whole episodes and queue them for writing."""
        batch = _concat([b for _, b in ready])
        ends = np.cumsum([b.num_rows for _, b in ready])
        files = [p for p, _ in ready]

        def file_of(row: int) -> Path:
            return files[int(np.searchsorted(ends, row, side="right"))]

        ep = batch["episode_index"].to_numpy()
        starts = np.flatnonzero(np.concatenate([[True], ep[1:] != ep[:-1]]))
        lengths = np.diff(np.append(starts, batch.num_rows))
        self._check_lengths(ep[starts], lengths, [file_of(s) for s in starts])

        cols = {name: self._cast(batch[name], FRAMES_REQUIRED[name], name, file_of(0)) for name in INDEX_COLUMNS}
        cols["task"] = self._tasks(batch, file_of)
        bad_rows = np.zeros(batch.num_rows, bool)
        for column, name in self.mapping.columns.items():
            cols[column], finite = self._mapped(batch, column, name, file_of)
            if finite is not None:
                bad_rows |= ~finite
            if column == "success":  # per episode: any frame's success
                per_episode = np.logical_or.reduceat(cols[column].to_numpy(zero_copy_only=False), starts)
                cols[column] = pa.array(np.repeat(per_episode, lengths))

        out = pa.RecordBatch.from_arrays([cols[n] for n in self.schema.names], schema=self.schema)
        bad_episodes = np.logical_or.reduceat(bad_rows, starts)
        if bad_episodes.any():
            for s in starts[bad_episodes]:
                first = s + int(np.argmax(bad_rows[s:]))
                self.dropped.append({"episode_index": int(ep[s]), "file": self._rel(file_of(first)),
                                     "frame_index": batch["frame_index"][first].as_py()})
            out = out.filter(pa.array(~np.repeat(bad_episodes, lengths)))
        self.episodes += int((~bad_episodes).sum())
        self.frames += out.num_rows
        self.out.append(out)
        self.out_rows += out.num_rows
        if self.out_rows >= BATCH_ROWS:
            self._flush()

    def _tasks(self, batch: pa.RecordBatch, file_of: Callable[[int], Path]) -> pa.Array:
        pos = pc.index_in(batch["task_index"], value_set=self.task_keys)
        if pos.null_count:
            row = int(np.flatnonzero(pos.is_null().to_numpy(zero_copy_only=False))[0])
            raise InputError(self.meta.tasks_path, f"task_index {batch['task_index'][row]} "
                             f"({self._where(batch, row)} in {self._rel(file_of(row))}) is not listed here")
        return self.task_values.take(pos)

    def _mapped(self, batch: pa.RecordBatch, column: str, name: str,
                file_of: Callable[[int], Path]) -> tuple[pa.Array, np.ndarray | None]:
        """One mapped column in its frames type; for state/action also which rows are all finite."""
        target = self.schema.field(column).type
        values, counts = _flatten(batch[name])
        size = target.list_size if pa.types.is_fixed_size_list(target) else 1
        if counts is not None and (counts != size).any():
            row = int(np.flatnonzero(counts != size)[0])
            raise InputError(file_of(row), f"{name!r} has {counts[row]} values at {self._where(batch, row)}, "
                             f"but meta/info.json says shape {self.meta.features[name].get('shape')}")
        if not pa.types.is_fixed_size_list(target):
            return self._cast(values, target, name, file_of(0)), None
        values = self._cast(values, target.value_type, name, file_of(0))
        finite = None
        if column in REQUIRED_FEATURES:
            finite = np.isfinite(values.to_numpy(zero_copy_only=False).reshape(-1, size)).all(axis=1)
            if not finite.all() and not self.drop_nonfinite:
                row = int(np.argmin(finite))
                raise InputError(file_of(row), f"non-finite {column} ({name!r}) at {self._where(batch, row)} "
                                 "(--drop_nonfinite drops such episodes)")
        return pa.FixedSizeListArray.from_arrays(values, size), finite

    def _check_lengths(self, episodes: np.ndarray, lengths: np.ndarray, files: list[Path]) -> None:
        for e, n, path in zip(episodes.tolist(), lengths.tolist(), files):
            listed = self.meta.episodes.get(e)
            if listed is None:
                raise InputError(path, f"episode {e} has rows here but is not listed in "
                                 f"{self._rel(self.meta.episodes_path)}")
            if listed.length != n:
                raise InputError(path, f"episode {e} has {n} frames, {self._rel(self.meta.episodes_path)} "
                                 f"says {listed.length}")
            self.seen.add(e)

    @staticmethod
    def _cast(arr: pa.Array, dtype: pa.DataType, name: str, path: Path) -> pa.Array:
        try:
            return arr.cast(dtype)
        except pa.ArrowInvalid as err:
            raise InputError(path, f"{name!r} does not fit {dtype} ({one_line(err)})") from None

    def _flush(self) -> None:
        if self.out_rows:
            self.writer.write_table(pa.Table.from_batches(self.out), row_group_size=self.out_rows)
        self.out, self.out_rows = [], 0


def _collected(meta: DatasetMeta) -> dict[str, str]:
    """What a `cerevla-data collect` sidecar says about the run, carried into the table so every
    table downstream names its stand-ins: the perception source (where environment_state came
    from; collect datasets without the key predate perception: the simulator's truth), the mode,
    and the residual (`source`, `stand_in`) when one ran."""
    try:
        sidecar = json.loads((meta.root / "meta" / "cerevla.json").read_text())
    except (OSError, ValueError):
        return {}
    if not isinstance(sidecar, dict):
        return {}
    out = {"cerevla.perception": str(sidecar.get("perception", "truth"))}
    if sidecar.get("mode"):
        out["cerevla.mode"] = str(sidecar["mode"])
    if isinstance(sidecar.get("round"), int):  # collected under a governor whose H5 was of round - 1
        out["cerevla.round"] = str(sidecar["round"])
    residual = sidecar.get("residual")
    if isinstance(residual, dict):
        out["cerevla.residual"] = json.dumps({"source": residual.get("source"), "stand_in": bool(residual.get("stand_in"))})
    return out


def _provenance(meta: DatasetMeta, mapping: Mapping) -> dict[str, str]:
    return {
        **_collected(meta),
        "cerevla.table": "frames",
        "cerevla.source": str(meta.root.resolve()),
        "cerevla.codebase_version": meta.version,
        "cerevla.fingerprint": fingerprint(meta),
        "cerevla.mapping": json.dumps(mapping.describe(), sort_keys=True),
        "cerevla.fps": json.dumps(meta.fps),
        "cerevla.robot_type": str(meta.info.get("robot_type")),
    }


def convert(root: str | Path, out: str | Path, overrides: dict[str, str] | None = None,
            drop_nonfinite: bool = False) -> dict[str, Any]:
    """Convert the dataset at `root` into the frames table `out`; returns the summary dict."""
    started = time.perf_counter()
    out = Path(out)
    if out.is_dir():
        raise InputError(out, "is a directory; --out takes a .parquet file path")
    meta = read_meta(root)
    mapping = detect(meta, overrides)
    require(meta, mapping)
    for path in meta.data_files:  # fail before writing anything
        check_file(path, "data file")
    provenance = _provenance(meta, mapping)
    schema = frames_schema(meta, mapping).with_metadata(provenance)
    columns = list(dict.fromkeys([*INDEX_COLUMNS, *mapping.columns.values()]))
    with atomic_path(out) as tmp, pq.ParquetWriter(tmp, schema, compression="zstd") as writer:
        stream = _Stream(meta, mapping, schema, writer, drop_nonfinite)
        with tqdm(total=meta.total_frames, unit="frame", desc="convert", disable=None, leave=False) as bar:
            for path in meta.data_files:
                for batch in _read(path, columns, meta, mapping):
                    stream.feed(path, batch)
                    bar.update(batch.num_rows)
            stream.finish()
        writer.add_key_value_metadata({"cerevla.dropped_episodes": json.dumps(stream.dropped)})
    return {
        "out": str(out),
        "source": provenance["cerevla.source"],
        "codebase_version": meta.version,
        "fingerprint": provenance["cerevla.fingerprint"],
        "episodes": stream.episodes,
        "frames": stream.frames,
        "columns": schema.names,
        "mapping": mapping.describe(),
        "videos": {k: {"present": p, "expected": n} for k, (p, n) in meta.videos.items()},
        "videos_missing": [k for k, (p, n) in meta.videos.items() if p < n],
        "dropped_episodes": stream.dropped,
        "seconds": round(time.perf_counter() - started, 3),
    }
