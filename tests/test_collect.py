"""`cerevla-data collect`: twin episodes -> a LeRobot v3.0 dataset that LeRobot and `convert` both read.

Seeds 1 and 2 were picked to give one failure (the full 600 ticks) and one success under `frr`; the
expected outcomes come from running the same seeds through `cerevla_data.rollout.runner.Runner`.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from lerobot_fixtures import last_json, run_cli

from cerevla_data.cli import main
from cerevla_data.collect import SIDECAR
from cerevla_data.collect.writer import _lerobot_dataset
from cerevla_data.errors import InputError
from cerevla_data.rollout.runner import Runner
from cerevla_data.sim.twin import Twin
from cerevla_data.tables import FEATURE_CANDIDATES

SEED, EPISODES, MODE = 1, 2, "frr"


def _collect(out: Path, *extra: str, episodes: int = EPISODES) -> dict:
    argv = ["collect", "--mode", MODE, "--residual.type=noisy_expert", "--perception.source", "truth", "--episodes", str(episodes), "--seed", str(SEED),
            "--out", str(out), "--json"]
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        assert main([*argv, *extra]) == 0
    return last_json(stdout.getvalue())


def _data(root: Path) -> pa.Table:
    return pa.concat_tables(pq.read_table(f) for f in sorted(root.glob("data/chunk-*/file-*.parquet")))


def _episode(table: pa.Table, episode: int, column: str) -> np.ndarray:
    rows = table.filter(pa.compute.equal(table["episode_index"], episode))
    return np.stack(rows[column].to_numpy(zero_copy_only=False))


@pytest.fixture(scope="module")
def expected_success() -> list[bool]:
    """Each episode's outcome from the reference runner on the same seed."""
    runner = Runner(Twin(), "noisy_expert")
    outcomes = [runner.run(SEED + i, MODE).success for i in range(EPISODES)]
    assert set(outcomes) == {False, True}, "the seeds should cover both outcomes"
    return outcomes


