"""The estimator's error model: ray-cast views, the fitted model, and the `error_model:FILE` source."""

from __future__ import annotations

import json

import mujoco
import numpy as np
import pytest

from cerevla_data.cli import main as cli
from cerevla_data.errors import InputError
from cerevla_data.perception.error_model import ErrorModel, read_error_model, write_error_model
from cerevla_data.perception.orange import PERCEPTION_NAMES, CameraEstimate, OrangeEstimator
from cerevla_data.perception.twin import twin_perception_config
from cerevla_data.rollout.runner import Runner
from cerevla_data.sim.error_view import Emulation
from cerevla_data.sim.kinematics import Kinematics
from cerevla_data.sim.render import TwinCameras
from cerevla_data.sim.tasks.base import APPROACH
from cerevla_data.sim.twin import Twin
from cerevla_data.sim.view import TwinView


@pytest.fixture(scope="module")
def config():
    return twin_perception_config(TwinCameras(width=320, height=240))


def synthetic(config, n: int = 3000, p_drop: float = 0.0, sigma: float = 0.0, p_flip: float = 0.0,
              seed: int = 0) -> dict:
    """Calibration records of oranges on the table in full view of both cameras, where the
    rendered estimator misses with `p_drop`, errs by N(0, sigma) per axis from the emulation and
    passes the held test where the emulation does not with `p_flip`."""
    rng = np.random.default_rng(seed)
    truth = np.column_stack([rng.uniform(0.18, 0.27, n), rng.uniform(-0.13, 0.05, n), np.full(n, 0.025)])
    rec = {"place": np.zeros(n, int), "truth": truth}
    for cam in config.cameras:
        seen = rng.random(n) >= p_drop
        rec.update({f"{cam}.fraction": np.ones(n), f"{cam}.e_seen": np.ones(n, bool), f"{cam}.e_xyz": truth,
                    f"{cam}.e_conf": np.ones(n), f"{cam}.e_at": np.zeros(n, bool), f"{cam}.r_seen": seen,
                    f"{cam}.r_xyz": np.where(seen[:, None], truth + rng.normal(0, sigma, (n, 3)), np.nan),
                    f"{cam}.r_conf": np.where(seen, 1.0, 0.0), f"{cam}.r_at": seen & (rng.random(n) < p_flip),
                    f"{cam}.r_pixels": np.where(seen, 400.0, 0.0)})
    return rec


@pytest.fixture(scope="module")
def exact_file(config, tmp_path_factory):
    """A model that adds nothing to the ray-cast emulation: the geometry alone."""
    return write_error_model(ErrorModel(config).fit(synthetic(config)), tmp_path_factory.mktemp("em") / "exact.json")


@pytest.fixture(scope="module")
def noisy_file(config, tmp_path_factory):
    model = ErrorModel(config).fit(synthetic(config, p_drop=0.2, sigma=0.003))
    return write_error_model(model, tmp_path_factory.mktemp("em") / "noisy.json")


def _move_orange(twin: Twin, xyz) -> None:
    q = twin.model.joint("orange").qposadr[0]
    twin.physics.data.qpos[q : q + 3] = xyz
    mujoco.mj_forward(twin.model, twin.physics.data)


def _hover(twin: Twin, height: float) -> None:
    """The grasp point `height` above the orange: the gripper hides part of it from the front."""
    kin = Kinematics(twin.model)
    orange = twin.observe().env_state[:3]
    d = twin.physics.data
    d.qpos[twin.physics.qpos_ids] = kin.solve(orange + [0, 0, height], twin.task.start_q, iters=60)
    mujoco.mj_forward(twin.model, d)


def test_hidden_orange_is_nan_and_an_open_view_is_seen(exact_file):
    twin = Twin()
    view = TwinView(twin, f"error_model:{exact_file}")
    o = twin.reset(0)
    open_view = view(o)
    assert np.linalg.norm(open_view.env_state[:3] - o.env_state[:3]) < 0.005
    assert open_view.perception[3] > 0.9 and open_view.perception[7] > 0.9  # both cameras see it whole
    _move_orange(twin, [0.22, 0.0, -0.2])  # under the table: every ray hits the table first
    hidden = view(twin.observe())
    assert np.isnan(hidden.env_state[:3]).all() and np.isfinite(hidden.env_state[3:]).all()
    np.testing.assert_array_equal(hidden.perception, np.zeros(len(PERCEPTION_NAMES), np.float32))
    assert hidden.stage == APPROACH and hidden.held is False


def test_the_gripper_over_the_orange_hides_part_of_it(config):
    twin = Twin()
    twin.reset(1)  # the orange near the front camera's line of sight under the arm
    emulation = Emulation(twin, OrangeEstimator(config))
    whole = emulation(twin.observe())[0]["front"].fraction
    _hover(twin, 0.02)
    part = emulation(twin.observe())[0]["front"].fraction
    assert whole > 0.95 and 0.0 < part < 0.9, (whole, part)


