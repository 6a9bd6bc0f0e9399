"""Camera calibrations: pinhole intrinsics with OpenCV's distortion model, and a pose.

Camera frames follow OpenCV (x right, y down, z forward). A pose is the camera's axes and centre
in its parent frame: the robot base for a fixed camera, the gripper body for a wrist camera
(whose base-frame pose then comes from forward kinematics). Plain numpy; OpenCV is imported only
to undistort or project through non-zero distortion.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cerevla_data.errors import InputError

PARENTS = ("base", "gripper")


@dataclass(frozen=True)
class Pose:
    """A rigid transform: `rotation` (3, 3) columns = child axes in the parent frame,
    `translation` (3,) child origin in the parent frame (m)."""

    rotation: np.ndarray
    translation: np.ndarray

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Child-frame points (..., 3) -> parent frame."""
        return np.asarray(points) @ self.rotation.T + self.translation

    def inverse(self) -> "Pose":
        rt = self.rotation.T
        return Pose(rt, -rt @ self.translation)

    def compose(self, child: "Pose") -> "Pose":
        """parent<-self then self<-child: the child's pose in this pose's parent frame."""
        return Pose(self.rotation @ child.rotation, self.apply(child.translation))


@dataclass(frozen=True)
class CameraCalibration:
    name: str
    width: int
    height: int
    K: np.ndarray  # (3, 3)
    dist: np.ndarray  # (5,) k1 k2 p1 p2 k3
    parent: str  # "base" or "gripper"
    pose: Pose  # camera in the parent frame

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.dist != 0))

    def normalized(self, pixels: np.ndarray) -> np.ndarray:
        """Undistorted normalized image coordinates (n, 2) (x/z, y/z) of pixel coordinates (n, 2)."""
        pixels = np.asarray(pixels, np.float64).reshape(-1, 2)
        if self.has_distortion:
            import cv2

            return cv2.undistortPoints(pixels.reshape(-1, 1, 2), self.K, self.dist).reshape(-1, 2)
        return (pixels - self.K[:2, 2]) / np.diag(self.K)[:2]

    def rays(self, pixels: np.ndarray) -> np.ndarray:
        """Unit viewing rays (n, 3) in the camera frame through pixel coordinates (n, 2)."""
        norm = self.normalized(pixels)
        rays = np.concatenate([norm, np.ones((len(norm), 1))], axis=1)
        return rays / np.linalg.norm(rays, axis=1, keepdims=True)

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Pixel coordinates (n, 2) of camera-frame points (n, 3) in front of the camera."""
        points_cam = np.asarray(points_cam, np.float64).reshape(-1, 3)
        if self.has_distortion:
            import cv2

            px, _ = cv2.projectPoints(points_cam, np.zeros(3), np.zeros(3), self.K, self.dist)
            return px.reshape(-1, 2)
        return points_cam[:, :2] / points_cam[:, 2:3] * np.diag(self.K)[:2] + self.K[:2, 2]

    # -- JSON ---------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {
            "width": self.width, "height": self.height,
            "K": self.K.tolist(), "dist": self.dist.tolist(), "parent": self.parent,
            "rotation": self.pose.rotation.tolist(), "translation": self.pose.translation.tolist(),
        }

    @classmethod
    def from_dict(cls, name: str, d: Any, path: str | Path | None = None) -> "CameraCalibration":
        where = f"cameras.{name}"
        try:
            width, height = int(d["width"]), int(d["height"])
            K = _matrix(d["K"], (3, 3), f"{where}.K", path)
            dist = _matrix(d["dist"], (5,), f"{where}.dist", path)
            rotation = _matrix(d["rotation"], (3, 3), f"{where}.rotation", path)
            translation = _matrix(d["translation"], (3,), f"{where}.translation", path)
            parent = str(d["parent"])
        except (KeyError, TypeError, ValueError) as err:
            raise InputError(path, f"{where}: missing or malformed entry ({type(err).__name__}: {err})") from None
        if parent not in PARENTS:
            raise InputError(path, f"{where}.parent is {parent!r}, expected one of {', '.join(PARENTS)}")
        if width < 1 or height < 1 or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise InputError(path, f"{where}: image size and focal lengths must be positive")
        if not np.allclose(rotation.T @ rotation, np.eye(3), atol=1e-6) or np.linalg.det(rotation) < 0:
            raise InputError(path, f"{where}.rotation is not a rotation matrix")
        return cls(name, width, height, K, dist, parent, Pose(rotation, translation))


def _matrix(value: Any, shape: tuple[int, ...], where: str, path: str | Path | None) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != shape or not np.all(np.isfinite(arr)):
        raise InputError(path, f"{where} must be {shape} finite numbers, got shape {arr.shape}")
    return arr
