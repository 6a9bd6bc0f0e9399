"""The twin's cameras and the orange estimator (perception core of issue #10)."""

from __future__ import annotations

import json

import mujoco
import numpy as np
import pytest
from twin_cameras import FakeTwinCamera

from cerevla_data.errors import InputError
from cerevla_data.perception.config import PerceptionConfig, read_config, write_config
from cerevla_data.perception.orange import PERCEPTION_NAMES, OrangeEstimator
from cerevla_data.perception.twin import twin_perception_config
from cerevla_data.rollout.runner import Runner
from cerevla_data.sim.render import TwinCameras
from cerevla_data.sim.render.model import RenderModelConfig, build_render_model
from cerevla_data.sim.scene import SceneConfig, build_model
from cerevla_data.sim.tasks.base import APPROACH, PLACE
from cerevla_data.sim.twin import Twin

pytestmark = pytest.mark.usefixtures("gl")
W, H = 320, 240


def sphere_image_centre(centre_cam: np.ndarray, radius: float) -> np.ndarray:
    """Normalized image coordinates (2,) of the centre of a sphere's silhouette (an ellipse).

    Off the optical axis the silhouette's centre lies outward of the centre's projection: at
    (tan(theta + alpha) + tan(theta - alpha)) / 2 along the radial direction, theta the centre's
    angle off the axis, alpha the sphere's angular radius (pinhole, undistorted coordinates).
    """
    p = np.asarray(centre_cam, np.float64)
    off = np.hypot(p[0], p[1])
    if off < 1e-12:
        return np.zeros(2)
    theta, alpha = np.arctan2(off, p[2]), np.arcsin(min(1.0, radius / np.linalg.norm(p)))
    return p[:2] / off * (np.tan(theta + alpha) + np.tan(theta - alpha)) / 2


@pytest.fixture(scope="module")
def cams(gl):
    with TwinCameras(width=W, height=H) as c:
        yield c


@pytest.fixture(scope="module")
def episode():
    """Seed 1 under the expert: approach, grasp, carry, release (106 ticks)."""
    twin = Twin()
    log = Runner(twin).run(1, "expert", record=True).log.arrays()
    held = []
    for state in log["sim_state"]:
        twin.physics.set_state(state)
        held.append(twin.task.is_grasped(twin.physics))
    return twin, log, np.array(held)


def test_render_model_has_the_physics_layout(cams):
    physics, render = build_model(SceneConfig()), cams.model
    assert (render.nq, render.nv, render.nu, render.nbody) == (physics.nq, physics.nv, physics.nu, physics.nbody)
    assert [render.body(i).name for i in range(render.nbody)] == [physics.body(i).name for i in range(physics.nbody)]
    assert render.mesh_facenum.sum() < physics.mesh_facenum.sum() / 10  # decimated visual meshes
    assert render.ncam == 2 and physics.ncam == 0


def test_images_from_state_and_from_mjdata_agree(cams, episode):
    twin, log, _ = episode
    state = log["sim_state"][40]
    from_state = cams.render(state)
    twin.physics.set_state(state)
    from_data = cams.render(twin.physics.data)
    for name in ("front", "wrist"):
        assert from_state[name].shape == (H, W, 3) and from_state[name].dtype == np.uint8
        np.testing.assert_array_equal(from_state[name], from_data[name])
    assert not np.array_equal(from_state["front"], cams.render(log["sim_state"][0])["front"])  # the arm moved
    with pytest.raises(ValueError, match="sim_state has shape"):
        cams.render(state[:-1])


def test_multisampling_is_each_cameras_own(cams, episode):
    """Instances share the cached render model; one's `samples` must not change another's images."""
    _, log, _ = episode
    state = log["sim_state"][40]
    before = cams.render(state)["front"]  # the default: no multisampling
    with TwinCameras(width=W, height=H) as fresh, TwinCameras(width=W, height=H, samples=4) as smooth:
        smoothed = smooth.render(state)["front"]  # made before `fresh` makes its GL context
        np.testing.assert_array_equal(fresh.render(state)["front"], before)
    edges = np.any(smoothed != before, axis=-1)
    assert 0 < edges.mean() < 0.1  # only the edges' pixels differ


