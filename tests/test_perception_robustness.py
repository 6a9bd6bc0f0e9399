"""Perception that survives a real table: the orange, not the largest orange-coloured thing; its
size measured, not assumed; held only when held; a camera bumped after calibration noticed.
(`benchmarks/bench_perception_robustness.py` measures the same at scale.)"""

from __future__ import annotations

import itertools
from dataclasses import replace

import mujoco
import numpy as np
import pytest

from cerevla_data.errors import InputError
from cerevla_data.perception.calibration import CameraCalibration, Pose
from cerevla_data.perception.config import PerceptionConfig
from cerevla_data.perception.monitor import CalibrationMonitor
from cerevla_data.perception.orange import CameraEstimate, OrangeEstimate, OrangeEstimator
from cerevla_data.perception.silhouette import fit_sphere
from cerevla_data.perception.tracking import OrangeTracker
from cerevla_data.perception.twin import twin_perception_config
from cerevla_data.sim.kinematics import Kinematics
from cerevla_data.sim.render.perturb import PerturbedCameras
from cerevla_data.sim.twin import Twin

W, H = 640, 480
CAMERA = CameraCalibration("front", W, H, np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]]), np.zeros(5),
                           "base", Pose(np.eye(3), np.zeros(3)))


def _sphere_outline(centre: np.ndarray, radius: float, n: int = 200) -> np.ndarray:
    """Pixels on the exact silhouette of a sphere seen by CAMERA (the cone of grazing rays)."""
    d = np.linalg.norm(centre)
    c = centre / d
    alpha = np.arcsin(radius / d)
    x = np.cross(c, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(c, x)
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    rays = np.cos(alpha) * c + np.sin(alpha) * (np.cos(t)[:, None] * x + np.sin(t)[:, None] * y)
    return CAMERA.project(rays)


def test_the_cone_fit_recovers_a_sphere_off_axis_and_half_hidden():
    centre = np.array([0.12, -0.08, 0.5])  # well off the optical axis: an ellipse, not a circle
    pts = _sphere_outline(centre, 0.025)
    fit = fit_sphere(CAMERA, pts, 1.0)
    assert fit.inliers == 1.0 and fit.span == 1.0 and fit.outside == 0.0
    np.testing.assert_allclose(fit.ray, centre / np.linalg.norm(centre), atol=1e-6)
    np.testing.assert_allclose(fit.sin_alpha, 0.025 / np.linalg.norm(centre), rtol=1e-6)
    # A straight occluder edge across it: the arc is still found, the edge lies inside the cone.
    arc = pts[pts[:, 0] < np.median(pts[:, 0]) + 5]
    edge = np.stack([np.full(40, arc[:, 0].max()), np.linspace(arc[:, 1].min(), arc[:, 1].max(), 40)], axis=1)
    half = fit_sphere(CAMERA, np.concatenate([arc, edge]), 1.0)
    np.testing.assert_allclose(half.ray, fit.ray, atol=1e-4)
    assert half.round(0.5, 0.05) and half.outside == 0.0


def test_a_square_outline_is_not_round():
    side = np.linspace(-20, 20, 41)
    square = np.concatenate([np.stack([side, np.full(41, v)], 1) for v in (-20, 20)]
                            + [np.stack([np.full(41, v), side], 1) for v in (-20, 20)]) + [320, 240]
    fit = fit_sphere(CAMERA, square, 1.0)
    assert fit is None or not fit.round(0.5, 0.05)


@pytest.fixture(scope="module")
def scene(gl):
    """The twin at its start posture, a 40 mm orange-coloured cube, a 15 mm ball and a ball of the
    orange's own size available."""
    twin = Twin()
    twin.reset(0)
    with PerturbedCameras(width=W, height=H, lookalikes=(("box", 0.02), ("sphere", 0.0075), ("sphere", 0.025))) as cams:
        yield twin, cams


def _estimate(est: OrangeEstimator, twin: Twin, cams: PerturbedCameras) -> OrangeEstimate:
    images = cams.render(twin.physics.data)
    return est.estimate({n: images[n] for n in est.config.cameras}, twin.units.from_radians(
        twin.physics.data.qpos[twin.physics.qpos_ids]))


def _put_orange(twin: Twin, xyz) -> None:
    q = twin.model.joint("orange").qposadr[0]
    twin.physics.data.qpos[q : q + 3] = xyz
    mujoco.mj_forward(twin.model, twin.physics.data)


@pytest.mark.parametrize("look", [0, 1])
def test_a_lookalike_is_never_taken_for_the_orange(scene, look):
    twin, cams = scene
    est = OrangeEstimator(twin_perception_config(PerturbedCameras(("front",), W, H)))
    cams.reset_perturbations()
    thing = np.array([0.28, -0.12, (0.02, 0.0075)[look]])
    cams.place_lookalike(look, thing, 0.5)
    _put_orange(twin, [0.2, 0.02, 0.025])
    seen = _estimate(est, twin, cams)
    assert seen.known and np.linalg.norm(seen.xyz - [0.2, 0.02, 0.025]) < 0.003
    _put_orange(twin, [0.2, 0.02, -0.3])  # the orange gone: the look-alike alone
    alone = _estimate(est, twin, cams)
    assert not alone.known, alone
    cams.reset_perturbations()


def test_an_orange_sized_ball_is_told_apart_by_where_the_orange_was(scene):
    """On one frame a ball of the orange's size and colour is an orange; over a run, the tracker
    keeps the orange it has been seeing, and takes the ball for it only once it alone persists."""
    twin, cams = scene
    config = twin_perception_config(cams)
    est = OrangeEstimator(config)
    tracker = OrangeTracker(est, confirm=3)
    cams.reset_perturbations()
    orange, ball = np.array([0.2, 0.02, 0.025]), np.array([0.27, -0.1, 0.025])
    _put_orange(twin, orange)
    joints = twin.units.from_radians(twin.physics.data.qpos[twin.physics.qpos_ids])

    def both():  # the frame through the estimator alone, then through the tracker
        images = cams.render(twin.physics.data)
        return est.estimate(images, joints), tracker.estimate(images, joints)

    alone, tracked = both()
    assert np.linalg.norm(tracked.xyz - orange) < 0.003 and np.linalg.norm(alone.xyz - orange) < 0.003
    cams.place_lookalike(2, ball)
    alone, tracked = both()
    assert not alone.known or np.linalg.norm(alone.xyz - orange) > 0.003  # the frame alone cannot tell
    assert np.linalg.norm(tracked.xyz - orange) < 0.003, tracked
    _put_orange(twin, [0.2, 0.02, -0.3])  # the orange gone, the arm far from both: the ball alone
    seen = [both() for _ in range(3)]
    assert all(np.linalg.norm(a.xyz - ball) < 0.003 for a, _ in seen)
    assert [t.known for _, t in seen] == [False, False, True] and tracker.rejected == 2
    assert np.linalg.norm(seen[-1][1].xyz - ball) < 0.003
    cams.reset_perturbations()


def test_a_first_sighting_beside_an_unsettled_lookalike_waits(scene):
    """With an orange-sized ball in view from the start, the frame says it saw two things, and a
    tracker with nothing known yet takes neither until a frame shows one alone."""
    twin, cams = scene
    est = OrangeEstimator(twin_perception_config(cams))
    tracker = OrangeTracker(est)
    cams.reset_perturbations()
    orange = np.array([0.2, 0.02, 0.025])
    _put_orange(twin, orange)
    joints = twin.units.from_radians(twin.physics.data.qpos[twin.physics.qpos_ids])
    clear = est.estimate(cams.render(twin.physics.data), joints)
    assert clear.known and not clear.ambiguous
    cams.place_lookalike(2, np.array([0.27, -0.1, 0.025]))
    images = cams.render(twin.physics.data)
    alone = est.estimate(images, joints)
    assert alone.ambiguous
    assert not tracker.estimate(images, joints).known and tracker.last is None
    cams.reset_perturbations()  # the ball gone: the orange alone
    tracked = tracker.estimate(cams.render(twin.physics.data), joints)
    assert np.linalg.norm(tracked.xyz - orange) < 0.003
    # an ambiguous estimate that still names a place is held off only while nothing is known
    tracker.reset()
    guess = OrangeEstimate(orange.copy(), 1.0, False, "wrist", ambiguous=True)
    assert not tracker.update(guess, np.array([0.0, 0.3, 0.2])).known
    tracker.update(OrangeEstimate(orange.copy(), 1.0, False, "wrist"), np.array([0.0, 0.3, 0.2]))
    assert tracker.update(guess, np.array([0.0, 0.3, 0.2])).known


def test_a_bigger_orange_is_measured_not_assumed(scene):
    twin, cams = scene
    est = OrangeEstimator(twin_perception_config(PerturbedCameras(("front",), W, H)))
    cams.reset_perturbations()
    cams.set_orange_radius(0.029)
    _put_orange(twin, [0.22, -0.05, 0.029])
    e = _estimate(est, twin, cams)
    cams.reset_perturbations()
    assert e.known and not e.held and np.linalg.norm(e.xyz - [0.22, -0.05, 0.029]) < 0.004, e.xyz


def test_an_open_jaw_in_front_of_the_orange_is_not_a_grasp(scene):
    """The open gripper between the orange and the front camera, at the closure range the held test
    runs in: the front camera sees the orange at the grasp pixel, the wrist camera does not; a
    front camera alone sees it too far away, resting where a resting orange's size puts it."""
    twin, cams = scene
    config = twin_perception_config(cams)
    both, front_only = OrangeEstimator(config), OrangeEstimator(replace(config, cameras={"front": config.cameras["front"]}))
    cams.reset_perturbations()
    front = cams.calibration("front").pose.translation
    kin = Kinematics(twin.model)
    held = 0
    for orange, u in itertools.product(np.array([[0.22, 0.0, 0.025], [0.2, -0.1, 0.025]]), (0.05, 0.07, 0.09, 0.11)):
        _put_orange(twin, orange)
        q = kin.solve(orange + u * (front - orange) / np.linalg.norm(front - orange), twin.task.start_q, iters=60)
        q[5] = twin.units.to_radians(np.array([0, 0, 0, 0, 0, 30.0]))[5]  # inside held_gripper
        twin.physics.data.qpos[twin.physics.qpos_ids] = q
        mujoco.mj_forward(twin.model, twin.physics.data)
        assert not twin.task.is_grasped(twin.physics)
        for est in (both, front_only):
            e = _estimate(est, twin, cams)
            held += e.held
            assert not e.known or np.linalg.norm(e.xyz - orange) < 0.01, (u, e.source, e.xyz)
    assert held == 0


def _estimate_pair(front_xyz, wrist_xyz, conf=1.0) -> OrangeEstimate:
    f = CameraEstimate(np.asarray(front_xyz, float), conf, False, 500.0)
    w = CameraEstimate(np.asarray(wrist_xyz, float), conf, False, 5000.0)
    return OrangeEstimate(w.xyz.copy(), conf, False, "wrist", f, w)


def test_the_monitor_fires_on_a_steady_offset_and_never_on_noise(scene):
    twin, cams = scene
    config = twin_perception_config(cams)
    rng = np.random.default_rng(0)
    quiet = CalibrationMonitor(config)
    p = np.array([0.2, 0.0, 0.025])
    for _ in range(3000):  # unbiased noise as measured on unmoved twin cameras (~1 mm), with outliers
        noise = rng.normal(0, 0.001, 3) + (rng.random() < 0.05) * rng.normal(0, 0.015, 3)
        assert quiet.update(_estimate_pair(p + noise, p)) is None
    bumped = CalibrationMonitor(config)
    fired = [bumped.update(_estimate_pair(p + [0.008, 0.0, 0.0] + rng.normal(0, 0.001, 3), p)) for _ in range(12)]
    assert fired.index(next(f for f in fired if f)) == bumped.window - 1
    assert "a camera moved since calibration" in fired[-1]
    held = CalibrationMonitor(config)  # a held or barely seen orange says nothing of the calibration
    for _ in range(20):
        assert held.update(_estimate_pair(p + [0.02, 0, 0], p, conf=0.3)) is None
    assert not CalibrationMonitor(twin_perception_config(PerturbedCameras(("front",), W, H))).checks


def test_radius_range_round_trips_and_is_checked(scene, tmp_path):
    _, cams = scene
    config = twin_perception_config(cams)
    assert config.radius_range == pytest.approx((0.02, 0.03))
    d = config.to_dict()
    assert PerceptionConfig.from_dict(d).radius_range == pytest.approx((0.02, 0.03))
    d["orange"]["radius_range"] = [0.03, 0.04]  # does not hold the nominal 0.025
    with pytest.raises(InputError, match="radius_range"):
        PerceptionConfig.from_dict(d, tmp_path / "p.json")


def test_once_the_cameras_disagree_every_estimate_is_unknown(scene):
    twin, cams = scene
    monitor = CalibrationMonitor(twin_perception_config(cams))
    p = np.array([0.2, 0.0, 0.025])
    agreeing = _estimate_pair(p, p)
    est, notice = monitor.checked(agreeing)
    assert est is agreeing and notice is None
    for _ in range(monitor.window):
        est, notice = monitor.checked(_estimate_pair(p + [0.01, 0.0, 0.0], p))
    assert notice and not est.known
    est, notice = monitor.checked(agreeing)  # once and for good, until the episode's reset
    assert notice and not est.known
    monitor.reset()
    est, notice = monitor.checked(agreeing)
    assert est is agreeing and notice is None


def test_the_tracker_lets_the_orange_move_only_where_something_moves_it(scene):
    twin, cams = scene
    tracker = OrangeTracker(OrangeEstimator(twin_perception_config(cams)), confirm=2)
    far = np.array([0.0, 0.3, 0.2])  # the grasp point, away from the table
    p = np.array([0.2, 0.0, 0.025])
    at = lambda xyz, held=False: OrangeEstimate(np.asarray(xyz, float), 1.0, held, "front")  # noqa: E731
    assert tracker.update(at(p), far).known  # the first sighting
    assert tracker.update(at(p + [0.03, 0, 0]), far).known  # within the gate: noise, a roll
    jumped = tracker.update(at(p + [0.2, 0, 0]), far)
    assert not jumped.known and jumped.source == "none"
    assert tracker.update(at(p + [0.2, 0, 0]), p + [0.2, 0, 0.03]).known  # the arm is there: it moved it
    assert tracker.update(at([0.1, 0.1, 0.2], held=True), far).held  # held: where the gripper is
    assert not tracker.update(at([0.1, 0.1, 0.025]), far).known  # resting the next moment: not this orange
    assert tracker.update(at([0.11, 0.1, 0.1]), far).known  # released, falling below where it was held
    assert tracker.update(at([0.12, 0.09, 0.025]), far).known  # and landed
    # a new place persisting `confirm` sightings, none at the last place between them
    assert [tracker.update(at(p + [0, 0.2, 0]), far).known for _ in range(2)] == [False, True]
    tracker.reset()
    assert tracker.last is None and tracker.update(at(p + [0.3, 0, 0]), far).known
    # jaws closed at the orange, the wrist camera blind: the front camera's resting orange may be held
    tracker.reset()
    jaws = p + [0.01, 0, 0.02]
    assert not tracker.update(at(p), jaws, closed=True).known
    assert tracker.update(at(p), jaws, closed=False).known
    assert tracker.update(at(p), far, closed=True).known  # closed away from it: it is not in them
    # ... as far from the jaws as the front camera misplaces a lifted orange (past the gate)
    tracker.reset()
    assert not tracker.update(at(p), p + [0.06, 0, 0.03], closed=True).known
    # the wrist camera sees something, but elsewhere: it does not see the orange there
    tracker.reset()
    seen = lambda xyz, wrist: OrangeEstimate(np.asarray(xyz, float), 1.0, False, "front", None,  # noqa: E731
                                             CameraEstimate(np.asarray(wrist, float), 1.0, False, 5000.0))
    assert not tracker.update(seen(p, p + [0.1, -0.1, 0]), jaws, closed=True).known
    assert tracker.update(seen(p, p), jaws, closed=True).known  # it sees it there: not in the jaws


def test_the_last_place_settles_candidates_that_disagree(scene):
    twin, cams = scene
    est = OrangeEstimator(twin_perception_config(cams))
    a, b = np.array([0.2, 0.0, 0.025]), np.array([0.3, -0.1, 0.025])
    cand = [CameraEstimate(b, 1.0, False, 900.0), CameraEstimate(a, 1.0, False, 800.0)]
    assert est._one(cand) is None
    np.testing.assert_array_equal(est._one(cand, near=a + 0.002).xyz, a)
    assert est._one(cand, near=np.array([0.0, 0.2, 0.025])) is None  # neither is where the orange was
    held = [CameraEstimate(b, 1.0, False, 900.0), CameraEstimate(a, 1.0, True, 800.0)]
    for near in (None, b):  # the one at the grasp point is held, whatever the last place says
        np.testing.assert_array_equal(est._one(held, near=near).xyz, a)
    per_cam = {"front": CameraEstimate(b, 1.0, False, 900.0), "wrist": CameraEstimate(a, 1.0, False, 5000.0)}
    grasp = np.array([0.0, 0.3, 0.2])
    assert not est.combine(per_cam, grasp).known
    np.testing.assert_array_equal(est.combine(per_cam, grasp, near=b).xyz, b)
