"""The orange estimator: camera images + joint state + calibrations -> the orange's position.

One pure, deterministic function serves the twin (rendered frames), the SO-101 (LeRobot camera
frames) and recorded datasets (decoded videos):

1. per camera, colour segmentation (HSV thresholds, OpenCV) on a coarse copy of the frame finds
   the largest orange blob; its centroid and area are then measured at full resolution inside
   the blob's box (keeps a 640x480 frame well under a millisecond);
2. the centroid's viewing ray (undistorted, pinhole) is intersected with the plane the orange's
   centre lies on when it rests: the table at `table_z + radius`, or the basket floor
   (`basket.goal` z) when the point falls inside the basket;
3. when the orange is between the jaws (the wrist camera sees it at the grasp point's pixel, or
   the front blob sits on the projected grasp point at the size it would have there) and the
   gripper is closed on it, the orange is held and its position is the grasp point from forward
   kinematics of the twin's MJCF (same calibration ranges as LeRobot's follower);
4. confidence = the seen area over the area a whole orange would have there; below
   `min_confidence` a camera does not see it. Nothing seen -> NaN xyz, and only then does the
   governor's fail-closed rule apply.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Mapping

import numpy as np

from cerevla_data.errors import InputError
from cerevla_data.perception.calibration import CameraCalibration, Pose, sphere_image_centre
from cerevla_data.perception.config import PerceptionConfig
from cerevla_data.sim.kinematics import Kinematics
from cerevla_data.sim.scene import build_model
from cerevla_data.sim.tasks.base import APPROACH, PLACE
from cerevla_data.sim.units import JointUnits
from cerevla_data.tables import IMAGE_PREFIX

# FRR's visual context z_vis, the RSSM's visual input and the frames column `perception`.
PERCEPTION_NAMES = ("front.x", "front.y", "front.z", "front.conf", "wrist.x", "wrist.y", "wrist.z", "wrist.conf", "held")
COARSE_WIDTH = 160  # segmentation first runs on a copy about this wide
MIN_BLOB_PX = 12  # full-resolution pixels; smaller blobs are noise
# A blob is "at the grasp point" when its centre is within this fraction of the orange's
# expected radius there, and at least this fraction of the expected area shows.
AT_GRASP_RADIUS = 0.5
AT_GRASP_AREA = (0.4, 1.6)
# A whole blob this much bigger than a resting orange would look is off the rest plane (lifted,
# falling): its depth then comes from its size instead.
LIFTED_AREA = 1.3
WHOLE = 0.9  # confidence of a view that shows (nearly) the whole orange


@dataclass(frozen=True)
class Blob:
    centre: np.ndarray  # (2,) pixel coordinates (OpenCV: integer pixel centres)
    area: float  # pixels
    clipped: bool  # touches the image border


@dataclass(frozen=True)
class CameraEstimate:
    xyz: np.ndarray  # (3,) base frame, m
    confidence: float
    at_grasp: bool  # the blob is the orange sitting at the grasp point
    pixels: float = 0.0  # blob area: more pixels, a more precise estimate


@dataclass(frozen=True)
class OrangeEstimate:
    xyz: np.ndarray  # (3,) m, robot base frame; NaN when unknown
    confidence: float
    held: bool
    source: str  # "front", "wrist", "grasp" or "none"
    front: CameraEstimate | None = None
    wrist: CameraEstimate | None = None

    @property
    def known(self) -> bool:
        return bool(np.all(np.isfinite(self.xyz)))

    def features(self) -> np.ndarray:
        """(9,) float32 in PERCEPTION_NAMES order, NaN-free: zeros with conf 0 where a camera
        does not see the orange."""
        out = np.zeros(len(PERCEPTION_NAMES), np.float32)
        for i, cam in enumerate((self.front, self.wrist)):
            if cam is not None:
                out[4 * i : 4 * i + 3] = cam.xyz
                out[4 * i + 3] = cam.confidence
        out[8] = float(self.held)
        return out


def image_of(images: Mapping[str, np.ndarray], camera: str) -> np.ndarray | None:
    """A camera's frame by its name (`front`, as LeRobot robots return it) or its dataset key."""
    img = images.get(camera)
    return images.get(IMAGE_PREFIX + camera) if img is None else img


