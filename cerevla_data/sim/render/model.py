"""The twin's render model: the physics scene plus cameras, light meshes and textures.

The physics model (`scene.build_model`) is never touched: its compiled bytes key the shipped
sample's replays and the MJB cache. This model is built from the same spec (same bodies, joints
and actuators, hence the same qpos and mjSTATE_INTEGRATION layout), then for drawing only:
- the arm's 322k-triangle visual meshes are welded (0.5 mm grid, which removes the CAD slivers
  that stop quadric decimation) and decimated with `fast-simplification`; the collision copies
  of the meshes are dropped (rendering never needs contacts);
- a front camera looking at the workspace and a wrist camera on the gripper body;
- a wood-grain table texture, matte materials, soft lighting, shadows off;
- the table drawn as a coarser grid (see `RenderModelConfig.table_grid_m`).
Compiled models are cached as MJB under the project's cache folder, keyed like the physics one.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from functools import lru_cache
from importlib.metadata import version
from pathlib import Path

import mujoco
import numpy as np

from cerevla_data.atomic import atomic_path
from cerevla_data.sim.scene import SceneConfig, _cache_path, arm_mjcf_path, build_model, build_spec

# Camera placements, like a typical SO-101 setup. The front camera stands across the table
# facing the robot; the wrist camera sits on the fixed jaw's back looking along the jaws.
FRONT_POS = (0.62, 0.04, 0.42)
FRONT_TARGET = (0.15, 0.04, 0.02)
FRONT_FOVY = 50.0  # degrees, vertical (a typical USB webcam)
# Wrist camera in the `gripperframe` site's axes (x out along the jaws, z toward the moving
# jaw), relative to the grasp point; it looks at a point just beyond the grasp point.
WRIST_OFFSET = (-0.06, 0.03, -0.02)
WRIST_LOOK = (0.02, 0.0, 0.0)
WRIST_FOVY = 70.0  # wide-angle wrist cameras
ORANGE_GROUP = 1  # the orange alone in its geom group, so a mask of it can be rendered (truth)
TABLE_TEXTURE_SIZE = 256


@dataclass(frozen=True)
class RenderModelConfig:
    """What the render model depends on besides the scene."""

    decimate: bool = True
    target_fraction: float = 0.05  # triangles kept per arm mesh
    weld_m: float = 0.0005  # vertex weld grid before decimation
    # MuJoCo draws a plane as a grid of quads at its third size (the physics scene's 1 cm: 40,000
    # quads for the 2 m table). On Mesa's CPU renderer that grid was the front camera's largest
    # cost. At 5 cm the lighting, interpolated over larger quads, moves a pixel by 4 grey levels at
    # most (the wrist camera near the table; under 1 on average) and the estimator's error not at
    # all (benchmarks/README.md).
    table_grid_m: float = 0.05


def look_at(pos: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Quaternion of a MuJoCo camera (looks along its -z, y up) at `pos` looking at `target`."""
    forward = np.asarray(target, float) - pos
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    rot = np.stack([right, np.cross(right, forward), -forward], axis=1)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, rot.ravel())
    return quat


def quat_mat(quat) -> np.ndarray:
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(quat, float))
    return mat.reshape(3, 3)


def _mesh_in_file_frame(model: mujoco.MjModel, i: int) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and faces of compiled mesh `i`, back in its file's frame (the compiler centres
    and rotates meshes and compensates in the geoms; a rebuilt mesh must start from the file's)."""
    v = model.mesh_vert[model.mesh_vertadr[i] : model.mesh_vertadr[i] + model.mesh_vertnum[i]].astype(np.float64)
    f = model.mesh_face[model.mesh_faceadr[i] : model.mesh_faceadr[i] + model.mesh_facenum[i]].astype(np.int64)
    return v @ quat_mat(model.mesh_quat[i]).T + model.mesh_pos[i], f


def _simplifier():
    try:
        import fast_simplification  # the `perception` extra; only a rebuilt render model needs it
    except ImportError:
        raise ModuleNotFoundError("the twin's render meshes are decimated with fast-simplification: "
                                  "pip install -e .[perception]", name="fast_simplification") from None
    return fast_simplification


