"""`cerevla-models train-nominal` and the LeRobot chunk-policy adapter: a tiny ACT on a 2-episode collect."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
import torch  # noqa: E402

from cerevla_data.collect.collect import collect  # noqa: E402
from cerevla_data.sim.twin import Twin  # noqa: E402
from cerevla_data.sim.units import UNIT_HIGH, UNIT_LOW  # noqa: E402
from cerevla_data.sim.view import TwinView  # noqa: E402
from cerevla_models.cli import main  # noqa: E402
from cerevla_models.nominal import LeRobotChunkPolicy  # noqa: E402
from cerevla_models.nominal.training import NominalTrainConfig, save, train  # noqa: E402

TINY = dict(steps=40, batch_size=8, dim_model=32, n_heads=4, dim_feedforward=64, n_encoder_layers=1,
            n_vae_encoder_layers=1, latent_dim=8, seed=0)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("nominal") / "expert2"
    collect("so101_orange_basket", "expert", episodes=2, seed=0, out=out, perception="truth")
    return out


@pytest.fixture(scope="module")
def trained(dataset, tmp_path_factory):
    tcfg = NominalTrainConfig(**TINY)
    result = train(dataset, tcfg, progress=False)
    out = tmp_path_factory.mktemp("nominal") / "act"
    save(result, out, tcfg, {"steps": tcfg.steps})
    return result, out


def _observations(n: int = 3):
    twin, view = Twin(), TwinView()
    obs = [twin.reset(123)]
    for _ in range(n - 1):
        obs.append(twin.step(obs[-1].joints + np.array([5.0, -3.0, 2.0, 0.0, 1.0, 4.0])))
    return [view(o) for o in obs]


@pytest.mark.slow
def test_loss_decreases(trained):
    result, _ = trained
    losses = np.asarray(result.losses)
    assert len(losses) == TINY["steps"] and np.all(np.isfinite(losses))
    assert losses[-10:].mean() < 0.5 * losses[:5].mean()


@pytest.mark.slow
def test_saved_folder_is_lerobot_and_pickle_free(trained):
    from lerobot.policies.act.modeling_act import ACTPolicy

    _, out = trained
    names = {p.name for p in out.iterdir()}
    assert {"config.json", "model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json"} <= names
    assert all(n.endswith((".json", ".safetensors", ".md")) for n in names), names
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["type"] == "act" and cfg["chunk_size"] == 50 and cfg["n_action_steps"] == 50
    assert cfg["pretrained_backbone_weights"] is None
    assert set(cfg["input_features"]) == {"observation.state", "observation.environment_state"}
    assert set(cfg["output_features"]) == {"action"}
    policy = ACTPolicy.from_pretrained(out)
    assert policy.config.chunk_size == 50


@pytest.mark.slow
def test_reload_gives_identical_chunks(trained):
    from lerobot.policies.factory import make_pre_post_processors

    result, out = trained
    fresh = LeRobotChunkPolicy(result.policy, result.preprocessor, result.postprocessor)
    loaded = LeRobotChunkPolicy.from_pretrained(out)
    again = LeRobotChunkPolicy.from_pretrained(out)
    assert loaded.replan_every == 5
    pre, _ = make_pre_post_processors(loaded.policy.config, pretrained_path=str(out))
    assert pre is not None
    for obs in _observations():
        for p in (fresh, loaded, again):
            p.reset(7)
        a, b, c = fresh.chunk(obs), loaded.chunk(obs), again.chunk(obs)
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(b, c)
        np.testing.assert_array_equal(b, loaded.chunk(obs))  # deterministic: eval mode, no sampling


@pytest.mark.slow
def test_adapter_chunks_shape_finite_in_range(trained):
    _, out = trained
    policy = LeRobotChunkPolicy.from_pretrained(out)
    policy.reset(0)
    for obs in _observations():
        chunk = policy.chunk(obs)
        assert chunk.shape == (50, 6) and chunk.dtype == np.float64
        assert np.all(np.isfinite(chunk))
        assert np.all(chunk >= UNIT_LOW) and np.all(chunk <= UNIT_HIGH)


@pytest.mark.slow
def test_runner_drives_twin_with_act(trained):
    from cerevla_data.rollout.runner import Runner

    _, out = trained
    runner = Runner(Twin(), nominal=LeRobotChunkPolicy.from_pretrained(out))
    a = runner.run(5, "base", record=True)
    b = runner.run(5, "base", record=True)
    assert a.ticks == b.ticks and a.success == b.success


@pytest.mark.slow
def test_cli_trains_and_reports_json(dataset, tmp_path, capsys):
    out = tmp_path / "cli_act"
    rc = main(["train-nominal", str(dataset), "--out", str(out), "--steps", "5", "--batch", "4", "--dim_model", "32",
               "--dim_feedforward", "64", "--json"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["steps"] == 5 and summary["chunk"] == 50 and summary["episodes"] == 2
    assert (out / "model.safetensors").is_file() and (out / "training.json").is_file()


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


def test_missing_dir_exits_2(tmp_path, capsys):
    rc = main(["train-nominal", str(tmp_path / "nope"), "--out", str(tmp_path / "o")])
    assert rc == 2
    assert "no such dataset folder" in _one_line_error(capsys)


@pytest.mark.slow
def test_dataset_without_environment_state_exits_2(dataset, tmp_path, capsys):
    bad = tmp_path / "bad"
    shutil.copytree(dataset, bad)
    info_path = bad / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    del info["features"]["observation.environment_state"]
    info_path.write_text(json.dumps(info))
    rc = main(["train-nominal", str(bad), "--out", str(tmp_path / "o"), "--steps", "2"])
    assert rc == 2
    err = _one_line_error(capsys)
    assert "observation.environment_state" in err and "info.json" in err
    assert not (tmp_path / "o").exists()


def test_not_a_dataset_and_bad_flags_exit_2(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["train-nominal", str(tmp_path / "empty"), "--out", str(tmp_path / "o")]) == 2
    assert "meta/info.json" in _one_line_error(capsys)
    assert main(["train-nominal", str(tmp_path / "empty"), "--out", str(tmp_path / "o"), "--steps", "0"]) == 2
    assert "--steps" in _one_line_error(capsys)


@pytest.mark.slow
def test_same_seed_same_weights(dataset):
    tcfg = NominalTrainConfig(**{**TINY, "steps": 8})
    a = train(dataset, tcfg, progress=False)
    b = train(dataset, tcfg, progress=False)
    assert a.losses == b.losses
    for (ka, va), (kb, vb) in zip(a.policy.state_dict().items(), b.policy.state_dict().items()):
        assert ka == kb and torch.equal(va, vb), ka