class OrangeEstimator:
    """`OrangeEstimator(config).estimate(images, joints) -> OrangeEstimate`.

    `images` maps camera names (or `observation.images.<name>`) to HWC uint8 RGB frames of the
    calibrated size; `joints` are the six follower positions (LeRobot units). Stateless: the same
    inputs give the same estimate.
    """

    def __init__(self, config: PerceptionConfig):
        self.config = config
        c = config.colour
        self._lo = np.array([c.hue[0], c.min_saturation, c.min_value], np.uint8)
        self._hi = np.array([c.hue[1], 255, 255], np.uint8)

    @cached_property
    def _arm(self):
        model = build_model()
        # The held orange's centre in the gripper body's frame: the grasp site plus the offset.
        site = model.site("grasp")
        assert model.body(site.bodyid[0]).name == "gripper"
        held = site.pos + np.asarray(self.config.held_offset)
        return Kinematics(model), JointUnits.from_model(model), site.bodyid[0], held

    def _forward(self, joints: np.ndarray) -> tuple[np.ndarray, Pose]:
        """Held-orange point and gripper body pose in the base frame for follower positions."""
        kin, units, body, held = self._arm
        kin.grasp_point(units.to_radians(joints))  # runs the kinematics on its scratch data
        gripper = Pose(kin.data.xmat[body].reshape(3, 3).copy(), kin.data.xpos[body].copy())
        return gripper.apply(held), gripper

    # -- public ---------------------------------------------------------------------------
    def estimate(self, images: Mapping[str, np.ndarray], joints: np.ndarray) -> OrangeEstimate:
        joints = np.asarray(joints, np.float64)
        if joints.shape != (6,) or not np.all(np.isfinite(joints)):
            raise InputError(None, f"joints must be 6 finite follower positions, got shape {joints.shape}")
        return self.combine(*self.camera_estimates(self.blobs(images), joints))

    def blobs(self, images: Mapping[str, np.ndarray]) -> dict[str, Blob | None]:
        """Each calibrated camera's orange blob (None: no orange seen), every frame checked first."""
        frames = {name: self._checked(images, calib) for name, calib in self.config.cameras.items()}
        return {name: self._blob(frame) for name, frame in frames.items()}

    def camera_estimates(self, blobs: Mapping[str, Blob | None],
                         joints: np.ndarray) -> tuple[dict[str, CameraEstimate | None], np.ndarray]:
        """Each camera's estimate from its orange blob (None: no blob), and the point where a held
        orange's centre is: the steps after segmentation (the error model feeds it ray-cast blobs)."""
        grasp, gripper = self._forward(joints)
        closed = self.closed(joints)
        per_cam: dict[str, CameraEstimate | None] = {}
        for name, calib in self.config.cameras.items():
            pose = calib.pose if calib.parent == "base" else gripper.compose(calib.pose)
            blob = blobs.get(name)
            per_cam[name] = None if blob is None else self._camera_estimate(blob, calib, pose, grasp if closed else None)
        return per_cam, grasp

    def closed(self, joints: np.ndarray) -> bool:
        """The gripper is in the range it holds the orange in (the held test runs only then)."""
        lo, hi = self.config.held_gripper
        return bool(lo <= joints[5] <= hi)

    def combine(self, per_cam: Mapping[str, CameraEstimate | None], grasp: np.ndarray) -> OrangeEstimate:
        """One estimate from the cameras': held when one sees the orange at the grasp point."""
        seen = {n: e for n, e in per_cam.items() if e is not None}
        if any(e.at_grasp for e in seen.values()):
            # Held: every camera that sees the orange sees it at the held point.
            per_cam = {n: e if e is None else CameraEstimate(grasp.copy(), e.confidence, True, e.pixels)
                       for n, e in per_cam.items()}
            conf = max(e.confidence for e in seen.values() if e.at_grasp)
            return OrangeEstimate(grasp.copy(), conf, True, "grasp", per_cam.get("front"), per_cam.get("wrist"))
        front, wrist = per_cam.get("front"), per_cam.get("wrist")
        if not seen:
            return OrangeEstimate(np.full(3, np.nan), 0.0, False, "none", front, wrist)
        # Of the whole views (occlusion and the image border shift a blob's centre), the one with
        # the most pixels (the closest camera); else the most complete view.
        whole = [n for n, e in seen.items() if e.confidence >= WHOLE]
        name = max(whole, key=lambda n: seen[n].pixels) if whole else max(seen, key=lambda n: seen[n].confidence)
        best = seen[name]
        return OrangeEstimate(best.xyz.copy(), best.confidence, False, name, front, wrist)

    def stage(self, estimate: OrangeEstimate) -> int:
        """The perceived stage (as the task's `stage`): place once held or in the basket."""
        return PLACE if estimate.held or self.in_basket(estimate.xyz) else APPROACH

    def env_state(self, estimate: OrangeEstimate) -> np.ndarray:
        """(6,) perceived orange xyz (NaN when unknown) and the basket goal from the config."""
        return np.concatenate([estimate.xyz, self.config.basket_goal])

    def in_basket(self, xyz: np.ndarray) -> bool:
        goal = np.asarray(self.config.basket_goal)
        return bool(np.all(np.abs(np.asarray(xyz)[:2] - goal[:2]) < self.config.basket_inner_half))

    # -- steps ----------------------------------------------------------------------------
    def _checked(self, images: Mapping[str, np.ndarray], calib: CameraCalibration) -> np.ndarray:
        img = image_of(images, calib.name)
        if img is None:
            have = ", ".join(map(str, images)) or "none"
            raise InputError(None, f"no image for camera {calib.name!r} (key {calib.name!r} or "
                             f"{IMAGE_PREFIX + calib.name!r}; images given: {have})")
        img = np.asarray(img)
        if img.shape != (calib.height, calib.width, 3) or img.dtype != np.uint8:
            raise InputError(None, f"camera {calib.name!r}: got a {img.dtype} image of shape {img.shape}, its "
                             f"calibration is for ({calib.height}, {calib.width}, 3) uint8 RGB")
        return img

    def _mask(self, rgb: np.ndarray) -> np.ndarray:
        import cv2

        return cv2.inRange(cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV), self._lo, self._hi)

    def _blob(self, rgb: np.ndarray) -> Blob | None:
        """The largest orange blob: found on a coarse copy, measured at full resolution."""
        import cv2

        h, w = rgb.shape[:2]
        step = max(1, w // COARSE_WIDTH)
        coarse = np.ascontiguousarray(rgb[::step, ::step])
        n, _, stats, _ = cv2.connectedComponentsWithStats(self._mask(coarse), connectivity=8)
        if n < 2:
            return None
        best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        x, y, bw, bh = (int(v) for v in stats[best, :4])
        x0, y0 = max(0, (x - 1) * step), max(0, (y - 1) * step)
        x1, y1 = min(w, (x + bw + 1) * step), min(h, (y + bh + 1) * step)
        mask = self._mask(np.ascontiguousarray(rgb[y0:y1, x0:x1]))
        m = cv2.moments(mask, binaryImage=True)
        if m["m00"] < MIN_BLOB_PX:
            return None
        clipped = bool((x0 == 0 and mask[:, 0].any()) or (y0 == 0 and mask[0].any())
                       or (x1 == w and mask[:, -1].any()) or (y1 == h and mask[-1].any()))
        return Blob(np.array([x0 + m["m10"] / m["m00"], y0 + m["m01"] / m["m00"]]), float(m["m00"]), clipped)

    def _expected_area(self, calib: CameraCalibration, depth: float) -> float:
        """Pixels a whole orange covers at `depth` (m along the optical axis)."""
        r = self.config.orange_radius
        return float(np.pi * calib.K[0, 0] * calib.K[1, 1] * (r / depth) ** 2)

    def _camera_estimate(self, blob: Blob, calib: CameraCalibration, pose: Pose,
                         grasp: np.ndarray | None) -> CameraEstimate | None:
        """The camera's estimate; with the gripper closed (`grasp` given) first the test for an
        orange held at `grasp`, whose pixel and size there come from forward kinematics."""
        g_cam = None if grasp is None else pose.inverse().apply(grasp)
        if g_cam is not None and g_cam[2] > 0.02:
            g_px = calib.project(g_cam)[0]
            expected = self._expected_area(calib, g_cam[2])
            near = np.linalg.norm(blob.centre - g_px) < AT_GRASP_RADIUS * np.sqrt(expected / np.pi)
            if near and AT_GRASP_AREA[0] <= blob.area / expected <= AT_GRASP_AREA[1]:
                return CameraEstimate(grasp.copy(), min(1.0, blob.area / expected), True, blob.area)
        xyz = self._locate(calib, pose, blob.centre)
        if xyz is None:
            return None
        depth = float((pose.inverse().apply(xyz))[2])
        ratio = blob.area / self._expected_area(calib, depth)
        if ratio > LIFTED_AREA and not blob.clipped:
            xyz = self._from_size(calib, pose, blob)
            ratio = 1.0
        if ratio < self.config.min_confidence:
            return None
        return CameraEstimate(xyz, min(1.0, ratio), False, blob.area)

    def _from_size(self, calib: CameraCalibration, pose: Pose, blob: Blob) -> np.ndarray:
        """A whole orange off the rest plane: depth from its apparent size along the centre's ray."""
        depth = self.config.orange_radius * np.sqrt(np.pi * calib.K[0, 0] * calib.K[1, 1] / blob.area)
        ray = np.append(calib.normalized(blob.centre)[0], 1.0)
        return pose.apply(ray * depth)

    def _locate(self, calib: CameraCalibration, pose: Pose, centre_px: np.ndarray) -> np.ndarray | None:
        """The resting orange whose silhouette is centred at `centre_px`: the silhouette centre
        sits outward of the centre's projection (perspective), so a fixed-point iteration moves
        the viewing ray until the predicted silhouette centre matches the measured one."""
        target = calib.normalized(centre_px)[0]
        ray_n = target.copy()
        xyz = None
        for _ in range(3):
            xyz = self._on_rest_plane(pose.translation, pose.rotation @ np.append(ray_n, 1.0))
            if xyz is None:
                return None
            ray_n = ray_n + target - sphere_image_centre(pose.inverse().apply(xyz), self.config.orange_radius)
        return xyz

    def _on_rest_plane(self, origin: np.ndarray, ray: np.ndarray) -> np.ndarray | None:
        """Where the ray meets the plane of a resting orange's centre: the table, or the basket
        floor when the table point lies inside the basket."""
        if ray[2] > -1e-6:
            return None  # looking up or level: never meets the table
        cfg = self.config
        point = origin + (cfg.table_z + cfg.orange_radius - origin[2]) / ray[2] * ray
        if self.in_basket(point):
            point = origin + (cfg.basket_goal[2] - origin[2]) / ray[2] * ray
        return point
