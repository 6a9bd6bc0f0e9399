"""The orange estimator: camera images + joint state + calibrations -> the orange's position.

One pure, deterministic function serves the twin (rendered frames), the SO-101 (LeRobot camera
frames) and recorded datasets (decoded videos):

1. per camera, colour segmentation (HSV thresholds, OpenCV) on a coarse copy of the frame finds
   the orange-coloured blobs; the largest few are measured at full resolution inside their boxes
   (centroid, area, outline), so the cost hardly grows with the image size;
2. the orange, not the largest orange-coloured thing: a blob's outline must lie on the cone of
   rays a sphere's silhouette makes (`silhouette.fit_sphere`, which also finds the arc of a partly
   hidden orange), and the sphere that cone makes resting on the table or the basket floor must
   have a radius in `radius_range` (smaller: a ball or a far-away thing; larger: the orange off
   the rest plane, lifted); two candidates in one camera that disagree -> that camera sees none;
3. the cone's axis (the ray to the sphere's centre: exact under perspective, and unbiased where
   part of the orange is hidden) is intersected with the plane the orange's centre lies on when it
   rests: the table at `table_z + radius`, or the basket floor when the point falls inside the
   basket; the radius is the measured one where it is off the nominal. A sphere too big to rest
   there is off the rest plane (lifted, falling): its distance comes from its angular size;
4. when the orange is between the jaws (it sits at the grasp point's pixel at the size and
   distance it would have there) and the gripper is closed on it, the orange is held and its
   position is the grasp point from forward kinematics of the twin's MJCF (same calibration
   ranges as LeRobot's follower); with a wrist camera, held needs the wrist camera's word (an
   open jaw in front of the orange puts it at the grasp pixel of the front camera only);
5. confidence = the seen area over the area a whole orange would have there; below
   `min_confidence` a camera does not see it. Cameras that see the orange more than
   `DISAGREE_CAMERAS` radii apart see two different things: nothing is known. Nothing seen -> NaN xyz,
   and only then does the governor's fail-closed rule apply.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Mapping

import numpy as np

from cerevla_data.errors import InputError
from cerevla_data.perception.calibration import CameraCalibration, Pose
from cerevla_data.perception.config import PerceptionConfig
from cerevla_data.perception.silhouette import SphereFit, fit_sphere, outline, resting_radius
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
WHOLE = 0.9  # confidence of a view that shows (nearly) the whole orange
CANDIDATES = 4  # the largest orange-coloured blobs of a frame that are measured
_OPEN = np.ones((3, 3), np.uint8)
# A blob is round when the outline points within OUTLINE_TOL_PX of one cone cover this fraction
# of the turn around its centre, and at most this fraction of the outline lies outside the cone
# (measured on the twin: a whole or partly hidden orange 0 rendered, up to 0.17 through AV1 video,
# a 40 mm cube 0.32-0.42).
ROUND = (0.4, 0.2)
OUTLINE_TOL_PX = 1.0
# m: the measured radius's noise. A radius this close to the nominal is the nominal; the
# radius range is widened by it on both sides before a blob is judged too small or too big.
RADIUS_TOL = 0.002
# Radii between two estimates that are of two things: pieces of one blob split by an occluder
# agree within one radius; two cameras within a few (a lifted orange whose size passes for a
# resting one's is placed on the rest plane, off by up to ~3 radii).
DISAGREE = 2.0
DISAGREE_CAMERAS = 4.0


@dataclass(frozen=True)
class Blob:
    centre: np.ndarray  # (2,) pixel coordinates (OpenCV: integer pixel centres)
    area: float  # pixels
    clipped: bool  # touches the image border
    # The sphere its outline fits (blobs that fit none are not the orange); a ray-cast blob
    # (`raycast`) carries the true one.
    sphere: SphereFit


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
    # Two things were seen and neither settled (two candidates of one camera, or the cameras apart):
    # either may be the orange, so a first sighting in such a frame is a guess (`OrangeTracker`
    # waits for a clear one).
    ambiguous: bool = False

    @classmethod
    def unknown(cls) -> "OrangeEstimate":
        return cls(np.full(3, np.nan), 0.0, False, "none")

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
    def estimate(self, images: Mapping[str, np.ndarray], joints: np.ndarray,
                 near: np.ndarray | None = None) -> OrangeEstimate:
        """`near`: where the orange was last seen (`tracking.OrangeTracker`), which settles two
        candidates that disagree."""
        return self.estimate_at(images, joints, near)[0]

    def estimate_at(self, images: Mapping[str, np.ndarray], joints: np.ndarray,
                    near: np.ndarray | None = None) -> tuple[OrangeEstimate, np.ndarray]:
        """`estimate`, and the grasp point it used (the tracker's too: one forward kinematics a tick)."""
        joints = np.asarray(joints, np.float64)
        if joints.shape != (6,) or not np.all(np.isfinite(joints)):
            raise InputError(None, f"joints must be 6 finite follower positions, got shape {joints.shape}")
        per_cam, grasp, ambiguous = self.camera_estimates(self.blobs(images), joints, near)
        return self.combine(per_cam, grasp, near=near, ambiguous=ambiguous), grasp

    def blobs(self, images: Mapping[str, np.ndarray]) -> dict[str, tuple[Blob, ...]]:
        """Each calibrated camera's round orange-coloured blobs, largest first (none: no orange
        seen), every frame checked first."""
        frames = {name: self._checked(images, calib) for name, calib in self.config.cameras.items()}
        return {name: self._blobs(frames[name], calib) for name, calib in self.config.cameras.items()}

    def camera_estimates(self, blobs: Mapping[str, tuple[Blob, ...]], joints: np.ndarray,
                         near: np.ndarray | None = None) -> tuple[dict[str, CameraEstimate | None], np.ndarray, tuple[str, ...]]:
        """Each camera's estimate from its candidate blobs (None: no orange, or two that disagree
        and neither is `near`, the orange's last place), the point where a held orange's centre
        is, and the cameras whose candidates disagreed unsettled: the steps after segmentation
        (the error model feeds it ray-cast blobs)."""
        grasp, gripper = self._forward(joints)
        closed = self.closed(joints)
        per_cam: dict[str, CameraEstimate | None] = {}
        ambiguous = []
        for name, calib in self.config.cameras.items():
            pose = calib.pose if calib.parent == "base" else gripper.compose(calib.pose)
            found = [e for b in blobs.get(name, ()) if (e := self._camera_estimate(b, calib, pose, grasp if closed else None))]
            per_cam[name] = self._one(found, near)
            if per_cam[name] is None and self._apart(found):
                ambiguous.append(name)
        return per_cam, grasp, tuple(ambiguous)

    def _apart(self, found: list[CameraEstimate]) -> bool:
        """Candidates of one camera that lie too far apart to be pieces of one orange."""
        return bool(found) and max(np.linalg.norm(e.xyz - found[0].xyz) for e in found) > DISAGREE * self.config.orange_radius

    def _one(self, found: list[CameraEstimate], near: np.ndarray | None = None) -> CameraEstimate | None:
        """The orange among a camera's candidates: pieces of one orange (an occluder splits it)
        agree, the largest places it and together they show what they show (their confidences
        add up); two that disagree are two things, and neither is trusted unless one is at the
        grasp point (held) or the ones at `near` (the orange's last place) agree."""
        apart = DISAGREE * self.config.orange_radius
        if self._apart(found):
            held = [e for e in found if e.at_grasp]
            if held:  # jaws closed: the held orange, wherever it was last seen (a wrong `near` must not hide it)
                found = held[:1]
            elif near is not None:
                found = [e for e in found if np.linalg.norm(e.xyz - near) <= apart]
        if not found:
            return None
        best = found[0]
        if max(np.linalg.norm(e.xyz - best.xyz) for e in found) > apart:
            return None
        if best.at_grasp:
            return best
        shown = min(1.0, sum(e.confidence for e in found))
        if shown < self.config.min_confidence:
            return None
        return CameraEstimate(best.xyz, shown, False, sum(e.pixels for e in found))

    def closed(self, joints: np.ndarray) -> bool:
        """The gripper is in the range it holds the orange in (the held test runs only then)."""
        lo, hi = self.config.held_gripper
        return bool(lo <= joints[5] <= hi)

    def combine(self, per_cam: Mapping[str, CameraEstimate | None], grasp: np.ndarray,
                near: np.ndarray | None = None, ambiguous: tuple[str, ...] = ()) -> OrangeEstimate:
        """One estimate from the cameras': held when one sees the orange at the grasp point; of two
        that disagree, the one at `near` (the orange's last place), if one is. `ambiguous`: the
        cameras that saw two things (`camera_estimates`); the estimate says so."""
        unsettled = bool(ambiguous)
        seen = {n: e for n, e in per_cam.items() if e is not None}
        # An open jaw in front of the orange puts it at the front camera's grasp pixel; only the
        # wrist camera, which looks along the jaws, tells held from occluded.
        judges = [seen.get("wrist")] if "wrist" in per_cam else list(seen.values())
        if any(e is not None and e.at_grasp for e in judges):
            # Held: every camera that sees the orange sees it at the held point.
            per_cam = {n: e if e is None else CameraEstimate(grasp.copy(), e.confidence, True, e.pixels)
                       for n, e in per_cam.items()}
            conf = max(e.confidence for e in seen.values() if e.at_grasp)
            return OrangeEstimate(grasp.copy(), conf, True, "grasp", per_cam.get("front"), per_cam.get("wrist"), unsettled)
        front, wrist = per_cam.get("front"), per_cam.get("wrist")
        # At the grasp pixel, and not held: behind the jaw, or held where the wrist camera lost it;
        # either way it is at no place a camera can tell.
        seen = {n: e for n, e in seen.items() if not e.at_grasp}
        points = [e.xyz for e in seen.values()]
        apart = len(points) > 1 and np.linalg.norm(points[0] - points[1]) > DISAGREE_CAMERAS * self.config.orange_radius
        if apart and near is not None:
            at = {n: e for n, e in seen.items() if np.linalg.norm(e.xyz - near) <= DISAGREE * self.config.orange_radius}
            seen, apart = (at, False) if len(at) == 1 else (seen, True)
        if not seen or apart:
            return OrangeEstimate(np.full(3, np.nan), 0.0, False, "none", front, wrist, unsettled or apart)
        # Of the whole views (occlusion and the image border shift a blob's centre), the one with
        # the most pixels (the closest camera); else the most complete view.
        whole = [n for n, e in seen.items() if e.confidence >= WHOLE]
        name = max(whole, key=lambda n: seen[n].pixels) if whole else max(seen, key=lambda n: seen[n].confidence)
        best = seen[name]
        return OrangeEstimate(best.xyz.copy(), best.confidence, False, name, front, wrist, unsettled)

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

    def _blobs(self, rgb: np.ndarray, calib: CameraCalibration) -> tuple[Blob, ...]:
        """The round orange-coloured blobs, largest first: found on a coarse copy, measured at full
        resolution (centroid, area, the sphere their outline fits)."""
        import cv2

        h, w = rgb.shape[:2]
        step = max(1, w // COARSE_WIDTH)
        # Every step-th pixel (what rgb[::step, ::step] holds, less a partial last row or column);
        # OpenCV's nearest-neighbour resize gathers them 4x faster than a strided numpy copy.
        coarse = cv2.resize(rgb[: h - h % step, : w - w % step], (w // step, h // step), interpolation=cv2.INTER_NEAREST)
        # The coarse blobs' outer outlines (8-connected, as components are), ordered by the pixels
        # they cover: the polygon through the boundary pixels' centres plus the half pixel around it.
        found, _ = cv2.findContours(self._mask(coarse), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        size = np.array([cv2.contourArea(c) + 0.5 * len(c) + 1.0 for c in found])
        out = []
        for i in np.argsort(-size, kind="stable")[:CANDIDATES]:
            x, y, bw, bh = cv2.boundingRect(found[i])
            x0, y0 = max(0, (x - 1) * step), max(0, (y - 1) * step)
            x1, y1 = min(w, (x + bw + 1) * step), min(h, (y + bh + 1) * step)
            # Opened: a camera's compression and noise leave one-pixel spurs and specks on a mask's
            # edge, which an outline test would read as shape.
            mask = cv2.morphologyEx(self._mask(np.ascontiguousarray(rgb[y0:y1, x0:x1])), cv2.MORPH_OPEN, _OPEN)
            contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            if not contours:
                continue
            contour = max(contours, key=len)
            if len(contours) > 1:  # a neighbour's pixels in the box: this blob alone
                alone = np.zeros_like(mask)
                cv2.drawContours(alone, [contour], -1, 255, cv2.FILLED)
                mask = cv2.bitwise_and(mask, alone)
            m = cv2.moments(mask, binaryImage=True)
            if m["m00"] < MIN_BLOB_PX:
                continue
            pts = outline(contour, (x0, y0), (w, h))
            fit = None if pts is None else fit_sphere(calib, pts, OUTLINE_TOL_PX)
            if fit is None or not fit.round(*ROUND):
                continue  # not a sphere's outline: a box, the arm's edge, a scrap of colour
            clipped = bool((x0 == 0 and mask[:, 0].any()) or (y0 == 0 and mask[0].any())
                           or (x1 == w and mask[:, -1].any()) or (y1 == h and mask[-1].any()))
            out.append(Blob(np.array([x0 + m["m10"] / m["m00"], y0 + m["m01"] / m["m00"]]), float(m["m00"]), clipped, fit))
        return tuple(out)

    def _expected_area(self, calib: CameraCalibration, depth: float, radius: float | None = None) -> float:
        """Pixels a whole orange (of `radius`, default the nominal) covers at `depth` (m along the
        optical axis)."""
        r = self.config.orange_radius if radius is None else radius
        return float(np.pi * calib.K[0, 0] * calib.K[1, 1] * (r / depth) ** 2)

    def _resting_radius(self, fit: SphereFit, pose: Pose) -> float | None:
        """The radius the fitted sphere has if it rests on the table, or on the basket floor where
        that puts it in the basket (None: no resting sphere makes this cone)."""
        cfg = self.config
        ray = pose.rotation @ fit.ray
        r = resting_radius(fit, ray, pose.translation, cfg.table_z)
        if r is not None and self.in_basket(pose.translation + r / fit.sin_alpha * ray):
            r = resting_radius(fit, ray, pose.translation, cfg.basket_goal[2] - cfg.orange_radius)
        return r

    def _camera_estimate(self, blob: Blob, calib: CameraCalibration, pose: Pose,
                         grasp: np.ndarray | None) -> CameraEstimate | None:
        """The camera's estimate of a candidate blob (None: not the orange, or too little of it);
        with the gripper closed (`grasp` given), `at_grasp` says whether it sits where a held
        orange would, at the pixel, size and distance forward kinematics give."""
        fit, nominal = blob.sphere, self.config.orange_radius
        lo, hi = self.config.radius_range
        lo, hi = lo - RADIUS_TOL, hi + RADIUS_TOL
        to_cam = pose.inverse()
        r_hat = self._resting_radius(fit, pose)
        if r_hat is not None and r_hat < lo:
            return None  # too small for an orange: a ball, a bead, a far-off thing
        resting, rest, radius = r_hat is not None and r_hat <= hi, None, nominal  # else too big to rest: lifted
        if resting:
            radius = nominal if abs(r_hat - nominal) <= RADIUS_TOL else float(np.clip(r_hat, *self.config.radius_range))
            rest = self._on_rest_plane(pose.translation, pose.rotation @ fit.ray, radius)
        g_cam = None if grasp is None else to_cam.apply(grasp)
        if g_cam is not None and g_cam[2] > 0.02:
            g_px = calib.project(g_cam)[0]
            expected = self._expected_area(calib, g_cam[2])
            r_held = float(np.linalg.norm(g_cam)) * fit.sin_alpha  # its radius if it is at the grasp point
            at_grasp = (np.linalg.norm(blob.centre - g_px) < AT_GRASP_RADIUS * np.sqrt(expected / np.pi)
                        and AT_GRASP_AREA[0] <= blob.area / expected <= AT_GRASP_AREA[1] and lo <= r_held <= hi)
            # A resting orange behind an open jaw sits at the front camera's grasp pixel too (5-12 cm
            # behind: 12-26 % farther, measured on the twin); where resting explains its size better
            # than the grasp point does and puts it elsewhere, it rests.
            if at_grasp and rest is not None and abs(r_hat - nominal) < abs(r_held - nominal):
                at_grasp = bool(np.linalg.norm(rest - grasp) <= nominal)
            if at_grasp:
                return CameraEstimate(grasp.copy(), min(1.0, blob.area / expected), True, blob.area)
        if resting and rest is None:
            return None
        xyz = rest if resting else pose.apply(fit.ray * nominal / fit.sin_alpha)  # lifted: distance from size
        ratio = blob.area / self._expected_area(calib, float(to_cam.apply(xyz)[2]), radius)
        return CameraEstimate(xyz, min(1.0, ratio), False, blob.area)  # `_one` applies min_confidence

    def _on_rest_plane(self, origin: np.ndarray, ray: np.ndarray, radius: float) -> np.ndarray | None:
        """Where the ray meets the plane of a resting orange's centre (of `radius`): the table, or
        the basket floor when the table point lies inside the basket."""
        if ray[2] > -1e-6:
            return None  # looking up or level: never meets the table
        cfg = self.config
        point = origin + (cfg.table_z + radius - origin[2]) / ray[2] * ray
        if self.in_basket(point):
            point = origin + (cfg.basket_goal[2] - cfg.orange_radius + radius - origin[2]) / ray[2] * ray
        return point
