"""RSSM H1 provider: training, checkpoints, batch == per-tick filtering, determinism, ranking."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import polars as pl
import pytest
import torch

from cerevla_data.errors import InputError
from cerevla_data.labels.features import compute_features
from cerevla_data.labels.h1 import GeometricH1, H1Provider, make_h1, relations, score_h1
from cerevla_data.rollout.frames import frames_from_runs
from cerevla_data.sim.twin import Twin
from cerevla_data.tables_io import column_matrix

import cerevla_models.rssm as rssm
from cerevla_models.rssm import RSSMConfig, RSSMH1, RSSMModel, RSSMTrainConfig
from cerevla_models.rssm.training import prepare, train, visual_config
from synthetic_perception import synthetic_perception

SMALL = RSSMConfig(hidden_dim=32, latent_dim=8, embed_dim=32, mlp_dim=64)
TINY_TRAIN = RSSMTrainConfig(steps=40, batch_size=8, window=12, seed=3)


@pytest.fixture(scope="module")
def frames() -> pl.DataFrame:
    return frames_from_runs(Twin(), [11, 12], mode="frr", max_ticks=90, chunks=True)


@pytest.fixture(scope="module")
def trained(frames):
    return train(prepare(frames, SMALL), SMALL, TINY_TRAIN, progress=False)


def test_training_loss_falls(frames):
    res = train(prepare(frames, SMALL), SMALL, RSSMTrainConfig(steps=120, batch_size=8, window=12, seed=0), progress=False)
    assert np.isfinite(res.losses).all()
    assert res.final_loss < 0.9 * res.initial_loss, (res.initial_loss, res.final_loss)  # KL floor: free nats


def test_same_seed_same_weights(frames, trained):
    again = train(prepare(frames, SMALL), SMALL, TINY_TRAIN, progress=False)
    for k, v in trained.model.state_dict().items():
        assert torch.equal(v, again.model.state_dict()[k]), k
    other = train(prepare(frames, SMALL), SMALL, RSSMTrainConfig(steps=40, batch_size=8, window=12, seed=4), progress=False)
    assert any(not torch.equal(v, other.model.state_dict()[k]) for k, v in trained.model.state_dict().items())


def test_checkpoint_reload_is_bit_exact(frames, trained, tmp_path):
    trained.model.save_pretrained(tmp_path)
    assert {p.name for p in tmp_path.iterdir()} >= {"model.safetensors", "config.json", "normalization.json"}
    loaded = RSSMModel.from_pretrained(tmp_path)
    for k, v in trained.model.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k]), k
    for k, v in trained.model.stats.items():
        assert torch.equal(v, loaded.stats[k]), k
    a = RSSMH1(trained.model).relation_change(frames)
    b = RSSMH1(loaded).relation_change(frames)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


def test_batch_equals_per_tick(frames, trained):
    provider = RSSMH1(trained.model)
    assert isinstance(provider, H1Provider)
    d_n, d_s = provider.relation_change(frames)
    assert d_n.shape == d_s.shape == (frames.height, 7) and d_n.dtype == np.float64
    assert np.isfinite(d_n).all() and not np.allclose(d_n, d_s)
    for e in (0, 1):  # per-tick filtering over each episode, advancing on the executed actions
        rows = np.flatnonzero(frames["episode_index"].to_numpy() == e)
        provider.reset()
        tick = []
        for row in frames[rows].iter_rows(named=True):
            row_in = {k: v for k, v in row.items() if k != "action"}  # the executed action is not known yet
            tick.append(np.concatenate(provider.relation_change_tick(row_in)))
            provider.record_executed(np.asarray(row["action"]))
        np.testing.assert_allclose(np.array(tick), np.c_[d_n[rows], d_s[rows]], atol=1e-5, rtol=0)


def test_belief_uses_history(frames, trained):
    """Filtering matters: the same tick scored after a different history gives a different prediction."""
    provider = RSSMH1(trained.model)
    row = frames.row(40, named=True)
    provider.reset()
    fresh = provider.relation_change_tick(row)[0]
    d_n, _ = provider.relation_change(frames)
    assert not np.allclose(fresh, d_n[40])


def test_registered_kind_and_features(frames, trained, tmp_path):
    trained.model.save_pretrained(tmp_path)
    rssm.register()
    provider = make_h1(f"rssm:{tmp_path}")
    assert provider.name == "rssm"
    feats = compute_features(frames, provider)
    assert feats["h1_score"].is_not_null().all() and np.isfinite(feats["h1_score"].to_numpy()).all()
    with pytest.raises(InputError):
        make_h1("rssm:")
    with pytest.raises(InputError):
        make_h1(f"rssm:{tmp_path / 'missing'}")


def test_bad_input(frames, trained):
    with pytest.raises(InputError, match="stage"):
        prepare(frames.drop("stage"), SMALL)
    bad = frames.with_columns(pl.when(pl.col("frame_index") == 3).then(pl.lit([float("nan")] * 3)).otherwise(pl.col("eef_pos")).alias("eef_pos"))
    with pytest.raises(InputError, match="NaN"):
        prepare(bad, SMALL)
    with pytest.raises(InputError):
        RSSMH1(trained.model).relation_change(frames.drop("action_native"))
    with pytest.raises(InputError, match="sorted"):
        RSSMH1(trained.model).relation_change(frames.reverse())


def test_an_unseen_object_is_no_relation_target(frames):
    """A tick whose perceived object is NaN (the robot's view had none) drops the changes from and
    to it as targets; the rest of the table trains as before."""
    unseen = frames.with_columns(pl.when(pl.col("frame_index") == 30).then(pl.lit([float("nan")] * 6))
                                 .otherwise(pl.col("env_state")).alias("env_state"))
    seen, part = prepare(frames, SMALL), prepare(unseen, SMALL)
    dropped = seen.has_next & ~part.has_next
    assert dropped.sum() == 4  # ticks 29 and 30 of each of the two episodes
    assert np.isfinite(part.d_rel).all() and np.array_equal(part.d_rel[part.has_next], seen.d_rel[part.has_next])
    assert np.isfinite(train(part, SMALL, TINY_TRAIN, progress=False).losses).all()


def test_cli_train_rssm(frames, tmp_path, capsys):
    from cerevla_models.cli import main

    path = tmp_path / "frames.parquet"
    frames.write_parquet(path)
    out = tmp_path / "ck"
    assert main(["train-rssm", str(path), "--out", str(out), "--steps", "3", "--hidden_dim", "16", "--latent_dim", "4", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["steps"] == 3 and summary["params"] > 0 and (out / "model.safetensors").is_file()
    assert main(["train-rssm", str(tmp_path / "nope.parquet"), "--out", str(out)]) == 2
    frames.drop("env_state").write_parquet(path)
    assert main(["train-rssm", str(path), "--out", str(out)]) == 2
    assert "env_state" in capsys.readouterr().err


def _sign_agreement(provider, frames, labels) -> tuple[float, int]:
    d_n, d_s = provider.relation_change(frames)
    r = relations(column_matrix(frames, "eef_pos"), column_matrix(frames, "env_state"))
    q, _ = score_h1(r, frames["stage"].to_numpy(), d_n, d_s)
    scored = frames.select("episode_index", "frame_index").with_columns(pl.Series("q", q))
    j = labels.join(scored, on=["episode_index", "frame_index"]).filter(pl.col("label") != 0)
    return float((np.sign(j["q"].to_numpy()) == j["label"].to_numpy()).mean()), j.height


@pytest.mark.slow
def test_rssm_h1_ranks_held_out_replays_within_a_tenth_of_the_geometric_h1():
    """sign(q_H1) agrees with the replay label's sign on held-out anchors at most 0.1 less often than
    the geometric H1 does (it reads the same relation map through the twin's kinematics); chance is 0.5."""
    from cerevla_data.labels.anchors import select_anchors
    from cerevla_data.labels.replay import LabelConfig, Replayer, label_episode

    twin = Twin()
    base = frames_from_runs(twin, range(200, 204), mode="base", chunks=True).with_columns(pl.col("episode_index") + 100)
    train_frames = pl.concat([frames_from_runs(twin, range(100, 110), mode="frr", chunks=True), base])
    test_frames = frames_from_runs(twin, range(300, 305), mode="frr", chunks=True)
    cfg = RSSMConfig()
    res = train(prepare(train_frames, cfg), cfg, RSSMTrainConfig(steps=400, seed=0), progress=False)
    anchors = select_anchors(test_frames)
    rep, parts = Replayer("so101_orange_basket"), []
    for (e,), a in anchors.group_by("episode_index", maintain_order=True):
        ep = test_frames.filter(pl.col("episode_index") == e).sort("frame_index")
        arrays = {c: np.array(ep[c].to_list(), dtype=np.float64) for c in ("action_native", "action_nominal", "sim_state")}
        out = label_episode(rep, arrays, a["frame_index"].to_numpy(), a["stage"].to_numpy(), LabelConfig())
        parts.append(a.with_columns(pl.Series("label", out["label"])))
    labels = pl.concat(parts)
    rate, n = _sign_agreement(RSSMH1(res.model), test_frames, labels)
    geo, _ = _sign_agreement(GeometricH1(), test_frames, labels)
    print(f"\nsign(q_H1) == sign(delta_u) on {n} non-neutral held-out anchors: RSSM {rate:.3f}, geometric {geo:.3f}")
    assert n > 50
    assert rate >= geo - 0.1, f"RSSM {rate:.3f} vs geometric {geo:.3f}"


# -- visual context: the perception vector replaces the true relation ---------------------------
@pytest.fixture(scope="module")
def perceived(frames) -> pl.DataFrame:
    """frames with the SYNTHETIC perception column (truth + noise; tests/synthetic_perception.py)."""
    return synthetic_perception(frames)


@pytest.fixture(scope="module")
def visual(perceived):
    cfg = dataclasses.replace(SMALL, **visual_config(perceived))
    assert (cfg.visual_column, cfg.visual_dim, cfg.visual_features) == ("perception", 9, 19)
    return train(prepare(perceived, cfg), cfg, TINY_TRAIN, progress=False).model


def test_rssm_reads_perception_and_no_true_relation(perceived, visual):
    provider = RSSMH1(visual)
    assert "perception" in provider.requires and "env_state" not in provider.requires and "stage" not in provider.requires
    base = provider.relation_change(perceived)
    truth_scrambled = perceived.with_columns(pl.col("env_state").shuffle(seed=0), pl.col("stage").shuffle(seed=1))
    for other in (truth_scrambled, perceived.drop("env_state", "stage")):
        d_n, d_s = provider.relation_change(other)
        assert np.array_equal(d_n, base[0]) and np.array_equal(d_s, base[1])
    d_n, _ = provider.relation_change(perceived.with_columns(pl.col("perception").shuffle(seed=0)))
    assert np.abs(d_n - base[0]).max() > 1e-6  # the perception vector is an input
    # per tick: a row without env_state scores like the batch path
    provider.reset()
    row = {k: v for k, v in perceived.row(0, named=True).items() if k not in ("env_state", "action")}
    np.testing.assert_allclose(provider.relation_change_tick(row)[0], base[0][0], atol=1e-6)
    with pytest.raises(InputError, match="perception"):
        provider.relation_change(perceived.drop("perception"))


def test_relation_change_is_still_supervised_from_the_recorded_relation(perceived):
    cfg = dataclasses.replace(SMALL, **visual_config(perceived))
    data = prepare(perceived, cfg)
    r = relations(column_matrix(perceived, "eef_pos"), column_matrix(perceived, "env_state"))
    nxt = data.has_next
    np.testing.assert_allclose(data.d_rel[nxt], (r[1:] - r[:-1])[nxt[:-1]], atol=1e-12)
    with pytest.raises(InputError, match="env_state"):
        prepare(perceived.drop("env_state"), cfg)


def test_cli_train_rssm_on_a_perception_table(perceived, tmp_path, capsys):
    from cerevla_models.cli import main

    path = tmp_path / "frames.parquet"
    perceived.write_parquet(path)
    args = ["train-rssm", str(path), "--steps", "3", "--hidden_dim", "16", "--latent_dim", "4", "--json"]
    assert main([*args, "--out", str(tmp_path / "a")]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert (summary["visual_column"], summary["visual_dim"]) == ("perception", 9)
    assert main([*args, "--out", str(tmp_path / "b")]) == 0
    assert (tmp_path / "a" / "model.safetensors").read_bytes() == (tmp_path / "b" / "model.safetensors").read_bytes()
