"""`cerevla-data convert`: the real SO-101 recording, hand-built v2.1 / multi-file v3.0, and bad inputs."""

from __future__ import annotations

import importlib
import json
import subprocess
import sys
from pathlib import Path
from typing import Callable

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
from lerobot_fixtures import FIXTURE, TASKS, copy_dataset, frames, last_json, run_cli, write_v21, write_v30

# the package re-exports the function `convert`, which shadows the module's name
convert_mod = importlib.import_module("cerevla_data.lerobot_io.convert")

LENGTHS = [20, 21, 22, 23, 24]


def _convert(capsys, src: Path, out: Path, *flags: str) -> dict:
    rc, stdout, stderr = run_cli(["convert", str(src), "--out", str(out), "--json", *flags], capsys)
    assert rc == 0, stderr
    return last_json(stdout)


def _expected(lengths: list[int], drop: tuple[int, ...] = ()) -> dict[str, np.ndarray]:
    cols = frames(lengths)
    keep = ~np.isin(cols["episode_index"], drop)
    return {k: v[keep] for k, v in cols.items()}


def _check_values(table: pa.Table, lengths: list[int], drop: tuple[int, ...] = ()) -> None:
    exp = _expected(lengths, drop)
    np.testing.assert_array_equal(table["episode_index"].to_numpy(), exp["episode_index"])
    np.testing.assert_array_equal(table["frame_index"].to_numpy(), exp["frame_index"])
    np.testing.assert_array_equal(np.stack(table["state"].to_numpy(zero_copy_only=False)), exp["observation.state"])
    np.testing.assert_array_equal(np.stack(table["action"].to_numpy(zero_copy_only=False)), exp["action"])
    assert table["task"].to_pylist() == [TASKS[t] for t in exp["task_index"]]
    # success is per episode: every frame of an episode whose last frame succeeded
    np.testing.assert_array_equal(table["success"].to_numpy(), exp["episode_index"] % 2 == 1)


def test_real_so101_recording(tmp_path, capsys):
    out = tmp_path / "frames.parquet"
    summary = _convert(capsys, FIXTURE, out)
    assert (summary["episodes"], summary["frames"]) == (4, 1492)
    assert summary["mapping"]["columns"] == {"state": "observation.state", "action": "action"}
    assert summary["videos_missing"] == ["observation.images.front", "observation.images.top"]

    table = pq.read_table(out)
    schema = table.schema
    assert schema.names == ["episode_index", "frame_index", "timestamp", "task_index", "task", "state", "action"]
    assert schema.field("state").type == pa.list_(pa.float32(), 6)
    assert schema.field("timestamp").type == pa.float64()
    assert table.num_rows == 1492
    assert set(table["task"].to_pylist()) == {"Pick the orange cube and place it in the box"}
    assert pc.count_distinct(table["episode_index"]).as_py() == 4

    source = pq.read_table(FIXTURE / "data/chunk-000/file-000.parquet")
    row = 800  # inside episode 2
    assert table["state"][row].as_py() == source["observation.state"][row].as_py()
    assert table["action"][row].as_py() == source["action"][row].as_py()
    assert table["episode_index"][row].as_py() == 2 and table["frame_index"][row].as_py() == 800 - 747

    meta = schema.metadata
    assert meta[b"cerevla.codebase_version"] == b"v3.0"
    assert meta[b"cerevla.source"] == str(FIXTURE).encode()
    assert meta[b"cerevla.fingerprint"].decode() == summary["fingerprint"] and len(summary["fingerprint"]) == 64
    assert json.loads(meta[b"cerevla.mapping"])["columns"]["state"] == "observation.state"


def test_human_summary_names_mapping_and_missing_videos(tmp_path, capsys):
    rc, stdout, _ = run_cli(["convert", str(FIXTURE), "--out", str(tmp_path / "f.parquet")], capsys)
    assert rc == 0
    assert "4 episodes, 1492 frames" in stdout
    assert "state <- observation.state" in stdout
    assert "missing: observation.images.front" in stdout