def decimate(verts: np.ndarray, faces: np.ndarray, fraction: float, weld_m: float) -> tuple[np.ndarray, np.ndarray]:
    fast_simplification = _simplifier()

    _, first, inverse = np.unique(np.round(verts / weld_m), axis=0, return_index=True, return_inverse=True)
    welded = inverse.reshape(-1)[faces]
    keep = (welded[:, 0] != welded[:, 1]) & (welded[:, 1] != welded[:, 2]) & (welded[:, 0] != welded[:, 2])
    target = max(64, int(len(faces) * fraction))
    return fast_simplification.simplify(verts[first], welded[keep], target_count=target)


def _light_meshes(spec: mujoco.MjSpec, physics: mujoco.MjModel, cfg: RenderModelConfig) -> None:
    """Visual geoms get (decimated) copies of their meshes; collision geoms go."""
    for i in range(physics.nmesh):
        name = physics.mesh(i).name
        verts, faces = _mesh_in_file_frame(physics, i)
        if cfg.decimate:
            verts, faces = decimate(verts, faces, cfg.target_fraction, cfg.weld_m)
        spec.add_mesh(name=f"{name}_render", uservert=verts.astype(np.float32).ravel(),
                      userface=faces.astype(np.int32).ravel())
    for geom in list(spec.geoms):
        if geom.type == mujoco.mjtGeom.mjGEOM_MESH:
            if geom.group == 2:
                geom.meshname = f"{geom.meshname}_render"
            else:
                spec.delete(geom)
    for i in range(physics.nmesh):
        spec.delete(spec.mesh(physics.mesh(i).name))


def _wood(size: int) -> np.ndarray:
    """A deterministic wood-grain texture around 1.0 (the material's rgba sets the colour)."""
    rng = np.random.default_rng(0)
    y, x = np.mgrid[0:size, 0:size] / size
    warp = 0.04 * np.sin(2 * np.pi * (3 * y + rng.uniform()))
    grain = np.sin(2 * np.pi * (6 * (x + warp) + 0.3 * np.sin(2 * np.pi * y)))
    noise = rng.normal(0, 1, (size, size))
    value = 0.94 + 0.04 * grain + 0.02 * noise
    rgb = np.clip(np.stack([value, value * 0.98, value * 0.95], axis=-1), 0, 1)
    return (rgb * 255).astype(np.uint8)


def _looks(spec: mujoco.MjSpec, cfg: RenderModelConfig) -> None:
    tex = spec.add_texture(name="table_wood", type=mujoco.mjtTexture.mjTEXTURE_2D, width=TABLE_TEXTURE_SIZE,
                           height=TABLE_TEXTURE_SIZE, nchannel=3)
    tex.data = _wood(TABLE_TEXTURE_SIZE).tobytes()
    table = spec.geom("table")
    mat = spec.add_material(name="table_wood", rgba=table.rgba, texrepeat=[8, 8], specular=0.1, shininess=0.1)
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "table_wood"
    table.material = "table_wood"
    table.size = [*table.size[:2], cfg.table_grid_m]
    orange = spec.geom("orange")
    orange.group = ORANGE_GROUP
    spec.add_material(name="orange_skin", rgba=orange.rgba, specular=0.25, shininess=0.2)
    orange.material = "orange_skin"
    spec.add_material(name="basket_wicker", rgba=spec.geom("basket_floor").rgba, specular=0.05, shininess=0.05)
    for geom in spec.geoms:
        if geom.name.startswith("basket_"):
            geom.material = "basket_wicker"
    # Light sums stay under 1 on a surface facing every light: a brighter orange would clip
    # to yellow, as an over-exposed camera shows it.
    for light in spec.lights:
        light.castshadow = False
        light.diffuse = [0.6] * 3
    head = spec.visual.headlight
    head.ambient, head.diffuse, head.specular = [0.15] * 3, [0.1] * 3, [0.05] * 3
    spec.worldbody.add_light(name="fill", pos=[0.6, -0.4, 0.8], dir=[-0.6, 0.4, -0.8], diffuse=[0.12] * 3,
                             specular=[0.05] * 3, castshadow=False)


