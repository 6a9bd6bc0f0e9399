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

from cerevla_data.errors import InputError
from cerevla_data.gl import gl_problem
from cerevla_data.perception.calibration import CameraCalibration, Pose
from cerevla_data.sim.physics import STATE_SPEC
from cerevla_data.sim.render.model import ORANGE_GROUP, RenderModelConfig, build_board_model, build_render_model, quat_mat
from cerevla_data.sim.scene import SceneConfig, build_model
from cerevla_data.tables import image_key  # noqa: F401  (re-exported: the dataset key of a camera)

CAMERAS = ("front", "wrist")
# The body a camera's calibrated pose is relative to (the front camera: the robot base = world).
CAMERA_PARENT = {"front": "base", "wrist": "gripper"}
# MuJoCo cameras look along -z with y up; OpenCV's along +z with y down.
MJ_TO_CV = np.diag([1.0, -1.0, -1.0])


@dataclass
class TwinCameras:
    """Renders the twin's cameras at one resolution from physics states or MjData."""

    cameras: tuple[str, ...] = CAMERAS
    width: int = 640
    height: int = 480
    scene: SceneConfig = field(default_factory=SceneConfig)
    model_cfg: RenderModelConfig = field(default_factory=RenderModelConfig)
    # Multisampling of the offscreen buffer (MuJoCo's `offsamples`, 4 by default there): over half
    # the render cost on Mesa's CPU renderer, and the estimator is no less accurate without it.
    samples: int = 0

    def __post_init__(self) -> None:
        self.cameras = tuple(self.cameras)
        unknown = [c for c in self.cameras if c not in CAMERAS]
        if unknown or not self.cameras:
            raise ValueError(f"unknown camera(s) {unknown or self.cameras}; the twin has {', '.join(CAMERAS)}")
        if self.width < 16 or self.height < 16:
            raise ValueError(f"image size {self.width}x{self.height} is too small")
        self.model = self._build_model()
        glob = self.model.vis.global_
        glob.offwidth, glob.offheight = max(glob.offwidth, self.width), max(glob.offheight, self.height)
        self.data = mujoco.MjData(self.model)
        self._physics = build_model(self.scene)
        self._physics_data = mujoco.MjData(self._physics)
        self.state_size = mujoco.mj_stateSize(self._physics, STATE_SPEC)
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
            mujoco.mj_setState(self._physics, self._physics_data, state, STATE_SPEC)
            self.data.qpos[:] = self._physics_data.qpos
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)

    def _build_model(self) -> mujoco.MjModel:
        return build_render_model(self.scene, self.model_cfg)

    # -- rendering --------------------------------------------------------------------
    @property
    def renderer(self) -> mujoco.Renderer:
        if self._renderer is None:
            # The render model is shared (cached); its GL context reads the samples once, here.
            self.model.vis.quality.offsamples = self.samples
            try:
                self._renderer = mujoco.Renderer(self.model, self.height, self.width)
            except Exception:
                # one line and exit 2 from the tools (InputError): rendering cannot run on this machine
                raise InputError(None, gl_problem() or "cannot create a MuJoCo renderer") from None
            # Freed before interpreter shutdown tears down the EGL bindings it needs.
            self._finalizer = weakref.finalize(self, _close_renderer, self._renderer)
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



    def orange_mask(self, camera: str, occluders: bool = True) -> np.ndarray:
        """Ground truth for benchmarks and tests: the orange's pixels in `camera` for the last
        state set (MuJoCo's segmentation rendering); `occluders=False` draws the orange alone."""
        r = self.renderer
        option = mujoco.MjvOption()
        if not occluders:
            option.geomgroup[:] = 0
            option.geomgroup[ORANGE_GROUP] = 1
        r.enable_segmentation_rendering()
        try:
            r.update_scene(self.data, camera=camera, scene_option=option)
            seg = r.render()
        finally:
            r.disable_segmentation_rendering()
        return (seg[..., 0] == self._orange) & (seg[..., 1] == mujoco.mjtObj.mjOBJ_GEOM)

    def orange_pixels(self, camera: str) -> tuple[int, int]:
        """(visible, unoccluded) orange pixel counts in `camera` for the last state set."""
        return (int(np.count_nonzero(self.orange_mask(camera))),
                int(np.count_nonzero(self.orange_mask(camera, occluders=False))))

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
        rotation = quat_mat(cam.quat) @ MJ_TO_CV
        parent = CAMERA_PARENT[camera]
        if parent != "base" and body.name != parent:
            raise AssertionError(f"camera {camera} is on body {body.name}, expected {parent}")
        return CameraCalibration(name=camera, width=self.width, height=self.height, K=K, dist=np.zeros(5),
                                 parent=parent, pose=Pose(rotation, np.array(cam.pos, dtype=np.float64)))

    def calibrations(self) -> Mapping[str, CameraCalibration]:
        return {c: self.calibration(c) for c in self.cameras}



