"""`cerevla-deploy calibrate-camera` on rendered ChArUco views of the twin, and the estimator on
the calibration it recovers."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from cerevla_data.perception.board import BoardConfig
from cerevla_data.perception.config import read_config, write_config
from cerevla_data.perception.orange import OrangeEstimator
from cerevla_data.perception.twin import twin_perception_config
from cerevla_data.rollout.runner import Runner
from cerevla_data.sim.render import TwinCameras
from cerevla_data.sim.render.cameras import BoardCameras
from cerevla_data.sim.twin import Twin
from cerevla_deploy.control.cli import main

pytestmark = [pytest.mark.slow, pytest.mark.usefixtures("gl")]
BOARD = BoardConfig(origin=[0.14, 0.12], z=0.001)
FLAGS = [f"--board.origin=[{BOARD.origin[0]},{BOARD.origin[1]}]", f"--board.z={BOARD.z}"]


def _save(path: Path, rgb: np.ndarray) -> None:
    cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


@pytest.fixture(scope="module")
def shots(tmp_path_factory, gl):
    """10 tilted views and the flat pose view at 640x480, the orange out of the way."""
    root = tmp_path_factory.mktemp("calib")
    (root / "views").mkdir()
    twin = Twin()
    twin.reset(0)
    with BoardCameras(("front",), board=BOARD) as cams:
        cams.set_state(twin.physics.data)
        q = cams.model.joint("orange").qposadr[0]
        cams.data.qpos[q : q + 3] = [1.5, 0.0, 0.025]
        for i, pose in enumerate(cams.tilted_poses(10, seed=0)):
            cams.place_board(pose)
            _save(root / f"views/{i:02d}.png", cams.render()["front"])
        cams.place_board(BOARD.pose_in_base())
        _save(root / "flat.png", cams.render()["front"])
        cams.place_board(BOARD.pose_in_base().compose(BOARD.pose_in_base()))  # somewhere out of view
        _save(root / "empty.png", cams.render()["front"])
        truth = cams.calibration("front")
        # The camera bumped 1 cm sideways after calibration, the board back at its place.
        cams.model.cam_pos[cams.model.camera("front").id] += [0.0, 0.01, 0.0]
        cams.place_board(BOARD.pose_in_base())
        _save(root / "bumped.png", cams.render()["front"])
    return root, truth


def _run(args: list[str], capsys) -> tuple[int, str, str]:
    rc = main(["calibrate-camera", *args])
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_recovers_the_camera_pose(shots, tmp_path, capsys):
    root, truth = shots
    out = tmp_path / "perception.json"
    rc, stdout, err = _run([f"--images={root / 'views'}", f"--pose_image={root / 'flat.png'}", *FLAGS,
                            f"--out={out}", "--json"], capsys)
    assert rc == 0, err
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["views"] == 10 and summary["pose_rms_px"] < 0.5
    calib = read_config(out).cameras["front"]
    assert np.linalg.norm(calib.pose.translation - truth.pose.translation) < 0.005
    r = calib.pose.rotation.T @ truth.pose.rotation
    assert np.rad2deg(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))) < 1.0
    assert abs(calib.K[0, 0] - truth.K[0, 0]) / truth.K[0, 0] < 0.01

    # The estimator on that recovered calibration (front camera only) finds the orange on the table.
    est = OrangeEstimator(read_config(out))
    twin = Twin()
    log = Runner(twin).run(2, "expert", record=True).log.arrays()
    errors = []
    with TwinCameras(("front",), 640, 480) as cams:
        for t in range(0, 30, 5):  # approach: the orange rests on the table
            e = est.estimate(cams.render(log["sim_state"][t]), log["state"][t])
            errors.append(np.linalg.norm(e.xyz - log["env_state"][t][:3]))
    assert np.median(errors) < 0.005, errors


def test_check_tells_a_bumped_camera_from_one_that_holds(shots, tmp_path, capsys):
    root, truth = shots
    config = write_config(twin_perception_config(TwinCameras(("front",), 640, 480)), tmp_path / "perception.json")
    rc, held, _ = _run([f"--check={config}", f"--pose_image={root / 'flat.png'}", *FLAGS], capsys)
    assert rc == 0 and "holds" in held
    rc, stdout, _ = _run([f"--check={config}", f"--pose_image={root / 'bumped.png'}", *FLAGS, "--json"], capsys)
    bumped = json.loads(stdout.strip().splitlines()[-1])
    assert rc == 1 and bumped["moved"] and bumped["reprojection_px"] > 5
    assert 8 < bumped["shift_mm"] < 12 and bumped["turn_deg"] < 0.2
    rc, _, err = _run([f"--check={config}", f"--pose_image={root / 'empty.png'}", *FLAGS], capsys)
    assert rc == 2 and "empty.png: the board was not found" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("case", ["no_board", "missing_images", "missing_pose", "bad_flag", "size_mismatch"])
def test_bad_input_is_one_line_and_writes_nothing(shots, tmp_path, capsys, case):
    root, _ = shots
    images, pose, extra = root / "views", root / "flat.png", []
    if case == "no_board":
        pose, expect = root / "empty.png", "empty.png: the board was not found"
    elif case == "missing_images":
        images, expect = tmp_path / "nothing", "nothing: --images must be a folder"
    elif case == "missing_pose":
        pose, expect = tmp_path / "flat.png", "flat.png: image not found"
    elif case == "bad_flag":
        extra, expect = ["--board.squares_x=seven"], "board.squares_x"
    else:
        small = tmp_path / "small"
        small.mkdir()
        cv2.imwrite(str(small / "a.png"), cv2.imread(str(root / "views/00.png"))[::2, ::2])
        images, expect = small, "a.png: is 320x240, the pose image 640x480"
    out = tmp_path / "perception.json"
    rc, _, err = _run([f"--images={images}", f"--pose_image={pose}", *FLAGS, *extra, f"--out={out}"], capsys)
    assert rc == 2 and expect in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()


class _Stills:
    """A LeRobot-style camera that shows the given image files in turn (RGB frames)."""

    def __init__(self, files: list[Path]):
        self.files, self.connected = list(files), False

    def connect(self, warmup: bool = True) -> None:
        self.connected = True

    def read(self) -> np.ndarray:
        assert self.connected
        return cv2.cvtColor(cv2.imread(str(self.files.pop(0))), cv2.COLOR_BGR2RGB)

    def disconnect(self) -> None:
        self.connected = False


def test_live_capture_takes_one_frame_per_enter(shots, tmp_path, capsys):
    from cerevla_deploy.control.calibrate import CalibrateConfig, CaptureConfig, capture, run

    root, truth = shots
    views = sorted((root / "views").glob("*.png"))[:8]
    camera = _Stills([*views, root / "flat.png"])
    prompts: list[str] = []
    cfg = CalibrateConfig(board=BOARD, out=str(tmp_path / "perception.json"),
                          capture=CaptureConfig(views=8, save_dir=str(tmp_path / "captured")))
    captured = capture(cfg, camera, prompt=prompts.append)
    assert len(prompts) == 9 and "lay the board flat" in prompts[-1] and not camera.connected and not camera.files
    assert len(list((tmp_path / "captured/views").glob("*.png"))) == 8
    summary = run(captured)
    assert summary["views"] == 8
    calib = read_config(summary["out"]).cameras["front"]
    assert np.linalg.norm(calib.pose.translation - truth.pose.translation) < 0.005
