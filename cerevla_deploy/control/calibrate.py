"""`cerevla-deploy calibrate-camera`: the front camera's intrinsics and pose from a ChArUco board.

    cerevla-deploy calibrate-camera --images=views/ --pose_image=flat.png \
        --board.squares_x=7 --board.squares_y=5 --board.square_mm=40 --board.marker_mm=30 \
        --board.origin=[0.10,0.10] --board.yaw_deg=0 --out=perception.json

`--images` holds 10-20 views of the board at different tilts and places (intrinsics);
`--pose_image` one view of the board lying flat on the table with its origin corner at
`--board.origin` (robot base frame, m; yaw about the vertical). Or capture them live from the
camera with LeRobot's OpenCVCamera: `--capture.index_or_path=0 --capture.views=15` (press Enter
for each view; the frames are kept in `--capture.save_dir`). The result is a perception
config (cerevla_data.perception.config) written atomically: the new camera plus the scene
(`--scene.*`, default the twin's), or merged into `--base=perception.json` (keeps its other
cameras and scene). Flags are draccus (LeRobot style).

A bumped camera? `--check=perception.json` re-checks the config's camera against one view of the
board flat at `--board.origin` (`--pose_image`, or one frame from `--capture.*`): the board's
corners projected through the calibration against where they are seen, and the camera's shift
and turn since; exit 1 when it is off by more than `--check_px` (re-run the calibration), 0 when
it holds. The running loop watches the same from the orange (`perception.monitor`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from cerevla_data.config.parse import CommandConfig
from cerevla_data.errors import InputError
from cerevla_data.perception.board import BoardConfig, calibrate, check_pose, detect, read_image
from cerevla_data.perception.config import PerceptionConfig, read_config, write_config
from cerevla_data.perception.twin import basket_goal
from cerevla_data.sim.scene import SceneConfig

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp")


@dataclass
class SceneSection:
    """The scene part of a new config; None = the twin's value."""

    basket_goal: list[float] | None = None  # where a resting orange's centre sits in the basket (m)
    basket_inner_half: float | None = None
    orange_radius: float | None = None
    table_z: float | None = None


@dataclass
class CaptureConfig:
    """Live capture with LeRobot's OpenCVCamera instead of --images/--pose_image."""

    index_or_path: str | None = None  # camera index (e.g. 0) or device path, as in --robot.cameras
    width: int = 640
    height: int = 480
    fps: int = 30
    views: int = 15  # tilted views for the intrinsics
    save_dir: str = "calibration_views"  # captured frames: views/NN.png and pose.png


@dataclass(kw_only=True)
class CalibrateConfig(CommandConfig):
    images: str = ""  # folder of board views for the intrinsics
    pose_image: str = ""  # the board flat on the table at board.origin
    board: BoardConfig = field(default_factory=BoardConfig)
    camera: str = "front"
    out: str = "perception.json"
    base: str | None = None  # existing perception config to update
    scene: SceneSection = field(default_factory=SceneSection)
    capture: CaptureConfig = field(default_factory=CaptureConfig)
    check: str | None = None  # a perception config to re-check (one board view) instead of calibrating
    check_px: float = 2.0  # RMS reprojection (px) above which the camera has moved


def _images(folder: Path) -> list[Path]:
    if not folder.is_dir():
        raise InputError(folder, "--images must be a folder of board views")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise InputError(folder, f"no images ({', '.join(IMAGE_SUFFIXES)}) in it")
    return files


def _scene_config(cfg: CalibrateConfig, calib) -> PerceptionConfig:
    if cfg.base:
        return read_config(cfg.base).with_camera(calib)

    twin, s = SceneConfig(), cfg.scene
    goal = s.basket_goal if s.basket_goal is not None else basket_goal(twin).tolist()
    if len(goal) != 3:
        raise InputError(None, f"--scene.basket_goal takes [x, y, z], got {goal!r}")
    return PerceptionConfig(
        cameras={calib.name: calib}, basket_goal=tuple(float(g) for g in goal),
        basket_inner_half=s.basket_inner_half if s.basket_inner_half is not None else twin.basket_inner_half,
        orange_radius=s.orange_radius if s.orange_radius is not None else twin.orange_radius,
        table_z=s.table_z if s.table_z is not None else 0.0,
    )


def lerobot_camera(cap: CaptureConfig):
    """LeRobot's own OpenCV camera (RGB frames) for `--capture.index_or_path`."""
    from lerobot.cameras.opencv import OpenCVCamera, OpenCVCameraConfig

    where = int(cap.index_or_path) if str(cap.index_or_path).isdigit() else Path(cap.index_or_path)
    return OpenCVCamera(OpenCVCameraConfig(index_or_path=where, fps=cap.fps, width=cap.width, height=cap.height))


