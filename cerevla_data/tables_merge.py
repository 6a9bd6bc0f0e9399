"""Frames tables of one robot, or labels tables of one contract -> one table (`cerevla-data merge`).

FRR learns from every tick the expert labelled, whatever drove the robot there: the nominal's own
episodes, then episodes under an earlier FRR (dataset aggregation: on a delta-action robot a
correction repeated every tick moves the robot where the nominal's episodes never go, so the
expert has to be asked there too), and a suite's FRR from every task's episodes. A suite's H5 and
thresholds likewise learn from every task's labelled anchors, so labels tables merge too.

Episodes are renumbered in input order (each table's own order kept), `task_index` is remapped onto
the union of the task strings in order of first appearance, every other column is carried as
written, and the metadata says what was merged (each input's path, fingerprint, mode and episode
offset). Labels must agree on what H5's feature contract checks (H1, K, eps, perception, the
episode time limit); their provenance becomes one: the tasks, the union of the episode seeds, and
a fingerprint of the frames they came from.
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
from cerevla_data.labels.provenance import features_made_with
from cerevla_data.seeds import expand, ranges
from cerevla_data.tables_io import table_metadata

SAME = ("table", "robot_type", "fps")  # metadata every frames input must share with the first


def _kind(path: Path, meta: dict[str, str], columns: list[str]) -> str:
    if meta.get("table") == "frames":
        return "frames"
    if "provenance" in meta and "label" in columns:
        return "labels"
    raise InputError(path, f"is not a frames table (cerevla.table: {meta.get('table')!r}) nor a labels table; merge takes "
                           "the frames tables of `cerevla-data convert` or the labels tables of `cerevla-data label`")


def _provenance(path: Path, meta: dict[str, str]) -> dict[str, Any]:
    try:
        return json.loads(meta["provenance"])
    except ValueError:
        raise InputError(path, "unreadable cerevla.provenance metadata") from None


def _contract(prov: dict[str, Any]) -> dict[str, Any]:
    """What an H5 fitted on these labels checks at run time, and the robot they were made on."""
    return {**features_made_with(prov), "robot_type": prov.get("source", {}).get("cerevla.robot_type")}


def _read(path: Path) -> tuple[pa.Table, dict[str, str], str]:
    meta = table_metadata(path)
    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowException) as err:
        raise InputError(path, f"cannot read as Parquet ({type(err).__name__})") from None
    return table, meta, _kind(path, meta, table.schema.names)


def _joined(values: list[str | None]) -> str:
    """One value where all inputs agree, else the JSON list of them (in input order)."""
    return values[0] if len(set(values)) == 1 and values[0] is not None else json.dumps(values)


def _common_schema(tables: list[pa.Table]) -> pa.Schema:
    """The first table's schema, but a fixed-size list column whose size differs between the inputs
    becomes a list of the same values: a simulator's state is as long as its scene (LIBERO-10's
    scenes differ), and the rows of each task keep their own length."""
    fields = []
    for field in tables[0].schema.remove_metadata():
        types = {t.schema.field(field.name).type for t in tables if field.name in t.schema.names}
        if len(types) > 1 and all(pa.types.is_fixed_size_list(t) for t in types) \
                and len({t.value_type for t in types}) == 1:
            field = field.with_type(pa.list_(field.type.value_type))
        fields.append(field)
    return pa.schema(fields)


def _renumbered(path: Path, table: pa.Table, schema: pa.Schema, first_path: Path, offset: int,
                tasks: dict[str, int]) -> tuple[pa.Table, int]:
    """`table` cast to `schema` (the first input's, `_common_schema`), its episodes from `offset` on,
    its task_index over `tasks`."""
    if table.schema.names != schema.names:
        missing = sorted(set(schema.names) - set(table.schema.names))
        extra = sorted(set(table.schema.names) - set(schema.names))
        raise InputError(path, f"columns differ from {first_path}'s (missing {missing}, extra {extra})")
    try:
        table = table.cast(schema).replace_schema_metadata(None)
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError, pa.ArrowTypeError) as err:
        raise InputError(path, f"a column's type does not fit {first_path}'s ({type(err).__name__})") from None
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
    return table, n


def _frames_metadata(metas: list[dict[str, str]], digest: str, merged: list[dict]) -> dict[str, str]:
    out = {f"cerevla.{k}": metas[0][k] for k in (*SAME, "codebase_version") if k in metas[0]}
    out.update({
        "cerevla.perception": _joined([m.get("perception") for m in metas]),
        "cerevla.mode": "+".join(dict.fromkeys(m.get("mode") or "unknown" for m in metas)),
        "cerevla.residual": json.dumps([json.loads(m["residual"]) if "residual" in m else None for m in metas]),
        "cerevla.source": json.dumps([m.get("source") for m in metas]),
        "cerevla.mapping": _joined([m.get("mapping") for m in metas]),
        "cerevla.fingerprint": digest,
        "cerevla.merged": json.dumps(merged),
    })
    return out


def _labels_metadata(provs: list[dict[str, Any]], contract: dict[str, Any], digest: str, merged: list[dict]) -> dict[str, str]:
    first = provs[0]
    tasks = list(dict.fromkeys(p.get("config", {}).get("label", {}).get("task") for p in provs))
    seeds = [expand(p["seeds"]) if p.get("seeds") is not None else None for p in provs]
    keys = dict.fromkeys(k for p in provs for k in p.get("source", {}))
    prov = {
        "package": first.get("package"),
        "config": {**first.get("config", {}), "label": {**first.get("config", {}).get("label", {}),
                                                         "task": tasks[0] if len(tasks) == 1 else tasks}},
        "time_limit": contract["time_limit"],
        "source": {k: _joined([p.get("source", {}).get(k) for p in provs]) for k in keys},
        "seeds": None if any(s is None for s in seeds) else ranges(set().union(*seeds)),
        "frames": digest,  # a stage handed anchors of these frames refuses them, as for one table
        "merged": merged,
    }
    return {"cerevla.provenance": json.dumps(prov)}


def merge_tables(paths: list[str | Path], out: str | Path) -> dict[str, Any]:
    """Merge the frames (or labels) tables `paths` into `out` (written atomically); returns the summary dict."""
    paths, out = [Path(p) for p in paths], Path(out)
    if not paths:
        raise InputError(None, "merge takes at least one frames or labels table")
    if any(p.resolve() == out.resolve() for p in paths):
        raise InputError(out, "is one of the inputs; write the merge to a new file")
    resolved = [p.resolve() for p in paths]
    for i, p in enumerate(resolved):
        if p in resolved[:i]:
            raise InputError(paths[i], "is listed twice (its episodes would be counted twice)")
    first, first_meta, kind = _read(paths[0])
    tables, metas, provs, tasks, merged, offset = [], [], [], {}, [], 0
    contract = None
    for path in paths:
        table, meta, this = (first, first_meta, kind) if path == paths[0] else _read(path)
        if this != kind:
            raise InputError(path, f"is a {this} table, but {paths[0]} is a {kind} table")
        if kind == "frames":
            for key in SAME:
                if meta.get(key) != first_meta.get(key):
                    raise InputError(path, f"{key} is {meta.get(key)!r}, but {paths[0]} has {first_meta.get(key)!r}")
            fingerprint, entry = meta.get("fingerprint"), {"mode": meta.get("mode")}
        else:
            prov = _provenance(path, meta)
            mine = _contract(prov)
            contract = contract or mine
            for key, value in mine.items():
                if value != contract[key]:
                    raise InputError(path, f"labels made with {key}={value!r}, but {paths[0]}'s with {key}={contract[key]!r} "
                                           "(one H5 needs features made the same way)")
            provs.append(prov)
            fingerprint = prov.get("frames")
            entry = {"mode": prov.get("source", {}).get("cerevla.mode"), "task": prov.get("config", {}).get("label", {}).get("task")}
        tables.append(table)
        metas.append(meta)
        merged.append({"table": str(path), "fingerprint": fingerprint, **entry})
    schema = _common_schema(tables)
    for i, (path, entry) in enumerate(zip(paths, merged)):
        tables[i], n = _renumbered(path, tables[i], schema, paths[0], offset, tasks)
        entry.update(episodes=n, episode_offset=offset)
        offset += n
    digest = hashlib.sha256("\n".join(str(m["fingerprint"]) for m in merged).encode()).hexdigest()
    metadata = _frames_metadata(metas, digest, merged) if kind == "frames" else _labels_metadata(provs, contract, digest, merged)
    result = pa.concat_tables(tables)
    write_parquet(result, out, metadata)
    return {"out": str(out), "table": kind, "episodes": offset, "frames": result.num_rows, "tasks": list(tasks),
            "fingerprint": digest, "merged": merged}
