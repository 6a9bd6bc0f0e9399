"""A sphere's silhouette as a cone of viewing rays: what tells the orange from other orange things.

Every viewing ray that grazes a sphere makes the same angle alpha with the ray to its centre c:
ray . c = cos(alpha). So v = c / cos(alpha) solves rays @ v = 1, linear in v: three outline rays
fix it, least squares on all of them refines it. The fit is exact for any pinhole (the rays are
undistorted) and off the optical axis, where the silhouette is an ellipse, not a circle. It finds
the arc of a partly hidden orange among the occluder's straight edges (RANSAC over deterministic
triples of outline points: same frame, same fit), and it tells a sphere from a box, whose outline
no cone fits. From the cone and the plane a resting sphere's centre lies on, its radius follows
(`resting_radius`): the orange's size is measured, not assumed.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from cerevla_data.perception.calibration import CameraCalibration

MIN_OUTLINE = 16  # outline points a fit needs (an orange a few pixels across is not judged)
MAX_OUTLINE = 120  # outline points a fit uses (evenly spread: the cost stays flat with size)
WHOLE_FIT = 0.95  # a one-step fit this many outline points agree with needs no RANSAC
SPAN_BINS = 36  # the outline's angular coverage around the centre, in 10-degree sectors


@dataclass(frozen=True)
class SphereFit:
    ray: np.ndarray  # (3,) unit ray to the sphere's centre, camera frame
    sin_alpha: float  # sine of the silhouette's angular radius: radius / distance
    inliers: float  # fraction of the outline (off the image border) on the cone
    span: float  # fraction of the turn around the centre that those inliers cover
    outside: float  # fraction of the outline outside the cone

    def round(self, min_span: float, max_outside: float) -> bool:
        """At least `min_span` of a sphere's outline in view and (nearly) nothing outside it. What
        hides part of an orange (a jaw, the arm, its own shadow side in a dim room) cuts into
        the silhouette; a box's corners stick out of any cone that fits the rest of it."""
        return self.span >= min_span and self.outside <= max_outside


def outline(contour: np.ndarray, offset: tuple[int, int], image_size: tuple[int, int]) -> np.ndarray | None:
    """(n, 2) pixel coordinates of an OpenCV contour (found in a crop whose top-left pixel is
    `offset` in an image of `image_size` (w, h)), at most MAX_OUTLINE of them, evenly spread,
    pushed half a pixel outward (a contour runs through boundary pixel centres, the silhouette's
    edge half a pixel beyond); points on the image border are dropped (the border, not the
    object, makes them). None when fewer than MIN_OUTLINE remain."""
    pts = contour.reshape(-1, 2)[:: max(1, len(contour) // MAX_OUTLINE)].astype(np.float64) + offset
    w, h = image_size
    inside = (pts[:, 0] > 0) & (pts[:, 1] > 0) & (pts[:, 0] < w - 1) & (pts[:, 1] < h - 1)
    out = pts - pts.mean(axis=0)
    pts = pts + 0.5 * out / np.maximum(np.sqrt((out * out).sum(axis=1, keepdims=True)), 1e-9)
    pts = pts[inside]
    return pts if len(pts) >= MIN_OUTLINE else None


@lru_cache(maxsize=256)
def _triples(n: int) -> np.ndarray:
    """Deterministic index triples spread along an outline of n points: wide ones for a whole
    silhouette, narrow ones that fit inside the arc of a partly hidden one."""
    starts = np.arange(0, n, max(1, n // 10))
    out = [np.stack([starts, starts + k, starts + 2 * k], axis=1) for k in sorted({n // 3, n // 5, n // 8}) if k >= 2]
    return np.concatenate(out) % n


def fit_sphere(calib: CameraCalibration, pixels: np.ndarray, tol_px: float) -> SphereFit | None:
    """The cone that most outline pixels lie on within `tol_px`; None when none is found. A whole
    silhouette's outline fits in one least-squares step; only a partly hidden one needs RANSAC."""
    rays = calib.rays(pixels)
    n = len(rays)
    tol = tol_px / calib.K[0, 0]
    v = _least_squares(rays)
    off = None if v is None else _off(rays, v[None])[0]
    if off is None or np.count_nonzero(np.abs(off) < tol) < WHOLE_FIT * n:
        a = rays[_triples(n)]  # (t, 3, 3)
        try:  # v with r . v = 1 for each triple's three rays
            v = np.linalg.solve(a, np.ones((len(a), 3, 1)))[..., 0]
        except np.linalg.LinAlgError:  # three rays in one plane (collinear pixels): drop those triples
            a = a[np.abs(np.linalg.det(a)) > 1e-12]
            if not len(a):
                return None
            v = np.linalg.solve(a, np.ones((len(a), 3, 1)))[..., 0]
        off = _off(rays, v)
        keep = np.abs(off[np.count_nonzero(np.abs(off) < tol, axis=1).argmax()]) < tol
        if np.count_nonzero(keep) < 3:
            return None
        v = _least_squares(rays[keep])
        if v is None:
            return None
        off = _off(rays, v[None])[0]
    keep = np.abs(off) < tol
    norm = float(np.sqrt(v @ v))
    if norm <= 1.0 or v[2] <= 0:
        return None  # cos(alpha) >= 1, or the cone points behind the camera
    ray = v / norm
    return SphereFit(ray, float(np.sqrt(1.0 - 1.0 / norm**2)), np.count_nonzero(keep) / n, _span(rays[keep], ray),
                     np.count_nonzero(off > tol) / n)


def _least_squares(rays: np.ndarray) -> np.ndarray | None:
    """v minimising |rays @ v - 1| (normal equations); None when the rays do not fix it."""
    try:
        return np.linalg.solve(rays.T @ rays, rays.sum(axis=0))
    except np.linalg.LinAlgError:
        return None


def _off(rays: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(t, n) angle (rad) of each ray outside (+) or inside (-) each cone v: rays . v = 1 on it,
    and the angle off it is about (1 - rays . v) * cos(alpha) / sin(alpha)."""
    cos_a = 1.0 / np.maximum(np.sqrt((v * v).sum(axis=1, keepdims=True)), 1.0 + 1e-12)
    return (1.0 - v @ rays.T) * cos_a / np.maximum(np.sqrt(1.0 - cos_a**2), 1e-9)


def _span(rays: np.ndarray, c: np.ndarray) -> float:
    """Fraction of the sectors around the direction c that rays fall in."""
    x = np.array([-c[2], 0.0, c[0]])  # c x (0, 1, 0): c never points along the image's y axis
    x /= np.sqrt(x @ x)
    y = np.array([c[1] * x[2] - c[2] * x[1], c[2] * x[0] - c[0] * x[2], c[0] * x[1] - c[1] * x[0]])
    sector = ((np.arctan2(rays @ y, rays @ x) + np.pi) * (SPAN_BINS / (2 * np.pi))).astype(int) % SPAN_BINS
    return np.count_nonzero(np.bincount(sector, minlength=SPAN_BINS)) / SPAN_BINS


def resting_radius(fit: SphereFit, ray_base: np.ndarray, origin: np.ndarray, floor_z: float) -> float | None:
    """The radius of the sphere this cone would be if it rested on the plane z = `floor_z`: its
    centre lies at floor_z + r along the ray, and r = distance * sin(alpha). None when no such
    sphere exists (the ray does not descend steeply enough)."""
    down = float(ray_base[2]) - fit.sin_alpha
    if down >= -1e-9:
        return None
    distance = (floor_z - float(origin[2])) / down
    return distance * fit.sin_alpha if distance > 0 else None
