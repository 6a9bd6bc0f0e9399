"""Geometry read off the compiled LIBERO scene: collision boxes, surfaces, handles.

Everything is a pure function of the MuJoCo model and the current data, so the relation map
and the stage built from it need no Python-side state beyond the exact snapshot.
"""

from __future__ import annotations

import mujoco
import numpy as np

RAY_CLEARANCE = 0.25  # m: surfaces are found by a ray cast down from this far above a point


def collision_geoms(model: mujoco.MjModel, body: int) -> np.ndarray:
    """Geom ids of `body` that collide (LIBERO's objects keep visual meshes in other geoms)."""
    ids = np.nonzero(model.geom_bodyid == body)[0]
    return ids[(model.geom_contype[ids] != 0) | (model.geom_conaffinity[ids] != 0)]


def world_box(model: mujoco.MjModel, data: mujoco.MjData, geoms: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned world box (lo, hi) around the geoms' own bounding boxes."""
    boxes = geom_boxes(model, data, geoms)
    return boxes[:, 0].min(axis=0), boxes[:, 1].max(axis=0)


def geom_boxes(model: mujoco.MjModel, data: mujoco.MjData, geoms: np.ndarray) -> np.ndarray:
    """(n, 2, 3) axis-aligned world boxes (lo, hi) of each geom's own bounding box."""
    mat = data.geom_xmat[geoms].reshape(-1, 3, 3)
    centre = data.geom_xpos[geoms] + np.einsum("gij,gj->gi", mat, model.geom_aabb[geoms, :3])
    half = np.einsum("gij,gj->gi", np.abs(mat), model.geom_aabb[geoms, 3:])
    return np.stack([centre - half, centre + half], axis=1)


def surface_below(model: mujoco.MjModel, data: mujoco.MjData, point: np.ndarray, exclude_body: int,
                  skip_bodies: np.ndarray, start: float = RAY_CLEARANCE) -> float:
    """Height of the first collision surface under `point` (a ray cast down from `start` above it).

    Only collision geoms (group 0) count; `exclude_body` (the object being placed) and
    `skip_bodies` (the robot, which may hang above the spot) are passed through, so the surface is
    where that object would come to rest.
    """
    origin = np.array([point[0], point[1], point[2] + start])
    down = np.array([0.0, 0.0, -1.0])
    groups = np.zeros(6, dtype=np.uint8)
    groups[0] = 1
    hit = np.zeros(1, dtype=np.int32)
    for _ in range(8):  # each pass steps just past one robot geom
        dist = mujoco.mj_ray(model, data, origin, down, groups, 1, exclude_body, hit)
        if dist < 0:
            return float(point[2])
        if model.geom_bodyid[hit[0]] not in skip_bodies:
            return float(origin[2] - dist)
        origin = origin + down * (dist + 1e-4)
    return float(point[2])


def own_surface(model: mujoco.MjModel, data: mujoco.MjData, point: np.ndarray, body: int,
                start: float = RAY_CLEARANCE) -> float:
    """Height of `body`'s own top surface under `point` (a ray cast down; other bodies passed
    through): a plate's floor inside its rim. `point`'s height when the ray misses the body."""
    origin = np.array([point[0], point[1], point[2] + start])
    down = np.array([0.0, 0.0, -1.0])
    groups = np.zeros(6, dtype=np.uint8)
    groups[0] = 1
    hit = np.zeros(1, dtype=np.int32)
    for _ in range(8):  # each pass steps just past one geom of another body
        dist = mujoco.mj_ray(model, data, origin, down, groups, 1, -1, hit)
        if dist < 0:
            break
        if model.geom_bodyid[hit[0]] == body:
            return float(origin[2] - dist)
        origin = origin + down * (dist + 1e-4)
    return float(point[2])


def clearance_above(model: mujoco.MjModel, data: mujoco.MjData, points: np.ndarray, exclude_body: int,
                    skip_bodies: np.ndarray, reach: float = RAY_CLEARANCE) -> float:
    """Free height above `points` (rays cast up; the object itself and the robot pass through)."""
    groups = np.zeros(6, dtype=np.uint8)
    groups[0] = 1
    hit, up, free = np.zeros(1, dtype=np.int32), np.array([0.0, 0.0, 1.0]), reach
    for p in points:
        origin = np.array(p, dtype=np.float64)
        for _ in range(8):
            dist = mujoco.mj_ray(model, data, origin, up, groups, 1, exclude_body, hit)
            if dist < 0 or origin[2] + dist - p[2] >= free:
                break
            if model.geom_bodyid[hit[0]] not in skip_bodies:
                free = origin[2] + dist - p[2]
                break
            origin = origin + up * (dist + 1e-4)
    return float(free)


def handle_geom(model: mujoco.MjModel, data: mujoco.MjData, joint: int, opening: np.ndarray | None) -> int:
    """The collision geom of a joint's moving body a hand pulls or pushes.

    Slide joint (a drawer): the geom furthest along the opening direction (the front handle).
    Hinge (a door, a knob): the geom furthest from the hinge axis (a handle, a knob's tab).
    """
    geoms = collision_geoms(model, int(model.jnt_bodyid[joint]))
    centres = data.geom_xpos[geoms]
    if model.jnt_type[joint] == mujoco.mjtJoint.mjJNT_SLIDE:
        return int(geoms[np.argmax(centres @ opening)])
    axis, anchor = data.xaxis[joint], data.xanchor[joint]
    off = centres - anchor
    radial = off - np.outer(off @ axis, axis)
    return int(geoms[np.argmax(np.linalg.norm(radial, axis=1))])


def rotate_about(point: np.ndarray, anchor: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    """`point` turned by `angle` about the line through `anchor` along unit `axis` (Rodrigues)."""
    v = point - anchor
    c, s = np.cos(angle), np.sin(angle)
    return anchor + v * c + np.cross(axis, v) * s + axis * (axis @ v) * (1 - c)
