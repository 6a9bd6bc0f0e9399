"""Offscreen cameras of the twin: `TwinCameras(...).render(state) -> {"front": HWC uint8, ...}`.

Rendering copies the physics state into the render model's own MjData and runs kinematics only
(microseconds); the physics is never stepped here, so state-only work is untouched. Images are
RGB, row 0 at the top, as LeRobot cameras return them; `image_key` gives the dataset feature name.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass, field
from typing import Mapping

import mujoco
import numpy as np

from cerevla_data.perception.calibration import CameraCalibration, Pose
from cerevla_data.sim.physics import STATE_SPEC
from cerevla_data.sim.render.model import ORANGE_GROUP, RenderModelConfig, build_render_model, quat_mat
from cerevla_data.sim.scene import SceneConfig

CAMERAS = ("front", "wrist")
# The body a camera's calibrated pose is relative to (the front camera: the robot base = world).
CAMERA_PARENT = {"front": "base", "wrist": "gripper"}
IMAGE_PREFIX = "observation.images."


def image_key(camera: str) -> str:
    """LeRobot's feature name of a camera: `observation.images.<name>`."""
    return f"{IMAGE_PREFIX}{camera}"


# MuJoCo cameras look along -z with y up; OpenCV's along +z with y down.
_MJ_TO_CV = np.diag([1.0, -1.0, -1.0])


@dataclass
class TwinCameras:
    """Renders the twin's cameras at one resolution from physics states or MjData."""

    cameras: tuple[str, ...] = CAMERAS
    width: int = 640
    height: int = 480
    scene: SceneConfig = field(default_factory=SceneConfig)
    model_cfg: RenderModelConfig = field(default_factory=RenderModelConfig)

    def __post_init__(self) -> None:
        self.cameras = tuple(self.cameras)
        unknown = [c for c in self.cameras if c not in CAMERAS]
        if unknown or not self.cameras:
            raise ValueError(f"unknown camera(s) {unknown or self.cameras}; the twin has {', '.join(CAMERAS)}")
        if self.width < 16 or self.height < 16:
            raise ValueError(f"image size {self.width}x{self.height} is too small")
        self.model = build_render_model(self.scene, self.model_cfg)
        glob = self.model.vis.global_
        glob.offwidth, glob.offheight = max(glob.offwidth, self.width), max(glob.offheight, self.height)
        self.data = mujoco.MjData(self.model)
        self.state_size = mujoco.mj_stateSize(self.model, STATE_SPEC)
        self._renderer: mujoco.Renderer | None = None
        self._orange = self.model.geom("orange").id

    # -- state ------------------------------------------------------------------------
    def set_state(self, source: np.ndarray | mujoco.MjData) -> None:
        """Pose the render model: a physics MjData, or an mjSTATE_INTEGRATION vector of it."""
        if isinstance(source, mujoco.MjData):
            if source.qpos.shape != self.data.qpos.shape:
                raise ValueError(f"MjData has nq={source.qpos.size}, the twin's render model {self.model.nq}")
            self.data.qpos[:] = source.qpos
        else:
            state = np.asarray(source, dtype=np.float64)
            if state.shape != (self.state_size,):
                raise ValueError(f"sim_state has shape {state.shape}, this scene's is ({self.state_size},)")
            mujoco.mj_setState(self.model, self.data, state, STATE_SPEC)
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)

    # -- rendering --------------------------------------------------------------------
    @property
    def renderer(self) -> mujoco.Renderer:
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, self.height, self.width)
            # Freed before interpreter shutdown tears down the EGL bindings it needs.
            self._finalizer = weakref.finalize(self, self._renderer.close)
        return self._renderer

    def render(self, source: np.ndarray | mujoco.MjData | None = None) -> dict[str, np.ndarray]:
        """{camera name: (height, width, 3) uint8 RGB}; `source=None` renders the last state set."""
        if source is not None:
            self.set_state(source)
        out = {}
        for name in self.cameras:
            self.renderer.update_scene(self.data, camera=name)
            out[name] = self.renderer.render()
        return out

    def orange_pixels(self, camera: str) -> tuple[int, int]:
        """Ground truth for benchmarks and tests: (visible, unoccluded) orange pixel counts in
        `camera` for the last state set, from MuJoCo's segmentation rendering."""
        r = self.renderer
        option = mujoco.MjvOption()
        r.enable_segmentation_rendering()
        try:
            r.update_scene(self.data, camera=camera, scene_option=option)
            visible = int(np.count_nonzero(self._orange_mask(r.render())))
            option.geomgroup[:] = 0
            option.geomgroup[ORANGE_GROUP] = 1
            r.update_scene(self.data, camera=camera, scene_option=option)
            alone = int(np.count_nonzero(self._orange_mask(r.render())))
        finally:
            r.disable_segmentation_rendering()
        return visible, alone

    def _orange_mask(self, seg: np.ndarray) -> np.ndarray:
        return (seg[..., 0] == self._orange) & (seg[..., 1] == mujoco.mjtObj.mjOBJ_GEOM)

    def close(self) -> None:
        if self._renderer is not None:
            self._finalizer()
            self._renderer = None

    def __enter__(self) -> "TwinCameras":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- calibration ------------------------------------------------------------------
    def calibration(self, camera: str) -> CameraCalibration:
        """The camera's true calibration: pinhole intrinsics from fovy and the image size (no
        distortion), pose in the robot base frame (front) or in the gripper body's frame (wrist)."""
        cam = self.model.camera(camera)
        fy = (self.height / 2) / np.tan(np.deg2rad(cam.fovy[0]) / 2)
        # OpenCV puts pixel centres on integers, so the image centre is at (w - 1) / 2.
        K = np.array([[fy, 0, (self.width - 1) / 2], [0, fy, (self.height - 1) / 2], [0, 0, 1.0]])
        body = self.model.body(cam.bodyid[0])
        rotation = quat_mat(cam.quat) @ _MJ_TO_CV
        parent = CAMERA_PARENT[camera]
        if parent != "base" and body.name != parent:
            raise AssertionError(f"camera {camera} is on body {body.name}, expected {parent}")
        return CameraCalibration(name=camera, width=self.width, height=self.height, K=K, dist=np.zeros(5),
                                 parent=parent, pose=Pose(rotation, np.array(cam.pos, dtype=np.float64)))

    def calibrations(self) -> Mapping[str, CameraCalibration]:
        return {c: self.calibration(c) for c in self.cameras}