EGL_NOT_INITIALIZED = 0x3001  # the EGL spec's error code for a display already terminated


def _close_renderer(renderer: mujoco.Renderer) -> None:
    """Free a renderer with its own context current: destroying an EGL context while another
    renderer's is current left that other renderer drawing garbage (Mesa, measured here). At a
    pool worker's exit the EGL display can be terminated first; then there is nothing left to free."""
    try:
        if renderer._gl_context is not None:
            renderer._gl_context.make_current()
        renderer.close()
    except Exception as err:  # PyOpenGL's EGLError (importing it here would load a GL platform)
        if getattr(err, "err", None) != EGL_NOT_INITIALIZED:
            raise


@dataclass
class BoardCameras(TwinCameras):
    """TwinCameras with a printed calibration board that `place_board` poses (tests, benchmarks)."""

    board: object = None  # a cerevla_data.perception.board.BoardConfig
    # Calibration views are stills, off the tick path: smooth edges keep the corners' sub-pixel
    # refinement as accurate as before (without: 2.11 mm against 1.62 mm, `bench_perception.py`).
    samples: int = 4

    def _build_model(self) -> mujoco.MjModel:
        image = self.board.image()
        b = self.board
        return build_board_model(image.tobytes(), image.shape, b.squares_x * b.square_mm / 1000,
                                 b.squares_y * b.square_mm / 1000, self.scene, self.model_cfg)

    def place_board(self, pose) -> None:
        """Put the board frame at `pose` (a calibration.Pose in the base frame)."""
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, np.asarray(pose.rotation, float).ravel())
        self.data.mocap_pos[0], self.data.mocap_quat[0] = pose.translation, quat
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)

    def tilted_poses(self, n: int, seed: int = 0, camera: str = "front") -> list:
        """`n` seeded board poses held in front of `camera` at 0.35-0.55 m, tilted up to 35 deg
        about both board axes: the views a person takes for intrinsics."""
        rng = np.random.default_rng(seed)
        cam = self.calibration(camera).pose
        b = self.board
        half = np.array([b.squares_x * b.square_mm, b.squares_y * b.square_mm, 0.0]) / 2000
        poses = []
        for _ in range(n):
            rx, ry = np.deg2rad(rng.uniform(-35, 35, 2))
            rz = np.deg2rad(rng.uniform(-15, 15))
            rot = cam.rotation @ _rot([1, 0, 0], rx) @ _rot([0, 1, 0], ry) @ _rot([0, 0, 1], rz)
            centre = cam.apply(np.array([*rng.uniform(-0.05, 0.05, 2), rng.uniform(0.35, 0.55)]))
            poses.append(Pose(rot, centre - rot @ half))
        return poses


def _rot(axis, angle: float) -> np.ndarray:
    mat = np.zeros(9)
    quat = np.zeros(4)
    mujoco.mju_axisAngle2Quat(quat, np.asarray(axis, float), angle)
    mujoco.mju_quat2Mat(mat, quat)
    return mat.reshape(3, 3)
