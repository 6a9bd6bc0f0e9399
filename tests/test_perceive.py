"""Twin datasets with camera videos (`collect --cameras`) and `cerevla-data perceive` on them.

One expert episode (seed 1, 106 frames) at 320x240 with the front and wrist cameras, written by
LeRobot's own writer as videos, read back by LeRobot (PyAV), then perceived offline.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow.parquet as pq
import pytest
from lerobot_fixtures import last_json, run_cli

from cerevla_data.collect import SIDECAR
from cerevla_data.perception.config import read_config, write_config
from cerevla_data.perception.orange import PERCEPTION_NAMES
from cerevla_data.perception.twin import twin_perception_config
from cerevla_data.sim.render import TwinCameras

pytestmark = [pytest.mark.slow, pytest.mark.usefixtures("gl")]
SIZE = (320, 240)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory, gl) -> Path:
    import contextlib
    import io

    from cerevla_data.cli import main

    out = tmp_path_factory.mktemp("cams") / "twin_cams"
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(["collect", "--mode", "expert", "--episodes", "1", "--seed", "1", "--out", str(out),
                     "--cameras", "front,wrist", "--image_size", "320x240", "--json"]) == 0
    return out


def test_lerobot_reads_the_videos_back(dataset):
    from lerobot.datasets import LeRobotDataset

    meta = json.loads((dataset / SIDECAR).read_text())
    assert meta["cameras"] == {"names": ["front", "wrist"], "width": 320, "height": 240}
    info = json.loads((dataset / "meta/info.json").read_text())
    for cam in ("front", "wrist"):
        assert info["features"][f"observation.images.{cam}"]["dtype"] == "video"
    ds = LeRobotDataset(meta["repo_id"], root=dataset, video_backend="pyav")
    item = ds[50]
    frame = item["observation.images.front"]
    assert tuple(frame.shape) == (3, 240, 320) and float(frame.std()) > 0.02
    # The decoded frame is the twin's render of that frame's recorded state (up to compression).
    state = ds.hf_dataset.data["sim_state"][50].values.to_numpy()
    with TwinCameras(("front",), *SIZE) as cams:
        rendered = cams.render(state)["front"].astype(np.float32) / 255
    decoded = frame.permute(1, 2, 0).numpy()
    assert np.abs(decoded - rendered).mean() < 0.03


def test_perceive_gives_real_features(dataset, tmp_path, capsys):
    out = tmp_path / "frames.parquet"
    rc, stdout, err = run_cli(["perceive", str(dataset), "--out", str(out), "--json"], capsys)
    assert rc == 0, err
    s = last_json(stdout)
    assert s["frames"] == 106 and s["cameras"] == ["front", "wrist"] and s["seen_rate"] > 0.95
    assert s["held_frames"] > 20 and s["truth_median_err_mm"] < 5
    meta = pq.read_schema(out).metadata
    assert meta[b"cerevla.perception"] == b"estimator" and b"cerevla.perception_config" in meta
    frames = pl.read_parquet(out)
    perception = np.stack(frames["perception"].to_numpy())
    assert perception.shape == (106, len(PERCEPTION_NAMES)) and np.isfinite(perception).all()
    env = np.stack(frames["env_state"].to_numpy())
    # Where the cameras' estimates do not make one place, the orange is unknown (NaN: fail-closed):
    # here one frame, the orange leaving the opening jaws.
    seen = np.isfinite(env[:, :3]).all(axis=1)
    assert seen.sum() >= 104
    np.testing.assert_allclose(env[:, 3:], np.broadcast_to(twin_perception_config(TwinCameras(("front",), *SIZE)).basket_goal, (106, 3)), atol=1e-6)
    assert set(frames["stage"].unique().to_list()) == {0, 1}
    labels = tmp_path / "features.parquet"
    rc, stdout, err = run_cli(["label", str(out), "--features_only", "--out", str(labels), "--json"], capsys)
    assert rc == 0, err
    feats = pl.read_parquet(labels)
    for col in ("dist_obj_eef", "dist_obj_goal", "stage_progress_10"):  # from the orange's place: unknown where it is
        assert feats[col].null_count() == 0 and (np.isfinite(feats[col].to_numpy()) == seen).all(), col
    stage = feats["stage_onehot_approach"]
    assert stage.null_count() == 0 and np.isfinite(stage.to_numpy()).all()


def _twin_config(tmp_path: Path, size=SIZE, cameras=("front", "wrist")) -> Path:
    return write_config(twin_perception_config(TwinCameras(cameras, *size)), tmp_path / "perception.json")


@pytest.mark.parametrize("case", ["missing_camera", "wrong_resolution", "corrupt_config", "missing_config",
                                  "broken_video"])
def test_bad_input_is_one_line_and_writes_nothing(dataset, tmp_path, capsys, case):
    root, argv = dataset, []
    if case == "missing_camera":
        cfg = read_config(_twin_config(tmp_path))
        cfg = cfg.with_camera(replace(cfg.cameras["front"], name="top"))
        argv = ["--perception.config", str(write_config(cfg, tmp_path / "p.json"))]
        expect = "no video feature 'observation.images.top'"
    elif case == "wrong_resolution":
        argv = ["--perception.config", str(_twin_config(tmp_path, size=(640, 480)))]
        expect = "observation.images.front is 320x240, its calibration 640x480"
    elif case == "corrupt_config":
        (tmp_path / "bad.json").write_text("{")
        argv, expect = ["--perception.config", str(tmp_path / "bad.json")], "bad.json: not a readable JSON"
    elif case == "missing_config":
        argv, expect = ["--perception.config", str(tmp_path / "none.json")], "none.json: perception config not found"
    else:
        root = tmp_path / "copy"
        shutil.copytree(dataset, root)
        video = next(root.glob("videos/observation.images.wrist/**/*.mp4"))
        video.write_bytes(video.read_bytes()[:2000])
        expect = "cannot decode observation.images.wrist"
    out = tmp_path / "frames.parquet"
    rc, stdout, err = run_cli(["perceive", str(root), "--out", str(out), *argv], capsys)
    assert rc == 2 and expect in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists() and not list(tmp_path.glob(".frames.parquet.*"))
