"""`cerevla-data info`: what a user wants to see first about a LeRobot dataset."""

from __future__ import annotations

from lerobot_fixtures import FIXTURE, TASKS, copy_dataset, last_json, run_cli, write_v21, write_v30


def test_real_recording_human(capsys):
    rc, stdout, _ = run_cli(["info", str(FIXTURE)], capsys)
    assert rc == 0
    assert "LeRobot v3.0  robot so101_follower  30 fps" in stdout
    assert "4 episodes, 1492 frames (49.7 s), 1 data file(s)" in stdout
    assert "Pick the orange cube and place it in the box" in stdout
    assert "observation.state         float32  [6]" in stdout and "-> state" in stdout
    assert "video, missing (0/1 files)" in stdout


def test_real_recording_json(capsys):
    rc, stdout, _ = run_cli(["info", str(FIXTURE), "--json"], capsys)
    assert rc == 0
    info = last_json(stdout)
    assert (info["codebase_version"], info["robot_type"], info["fps"]) == ("v3.0", "so101_follower", 30)
    assert (info["episodes"], info["frames"], info["data_files"]) == (4, 1492, 1)
    assert info["features"]["observation.state"] == {"dtype": "float32", "shape": [6]}
    assert info["features"]["observation.images.top"]["shape"] == [480, 640, 3]
    assert info["tasks"] == [{"task_index": 0, "task": "Pick the orange cube and place it in the box"}]
    assert info["videos"]["observation.images.front"] == {"present": 0, "expected": 1}
    assert info["videos_present"] is False
    assert info["mapping"]["columns"] == {"state": "observation.state", "action": "action"}
    assert info["missing_required"] == []


def test_v21_and_multi_file_v30(tmp_path, capsys):
    v21 = write_v21(tmp_path / "v21", [5, 6, 7], chunks_size=2)
    info = last_json(run_cli(["info", str(v21), "--json"], capsys)[1])
    assert (info["codebase_version"], info["episodes"], info["frames"], info["data_files"]) == ("v2.1", 3, 18, 3)
    assert [t["task"] for t in info["tasks"]] == list(TASKS)
    assert info["videos"] == {"observation.images.wrist": {"present": 0, "expected": 3}}
    assert info["mapping"]["columns"]["success"] == "next.success"

    v30 = write_v30(tmp_path / "v30", [5, 6, 7, 8], n_files=2)
    info = last_json(run_cli(["info", str(v30), "--json"], capsys)[1])
    assert (info["episodes"], info["frames"], info["data_files"], info["videos"]) == (4, 26, 2, {})


def test_map_preview_and_missing_state(tmp_path, capsys):
    src = copy_dataset(FIXTURE, tmp_path / "ds")
    text = (src / "meta/info.json").read_text().replace('"observation.state"', '"observation.joints"')
    (src / "meta/info.json").write_text(text)
    rc, stdout, _ = run_cli(["info", str(src)], capsys)
    assert rc == 0 and "no state feature detected: pass convert --map state=FEATURE" in stdout
    info = last_json(run_cli(["info", str(src), "--json", "--map", "state=observation.joints"], capsys)[1])
    assert info["mapping"]["columns"]["state"] == "observation.joints"
    assert info["mapping"]["source"]["state"] == "--map"


def test_bad_dataset(tmp_path, capsys):
    rc, stdout, stderr = run_cli(["info", str(tmp_path / "nope")], capsys)
    assert rc == 2 and stdout == ""
    assert stderr.strip() == f"cerevla-data: error: {tmp_path / 'nope'}: not a directory"

    src = copy_dataset(FIXTURE, tmp_path / "ds")
    (src / "meta/episodes/chunk-000/file-000.parquet").write_text("version https://git-lfs.github.com/spec/v1\n")
    rc, _, stderr = run_cli(["info", str(src), "--json"], capsys)
    assert rc == 2
    assert stderr.strip().endswith("meta/episodes/chunk-000/file-000.parquet: Git LFS pointer file, "
                                   "not the real content (run `git lfs pull` in the dataset)")