def test_ray_cast_fractions_match_rendered_segmentation(gl, config):
    """Open, partly hidden and hidden views: the ray-cast fraction against MuJoCo's
    segmentation rendering of the same render model (what the estimator's images show)."""
    twin = Twin()
    twin.reset(1)
    with TwinCameras(width=320, height=240) as cams:
        emulation = Emulation(twin, OrangeEstimator(config), cams)
        checked = []
        for setup in (lambda: None, lambda: _hover(twin, 0.0), lambda: _hover(twin, 0.03),
                      lambda: _move_orange(twin, [0.22, 0.0, -0.2])):
            setup()
            cams.render(twin.physics.data)
            views = emulation(twin.observe(), posed=True)[0]
            for cam in ("front", "wrist"):
                seen, alone = cams.orange_pixels(cam)
                truth = seen / alone if alone else 0.0  # of the part inside the image
                checked.append(truth)
                expected = truth * views[cam].in_frame
                assert abs(views[cam].fraction - expected) < 0.06, (cam, views[cam].fraction, truth, views[cam].in_frame)
        assert min(checked) == 0.0 and any(0.1 < f < 0.9 for f in checked) and max(checked) > 0.95


def test_error_model_gives_the_estimator_layout(gl, exact_file):
    twin = Twin()
    o = twin.reset(1)
    estimator_view = TwinView(twin, "estimator")
    try:
        a = estimator_view(o)
    finally:
        estimator_view.close()
    b = TwinView(twin, f"error_model:{exact_file}")(o)
    for field in ("state", "eef_pos", "env_state", "perception"):
        x, y = getattr(a, field), getattr(b, field)
        assert (x.shape, x.dtype) == (y.shape, y.dtype), field
    assert type(a.stage) is type(b.stage) and type(a.held) is type(b.held)
    assert (a.stage, a.held) == (b.stage, b.held)
    np.testing.assert_allclose(b.env_state, a.env_state, atol=0.004)
    np.testing.assert_allclose(b.perception, a.perception, atol=0.05)
    assert b.sim is o and "front" not in b.raw  # no images: nothing was rendered