@pytest.fixture(scope="module")
def collected(tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("collect") / "so101_frr"
    return out, _collect(out)


@pytest.mark.slow
def test_summary_and_sidecar(collected, expected_success):
    out, summary = collected
    meta = json.loads((out / SIDECAR).read_text())
    assert [e["success"] for e in meta["episodes"]] == expected_success
    assert [e["seed"] for e in meta["episodes"]] == [SEED, SEED + 1]
    assert summary["episodes"] == EPISODES and summary["success_rate"] == np.mean(expected_success)
    assert summary["frames"] == sum(e["frames"] for e in meta["episodes"]) == _data(out).num_rows
    assert meta["residual"]["source"] == "noisy_expert" and meta["residual"]["stand_in"] is True and meta["mode"] == MODE


@pytest.mark.slow
def test_lerobot_reads_it_back(collected, expected_success):
    import torch

    out, summary = collected
    repo_id = json.loads((out / SIDECAR).read_text())["repo_id"]
    ds = _lerobot_dataset()(repo_id, root=out, video_backend="pyav")
    assert len(ds) == summary["frames"] and ds.num_episodes == EPISODES
    table = _data(out)
    row = summary["frames"] - 1  # the last frame of the last episode
    item = ds[row]
    np.testing.assert_array_equal(item["action"].numpy(), table["action"][row].values.to_numpy())
    assert bool(item["next.success"]) == expected_success[-1] and item["task"] == "Grab the orange to basket" and int(item["seed"]) == SEED + 1
    # LeRobot keeps float64 in its Arrow table, but __getitem__ builds tensors with torch.tensor(list of
    # floats), i.e. float32: exact sim_state must be read with pyarrow (or `convert`), not through torch.
    stored = ds.hf_dataset.data.column("sim_state")
    assert stored.type.value_type == pa.float64() and stored.equals(table["sim_state"])
    assert item["sim_state"].dtype == torch.float32


@pytest.mark.slow
def test_convert_maps_every_column(collected, expected_success, tmp_path, capsys):
    out, summary = collected
    frames = tmp_path / "frames.parquet"
    rc, stdout, stderr = run_cli(["convert", str(out), "--out", str(frames), "--json"], capsys)
    assert rc == 0, stderr
    # closure_error is recorded by backends with articulated objects (LIBERO), not by the twin.
    assert set(last_json(stdout)["mapping"]["columns"]) == set(FEATURE_CANDIDATES) - {"closure_error"}
    table = pq.read_table(frames)
    assert table.num_rows == summary["frames"]
    assert table.schema.field("sim_state").type == pa.list_(pa.float64(), Twin().physics.state_size)
    success = table.group_by("episode_index").aggregate([("success", "all")]).sort_by("episode_index")
    assert success["success_all"].to_pylist() == expected_success
    # the table names its stand-ins, so the labels and the H5 fitted on them do too
    meta = table.schema.metadata
    assert json.loads(meta[b"cerevla.residual"]) == {"source": "noisy_expert", "stand_in": True}
    assert meta[b"cerevla.perception"] == b"truth" and meta[b"cerevla.mode"] == MODE.encode()


@pytest.mark.slow
def test_sim_state_is_exact(collected):
    """Recorded sim_state is the log's float64 bit for bit, and recorded actions replay it exactly."""
    out, _ = collected
    table = _data(out)
    twin = Twin()
    log = Runner(twin, "noisy_expert").run(SEED + 1, MODE, record=True).log.arrays()
    sim_state = _episode(table, 1, "sim_state")
    assert sim_state.dtype == np.float64 and np.array_equal(sim_state, log["sim_state"])
    for episode in range(EPISODES):
        sim_state, action = _episode(table, episode, "sim_state"), _episode(table, episode, "action")
        for t in range(len(action) - 1):
            twin.physics.set_state(sim_state[t])
            twin.step(action[t])
            assert np.array_equal(twin.physics.get_state(), sim_state[t + 1]), (episode, t)


@pytest.mark.slow
def test_deterministic_and_resumable(collected, tmp_path):
    out, _ = collected
    again = tmp_path / "again"
    _collect(again, episodes=1)
    reference = _data(out)
    first = json.loads((out / SIDECAR).read_text())["episodes"][0]["frames"]
    assert _data(again).equals(reference.slice(0, first))
    resumed = _collect(again, "--resume")
    assert (resumed["episodes"], resumed["new_episodes"]) == (EPISODES, 1)
    assert len(list(again.glob("data/chunk-*/file-*.parquet"))) == 2  # resume appends a file, never rewrites
    assert _data(again).equals(reference)
    assert json.loads((again / SIDECAR).read_text()) == json.loads((out / SIDECAR).read_text()) | {"repo_id": "cerevla/again"}


@pytest.mark.slow
def test_a_process_pool_writes_the_same_dataset(collected, tmp_path):
    """Episodes run on two spawned workers come back in any order and are written in seed order."""
    out, summary = collected
    pooled = _collect(tmp_path / "pooled", "--workers", "2")
    assert _data(tmp_path / "pooled").equals(_data(out))
    assert json.loads((tmp_path / "pooled" / SIDECAR).read_text()) == \
        json.loads((out / SIDECAR).read_text()) | {"repo_id": "cerevla/pooled"}
    assert pooled["successes"] == summary["successes"] and pooled["retried"] == []


@pytest.mark.slow
def test_resume_cleans_up_after_a_kill(collected, tmp_path):
    out, summary = collected
    # A kill between the two renames of a commit leaves only the previous dataset, under `.NAME.old`,
    # and the killed batch's staging dir.
    shutil.copytree(out, tmp_path / ".ds.old")
    (tmp_path / ".ds.k1ll3d.partial/dataset").mkdir(parents=True)
    resumed = _collect(tmp_path / "ds", "--resume")
    assert (resumed["episodes"], resumed["new_episodes"], resumed["frames"]) == (EPISODES, 0, summary["frames"])
    assert os.listdir(tmp_path) == ["ds"]


@pytest.mark.parametrize("argv, problem", [
    (["--mode", "teleop"], "unknown --mode 'teleop'"),
    (["--mode", "frr", "--task", "libero_10"], "unknown --task 'libero_10'"),
    (["--mode", "frr", "--residual.type=noisy_expert", "--episodes", "0"], "must be >= 1"),
    (["--mode", "frr"], "needs a residual"),  # the stand-in only ever runs by name
    (["--mode", "vla_corrector"], "unknown --mode 'vla_corrector'"),  # the peers' runs are evaluations
    (["--mode", "cerevla", "--residual.type=noisy_expert"], "needs --h5"),  # a governed collection needs its H5
    (["--mode", "frr", "--residual.type=frr", "--residual.path=/nonexistent"], "no such FRR checkpoint folder"),
])
def test_bad_arguments_are_one_line(argv, problem, tmp_path, capsys):
    rc, _, stderr = run_cli(["collect", "--episodes", "1", "--out", str(tmp_path / "ds"), *argv], capsys)
    assert rc == 2 and problem in stderr and len(stderr.strip().splitlines()) == 1


def test_existing_dir_is_refused(tmp_path, capsys):
    (tmp_path / "ds").mkdir()
    (tmp_path / "ds/notes.txt").write_text("mine")
    base = ["collect", "--mode", "base", "--episodes", "1", "--out", str(tmp_path / "ds")]
    rc, _, stderr = run_cli(base, capsys)
    assert rc == 2 and "--resume" in stderr and len(stderr.strip().splitlines()) == 1
    rc, _, stderr = run_cli([*base, "--resume"], capsys)
    assert rc == 2 and "not a finalized" in stderr and len(stderr.strip().splitlines()) == 1
    assert os.listdir(tmp_path) == ["ds"]  # nothing staged or left behind


@pytest.mark.slow
def test_resume_refuses_another_mode(collected, capsys):
    out, _ = collected
    rc, _, stderr = run_cli(["collect", "--mode", "base", "--episodes", "3", "--seed", str(SEED), "--out", str(out),
                             "--resume"], capsys)
    assert rc == 2 and "mode='frr'" in stderr and len(stderr.strip().splitlines()) == 1


def test_missing_lerobot_is_one_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "lerobot.datasets", None)
    with pytest.raises(InputError, match=r"pip install -e \.\[deploy\]"):
        _lerobot_dataset()


def test_core_imports_without_lerobot():
    code = "import sys, cerevla_data.cli, cerevla_data.collect; assert not {'lerobot', 'torch'} & set(sys.modules)"
    subprocess.run([sys.executable, "-c", code], check=True)