def capture(cfg: CalibrateConfig, camera, prompt=input) -> CalibrateConfig:
    """Take the views and the pose image from a connected-on-demand LeRobot-style camera (one
    frame per Enter) into `capture.save_dir`; returns the config pointing at them."""
    import cv2

    cap = cfg.capture
    views = Path(cap.save_dir) / "views"
    views.mkdir(parents=True, exist_ok=True)
    _connect(camera, cap)
    try:
        for i in range(cap.views):
            prompt(f"view {i + 1}/{cap.views}: hold the board still, tilted 20-40 deg somewhere new, press Enter ")
            frame = camera.read()
            found = detect(cfg.board, frame)
            print(f"  {0 if found is None else len(found.object_points)} ChArUco corners")
            cv2.imwrite(str(views / f"{i:02d}.png"), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
        pose = _pose_frame(cfg, camera, prompt)
    finally:
        camera.disconnect()
    return replace(cfg, images=str(views), pose_image=str(pose))


def _connect(camera, cap: CaptureConfig) -> None:
    try:
        camera.connect()
    except Exception as err:  # LeRobot: ConnectionError / RuntimeError with the camera's name
        raise InputError(None, f"cannot open camera {cap.index_or_path!r} ({type(err).__name__}: "
                         f"{' '.join(str(err).split())})") from None


def _pose_frame(cfg: CalibrateConfig, camera, prompt) -> Path:
    import cv2

    prompt(f"lay the board flat on the table, origin corner at {cfg.board.origin}, yaw {cfg.board.yaw_deg} deg; "
           "press Enter ")
    pose = Path(cfg.capture.save_dir) / "pose.png"
    pose.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(pose), cv2.cvtColor(camera.read(), cv2.COLOR_RGB2BGR))
    return pose


def check(cfg: CalibrateConfig, camera=None, prompt=input) -> dict[str, Any]:
    """`--check`: the config's camera against one view of the board at its measured place."""
    config = read_config(cfg.check)
    calib = config.cameras.get(cfg.camera)
    if calib is None or calib.parent != "base":
        raise InputError(cfg.check, f"has no fixed (parent 'base') camera {cfg.camera!r} to check against the board")
    if cfg.capture.index_or_path is not None or camera is not None:
        camera = camera or lerobot_camera(cfg.capture)
        _connect(camera, cfg.capture)
        try:
            cfg = replace(cfg, pose_image=str(_pose_frame(cfg, camera, prompt)))
        finally:
            camera.disconnect()
    if not cfg.pose_image:
        raise InputError(None, "--check needs --pose_image=FILE (the board flat at --board.origin) or --capture.*")
    path = Path(cfg.pose_image)
    img = read_image(path)
    if (img.shape[1], img.shape[0]) != (calib.width, calib.height):
        raise InputError(path, f"is {img.shape[1]}x{img.shape[0]}, camera {cfg.camera!r} is calibrated at "
                         f"{calib.width}x{calib.height}")
    view = detect(cfg.board, img, path.name)
    if view is None:
        raise InputError(path, "the board was not found (fewer than 8 ChArUco corners); check --board.* against the print")
    found = check_pose(cfg.board, view, calib)
    moved = found["reprojection_px"] > cfg.check_px
    return {"camera": cfg.camera, "config": cfg.check, **{k: round(v, 3) for k, v in found.items()},
            "check_px": cfg.check_px, "moved": moved, "exit_code": int(moved)}


def run(cfg: CalibrateConfig, camera=None) -> dict[str, Any]:
    if cfg.capture.index_or_path is not None or camera is not None:
        cfg = capture(cfg, camera or lerobot_camera(cfg.capture))
    if not cfg.images or not cfg.pose_image:
        raise InputError(None, "--images=DIR (tilted views) and --pose_image=FILE (board flat at --board.origin) are needed")
    board = cfg.board
    board.opencv()  # a bad board is one line before any image is read
    pose_path = Path(cfg.pose_image)
    pose_img = read_image(pose_path)
    size = (pose_img.shape[1], pose_img.shape[0])
    views, skipped = [], []
    for path in _images(Path(cfg.images)):
        img = read_image(path)
        if (img.shape[1], img.shape[0]) != size:
            raise InputError(path, f"is {img.shape[1]}x{img.shape[0]}, the pose image {size[0]}x{size[1]}: "
                             "all views must come from the same camera mode")
        view = detect(board, img, path.name)
        (views if view is not None else skipped).append(view if view is not None else path.name)
    pose_view = detect(board, pose_img, pose_path.name)
    if pose_view is None:
        raise InputError(pose_path, "the board was not found (fewer than 8 ChArUco corners); check --board.* "
                         "against the print")
    calib, errors = calibrate(board, views, pose_view, size, name=cfg.camera)
    config = _scene_config(cfg, calib)
    out = write_config(config, cfg.out)
    return {"out": str(out), "camera": cfg.camera, "width": size[0], "height": size[1],
            "position": calib.pose.translation.round(5).tolist(), "fx": round(float(calib.K[0, 0]), 3),
            "fy": round(float(calib.K[1, 1]), 3), "skipped": skipped, "board": asdict(board), **errors}


CONFIG = CalibrateConfig


def handle(cfg: CalibrateConfig) -> dict:
    if cfg.check:
        summary = check(cfg)
        if not cfg.json:
            verdict = "MOVED since calibration: re-run calibrate-camera" if summary["moved"] else "holds"
            print(f"camera {summary['camera']} of {summary['config']}: the board lands {summary['reprojection_px']:.2f} px "
                  f"from its calibrated projection (camera {summary['shift_mm']:.1f} mm, {summary['turn_deg']:.2f} deg "
                  f"from it): {verdict}")
        return summary
    summary = run(cfg)
    if not cfg.json:
        print(f"wrote {summary['out']}: camera {summary['camera']} {summary['width']}x{summary['height']}, "
              f"{summary['views']} views ({len(summary['skipped'])} without the board), reprojection "
              f"{summary['intrinsics_rms_px']:.2f} px (intrinsics) / {summary['pose_rms_px']:.2f} px (pose), "
              f"camera at {summary['position']} m")
    return summary
