"""The orange as each calibrated camera would segment it, from ray casts instead of rendering.

For a camera (its calibrated intrinsics, and its pose: fixed in the base frame, or on the
gripper body) the orange's silhouette is sampled on the pixel grid the estimator segments (its
coarse copy: every `width // COARSE_WIDTH`-th pixel, coarser still for a large silhouette).
Each sample's viewing ray is intersected with the orange sphere and cast with MuJoCo's
`mj_ray` against the model the cameras draw (the geom groups mjvOption draws, the orange
body excluded): a sample shows the orange when it lies inside the image and nothing is hit
before the sphere. As the estimator does, the largest 8-connected piece of the visible samples
sets a box, and the visible samples in that box make the `Blob` (centroid, area in pixels,
touching the border) that the estimator's steps after segmentation take
(`OrangeEstimator.camera_estimates`), with the sphere the estimator would fit to its outline: the
true one, its share of the outline in view from rays cast just inside the rim at RIM angles
(inside the image, unoccluded); below the estimator's roundness share the camera has no blob.

Cast against the render model (`TwinCameras(...).model`, decimated meshes, same bodies): the
full-resolution physics meshes differ from what is drawn where the arm is thin (a jaw tip one
pixel wide occludes in the images but not in the physics meshes).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from scipy import ndimage

from cerevla_data.perception.calibration import CameraCalibration, Pose
from cerevla_data.perception.orange import COARSE_WIDTH, MIN_BLOB_PX, ROUND, Blob
from cerevla_data.perception.silhouette import SphereFit

# mjvOption's default geom groups, what the twin's cameras draw: 0-2 (table, basket, the arm's
# visual meshes, the orange); 3 (collision meshes, jaw pads) is never drawn.
DRAWN_GROUPS = np.array([1, 1, 1, 0, 0, 0], np.uint8)
MAX_SAMPLES = 200  # silhouette box samples per camera at most (the grid step grows to fit)
_CIRCLE = np.linspace(0, 2 * np.pi, 16, endpoint=False)
RIM = np.linspace(0, 2 * np.pi, 36, endpoint=False)  # as the estimator's 10-degree sectors
RIM_INSET = 0.97  # rim rays at this fraction of the silhouette's angular radius: on the sphere
_EIGHT = np.ones((3, 3), bool)  # 8-connectivity, as the estimator's segmentation


@dataclass(frozen=True)
class View:
    """What one camera sees of the orange."""

    fraction: float  # visible / whole silhouette (0: out of view or hidden)
    blob: Blob | None  # the piece the estimator would measure; None below MIN_BLOB_PX
    in_frame: float = 0.0  # the silhouette's share inside the image (an image shows no more)


class RayCaster:
    """`RayCaster(model, cameras, radius).views(data) -> {camera: View}` for an MjData of `model`
    after kinematics: the wrist camera's pose comes from its gripper body there."""

    def __init__(self, model: mujoco.MjModel, cameras: dict[str, CameraCalibration], radius: float,
                 max_samples: int = MAX_SAMPLES):
        self.model, self.cameras, self.radius, self.max_samples = model, dict(cameras), float(radius), max_samples
        self._orange = model.body("orange").id
        self._parent = {"base": None, "gripper": model.body("gripper").id}
        unknown = {c.parent for c in self.cameras.values()} - set(self._parent)
        if unknown:
            raise ValueError(f"camera parent(s) {sorted(unknown)} unknown to the ray caster")

    def pose(self, data: mujoco.MjData, calib: CameraCalibration) -> Pose:
        """The camera's pose in the base frame."""
        body = self._parent[calib.parent]
        if body is None:
            return calib.pose
        return Pose(data.xmat[body].reshape(3, 3).copy(), data.xpos[body].copy()).compose(calib.pose)

    def views(self, data: mujoco.MjData) -> dict[str, View]:
        centre = data.xpos[self._orange]
        return {name: self.view(data, calib, self.pose(data, calib), centre) for name, calib in self.cameras.items()}

    def view(self, data: mujoco.MjData, calib: CameraCalibration, pose: Pose, centre: np.ndarray) -> View:
        p = pose.inverse().apply(centre)  # the orange's centre in the camera frame (OpenCV axes)
        grid = self._grid(calib, p)
        if grid is None:
            return View(0.0, None)
        us, vs, step = grid
        px = np.column_stack([np.tile(us, len(vs)), np.repeat(vs, len(us))])  # row-major over (vs, us)
        rays = calib.rays(px)
        # A ray's first hit on the sphere: t = d.p - sqrt((d.p)^2 - |p|^2 + r^2) where real.
        dp = rays @ p
        disc = dp**2 - p @ p + self.radius**2
        on = disc > 0
        if not on.any():
            return View(0.0, None)
        t_sphere = dp - np.sqrt(np.maximum(disc, 0))
        in_frame = on & (px[:, 0] >= 0) & (px[:, 0] <= calib.width - 1) & (px[:, 1] >= 0) & (px[:, 1] <= calib.height - 1)
        visible = np.zeros(len(px), bool)
        if in_frame.any():
            visible[in_frame] = self._unoccluded(data, pose, rays[in_frame], t_sphere[in_frame])
        fraction = float(visible.sum() / on.sum())
        piece = self._piece(visible.reshape(len(vs), len(us)), us, vs, step, calib)
        blob = None
        if piece is not None:  # with the sphere the estimator would fit to its outline: the true one
            cone = _cone(p, self.radius)
            shown = self._rim_shown(data, calib, pose, p, cone)
            blob = Blob(*piece, SphereFit(cone[0], cone[3], shown, shown, 0.0))
            if not blob.sphere.round(*ROUND):
                blob = None  # too little of its outline in view: the estimator would not trust it
        return View(fraction, blob, float(in_frame.sum() / on.sum()))

    def _rim_shown(self, data: mujoco.MjData, calib: CameraCalibration, pose: Pose, p: np.ndarray, cone) -> float:
        """The share of RIM rays, cast just inside the silhouette (`cone`, of `_cone`), that show the
        orange inside the image (off its border pixel) with nothing in front."""
        d, u, v, sin_a, _ = cone
        a = np.arcsin(sin_a) * RIM_INSET
        rays = np.cos(a) * d + np.sin(a) * (np.cos(RIM)[:, None] * u + np.sin(RIM)[:, None] * v)
        px = calib.project(rays)
        inside = (px[:, 0] > 0) & (px[:, 1] > 0) & (px[:, 0] < calib.width - 1) & (px[:, 1] < calib.height - 1)
        if not inside.any():
            return 0.0
        dp = rays[inside] @ p
        t = dp - np.sqrt(np.maximum(dp**2 - p @ p + self.radius**2, 0))
        return float(self._unoccluded(data, pose, rays[inside], t).sum() / len(RIM))

    def _grid(self, calib: CameraCalibration, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, int] | None:
        """Pixel samples over the silhouette's box (the cone of rays tangent to the sphere), on the
        estimator's coarse grid (multiples of its step), coarser so at most `max_samples` fit."""
        dist = float(np.linalg.norm(p))
        if dist <= self.radius * 1.05 or p[2] <= self.radius:
            return None  # at or behind the camera: never a usable view
        d, u, v, sin_a, cos_a = _cone(p, self.radius)
        edge = cos_a * d + sin_a * (np.cos(_CIRCLE)[:, None] * u + np.sin(_CIRCLE)[:, None] * v)
        if np.any(edge[:, 2] <= 1e-3):
            return None  # the silhouette reaches the camera plane: beside the lens
        box = calib.project(edge / cos_a)  # slightly widened: the box covers the whole silhouette
        lo, hi = np.floor(box.min(axis=0)), np.ceil(box.max(axis=0))
        if hi[0] < 0 or hi[1] < 0 or lo[0] > calib.width - 1 or lo[1] > calib.height - 1:
            return None  # wholly outside the image
        coarse = max(1, calib.width // COARSE_WIDTH)
        span = hi - lo + 1
        step = coarse * max(1, int(np.ceil(np.sqrt(span[0] * span[1] / coarse**2 / self.max_samples))))
        us = np.arange(np.ceil(lo[0] / step) * step, hi[0] + 1, step)
        vs = np.arange(np.ceil(lo[1] / step) * step, hi[1] + 1, step)
        if len(us) == 0 or len(vs) == 0:
            return None
        return us, vs, step

    def _unoccluded(self, data: mujoco.MjData, pose: Pose, rays_cam: np.ndarray, t_sphere: np.ndarray) -> np.ndarray:
        # One mj_ray per ray: mj_multiRay's angular pre-culling missed thin mesh parts that
        # mj_ray hits (MuJoCo 3.17 on the render model: 5% of silhouette rays came back farther).
        origin = np.ascontiguousarray(pose.translation, np.float64)
        geomid = np.zeros(1, np.int32)
        hits = np.array([mujoco.mj_ray(self.model, data, origin, ray, DRAWN_GROUPS, 1, self._orange, geomid)
                         for ray in rays_cam @ pose.rotation.T])
        return (hits < 0) | (hits >= t_sphere)

    @staticmethod
    def _piece(visible: np.ndarray, us: np.ndarray, vs: np.ndarray, step: int,
               calib: CameraCalibration) -> tuple[np.ndarray, float, bool] | None:
        """The estimator's measurement (centroid, area, clipped): the largest piece's box, widened
        by one coarse pixel, and every visible sample inside it; the area is every piece's (the
        estimator adds up the pieces an occluder splits the orange into)."""
        labels, n = ndimage.label(visible, structure=_EIGHT)
        if n == 0:
            return None
        sizes = np.bincount(labels.ravel())[1:]
        rows, cols = np.nonzero(labels == 1 + int(np.argmax(sizes)))
        r0, r1 = max(0, rows.min() - 1), rows.max() + 2
        c0, c1 = max(0, cols.min() - 1), cols.max() + 2
        box = visible[r0:r1, c0:c1]
        if float(box.sum()) * step**2 < MIN_BLOB_PX:
            return None
        rr, cc = np.nonzero(box)
        x, y = us[c0 + cc], vs[r0 + rr]
        clipped = bool(np.any((x < step) | (x > calib.width - 1 - step) | (y < step) | (y > calib.height - 1 - step)))
        return np.array([x.mean(), y.mean()]), float(visible.sum()) * step**2, clipped


def _cone(p: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float]:
    """The silhouette cone of a sphere centred at p (camera frame): its axis d, two unit vectors
    across it, and the sine and cosine of its half-angle."""
    dist = float(np.linalg.norm(p))
    d = p / dist
    # Two unit vectors across the viewing direction (d lies near the optical axis +z).
    u = np.array([d[2], 0.0, -d[0]]) / np.hypot(d[0], d[2])
    v = np.array([d[1] * u[2] - d[2] * u[1], d[2] * u[0] - d[0] * u[2], d[0] * u[1] - d[1] * u[0]])
    sin_a = radius / dist
    return d, u, v, sin_a, float(np.sqrt(1 - sin_a**2))