def test_the_coarser_table_grid_barely_changes_the_images(cams, episode):
    """The table is drawn as a 5 cm grid, not the physics scene's 1 cm (its cost on a CPU renderer);
    the lighting interpolated over larger quads moves a pixel by a few grey levels at most, and
    under one on average, in either camera (the wrist camera, near the table, the most)."""
    _, log, _ = episode
    assert cams.model.geom_size[cams.model.geom("table").id, 2] == RenderModelConfig().table_grid_m == 0.05
    with TwinCameras(width=W, height=H, model_cfg=RenderModelConfig(table_grid_m=0.01)) as fine:
        assert fine.model.geom_size[fine.model.geom("table").id, 2] == 0.01
        for state in log["sim_state"][::25]:
            coarse, detailed = cams.render(state), fine.render(state)
            for name in cams.cameras:
                diff = np.abs(coarse[name].astype(int) - detailed[name])
                assert diff.max() <= 4 and diff.mean() < 1, name


def test_calibration_projects_the_orange_onto_its_pixels(cams, episode):
    """The true calibration (intrinsics from fovy, pose) puts the orange's silhouette where its
    segmentation mask is, in both cameras (conventions: pixel centres, axes, wrist parent)."""
    from cerevla_data.perception.calibration import Pose

    twin, log, _ = episode
    checked = {"front": 0, "wrist": 0}
    for state in log["sim_state"][:60:6]:
        twin.physics.set_state(state)
        cams.set_state(state)
        d, m = twin.physics.data, twin.model
        orange = d.xpos[m.body("orange").id]
        gripper = Pose(d.xmat[m.body("gripper").id].reshape(3, 3).copy(), d.xpos[m.body("gripper").id].copy())
        for name in checked:
            calib = cams.calibration(name)
            pose = gripper.compose(calib.pose) if calib.parent == "gripper" else calib.pose
            mask = cams.orange_mask(name, occluders=False)
            ys, xs = np.nonzero(mask)
            if len(xs) < 50 or mask[[0, -1]].any() or mask[:, [0, -1]].any():
                continue  # too small or cut by the image border
            # A sphere's silhouette is an ellipse centred outward of its centre's projection.
            px = calib.K[:2, 2] + calib.K[0, 0] * sphere_image_centre(pose.inverse().apply(orange), 0.025)
            np.testing.assert_allclose([xs.mean(), ys.mean()], px, atol=1.0)
            checked[name] += 1
    assert min(checked.values()) >= 2, checked


def test_fake_lerobot_camera_renders_the_given_state(cams, episode):
    twin, log, _ = episode
    twin.physics.set_state(log["sim_state"][60])
    cam = FakeTwinCamera("wrist", lambda: twin.physics.data, W, H)
    cam.connect()
    try:
        np.testing.assert_array_equal(cam.read(), cams.render(twin.physics.data)["wrist"])
    finally:
        cam.disconnect()
    assert not cam.is_connected


@pytest.fixture(scope="module")
def estimator(cams):
    return OrangeEstimator(twin_perception_config(cams))


def test_estimator_follows_the_orange_through_an_episode(cams, estimator, episode):
    twin, log, held = episode
    errors, stages, detected_held = [], [], []
    for t in range(0, len(log["sim_state"]), 4):
        est = estimator.estimate(cams.render(log["sim_state"][t]), log["state"][t])
        errors.append(np.linalg.norm(est.xyz - log["env_state"][t][:3]))
        stages.append(estimator.stage(est) == log["stage"][t])
        detected_held.append(est.held == held[t])
        feats = est.features()
        assert feats.shape == (len(PERCEPTION_NAMES),) and feats.dtype == np.float32 and np.isfinite(feats).all()
        assert feats[8] == float(est.held) and 0 <= est.confidence <= 1
        np.testing.assert_array_equal(estimator.env_state(est)[3:], estimator.config.basket_goal)
    errors = np.array(errors)
    assert np.isfinite(errors).all()
    assert np.median(errors) < 0.005 and np.percentile(errors, 90) < 0.015
    assert np.mean(stages) > 0.9 and np.mean(detected_held) > 0.9
    assert held.any() and (~held).any()


