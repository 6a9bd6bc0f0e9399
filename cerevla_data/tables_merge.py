"""Frames tables of one robot -> one table (`cerevla-data merge`).

FRR learns from every tick the expert labelled, whatever drove the robot there: the nominal's own
episodes, then episodes under an earlier FRR (dataset aggregation: on a delta-action robot a
correction repeated every tick moves the robot where the nominal's episodes never go, so the
expert has to be asked there too), and a suite's FRR from every task's episodes. Episodes are
renumbered in input order (each table's own order kept), `task_index` is remapped onto the union
of the task strings in order of first appearance, every other column is carried as written, and
the metadata says what was merged (each input's path, fingerprint, mode and episode offset).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq

from cerevla_data.atomic import write_parquet
from cerevla_data.errors import InputError
from cerevla_data.tables_io import table_metadata

SAME = ("table", "robot_type", "fps")  # metadata every input must share with the first


def _read(path: Path) -> tuple[pa.Table, dict[str, str]]:
    meta = table_metadata(path)
    if meta.get("table") != "frames":
        raise InputError(path, f"is not a frames table (cerevla.table: {meta.get('table')!r}); merge takes "
                               "the frames tables of `cerevla-data convert`")
    try:
        return pq.read_table(path), meta
    except (OSError, pa.ArrowException) as err:
        raise InputError(path, f"cannot read as Parquet ({type(err).__name__})") from None


def _joined(values: list[str | None]) -> str:
    """One value where all inputs agree, else the JSON list of them (in input order)."""
    return values[0] if len(set(values)) == 1 and values[0] is not None else json.dumps(values)


def merge_frames(paths: list[str | Path], out: str | Path) -> dict[str, Any]:
    """Merge the frames tables `paths` into `out` (written atomically); returns the summary dict."""
    paths, out = [Path(p) for p in paths], Path(out)
    if not paths:
        raise InputError(None, "merge takes at least one frames table")
    if any(p.resolve() == out.resolve() for p in paths):
        raise InputError(out, "is one of the inputs; write the merge to a new file")
    resolved = [p.resolve() for p in paths]
    for i, p in enumerate(resolved):
        if p in resolved[:i]:
            raise InputError(paths[i], "is listed twice (its episodes would be counted twice)")
    first, first_meta = _read(paths[0])
    tables, metas, tasks, merged, offset = [], [], {}, [], 0
    for path in paths:
        table, meta = (first, first_meta) if path == paths[0] else _read(path)
        for key in SAME:
            if meta.get(key) != first_meta.get(key):
                raise InputError(path, f"{key} is {meta.get(key)!r}, but {paths[0]} has {first_meta.get(key)!r}")
        if table.schema.names != first.schema.names:
            missing = sorted(set(first.schema.names) - set(table.schema.names))
            extra = sorted(set(table.schema.names) - set(first.schema.names))
            raise InputError(path, f"columns differ from {paths[0]}'s (missing {missing}, extra {extra})")
        try:
            table = table.cast(first.schema.remove_metadata()).replace_schema_metadata(None)
        except (pa.ArrowInvalid, pa.ArrowNotImplementedError) as err:
            raise InputError(path, f"a column's type does not fit {paths[0]}'s ({type(err).__name__})") from None
        index = pl.from_arrow(table.select([c for c in ("episode_index", "task_index", "task") if c in table.schema.names]))
        episodes = index.get_column("episode_index").rank("dense").cast(pl.Int64) - 1
        n = int(episodes.max() + 1) if len(episodes) else 0
        table = table.set_column(table.schema.get_field_index("episode_index"), "episode_index",
                                 pa.array((episodes + offset).to_numpy()).cast(table.schema.field("episode_index").type))
        if "task" in index.columns:  # one task_index per task string over all inputs
            for name in index.sort("task_index").get_column("task").unique(maintain_order=True):
                tasks.setdefault(name, len(tasks))
            remapped = index.get_column("task").replace_strict(tasks, return_dtype=pl.Int64)
            table = table.set_column(table.schema.get_field_index("task_index"), "task_index",
                                     pa.array(remapped.to_numpy()).cast(table.schema.field("task_index").type))
        merged.append({"table": str(path), "fingerprint": meta.get("fingerprint"), "mode": meta.get("mode"),
                       "episodes": n, "episode_offset": offset})
        tables.append(table)
        metas.append(meta)
        offset += n
    digest = hashlib.sha256("\n".join(str(m["fingerprint"]) for m in merged).encode()).hexdigest()
    metadata = {f"cerevla.{k}": first_meta[k] for k in (*SAME, "codebase_version") if k in first_meta}
    metadata.update({
        "cerevla.perception": _joined([m.get("perception") for m in metas]),
        "cerevla.mode": "+".join(dict.fromkeys(m.get("mode") or "unknown" for m in metas)),
        "cerevla.residual": json.dumps([json.loads(m["residual"]) if "residual" in m else None for m in metas]),
        "cerevla.source": json.dumps([m.get("source") for m in metas]),
        "cerevla.mapping": _joined([m.get("mapping") for m in metas]),
        "cerevla.fingerprint": digest,
        "cerevla.merged": json.dumps(merged),
    })
    result = pa.concat_tables(tables)
    write_parquet(result, out, metadata)
    return {"out": str(out), "episodes": offset, "frames": result.num_rows, "tasks": list(tasks),
            "fingerprint": digest, "merged": merged}
