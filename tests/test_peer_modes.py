"""The comparison modes on the twin: their learned models' commands, FutureRTC at d = 0 is base
bit for bit, every new mode is deterministic per seed, bad configurations are one line."""

from __future__ import annotations

import json

import numpy as np
import polars as pl
import pytest

from cerevla_data.rollout.frames import frames_from_runs
from cerevla_data.rollout.runner import Runner
from cerevla_data.runtime.future_rtc import FutureRTCConfig
from cerevla_data.runtime.modes import get_mode
from cerevla_data.runtime.observation import RobotObs
from cerevla_data.runtime.planners import PlanningConfig
from cerevla_data.runtime.vla_corrector import VLACorrectorConfig, consequence_error
from cerevla_data.sim.twin import Twin
from cerevla_data.tables_io import column_matrix
from cerevla_models.cli import main as models_main
from cerevla_models.dynamics import DynamicsPredictor
from cerevla_models.dynamics.training import prepare

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def models(peer_models):
    return peer_models


@pytest.fixture(scope="module")
def planning(models) -> PlanningConfig:
    return PlanningConfig(vla_corrector=VLACorrectorConfig(dynamics=str(models["dynamics"])),
                          future_rtc=FutureRTCConfig(handoff=str(models["handoff"])))


@pytest.fixture(scope="module")
def runner() -> Runner:
    return Runner(Twin(), "noisy_expert")


def _actions(runner, mode, planning, seed, max_ticks=None):
    res = runner.run(seed, get_mode(mode).configured(planning), record=True, record_expert=False, max_ticks=max_ticks)
    return res, res.log.arrays()["action"]


# ----------------------------------------------------------------------------- the commands
@pytest.mark.parametrize("command", ["dynamics", "handoff"])
def test_training_is_deterministic(models, tmp_path, command):
    again = tmp_path / command
    assert models_main([f"train-{command}", str(models["frames"]), "--out", str(again), "--steps", str(models["steps"]),
                        "--json"]) == 0
    for name in ("model.safetensors", "config.json", "normalization.json"):
        assert (again / name).read_bytes() == (models[command] / name).read_bytes()
    summary = json.loads((again / "training.json").read_text())
    assert summary["final_loss"] < summary["initial_loss"]