def test_no_renderer_is_created(exact_file, monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("the error model created a mujoco.Renderer")

    monkeypatch.setattr(mujoco, "Renderer", refuse)
    twin = Twin()
    ep = Runner(twin, view=TwinView(twin, f"error_model:{exact_file}")).run(2, "base", record=True, max_ticks=30)
    perception = ep.log.arrays()["perception"]
    assert perception.shape == (30, 9) and (perception[:, 3] > 0).any()


def test_same_seed_same_perception_other_seed_other_draws(noisy_file):
    twin = Twin()
    runs = [Runner(twin, view=TwinView(twin, f"error_model:{noisy_file}")).run(3, "base", record=True, max_ticks=40)
            .log.arrays() for _ in range(2)]
    for key in ("perception", "env_state", "action"):
        assert runs[0][key].tobytes() == runs[1][key].tobytes(), key
    view = TwinView(twin, f"error_model:{noisy_file}")
    o = twin.reset(3)
    snap = twin.snapshot()
    draws = []
    for _ in range(2):
        twin.restore(snap)
        view.reset(3)
        draws.append(view(twin.observe()).perception.tobytes())
    assert draws[0] == draws[1]  # a restored tick draws what it drew before
    other = []
    for seed in range(5, 25):
        view.reset(seed)
        other.append(view(o).perception.tobytes())
    assert len(set(other)) > 1  # the episode seed drives the draws


def test_loaded_model_reproduces_its_calibration_stats(config, tmp_path):
    model = ErrorModel(config, {"note": "synthetic"}).fit(synthetic(config, n=4000, p_drop=0.2, sigma=0.003))
    path = write_error_model(model, tmp_path / "em.json")
    again = read_error_model(path)
    assert again.stats() == model.stats() == json.loads(path.read_text())["stats"]
    assert again.calibration == {"note": "synthetic"} and again.config.to_dict() == config.to_dict()
    st = again.resolved("front", "table", "whole", "seen")
    assert abs(st.p_drop - 0.2) < 0.03
    rng = np.random.default_rng(1)
    e = CameraEstimate(np.zeros(3), 1.0, False, 400.0)
    n = 4000
    fractions = {"front": 1.0, "wrist": 1.0}
    out = [again.perturb({"front": e, "wrist": e}, fractions, "table", np.zeros(3), False, rng)["front"] for _ in range(n)]
    seen = [x for x in out if x is not None]
    assert abs((n - len(seen)) / n - st.p_drop) < 4 * np.sqrt(st.p_drop * (1 - st.p_drop) / n)
    median_mm = np.median([np.linalg.norm(x.xyz) for x in seen]) * 1e3
    assert abs(median_mm - st.stats()["residual_median_mm"]) < 0.1 * st.stats()["residual_median_mm"]
    # sigma 3 mm per axis: the 3-D error's median is about 1.54 sigma
    assert 4.0 < median_mm < 5.3


def test_each_class_samples_around_the_reference_its_errors_are_smaller_from(config):
    rec = synthetic(config, sigma=0.0005)
    truth = rec["truth"]
    rec["front.e_xyz"] = truth + [0.004, 0.0, 0.0]  # an emulation 4 mm off, rendered near the truth
    rec["wrist.e_xyz"] = truth + [0.0, 0.006, 0.0]  # an emulation 6 mm off, rendered near it
    rec["wrist.r_xyz"] = rec["wrist.e_xyz"] + np.random.default_rng(3).normal(0, 0.0005, truth.shape)
    model = ErrorModel(config).fit(rec)
    assert model.resolved("front", "table", "whole", "seen").reference == "truth"
    assert model.resolved("wrist", "table", "whole", "seen").reference == "emulation"
    emulated = {"front": CameraEstimate(np.array([0.204, 0.0, 0.025]), 1.0, False, 400.0),
                "wrist": CameraEstimate(np.array([0.2, 0.006, 0.025]), 1.0, False, 400.0)}
    out = model.perturb(emulated, {"front": 1.0, "wrist": 1.0}, "table", np.array([0.2, 0.0, 0.025]), False,
                        np.random.default_rng(0))
    np.testing.assert_allclose(out["front"].xyz, [0.2, 0.0, 0.025], atol=0.002)
    np.testing.assert_allclose(out["wrist"].xyz, [0.2, 0.006, 0.025], atol=0.002)


def test_held_test_disagreements_pass_only_with_the_gripper_closed(config):
    model = ErrorModel(config).fit(synthetic(config, p_flip=0.5))
    rng = np.random.default_rng(2)
    e = CameraEstimate(np.zeros(3), 1.0, False, 400.0)
    held = {closed: np.mean([model.perturb({"front": e, "wrist": e}, {"front": 1.0, "wrist": 1.0}, "table",
                                           np.zeros(3), closed, rng)["front"].at_grasp for _ in range(2000)])
            for closed in (False, True)}
    assert held[False] == 0.0 and 0.45 < held[True] < 0.55


@pytest.mark.parametrize("case", ["missing", "not_json", "format", "counts", "pool", "no_camera_class", "stats",
                                  "samples"])
def test_bad_model_file_is_one_clear_error(case, exact_file, tmp_path):
    doc = json.loads(exact_file.read_text())
    path = tmp_path / f"{case}.json"
    if case == "not_json":
        path.write_text(exact_file.read_text()[:200])
    elif case == "format":
        doc["format"] = "something/else"
    elif case == "counts":
        doc["classes"]["front/table/whole"]["n_drop"] = doc["classes"]["front/table/whole"]["n_seen"] + 1
    elif case == "pool":
        doc["classes"]["front/table/whole"]["residual"] = [[0.0, "x"]]
    elif case == "no_camera_class":
        del doc["classes"]["wrist/*/*"]
    elif case == "stats":
        doc["classes"]["front/table/whole"]["n_drop"] += 1  # a miss the stats do not know
    elif case == "samples":
        del doc["emulation"]
    if case not in ("missing", "not_json"):
        path.write_text(json.dumps(doc))
    with pytest.raises(InputError) as err:
        TwinView(Twin(), f"error_model:{path}")
    message = str(err.value)
    assert str(path) in message and "\n" not in message


def test_unknown_source_is_refused():
    with pytest.raises(ValueError, match="error_model:FILE"):
        TwinView(Twin(), "error_model")
    with pytest.raises(ValueError, match="unknown perception source"):
        TwinView(Twin(), "magic")


def test_calibrate_cli_bad_input_is_one_line(tmp_path, capsys):
    out = str(tmp_path / "e.json")
    assert cli(["calibrate-error-model", "--episodes", "1", "--modes", "expert,nope", "--out", out]) == 2
    err = capsys.readouterr().err.strip()
    assert "unknown mode(s) nope" in err and "\n" not in err
    assert cli(["calibrate-error-model", "--episodes", "0", "--out", str(tmp_path / "e.json")]) == 2
    assert "--episodes must be at least 1" in capsys.readouterr().err
    work = tmp_path / "e.json.work"
    work.mkdir()
    (work / "config.json").write_text(json.dumps({"modes": ["other"]}))
    assert cli(["calibrate-error-model", "--episodes", "1", "--modes", "expert", "--resume",
                "--out", str(tmp_path / "e.json")]) == 2
    assert "rerun without --resume" in capsys.readouterr().err
    assert not (tmp_path / "e.json").exists()


@pytest.mark.slow
def test_calibrate_cli_fits_a_model_from_rendered_episodes(gl, tmp_path, capsys):
    out = tmp_path / "em.json"
    assert cli(["calibrate-error-model", "--episodes", "1", "--seed", "1", "--modes", "expert", "--out", str(out),
                "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    model = read_error_model(out)
    figures = model.calibration["figures"]
    assert {k: summary[k] for k in figures} == figures
    assert model.calibration["ticks"] == summary["ticks"] > 50 and model.calibration["modes"] == ["expert"]
    # The emulation sees what the rendered estimator sees, holds when it holds.
    assert figures["emulation_held_agreement"] > 0.95 and figures["emulation_front_seen_agreement"] > 0.95
    assert figures["rendered_median_err_mm"] < 5 and not out.with_name("em.json.work").exists()
    assert model.stats()["front/*/*"]["n_seen"] > 50


@pytest.mark.slow
def test_calibration_on_two_workers_fits_the_same_model(gl, tmp_path, capsys):
    """Each worker writes its own episodes' shards; the model is the one the serial run fits."""
    common = ["calibrate-error-model", "--episodes", "1", "--seed", "3", "--modes", "expert,base", "--json"]
    assert cli([*common, "--out", str(tmp_path / "serial.json")]) == 0
    assert cli([*common, "--out", str(tmp_path / "pooled.json"), "--workers", "2"]) == 0
    assert (tmp_path / "pooled.json").read_bytes() == (tmp_path / "serial.json").read_bytes()


def _ar1(rng, n: int, rho: float, sigma: float) -> np.ndarray:
    """(n, 3) errors of an AR(1) process with lag-1 autocorrelation rho and marginal std sigma."""
    e = np.empty((n, 3))
    e[0] = rng.normal(0, sigma, 3)
    for t in range(1, n):
        e[t] = rho * e[t - 1] + rng.normal(0, sigma * np.sqrt(1 - rho * rho), 3)
    return e


def test_persistence_is_fitted_as_the_lag1_autocorrelation_within_episodes(config):
    """Consecutive ticks of one episode only: the same errors shuffled across ticks carry none."""
    rec = synthetic(config, n=2000, sigma=0.0)
    rng = np.random.default_rng(4)
    ticks = np.tile(np.arange(200), 10)
    rec.update(mode=np.repeat(["base"], 2000), seed=np.repeat(np.arange(10), 200), tick=ticks)
    for cam in config.cameras:
        err = np.concatenate([_ar1(rng, 200, 0.8, 0.003) for _ in range(10)])
        rec[f"{cam}.r_xyz"] = rec[f"{cam}.e_xyz"] + err
    model = ErrorModel(config).fit(rec)
    assert abs(model.persistence_ - 0.8) < 0.05 and model.persistence_fit_["pairs"] == 2 * 10 * 199
    assert abs(model.persistence_fit_["lag5"] - 0.8 ** 5) < 0.1
    shuffled = dict(rec, tick=rng.permutation(ticks))
    assert ErrorModel(config).fit(shuffled).persistence_ < 0.1
    without = {k: v for k, v in rec.items() if k not in ("mode", "seed", "tick")}
    assert ErrorModel(config).fit(without).persistence_ == 0.0  # no episodes, nothing to measure


@pytest.mark.parametrize("persistence", [0.0, 0.8])
def test_error_model_draws_hold_as_long_as_the_measured_persistence(config, tmp_path, persistence):
    """The source's per-camera errors on a resting orange have the lag-1 autocorrelation the model
    was calibrated to (within sampling noise over 400 ticks), and a restored tick draws the same."""
    model = ErrorModel(config).fit(synthetic(config, sigma=0.003))
    model.persistence_ = persistence
    path = write_error_model(model, tmp_path / "em.json")
    assert read_error_model(path).persistence_ == persistence
    twin = Twin()
    view = TwinView(twin, f"error_model:{path}")
    twin.reset(7)
    view.reset(7)
    hold = twin.observe().joints
    front = []
    for _ in range(400):
        front.append(view(twin.observe()).perception[:3].astype(np.float64))
        twin.step(hold)
    front = np.array(front)
    from cerevla_data.perception.error_model import lag_autocorrelation

    rho, pairs = lag_autocorrelation(front[50:], np.zeros(350), np.arange(350))  # the arm settled
    assert pairs == 349 and abs(rho - persistence) < 0.15
    snap = twin.snapshot()
    first = view(twin.observe()).perception.tobytes()
    view.reset(7)  # a fresh view state: the renewal tick is found again from the seed and the tick
    twin.restore(snap)
    assert view(twin.observe()).perception.tobytes() == first