def _cameras(spec: mujoco.MjSpec) -> None:
    pos = np.array(FRONT_POS)
    spec.worldbody.add_camera(name="front", pos=pos, quat=look_at(pos, np.array(FRONT_TARGET), np.array([0, 0, 1.0])),
                              fovy=FRONT_FOVY)
    site = spec.site("gripperframe")
    axes = quat_mat(site.quat)  # columns: jaw axis, side, closing direction (gripper body frame)
    grasp = np.array(spec.site("grasp").pos)
    cam = grasp + axes @ np.array(WRIST_OFFSET)
    look = grasp + axes @ np.array(WRIST_LOOK)
    spec.body("gripper").add_camera(name="wrist", pos=cam, quat=look_at(cam, look, -axes[:, 2]), fovy=WRIST_FOVY)


def render_spec(scene: SceneConfig, cfg: RenderModelConfig) -> mujoco.MjSpec:
    spec = build_spec(scene)
    _light_meshes(spec, build_model(scene), cfg)
    _looks(spec, cfg)
    _cameras(spec)
    return spec


def _render_cache_path(scene: SceneConfig, cfg: RenderModelConfig, extra: bytes) -> Path:
    simplifier = version("fast-simplification") if cfg.decimate else "-"
    h = hashlib.sha256(f"{mujoco.__version__}|{scene!r}|{cfg!r}|{simplifier}".encode())
    for part in (Path(arm_mjcf_path()).read_bytes(), Path(__file__).read_bytes(), extra):
        h.update(part)
    # The physics cache's key covers scene.py; its folder is the project's cache folder.
    h.update(_cache_path(scene).name.encode())
    return _cache_path(scene).parent / f"so101_render-{h.hexdigest()[:16]}.mjb"


def cached_compile(spec_fn, scene: SceneConfig, cfg: RenderModelConfig, extra: bytes = b"") -> mujoco.MjModel:
    """Compile `spec_fn()` once per key; later calls load the MJB (decimation takes seconds)."""
    if cfg.decimate:
        _simplifier()
    path = _render_cache_path(scene, cfg, extra)
    if path.exists():
        try:
            return mujoco.MjModel.from_binary_path(str(path))
        except Exception:  # a damaged cache file is rebuilt below
            pass
    model = spec_fn().compile()
    try:
        with atomic_path(path) as tmp:
            mujoco.mj_saveModel(model, str(tmp), None)
    except OSError:
        pass
    return model


@lru_cache(maxsize=4)
def build_render_model(scene: SceneConfig = SceneConfig(), cfg: RenderModelConfig = RenderModelConfig()) -> mujoco.MjModel:
    return cached_compile(lambda: render_spec(scene, cfg), scene, cfg)


def _add_board(spec: mujoco.MjSpec, image: np.ndarray, width_m: float, height_m: float) -> None:
    """A mocap body `board` carrying a textured quad in the board's own frame (OpenCV's: x right,
    y down the printed page, z into the board; the printed face looks along -z)."""
    h, w = image.shape[:2]
    tex = spec.add_texture(name="board", type=mujoco.mjtTexture.mjTEXTURE_2D, width=w, height=h, nchannel=3)
    tex.data = np.repeat(image[..., None], 3, axis=2).tobytes()
    mat = spec.add_material(name="board", specular=0.0, shininess=0.0)
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "board"
    verts = np.array([[0, 0, 0], [width_m, 0, 0], [width_m, height_m, 0], [0, height_m, 0]], np.float32)
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)
    faces = np.array([[0, 2, 1], [0, 3, 2]], np.int32)  # counter-clockwise seen from -z
    spec.add_mesh(name="board", uservert=verts.ravel(), userface=faces.ravel(), usertexcoord=uv.ravel(),
                  userfacetexcoord=faces.ravel(), inertia=mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL)
    body = spec.worldbody.add_body(name="board", mocap=True)
    body.add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname="board", material="board", contype=0, conaffinity=0,
                  mass=0.01)


@lru_cache(maxsize=2)
def build_board_model(board_image_bytes: bytes, shape: tuple[int, int], width_m: float, height_m: float,
                      scene: SceneConfig = SceneConfig(), cfg: RenderModelConfig = RenderModelConfig()) -> mujoco.MjModel:
    """The render model plus a posable calibration board (`data.mocap_pos/quat[0]`)."""
    image = np.frombuffer(board_image_bytes, np.uint8).reshape(shape)

    def spec_fn() -> mujoco.MjSpec:
        spec = render_spec(scene, cfg)
        _add_board(spec, image, width_m, height_m)
        return spec

    return cached_compile(spec_fn, scene, cfg, extra=board_image_bytes + repr((shape, width_m, height_m)).encode())
