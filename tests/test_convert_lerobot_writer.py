"""Convert datasets written by LeRobot's own recorder API (v3.0), split over several files and chunks.

lerobot is a test dependency here on purpose (it is installed in CI): this is the format users bring.
"""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from lerobot.datasets import LeRobotDataset
from lerobot_fixtures import last_json, run_cli

LENGTHS = [9, 12, 10, 11, 8]
TASKS = ("Grab the orange to basket", "Put the orange back")


def _vec(dim: int, dtype: str = "float32") -> dict:
    return {"dtype": dtype, "shape": (dim,), "names": None}


FEATURES = {
    "observation.state": _vec(6),
    "action": _vec(6),
    "action_nominal": _vec(6),
    "alpha": _vec(1),
    "plan_age": _vec(1, "int64"),
    "sim_state": _vec(13, "float64"),
    "next.success": _vec(1, "bool"),
    "observation.extra": _vec(2),
    "observation.images.wrist": {"dtype": "image", "shape": (8, 8, 3), "names": ["height", "width", "channels"]},
}


def _frame(ep: int, i: int, rng: np.random.Generator) -> dict:
    return {
        "observation.state": rng.standard_normal(6).astype(np.float32),
        "action": rng.standard_normal(6).astype(np.float32),
        "action_nominal": rng.standard_normal(6).astype(np.float32),
        "alpha": np.array([i / 10], np.float32),
        "plan_age": np.array([i % 5]),
        "sim_state": rng.standard_normal(13),
        "next.success": np.array([ep == 3 and i == LENGTHS[ep] - 1]),
        "observation.extra": np.zeros(2, np.float32),
        "observation.images.wrist": np.zeros((8, 8, 3), np.uint8),
        "task": TASKS[ep % 2],
    }


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> tuple:
    root = tmp_path_factory.mktemp("lerobot") / "so101_sim"
    ds = LeRobotDataset.create("cerevla/so101_sim", fps=30, features=FEATURES, root=root, robot_type="so101_follower",
                               use_videos=False)
    # One episode per data file and two files per chunk folder: several files and chunks from a small dataset.
    ds.meta.update_chunk_settings(chunks_size=2, data_files_size_in_mb=1e-6)
    rng = np.random.default_rng(7)
    fed = []
    for ep, n in enumerate(LENGTHS):
        for i in range(n):
            frame = _frame(ep, i, rng)
            fed.append(dict(frame))  # add_frame pops "task"
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    return root, fed


def test_lerobot_written_dataset(recorded, tmp_path, capsys):
    root, fed = recorded
    assert len(list(root.glob("data/chunk-*/file-*.parquet"))) == 5 and len(list(root.glob("data/chunk-*"))) == 3
    out = tmp_path / "frames.parquet"
    rc, stdout, stderr = run_cli(["convert", str(root), "--out", str(out), "--json"], capsys)
    assert rc == 0, stderr
    summary = last_json(stdout)
    assert (summary["episodes"], summary["frames"]) == (5, sum(LENGTHS))
    assert summary["mapping"]["columns"] == {
        "state": "observation.state", "action": "action", "action_nominal": "action_nominal", "alpha": "alpha",
        "plan_age": "plan_age", "sim_state": "sim_state", "success": "next.success"}
    assert summary["mapping"]["ignored"] == ["observation.extra", "observation.images.wrist"]

    table = pq.read_table(out)
    schema = table.schema
    assert schema.field("sim_state").type == pa.list_(pa.float64(), 13)
    assert schema.field("plan_age").type == pa.int32() and schema.field("alpha").type == pa.float32()
    for column, feature in (("state", "observation.state"), ("action", "action"), ("sim_state", "sim_state")):
        np.testing.assert_array_equal(np.stack(table[column].to_numpy(zero_copy_only=False)),
                                      np.stack([f[feature] for f in fed]))
    np.testing.assert_array_equal(table["alpha"].to_numpy(), np.concatenate([f["alpha"] for f in fed]))
    ep = table["episode_index"].to_numpy()
    np.testing.assert_array_equal(ep, np.repeat(np.arange(len(LENGTHS)), LENGTHS))
    np.testing.assert_array_equal(table["success"].to_numpy(), ep == 3)
    assert table["task"].to_pylist() == [f["task"] for f in fed]
    assert json.loads(schema.metadata[b"cerevla.mapping"])["columns"]["sim_state"] == "sim_state"

    # LeRobot's own reader agrees on what the dataset holds.
    reread = LeRobotDataset("cerevla/so101_sim", root=root)
    assert reread.num_frames == table.num_rows and reread.num_episodes == 5


def test_lerobot_written_dataset_info(recorded, capsys):
    root, _ = recorded
    info = last_json(run_cli(["info", str(root), "--json"], capsys)[1])
    assert (info["codebase_version"], info["episodes"], info["data_files"]) == ("v3.0", 5, 5)
    assert [t["task"] for t in info["tasks"]] == list(TASKS)
    assert info["features"]["sim_state"] == {"dtype": "float64", "shape": [13]}