def test_v21_multi_chunk(tmp_path, capsys):
    src = write_v21(tmp_path / "v21", LENGTHS, chunks_size=2)  # chunk-000, -001, -002
    (src / "videos/chunk-000/observation.images.wrist").mkdir(parents=True)
    (src / "videos/chunk-000/observation.images.wrist/episode_000000.mp4").write_bytes(b"")
    summary = _convert(capsys, src, tmp_path / "f.parquet")
    assert summary["codebase_version"] == "v2.1"
    assert (summary["episodes"], summary["frames"]) == (5, sum(LENGTHS))
    assert summary["videos"] == {"observation.images.wrist": {"present": 1, "expected": 5}}
    table = pq.read_table(tmp_path / "f.parquet")
    assert table.schema.field("action").type == pa.list_(pa.float32(), 6)
    _check_values(table, LENGTHS)


def test_v30_multi_file_multi_chunk(tmp_path, capsys):
    src = write_v30(tmp_path / "v30", LENGTHS, n_files=3, files_per_chunk=2)
    assert len(list(src.glob("data/chunk-*/file-*.parquet"))) == 3
    assert len(list(src.glob("data/chunk-*"))) == 2
    summary = _convert(capsys, src, tmp_path / "f.parquet")
    assert summary["frames"] == sum(LENGTHS)
    assert summary["mapping"]["columns"]["success"] == "next.success"
    _check_values(pq.read_table(tmp_path / "f.parquet"), LENGTHS)


def test_small_batches_give_the_same_table(tmp_path, capsys, monkeypatch):
    """Episodes cut across record batches and row groups are reassembled exactly."""
    src = write_v30(tmp_path / "v30", LENGTHS, n_files=2, row_group_rows=9)
    _convert(capsys, src, tmp_path / "big.parquet")
    monkeypatch.setattr(convert_mod, "BATCH_ROWS", 7)
    _convert(capsys, src, tmp_path / "small.parquet")
    small = pq.read_table(tmp_path / "small.parquet")
    assert small.equals(pq.read_table(tmp_path / "big.parquet"))
    assert pq.ParquetFile(tmp_path / "small.parquet").metadata.num_row_groups > 1
    _check_values(small, LENGTHS)


def _rename_state(src: Path) -> None:
    info = json.loads((src / "meta/info.json").read_text())
    info["features"]["observation.joints"] = info["features"].pop("observation.state")
    (src / "meta/info.json").write_text(json.dumps(info))
    path = src / "data/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    pq.write_table(table.rename_columns(["observation.joints" if n == "observation.state" else n
                                         for n in table.column_names]), path)


def test_map_override(tmp_path, capsys):
    src = write_v30(tmp_path / "v30", LENGTHS)
    _rename_state(src)
    out = tmp_path / "f.parquet"
    rc, _, stderr = run_cli(["convert", str(src), "--out", str(out)], capsys)
    assert rc == 2 and "pass --map state=FEATURE" in stderr and "observation.joints" in stderr
    summary = _convert(capsys, src, out, "--map", "state=observation.joints", "--map", "action_nominal=action")
    assert summary["mapping"]["source"] == {"state": "--map", "action": "auto", "action_nominal": "--map",
                                            "success": "auto"}
    table = pq.read_table(out)
    _check_values(table, LENGTHS)
    assert table["action_nominal"].equals(table["action"])


def test_drop_nonfinite(tmp_path, capsys):
    src = write_v30(tmp_path / "v30", LENGTHS)
    _poke_state(src, row=LENGTHS[0] + 3, value=np.inf)
    summary = _convert(capsys, src, tmp_path / "f.parquet", "--drop_nonfinite")
    assert summary["episodes"] == 4
    assert summary["dropped_episodes"] == [{"episode_index": 1, "frame_index": 3,
                                            "file": "data/chunk-000/file-000.parquet"}]
    table = pq.read_table(tmp_path / "f.parquet")
    _check_values(table, LENGTHS, drop=(1,))
    # known only at the end, so it is in the file's key-value metadata (with the rest), not the Arrow schema
    kv = pq.read_metadata(tmp_path / "f.parquet").metadata
    assert json.loads(kv[b"cerevla.dropped_episodes"])[0]["episode_index"] == 1
    assert kv[b"cerevla.codebase_version"] == b"v3.0"