@pytest.mark.parametrize("command", ["dynamics", "handoff"])
def test_bad_frames_are_one_line(models, tmp_path, capsys, command):
    bad = tmp_path / "bad.parquet"
    pl.read_parquet(models["frames"]).drop("eef_pos").write_parquet(bad)
    assert models_main([f"train-{command}", str(bad), "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "eef_pos" in err[0] and "bad.parquet" in err[0]


def test_dynamics_predicts_the_direction_of_unseen_changes(models):
    """On another nominal episode, f's 10-tick predictions point along what happened clearly
    better than the training set's mean change does (E: 0 same direction, 1 orthogonal)."""
    f = DynamicsPredictor.load(models["dynamics"])
    data = prepare(frames_from_runs(Twin(), [950], "base"), f.model.cfg)
    mean = prepare(pl.read_parquet(models["frames"]), f.model.cfg)["dz"].mean(0)
    learned = [consequence_error(f.predict(z, a, c), dz, f.scale) for z, a, c, dz in zip(data["z"], data["a"], data["c"], data["dz"])]
    constant = [consequence_error(mean, dz, f.scale) for dz in data["dz"]]
    assert np.median(learned) < 0.8 * np.median(constant)


def test_oggs_step_is_within_the_nominals_own_motion(models):
    """One guided replan moves the first action by less than the nominal's command moves in one
    tick (median over joints and ticks of a held-out episode), and not by nothing: the original's
    step (0.55 eta) on f's standardized increment. A step in standardized absolute goals moved it
    2.2x the per-tick change (benchmarks/bench_vla_corrector.py)."""
    f = DynamicsPredictor.load(models["dynamics"])
    frames = frames_from_runs(Twin(), [950], "base")
    data = prepare(frames, f.model.cfg)
    step = VLACorrectorConfig().guidance_effective
    shift = [f.guide(z, a, c, f.predict(z, a, c) - dz, step) - a for z, a, c, dz in zip(data["z"], data["a"], data["c"], data["dz"])]
    per_tick = np.abs(np.diff(column_matrix(frames.sort("frame_index"), "action"), axis=0))
    assert 0 < np.median(np.abs(shift)) < np.median(per_tick)


def test_handoff_predictor_beats_the_stale_observation(models):
    """On another nominal episode, the predicted joints and object at the handoff are closer to
    the truth than the stale observation's."""
    from cerevla_models.handoff import HandoffPredictor

    h = HandoffPredictor.load(models["handoff"])
    frames = frames_from_runs(Twin(), [950], "base")
    state, eef, env, action = (column_matrix(frames, c) for c in ("state", "eef_pos", "env_state", "action"))
    stage = frames.get_column("stage").to_numpy()
    d = 4
    err_pred, err_stale = [], []
    for t in range(d, len(state), 7):
        s = t - d
        stale = RobotObs(state[s], {}, eef[s], env[s], int(stage[s]))
        q, p, o = h.predict(stale, action[s:t], d)
        err_pred.append(np.abs(q - state[t]).mean())
        err_stale.append(np.abs(state[s] - state[t]).mean())
    assert np.mean(err_pred) < 0.7 * np.mean(err_stale)


# ------------------------------------------------------------------------------------ modes
def test_future_rtc_at_delay_zero_is_base_bit_for_bit(runner, planning):
    for seed in (1, 4):
        base, a_base = _actions(runner, "base", planning, seed)
        zero, a_zero = _actions(runner, "future_rtc@0", planning, seed)
        np.testing.assert_array_equal(a_zero, a_base)
        assert zero.success == base.success and zero.ticks == base.ticks
    _, a_late = _actions(runner, "future_rtc@2", planning, 1, max_ticks=200)
    assert not np.array_equal(a_late, a_base[:200])  # the delay is real


@pytest.mark.parametrize("mode", ["vla_corrector", "vla_corrector_ogg", "future_rtc@2", "future_rtc_oracle@4", "rtc@0",
                                  "rtc@3", "base@4"])
def test_each_new_mode_is_deterministic_per_seed(runner, planning, mode):
    first, a1 = _actions(runner, mode, planning, 7, max_ticks=180)
    _actions(runner, mode, planning, 8, max_ticks=60)  # another episode in between
    again, a2 = _actions(runner, mode, planning, 7, max_ticks=180)
    np.testing.assert_array_equal(a1, a2)
    assert first.counts == again.counts


def test_vla_corrector_triggers_replan_off_schedule(runner, planning):
    res, _ = _actions(runner, "vla_corrector", planning, 3)
    base, _ = _actions(runner, "base", planning, 3)
    assert res.counts["triggers"] > 0
    log = res.log.arrays()
    off = np.flatnonzero((log["plan_age"][1:] == 0) & (log["plan_age"][:-1] < 4))  # a new chunk before age 5
    assert len(off) > 0 and res.counts["replans"] > base.counts["replans"] * res.ticks / base.ticks


# ------------------------------------------------------------------------------ bad configs
def test_deploy_refuses_a_peer_mode_without_its_model(tmp_path, capsys):
    from cerevla_deploy.control.cli import main

    for argv, needle in ((["--mode=vla_corrector"], "--vla_corrector.dynamics"),
                         (["--mode=future_rtc@2"], "--future_rtc.handoff"),
                         (["--mode=rtc@9"], "0..R"), (["--mode=frr@2"], "takes no delay"),
                         (["--mode=future_rtc", "--future_rtc.handoff", str(tmp_path)], "not a handoff checkpoint")):
        assert main(["run", "--robot.type=sim", *argv, f"--log.dir={tmp_path}"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and needle in err[0], (argv, err)


def test_eval_refuses_a_peer_mode_without_its_model(tmp_path, capsys):
    from cerevla_deploy.evaluation.cli import main

    assert main(["--modes", "base,future_rtc@2", "--episodes", "1", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--future_rtc.handoff" in err[0]


def test_a_model_of_another_robot_is_one_line(planning):
    """The twin's models record the SO-101 they were trained on; LIBERO's Panda refuses them."""
    from cerevla_data.errors import InputError
    from cerevla_data.runtime.planners import check_models
    from cerevla_data.sim.backends import robot_type_of

    for mode, flag in (("future_rtc@2", "--future_rtc.handoff"), ("vla_corrector", "--vla_corrector.dynamics")):
        m = get_mode(mode).configured(planning)
        check_models(m, planning, robot_type=robot_type_of("so101_orange_basket"))
        with pytest.raises(InputError) as err:
            check_models(m, planning, robot_type=robot_type_of("libero_goal/open_the_middle_drawer_of_the_cabinet"))
        assert flag in str(err.value) and "so101_follower" in str(err.value) and "panda" in str(err.value)


def test_the_handoff_prediction_stays_inside_what_the_rollouts_showed(peer_models):
    """A wrist roll far from the nominal rollouts' (near-constant there) must not send the grasp
    point metres away: inputs are clipped in standard deviations, outputs to the training range."""
    from cerevla_models.handoff import HandoffPredictor

    model = HandoffPredictor.load(peer_models["handoff"])
    frames = pl.read_parquet(peer_models["frames"]).sort("episode_index", "frame_index")
    row = frames.row(40, named=True)
    state = np.array(row["state"], dtype=np.float64)
    state[4] += 60.0  # wrist roll, follower units
    stale = RobotObs(state, {}, np.array(row["eef_pos"]), np.array(row["env_state"]), int(row["stage"]), False, None)
    committed = np.repeat(state[None], 3, axis=0)
    joints, eef, obj = model.predict(stale, committed, 3)
    scale, low, high = model.stats["target_scale"], model.stats["target_low"], model.stats["target_high"]
    bound = np.maximum(np.abs(low), np.abs(high)) * scale
    assert np.all(np.abs(eef - stale.eef_pos) <= bound[6:9] + 1e-12)
    assert np.all(np.abs(obj - stale.env_state[:3]) <= bound[9:12] + 1e-12)
    assert np.linalg.norm(eef - stale.eef_pos) < 0.1  # metres: a few ticks of arm motion at most
