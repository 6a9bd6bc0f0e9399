"""`cerevla-data label` end to end: table contract, determinism across threads/workers/executors,
resume after kill -9, audit, and the messages for inputs it cannot label."""

from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import polars as pl
import pyarrow.parquet as pq
import pytest

from cerevla_data.atomic import current_umask
from cerevla_data.cli import main
from cerevla_data.rollout.frames import frames_from_runs
from cerevla_data.sim.twin import Twin
from cerevla_data.tables import FEATURE_NAMES, LABEL_KEYS

FIXTURE = Path(__file__).resolve().parents[1].parent / "shared/fixtures/lerobot/so101_orange_record_v30"


@pytest.fixture(scope="module")
def frames_path(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("frames") / "frames.parquet"
    frames_from_runs(Twin(), [0, 1, 2, 3], max_ticks=160).write_parquet(path)
    return path


def _run(src, out, *extra, capsys=None) -> dict:
    assert main(["label", str(src), "--out", str(out), "--json", *extra]) == 0
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_labels_table_contract_and_audit(frames_path, tmp_path, capsys):
    out = tmp_path / "labels.parquet"
    s = _run(frames_path, out, "--workers", "1", "--audit", "6", capsys=capsys)
    assert stat.S_IMODE(out.stat().st_mode) == 0o666 & ~current_umask()  # as open() would make it
    table = pl.read_parquet(out)
    assert table.columns == [*LABEL_KEYS, *FEATURE_NAMES]
    assert s["anchors"] == table.height > 100
    assert set(table["label"].unique()) == {-1, 0, 1}  # all three classes, neutral rows kept
    assert s["audit"] == {"anchors": 6, "max_abs_diff": 0.0, "exact": True}
    assert not (tmp_path / "labels.parquet.work").exists()
    meta = json.loads(pq.read_schema(out).metadata[b"cerevla.provenance"])
    assert meta["config"]["label"]["k"] == 5 and meta["config"]["h1"] == "geometric"
    # stage is the one recorded at the anchor tick
    frames = pl.read_parquet(frames_path).select("episode_index", "frame_index", pl.col("stage").alias("recorded"))
    joined = table.join(frames, on=["episode_index", "frame_index"])
    assert (joined["stage"] == joined["recorded"]).all()


def test_output_is_byte_identical_for_1_or_2_threads_and_2_worker_processes(frames_path, tmp_path, capsys):
    runs = {"t1": ["--threads", "1"], "t2": ["--threads", "2"], "w2": ["--workers", "2", "--threads", "1"]}
    outs = {}
    for name, flags in runs.items():
        s = _run(frames_path, tmp_path / f"{name}.parquet", *flags, capsys=capsys)
        assert (s["threads"], s["workers"], s["kernel"]) == (int(flags[-1]), 2 if name == "w2" else 1, "rollout")
        assert s["anchors_per_s"] > 0
        outs[name] = (tmp_path / f"{name}.parquet").read_bytes()
    assert outs["t1"] == outs["t2"] == outs["w2"]


@pytest.mark.slow
def test_ray_executor_gives_the_same_bytes(frames_path, tmp_path, capsys):
    import ray  # a declared test dependency: no skip

    local, viaray = tmp_path / "local.parquet", tmp_path / "ray.parquet"
    _run(frames_path, local, "--workers", "1", capsys=capsys)
    try:
        _run(frames_path, viaray, "--executor", "ray", "--workers", "2", capsys=capsys)
    finally:
        ray.shutdown()
    assert local.read_bytes() == viaray.read_bytes()


@pytest.mark.slow
def test_resume_after_kill_9_equals_an_uninterrupted_run(frames_path, tmp_path, capsys):
    full = tmp_path / "full.parquet"
    _run(frames_path, full, "--workers", "1", capsys=capsys)
    out = tmp_path / "resumed.parquet"
    shards = tmp_path / "resumed.parquet.work" / "shards"
    cmd = [sys.executable, "-m", "cerevla_data.cli", "label", str(frames_path), "--out", str(out), "--workers", "1"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env={**os.environ, "HF_HUB_OFFLINE": "1"})
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not (shards.exists() and any(shards.glob("episode_*.parquet"))):
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done = len(list(shards.glob("episode_*.parquet")))
    assert 1 <= done < 4, "the kill must land mid-run"
    assert not out.exists()
    s = _run(frames_path, out, "--workers", "1", "--resume", capsys=capsys)
    assert s["resumed_episodes"] == done
    assert out.read_bytes() == full.read_bytes()


def test_resume_refuses_shards_of_another_configuration(frames_path, tmp_path, capsys):
    out = tmp_path / "x.parquet"
    work = tmp_path / "x.parquet.work"
    work.mkdir()
    (work / "config.json").write_text(json.dumps({"label": {"k": 9}}))
    assert main(["label", str(frames_path), "--out", str(out), "--resume", "--workers", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "another configuration" in err[0]


def test_real_robot_recording_gets_a_clear_message_and_features_only(tmp_path, capsys):
    out = tmp_path / "labels.parquet"
    assert main(["label", str(FIXTURE), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "sim_state" in err[0] and "--features_only" in err[0]
    assert not out.exists()
    s = _run(FIXTURE, out, "--features_only", capsys=capsys)
    feats = pl.read_parquet(out)
    assert s["rows"] == feats.height == 1492
    assert feats["episode_progress"].null_count() == 0


def test_bad_inputs_are_one_line(tmp_path, capsys, frames_path):
    lfs = tmp_path / "lfs.parquet"
    lfs.write_text("version https://git-lfs.github.com/spec/v1\noid sha256:abc\nsize 12\n")
    assert main(["label", str(lfs), "--out", str(tmp_path / "o.parquet")]) == 2
    assert "Git LFS pointer" in capsys.readouterr().err
    assert main(["label", str(tmp_path / "missing.parquet"), "--out", str(tmp_path / "o.parquet")]) == 2
    assert "no such file" in capsys.readouterr().err
    assert main(["label", str(frames_path), "--out", str(tmp_path / "o.parquet"), "--threads", "0"]) == 2
    assert "--threads must be >= 1" in capsys.readouterr().err.strip()
    bad = tmp_path / "short_state.parquet"
    pl.read_parquet(frames_path).with_columns(pl.col("sim_state").list.head(10)).write_parquet(bad)
    assert main(["label", str(bad), "--out", str(tmp_path / "o.parquet")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "sim_state has length" in err[0]


def test_labels_of_two_collections_merge_into_one_h5_contract(frames_path, tmp_path, capsys):
    """A suite's H5 learns from every task's anchors: labels tables merge like frames tables
    (episodes renumbered, seeds united, one frames fingerprint), and fit-h5 takes the merge; labels
    made with another K refuse in one line."""
    from cerevla_models.cli import main as models_main

    later = tmp_path / "later.parquet"
    frames_from_runs(Twin(), [4, 5], max_ticks=160).write_parquet(later)
    a, b, other_k = tmp_path / "a.parquet", tmp_path / "b.parquet", tmp_path / "k3.parquet"
    _run(frames_path, a, "--workers", "1", capsys=capsys)
    _run(later, b, "--workers", "1", capsys=capsys)
    _run(later, other_k, "--workers", "1", "--k", "3", capsys=capsys)
    out = tmp_path / "merged.parquet"
    assert main(["merge", str(a), str(b), "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    ta, tb, tm = pl.read_parquet(a), pl.read_parquet(b), pl.read_parquet(out)
    assert (summary["table"], summary["episodes"], summary["frames"]) == ("labels", 6, ta.height + tb.height)
    assert tm["episode_index"].to_list() == ta["episode_index"].to_list() + (tb["episode_index"] + 4).to_list()
    assert tm.drop("episode_index").equals(pl.concat([ta, tb]).drop("episode_index"))
    prov = {p: json.loads(pq.read_schema(p).metadata[b"cerevla.provenance"]) for p in (a, b, out)}
    assert prov[out]["seeds"] == [[0, 5]] and prov[a]["seeds"] == [[0, 3]]
    assert prov[out]["frames"] not in (prov[a]["frames"], prov[b]["frames"])
    assert [(m["episodes"], m["episode_offset"]) for m in prov[out]["merged"]] == [(4, 0), (2, 4)]
    assert models_main(["fit-h5", str(out), "--out", str(tmp_path / "h5"), "--folds", "2", "--json"]) == 0
    contract = json.loads((tmp_path / "h5" / "h5.json").read_text())["contract"]
    assert (contract["k"], contract["seeds"], contract["frames"]) == (5, [[0, 5]], prov[out]["frames"])
    capsys.readouterr()
    assert main(["merge", str(a), str(other_k), "--out", str(tmp_path / "bad.parquet")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "k=3" in err[0] and "k3.parquet" in err[0], err
    assert not (tmp_path / "bad.parquet").exists()
