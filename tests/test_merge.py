"""`cerevla-data merge`: frames tables -> one table, episodes renumbered, tasks united, inputs named."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
from lerobot_fixtures import FIXTURE, TASKS, last_json, run_cli, write_v30


def _frames(tmp_path: Path, name: str, lengths: list[int], seed: int, capsys) -> Path:
    out = tmp_path / f"{name}.parquet"
    rc, _, _ = run_cli(["convert", str(write_v30(tmp_path / name, lengths, seed=seed)), "--out", str(out)], capsys)
    assert rc == 0
    return out


def _rewrite(src: Path, dst: Path, columns: dict[str, pa.Array] | None = None, **meta: str) -> Path:
    """`src` with some columns replaced and some cerevla.* metadata changed (a table another run wrote)."""
    table = pq.read_table(src)
    for name, values in (columns or {}).items():
        table = table.set_column(table.schema.get_field_index(name), name, values)
    merged = dict(pq.read_schema(src).metadata)
    merged.update({f"cerevla.{k}".encode(): v.encode() for k, v in meta.items()})
    pq.write_table(table.replace_schema_metadata(merged), dst)
    return dst


def test_episodes_renumbered_tasks_united_columns_carried(tmp_path, capsys):
    a = _frames(tmp_path, "a", [5, 7, 6], 0, capsys)
    b = _frames(tmp_path, "b", [4, 3], 1, capsys)
    # b's tasks renamed: its task 0 is a's task 1, its task 1 is new, so b's task_index must be remapped
    renamed = {TASKS[0]: TASKS[1], TASKS[1]: "Put the orange in the bowl"}
    b_tasks = pq.read_table(b)["task"].to_pylist()
    b = _rewrite(b, tmp_path / "b2.parquet", {"task": pa.array([renamed[t] for t in b_tasks])}, mode="frr")
    out = tmp_path / "m.parquet"
    rc, stdout, _ = run_cli(["merge", str(a), str(b), "--out", str(out), "--json"], capsys)
    assert rc == 0
    summary = last_json(stdout)
    assert (summary["episodes"], summary["frames"]) == (5, 25)
    assert summary["tasks"] == [TASKS[0], TASKS[1], "Put the orange in the bowl"]

    ta, tb, tm = pq.read_table(a), pq.read_table(b), pq.read_table(out)
    assert tm.schema.names == ta.schema.names and tm.schema.remove_metadata() == ta.schema.remove_metadata()
    np.testing.assert_array_equal(tm["episode_index"].to_numpy(),
                                  np.concatenate([ta["episode_index"].to_numpy(), tb["episode_index"].to_numpy() + 3]))
    for name in set(ta.schema.names) - {"episode_index", "task_index"}:
        assert tm[name].combine_chunks().equals(pa.concat_arrays([ta[name].combine_chunks(), tb[name].combine_chunks()])), name
    index = {t: i for i, t in enumerate(summary["tasks"])}
    assert tm["task_index"].to_pylist() == [index[t] for t in tm["task"].to_pylist()]
    assert pc.min(tm["task_index"]).as_py() == 0

    meta = {k.decode(): v.decode() for k, v in pq.read_schema(out).metadata.items()}
    assert meta["cerevla.table"] == "frames" and meta["cerevla.mode"] == "unknown+frr"
    merged = json.loads(meta["cerevla.merged"])
    assert [(m["table"], m["episodes"], m["episode_offset"]) for m in merged] == [(str(a), 3, 0), (str(b), 2, 3)]
    # the same inputs give the same bytes
    again = tmp_path / "again.parquet"
    assert run_cli(["merge", str(a), str(b), "--out", str(again)], capsys)[0] == 0
    assert again.read_bytes() == out.read_bytes()


def test_vectors_of_another_length_merge_as_lists(tmp_path, capsys):
    """A simulator's state is as long as its scene (LIBERO-10's scenes differ): a fixed-size vector
    column of another size in one input merges as a list column, each row its own length."""
    a = _frames(tmp_path, "a", [5, 7], 0, capsys)
    b = _frames(tmp_path, "b", [4], 1, capsys)
    ta = pq.read_table(a)
    name = next(f.name for f in ta.schema if pa.types.is_fixed_size_list(f.type))
    size, value = ta.schema.field(name).type.list_size, ta.schema.field(name).type.value_type
    rows = pq.read_table(b).num_rows
    longer = pa.FixedSizeListArray.from_arrays(pa.array(np.arange(rows * (size + 2), dtype=np.float64)).cast(value), size + 2)
    b = _rewrite(b, tmp_path / "b2.parquet", {name: longer})
    out = tmp_path / "m.parquet"
    assert run_cli(["merge", str(a), str(b), "--out", str(out)], capsys)[0] == 0
    tm = pq.read_table(out)
    assert tm.schema.field(name).type == pa.list_(value)
    lengths = pc.list_value_length(tm[name]).to_pylist()
    assert lengths == [size] * ta.num_rows + [size + 2] * rows
    assert tm[name].to_pylist()[ta.num_rows:] == longer.to_pylist()


@pytest.mark.parametrize("problem", ["labels", "robot", "columns", "type", "self", "twice", "missing"])
def test_bad_input_is_one_line_and_writes_nothing(tmp_path, capsys, problem):
    a = _frames(tmp_path, "a", [5, 7], 0, capsys)
    out = tmp_path / "m.parquet"
    if problem == "labels":  # a table of another kind (here: no cerevla metadata at all)
        bad = tmp_path / "labels.parquet"
        pq.write_table(pa.table({"episode_index": [0], "label": [1]}), bad)
        expected = "is not a frames table"
    elif problem == "robot":
        bad = _rewrite(a, tmp_path / "panda.parquet", robot_type="panda")
        expected = "robot_type is 'panda'"
    elif problem == "columns":
        real = tmp_path / "real.parquet"
        assert run_cli(["convert", str(FIXTURE), "--out", str(real)], capsys)[0] == 0
        bad = _rewrite(real, tmp_path / "real30.parquet", robot_type=pq.read_schema(a).metadata[b"cerevla.robot_type"].decode(),
                       fps=pq.read_schema(a).metadata[b"cerevla.fps"].decode())
        expected = "columns differ"
    elif problem == "type":  # a column of another type: text where the first has numbers
        rows = pq.read_table(a).num_rows
        bad = _rewrite(a, tmp_path / "text.parquet", {"timestamp": pa.array(["late"] * rows)})
        expected = "a column's type does not fit"
    elif problem == "self":
        bad, out = a, a
        expected = "is one of the inputs"
    elif problem == "twice":
        bad = a
        expected = "is listed twice"
    else:
        bad = tmp_path / "nowhere.parquet"
        expected = "nowhere.parquet"
    before = a.read_bytes()
    rc, _, stderr = run_cli(["merge", str(a), str(bad), "--out", str(out)], capsys)
    assert rc == 2
    assert len(stderr.strip().splitlines()) == 1 and expected in stderr, stderr
    assert a.read_bytes() == before
    assert problem == "self" or not out.exists()