def test_unseen_orange_is_nan_with_zero_features(cams, estimator, episode):
    twin, log, _ = episode
    twin.physics.set_state(log["sim_state"][0])
    q = twin.model.joint("orange").qposadr[0]
    twin.physics.data.qpos[q : q + 3] = [1.5, 0.0, 0.025]  # behind the front camera, out of every view
    mujoco.mj_forward(twin.model, twin.physics.data)
    est = estimator.estimate(cams.render(twin.physics.data), log["state"][0])
    assert not est.known and np.isnan(est.xyz).all() and est.source == "none" and not est.held
    np.testing.assert_array_equal(est.features(), np.zeros(9, np.float32))
    assert estimator.stage(est) == APPROACH and np.isnan(estimator.env_state(est)[:3]).all()


def test_orange_in_the_basket_is_on_the_basket_floor(cams, estimator, episode):
    twin, log, _ = episode
    est = estimator.estimate(cams.render(log["sim_state"][-1]), log["state"][-1])
    goal = np.array(estimator.config.basket_goal)
    assert est.known and abs(est.xyz[2] - goal[2]) < 1e-9
    assert np.linalg.norm(est.xyz - log["env_state"][-1][:3]) < 0.006
    assert estimator.stage(est) == PLACE


def test_estimate_is_deterministic(cams, estimator, episode):
    _, log, _ = episode
    images = cams.render(log["sim_state"][50])
    a, b = estimator.estimate(images, log["state"][50]), estimator.estimate(dict(images), log["state"][50].copy())
    np.testing.assert_array_equal(a.xyz, b.xyz)
    assert (a.confidence, a.held, a.source) == (b.confidence, b.held, b.source)
    # LeRobot dataset keys work as well as camera names.
    c = estimator.estimate({f"observation.images.{k}": v for k, v in images.items()}, log["state"][50])
    np.testing.assert_array_equal(a.xyz, c.xyz)


def test_bad_frames_are_one_clear_error(cams, estimator, episode):
    _, log, _ = episode
    images = cams.render(log["sim_state"][0])
    joints = log["state"][0]
    with pytest.raises(InputError, match="no image for camera 'wrist'"):
        estimator.estimate({"front": images["front"]}, joints)
    with pytest.raises(InputError, match=r"camera 'front'.*\(240, 320, 3\) uint8"):
        estimator.estimate({**images, "front": images["front"][::2, ::2]}, joints)
    with pytest.raises(InputError, match="uint8"):
        estimator.estimate({**images, "front": images["front"].astype(np.float32)}, joints)
    with pytest.raises(InputError, match="6 finite follower positions"):
        estimator.estimate(images, joints[:5])


def test_config_round_trips_and_bad_files_name_themselves(tmp_path, estimator):
    path = write_config(estimator.config, tmp_path / "perception.json")
    again = read_config(path)
    assert again.to_dict() == estimator.config.to_dict()
    with pytest.raises(InputError, match="not found") as err:
        read_config(tmp_path / "missing.json")
    assert "missing.json" in str(err.value)
    (tmp_path / "corrupt.json").write_text("{ not json")
    with pytest.raises(InputError, match="corrupt.json: not a readable JSON"):
        read_config(tmp_path / "corrupt.json")
    doc = json.loads(path.read_text())
    del doc["cameras"]["front"]
    (tmp_path / "nofront.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match="nofront.json: needs a calibration for the 'front' camera"):
        read_config(tmp_path / "nofront.json")
    doc = json.loads(path.read_text())
    doc["cameras"]["front"]["K"] = [[1, 0], [0, 1]]
    (tmp_path / "badk.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match=r"badk.json: cameras.front.K must be \(3, 3\)"):
        read_config(tmp_path / "badk.json")
    with pytest.raises(ValueError, match="needs a 'front' camera"):
        PerceptionConfig(cameras={}, basket_goal=(0, 0, 0), basket_inner_half=0.1)


def test_render_model_leaves_the_physics_model_alone():
    """The physics MJB (the shipped sample's replays) is what `build_model` compiles, untouched by
    the render model built from the same spec."""
    physics = build_model(SceneConfig())
    before = physics.mesh_facenum.sum(), physics.ngeom, physics.ncam
    build_render_model(SceneConfig())
    assert (physics.mesh_facenum.sum(), physics.ngeom, physics.ncam) == before