def test_subprocess_entry_point(tmp_path):
    out = tmp_path / "f.parquet"
    cmd = [sys.executable, "-m", "cerevla_data.cli", "convert", str(FIXTURE), "--out", str(out), "--json"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout.strip().splitlines()[-1])["frames"] == 1492
    bad = subprocess.run([*cmd[:4], str(tmp_path), "--out", str(tmp_path / "g.parquet")],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2
    assert bad.stderr.strip() == f"cerevla-data: error: {tmp_path}/meta/info.json: missing info.json " \
                                 "(is this a LeRobot dataset directory?)"


def test_lerobot_io_imports_no_torch():
    code = ("import sys, cerevla_data.cli.convert, cerevla_data.cli.info; "
            "assert not {'torch', 'lerobot'} & set(sys.modules), 'heavy import'")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


# -- bad input: exit 2, one line naming the file, and the old output left alone ----------------------

def _poke_state(src: Path, row: int, value: float, path: str = "data/chunk-000/file-000.parquet") -> None:
    table = pq.read_table(src / path)
    state = np.stack(table["observation.state"].to_numpy(zero_copy_only=False))
    state[row, 2] = value
    column = pa.FixedSizeListArray.from_arrays(pa.array(state.reshape(-1)), state.shape[1])
    pq.write_table(table.set_column(table.schema.get_field_index("observation.state"), "observation.state", column),
                   src / path)


def _edit_info(src: Path, edit: Callable[[dict], None]) -> None:
    info = json.loads((src / "meta/info.json").read_text())
    edit(info)
    (src / "meta/info.json").write_text(json.dumps(info))


def _rewrite(src: Path, path: str, edit: Callable[[pa.Table], pa.Table]) -> None:
    pq.write_table(edit(pq.read_table(src / path)), src / path)


def _overwrite(path: Path, offset: int, n: int) -> None:
    """Garbage in the middle of a file whose footer is intact."""
    data = bytearray(path.read_bytes())
    data[offset:offset + n] = b"\x13" * n
    path.write_bytes(bytes(data))


def _swap_rows(t: pa.Table, i: int, j: int) -> pa.Table:
    order = np.arange(t.num_rows)
    order[[i, j]] = order[[j, i]]
    return t.take(order)


def _ragged_v21(src: Path) -> None:
    path = src / "data/chunk-000/episode_000001.parquet"
    table = pq.read_table(path)
    rows = table["action"].to_pylist()
    rows[4] = rows[4][:5]
    pq.write_table(table.set_column(table.schema.get_field_index("action"), "action",
                                    pa.array(rows, pa.list_(pa.float32()))), path)


E0 = LENGTHS[0]
DATA = "data/chunk-000/file-000.parquet"
# case -> (layout, break it, file named in the message, words in the message)
BAD_INPUTS: dict[str, tuple[str, Callable[[Path], None], str, str]] = {
    "missing_info": ("v30", lambda s: (s / "meta/info.json").unlink(), "meta/info.json", "missing"),
    "unknown_version": ("v30", lambda s: _edit_info(s, lambda i: i.update(codebase_version="v1.6")),
                        "meta/info.json", "unknown codebase_version 'v1.6'"),
    "lfs_pointer_data": ("fixture", lambda s: (s / DATA).write_text(
        "version https://git-lfs.github.com/spec/v1\noid sha256:abc\nsize 123\n"), DATA, "Git LFS pointer"),
    "lfs_pointer_tasks": ("fixture", lambda s: (s / "meta/tasks.parquet").write_text(
        "version https://git-lfs.github.com/spec/v1\n"), "meta/tasks.parquet", "Git LFS pointer"),
    "missing_data_file": ("v21", lambda s: (s / "data/chunk-000/episode_000002.parquet").unlink(),
                          "data/chunk-000/episode_000002.parquet", "missing data file"),
    "truncated": ("v30", lambda s: (s / DATA).write_bytes((s / DATA).read_bytes()[:2000]), DATA,
                  "corrupt or truncated"),
    "corrupt_page": ("fixture", lambda s: _overwrite(s / DATA, 2000, 4000), DATA, "corrupt or truncated"),
    "not_parquet": ("v30", lambda s: (s / DATA).write_bytes(b"\x00garbage" * 100), DATA, "corrupt or truncated"),
    "shape_vs_info": ("v30", lambda s: _edit_info(s, lambda i: i["features"]["observation.state"].update(shape=[7])),
                      DATA, "has 6 values per frame, but meta/info.json says shape [7]"),
    "ragged_v21": ("v21", _ragged_v21, "episode_000001.parquet", "'action' has 5 values at episode 1 frame 4"),
    "nan_state": ("v30", lambda s: _poke_state(s, E0 + 3, np.nan), DATA,
                  "non-finite state ('observation.state') at episode 1 frame 3"),
    "episode_gap": ("v30", lambda s: _rewrite(s, DATA, lambda t: t.filter(pc.not_equal(t["episode_index"], 2))),
                    DATA, "episode 2 is listed in meta/episodes but has no rows here"),
    "episode_not_in_meta": ("v30", lambda s: _rewrite(s, "meta/episodes/chunk-000/file-000.parquet",
                                                      lambda t: t.slice(0, 4)), DATA,
                            "episode 4 has rows here but is not listed in meta/episodes"),
    "length_vs_meta": ("v21", lambda s: (s / "meta/episodes.jsonl").write_text(
        (s / "meta/episodes.jsonl").read_text().replace('"length": 20', '"length": 19')),
        "episode_000000.parquet", "episode 0 has 20 frames, meta/episodes.jsonl says 19"),
    "frames_out_of_order": ("v30", lambda s: _rewrite(s, DATA, lambda t: _swap_rows(t, E0 + 5, E0 + 6)), DATA,
                            "frames out of order in episode 1: frame_index 6 follows 4"),
    "episode_restarts_late": ("v30", lambda s: _rewrite(s, DATA, lambda t: t.slice(1)), DATA,
                              "episode 0 starts at frame_index 1, expected 0"),
    "no_state_feature": ("v30", lambda s: _edit_info(s, lambda i: i["features"].pop("observation.state")),
                         "meta/info.json", "no state feature (tried observation.state, state"),
    "column_missing_in_data": ("v30", lambda s: _rewrite(s, DATA, lambda t: t.drop_columns(["action"])), DATA,
                               "column 'action' missing"),
    "unknown_task": ("v30", lambda s: _rewrite(s, "meta/tasks.parquet", lambda t: t.slice(0, 1)),
                     "meta/tasks.parquet", "task_index 1 (episode 1 frame 0 in data/chunk-000/file-000.parquet)"),
}


@pytest.mark.parametrize("case", BAD_INPUTS)
def test_bad_input(case, tmp_path, capsys):
    layout, breaker, named, words = BAD_INPUTS[case]
    src = tmp_path / "ds"
    if layout == "fixture":
        copy_dataset(FIXTURE, src)
    elif layout == "v21":
        write_v21(src, LENGTHS)
    else:
        write_v30(src, LENGTHS)
    breaker(src)
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    out = out_dir / "frames.parquet"
    out.write_bytes(b"previous table")
    rc, _, stderr = run_cli(["convert", str(src), "--out", str(out), "--json"], capsys)
    assert rc == 2
    line = stderr.strip()
    assert "\n" not in line and line.startswith("cerevla-data: error: ")
    assert f"{src}/{named}" in line if named.startswith(("meta", "data")) else named in line
    assert words in line
    assert out.read_bytes() == b"previous table"
    assert [p.name for p in out_dir.iterdir()] == ["frames.parquet"]  # no temp file left behind


def test_bad_input_creates_no_file(tmp_path, capsys):
    src = write_v30(tmp_path / "ds", LENGTHS)
    _poke_state(src, 3, np.nan)
    rc, _, _ = run_cli(["convert", str(src), "--out", str(tmp_path / "out/frames.parquet")], capsys)
    assert rc == 2
    assert list((tmp_path / "out").iterdir()) == []


def test_bad_map_flag(tmp_path, capsys):
    rc, _, stderr = run_cli(["convert", str(FIXTURE), "--out", str(tmp_path / "f.parquet"), "--map", "state"], capsys)
    assert rc == 2 and "expected COLUMN=FEATURE" in stderr
