"""Atomic writes: the file appears whole or not at all, with the mode `open()` would give it."""

from __future__ import annotations

import os
import stat

import pyarrow as pa
import pytest

from cerevla_data.atomic import atomic_path, current_umask, write_json, write_parquet


@pytest.fixture
def umask():
    """Set the process umask for one test, restore it after."""
    previous = os.umask(0o022)
    yield lambda mask: os.umask(mask)
    os.umask(previous)


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


@pytest.mark.parametrize("mask, mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_written_files_follow_the_umask_like_open(tmp_path, umask, mask, mode):
    umask(mask)
    assert current_umask() == mask
    parquet = write_parquet(pa.table({"x": [1, 2]}), tmp_path / "t.parquet")
    js = write_json({"a": 1}, tmp_path / "t.json")
    with atomic_path(tmp_path / "t.txt") as tmp:
        tmp.write_text("hello")
    with open(tmp_path / "plain.txt", "w") as f:  # the reference: what open() gives
        f.write("x")
    assert {_mode(p) for p in (parquet, js, tmp_path / "t.txt")} == {_mode(tmp_path / "plain.txt")} == {mode}


def test_a_failed_write_leaves_the_old_file_and_no_temp(tmp_path):
    target = write_json({"v": 1}, tmp_path / "t.json")
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("killed mid-write")
    assert target.read_text().strip().endswith("}") and '"v": 1' in target.read_text()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.json"]
