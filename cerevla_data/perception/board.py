"""Camera calibration from a printed ChArUco board, with OpenCV.

Intrinsics come from several views of the board at different tilts (`cv2.calibrateCamera` on
ChArUco corners); the pose relative to the robot base from one view of the board lying flat on
the table at a measured position (`cv2.solvePnP`). The board's frame is OpenCV's: origin at the
outer top-left corner of the printed board, x to the right along its rows of squares, y down the
printed page, z into the board. Lying face up with its x axis at `yaw_deg` from the robot's x
axis (counter-clockwise seen from above), the board's y axis is x turned 90 degrees clockwise.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cerevla_data.errors import InputError
from cerevla_data.perception.calibration import CameraCalibration, Pose

MIN_CORNERS = 8  # ChArUco corners a view needs to count


@dataclass(frozen=True)
class BoardConfig:
    """The printed board. Measure the squares on the print: printers scale."""

    squares_x: int = 7
    squares_y: int = 5
    square_mm: float = 40.0
    marker_mm: float = 30.0
    dictionary: str = "DICT_4X4_50"
    # The board's origin corner in the robot base frame (m), its yaw (deg) and the height of its
    # surface (table + paper) for the pose view.
    origin: list[float] = field(default_factory=lambda: [0.10, 0.10])
    yaw_deg: float = 0.0
    z: float = 0.0

    def opencv(self):
        import cv2

        name = getattr(cv2.aruco, self.dictionary, None)
        if not isinstance(name, int):
            raise InputError(None, f"unknown --board.dictionary {self.dictionary!r} (e.g. DICT_4X4_50, DICT_5X5_100)")
        if self.squares_x < 3 or self.squares_y < 3 or not 0 < self.marker_mm < self.square_mm:
            raise InputError(None, "the board needs >= 3x3 squares and 0 < marker_mm < square_mm")
        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_mm / 1000,
                                      self.marker_mm / 1000, cv2.aruco.getPredefinedDictionary(name))

    def image(self, px_per_square: int = 100) -> np.ndarray:
        """The board as printed (grey uint8, no margin), e.g. for a texture or a print."""
        size = (self.squares_x * px_per_square, self.squares_y * px_per_square)
        return self.opencv().generateImage(size, marginSize=0)

    def pose_in_base(self) -> Pose:
        """The board frame in the robot base frame, for the board lying face up at `origin`."""
        if len(self.origin) != 2:
            raise InputError(None, f"--board.origin takes [x, y] in metres, got {self.origin!r}")
        yaw = np.deg2rad(self.yaw_deg)
        x = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        z = np.array([0.0, 0.0, -1.0])
        return Pose(np.stack([x, np.cross(z, x), z], axis=1), np.array([*self.origin, self.z], float))


@dataclass(frozen=True)
class View:
    name: str
    object_points: np.ndarray  # (n, 3) board frame
    image_points: np.ndarray  # (n, 2) pixels


def detect(board: BoardConfig, image: np.ndarray, name: str = "image") -> View | None:
    """ChArUco corners in one image (RGB or grey); None when fewer than MIN_CORNERS are found."""
    import cv2

    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    cv_board = board.opencv()
    corners, ids, _, _ = cv2.aruco.CharucoDetector(cv_board).detectBoard(grey)
    if ids is None or len(ids) < MIN_CORNERS:
        return None
    obj, img = cv_board.matchImagePoints(corners, ids)
    return View(name, obj.reshape(-1, 3).astype(np.float64), img.reshape(-1, 2).astype(np.float64))


def calibrate(board: BoardConfig, views: list[View], pose_view: View, size: tuple[int, int], name: str = "front",
              fix_k3: bool = True) -> tuple[CameraCalibration, dict[str, float]]:
    """Intrinsics from `views`, the camera's pose in the base frame from `pose_view` (board flat
    at its configured place); returns the calibration and its RMS reprojection errors (px)."""
    import cv2

    width, height = size
    if len(views) < 3:
        raise InputError(None, f"{len(views)} usable views of the board; intrinsics need at least 3 (10-20 advised)")
    flags = cv2.CALIB_FIX_K3 if fix_k3 else 0
    rms, K, dist, _, _ = cv2.calibrateCamera([v.object_points.astype(np.float32) for v in views],
                                             [v.image_points.astype(np.float32) for v in views], (width, height),
                                             None, None, flags=flags)
    ok, rvec, tvec = cv2.solvePnP(pose_view.object_points, pose_view.image_points, K, dist,
                                  flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise InputError(pose_view.name, "solvePnP found no board pose in the pose view")
    projected, _ = cv2.projectPoints(pose_view.object_points, rvec, tvec, K, dist)
    pose_rms = float(np.sqrt(np.mean(np.sum((projected.reshape(-1, 2) - pose_view.image_points) ** 2, axis=1))))
    board_in_cam = Pose(cv2.Rodrigues(rvec)[0], tvec.reshape(3))
    cam_in_base = board.pose_in_base().compose(board_in_cam.inverse())
    calib = CameraCalibration(name, width, height, K, dist.reshape(-1)[:5], "base", cam_in_base)
    return calib, {"intrinsics_rms_px": float(rms), "pose_rms_px": pose_rms, "views": len(views)}


def check_pose(board: BoardConfig, view: View, calib: CameraCalibration) -> dict[str, float]:
    """How far a camera is from its calibration, from one view of the board flat at its measured
    place: the board's corners projected through the calibration against where they are seen
    (RMS px), and the camera pose this view implies against the calibrated one (mm, degrees)."""
    import cv2

    seen_in_base = board.pose_in_base()
    projected = calib.project(calib.pose.inverse().apply(seen_in_base.apply(view.object_points)))
    rms = float(np.sqrt(np.mean(np.sum((projected - view.image_points) ** 2, axis=1))))
    ok, rvec, tvec = cv2.solvePnP(view.object_points, view.image_points, calib.K, calib.dist,
                                  flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise InputError(view.name, "solvePnP found no board pose in the view")
    now = seen_in_base.compose(Pose(cv2.Rodrigues(rvec)[0], tvec.reshape(3)).inverse())
    turn = calib.pose.rotation.T @ now.rotation
    return {"reprojection_px": rms, "shift_mm": float(np.linalg.norm(now.translation - calib.pose.translation) * 1e3),
            "turn_deg": float(np.rad2deg(np.arccos(np.clip((np.trace(turn) - 1) / 2, -1.0, 1.0))))}


def read_image(path: Path) -> np.ndarray:
    """An image file as RGB uint8 (InputError naming the file when unreadable)."""
    import cv2

    if not Path(path).is_file():
        raise InputError(path, "image not found")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(path, "not a readable image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
