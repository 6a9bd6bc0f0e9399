"""FRR: training on twin frames, expert-distance of its corrections, checkpoints, determinism,
non-finite fallback, the residual-source protocol and the `train-frr` command."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import torch

from cerevla_data.cli import main as data_main
from cerevla_data.errors import InputError
from cerevla_data.rollout.frames import frames_from_runs
from cerevla_data.rollout.runner import Runner
from cerevla_data.sim.twin import Twin
from cerevla_models.cli import main
from cerevla_models.frr import (FRRConfig, FRRModel, FRRResidual, FRRTrainConfig, config_for_frames, decide,
                                draw_noise, frames_to_data, propose, train)
from cerevla_models.frr.dataset import compute_stats
from episode_ticks import base_ticks as _ticks
from synthetic_perception import synthetic_perception

TRAIN_SEEDS, HELD_OUT_SEEDS = (0, 2, 3, 5), (4,)
# Small enough to train in seconds on two CPU cores; same architecture as the default.
TINY = dict(hidden_dim=64, flow_width=64, flow_blocks=2, time_embed_dim=16)


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """Batch-1 inference and bit-exact training both want one torch thread (and on a busy
    two-core runner, idle OpenMP workers cost more than they give)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def twin() -> Twin:
    return Twin()


@pytest.fixture(scope="module")
def frames(twin) -> pl.DataFrame:
    """frr-mode twin episodes with the chunk columns; the last episode is held out."""
    return frames_from_runs(twin, TRAIN_SEEDS + HELD_OUT_SEEDS, mode="frr", chunks=True)


@pytest.fixture(scope="module")
def split(frames):
    held_out = pl.col("episode_index") >= len(TRAIN_SEEDS)
    return frames.filter(~held_out), frames.filter(held_out)


@pytest.fixture(scope="module")
def trained(split):
    train_frames, _ = split
    cfg = config_for_frames(train_frames, **TINY)
    return train(frames_to_data(train_frames, cfg), cfg, FRRTrainConfig(steps=600, batch_size=128, lr=2e-3, seed=0),
                 progress=False)


def _run(source: FRRResidual, ticks: list[tuple], seed: int) -> np.ndarray:
    source.reset(seed)
    return np.array([np.r_[d, a] for d, a in (source.propose(o, c, age) for o, c, age in ticks)])


@pytest.mark.slow
def test_training_loss_falls(trained):
    first, last = np.mean(trained.losses[:20]), np.mean(trained.losses[-50:])
    assert np.isfinite(trained.losses).all()
    assert last < 0.6 * first, (first, last)
    assert trained.parts["flow"] < 0.8  # the untrained velocity field scores about 1 + E|R*|^2


@pytest.mark.slow
def test_corrections_move_toward_expert_on_held_out_ticks(trained, split):
    model = trained.model
    _, held_out = split
    data = frames_to_data(held_out, model.cfg)
    p = propose(model, data.context, torch.Generator().manual_seed(0))
    a_n, a_e = data.context.a_nominal, data.expert[:, 0]
    zero = (a_n - a_e).norm(dim=1)
    frr = (a_n + p.delta - a_e).norm(dim=1)
    changed = p.choice != 0
    # Where the nominal is off (its error above the median) there is something to correct; on the
    # rest a correction mostly adds its own noise, which is what the governor is there to veto.
    off = changed & (zero > zero.median())
    rate = float((frr[off] < zero[off]).float().mean())
    print(f"held-out ticks {len(zero)}: corrected {float(changed.float().mean()):.2f}; where the nominal is off, "
          f"closer to the expert on {rate:.2f}; mean distance {float(zero.mean()):.2f} -> {float(frr.mean()):.2f}")
    assert frr.mean() < zero.mean()
    assert rate > 0.5


def test_checkpoint_roundtrip_is_bit_exact(tmp_path, split):
    train_frames, held_out = split
    cfg = config_for_frames(train_frames, **TINY)
    model = train(frames_to_data(train_frames, cfg), cfg, FRRTrainConfig(steps=5, batch_size=32), progress=False).model
    model.save_pretrained(tmp_path)
    loaded = FRRModel.from_pretrained(tmp_path)
    assert loaded.cfg == model.cfg
    for (k, a), (k2, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert k == k2 and torch.equal(a, b), k
    ctx = frames_to_data(held_out, cfg).context
    p1, p2 = (propose(m, ctx, torch.Generator().manual_seed(3)) for m in (model, loaded))
    assert torch.equal(p1.delta, p2.delta) and torch.equal(p1.alpha, p2.alpha) and torch.equal(p1.choice, p2.choice)


@pytest.mark.slow
def test_inference_deterministic_under_seed(twin, trained):
    source = FRRResidual(trained.model)
    ticks = _ticks(twin, 12)
    a, b, other = _run(source, ticks, 7), _run(source, ticks, 7), _run(source, ticks, 8)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, other)


def test_a_multi_task_frr_finds_its_task_by_the_instruction(twin, split, tmp_path):
    """Frames of two tasks (a suite's, after `cerevla-data merge`): the config names each
    task_index's instruction, the running task's instruction picks the task embedding, and a
    task the model never saw is refused in one line."""
    train_frames, _ = split
    other = "Put the orange back"
    second = train_frames.filter(pl.col("episode_index") < 2).with_columns(
        task_index=pl.lit(1, pl.Int64), task=pl.lit(other), episode_index=pl.col("episode_index") + 100)
    two = pl.concat([train_frames, second])
    cfg = config_for_frames(two, **TINY)
    assert (cfg.n_tasks, cfg.tasks) == (2, (twin.task.instruction, other))
    model = train(frames_to_data(two, cfg), cfg, FRRTrainConfig(steps=30, batch_size=64, seed=0), progress=False).model
    model.save_pretrained(tmp_path / "two")
    runner = Runner(twin, f"frr:{tmp_path / 'two'}")  # the twin's instruction is task 0
    assert int(runner.residual.model.task[0]) == 0
    ticks = _ticks(twin, 6)
    own, moved = FRRResidual(model), FRRResidual(model)
    moved.select_task(other)
    assert int(moved.task[0]) == 1 and not np.array_equal(_run(own, ticks, 3), _run(moved, ticks, 3))
    unseen = two.with_columns(task=pl.format("{} (elsewhere)", pl.col("task")))
    model = train(frames_to_data(unseen, cfg := config_for_frames(unseen, **TINY)), cfg,
                  FRRTrainConfig(steps=2, batch_size=64, seed=0), progress=False).model
    model.save_pretrained(tmp_path / "unseen")
    with pytest.raises(InputError, match="learned the tasks .* not 'Grab the orange to basket'"):
        Runner(twin, f"frr:{tmp_path / 'unseen'}")
    with pytest.raises(InputError, match="do not pair one to one"):
        config_for_frames(pl.concat([train_frames, second.with_columns(task_index=pl.lit(0, pl.Int64))]))


def test_variants_alpha(twin, trained):
    ticks = _ticks(twin, 6)
    plain, mod = FRRResidual(trained.model, "frr"), FRRResidual(trained.model, "frr_mod")
    assert (_run(plain, ticks, 1)[:, -1] == 1.0).all()
    alphas = _run(mod, ticks, 1)[:, -1]
    assert ((alphas >= 0) & (alphas <= 1)).all() and alphas.min() < 1  # the learned modulation
    with pytest.raises(ValueError, match="variant"):
        FRRResidual(trained.model, "cerevla")


def test_non_finite_output_falls_back_to_nominal(twin):
    torch.manual_seed(0)
    model = FRRModel(FRRConfig(**TINY))
    ticks = _ticks(twin, 3)
    with torch.no_grad():
        model.flow_out[1].bias.fill_(float("nan"))  # every sampled residual is NaN
    delta = _run(FRRResidual(model), ticks, 0)[:, :-1]
    assert np.array_equal(delta, np.zeros_like(delta))
    with torch.no_grad():
        model.heads["alpha"][2].bias.fill_(float("nan"))  # NaN alpha too
    out = _run(FRRResidual(model), ticks, 0)
    assert np.array_equal(out, np.zeros_like(out))


@pytest.mark.slow
def test_runner_episode_with_frr(twin, trained, tmp_path):
    trained.model.save_pretrained(tmp_path)
    runner = Runner(twin, f"frr:{tmp_path}")
    ep = runner.run(2, "frr_mod", record=True)
    log = ep.log.arrays()
    assert ep.ticks > 0 and np.isfinite(log["action_native"]).all()
    assert ((log["alpha"] >= 0) & (log["alpha"] <= 1)).all()
    assert np.abs(log["action_native"] - log["action_nominal"]).max() > 0  # FRR did correct


# -- command line ------------------------------------------------------------------------
SAMPLE = Path(__file__).resolve().parents[1] / "datasets" / "so101_orange_basket_frr_sample"


@pytest.fixture(scope="module")
def frames_path(tmp_path_factory) -> Path:
    """The shipped sample dataset through `cerevla-data convert`: the real input path."""
    path = tmp_path_factory.mktemp("frr") / "frames.parquet"
    assert data_main(["convert", str(SAMPLE), "--out", str(path)]) == 0
    return path


def _train_cli(frames_path: Path, out: Path, capsys) -> dict:
    argv = ["train-frr", str(frames_path), "--out", str(out), "--steps", "8", "--batch", "32", "--seed", "3", "--json", "--quiet"]
    assert main(argv) == 0
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_cli_trains_saves_and_is_seeded(tmp_path, frames_path, capsys):
    s1 = _train_cli(frames_path, tmp_path / "a", capsys)
    s2 = _train_cli(frames_path, tmp_path / "b", capsys)
    cfg = config_for_frames(pl.read_parquet(frames_path))  # the sample records the perception column
    assert cfg.visual_dim == 9 and s1["params"] == sum(p.numel() for p in FRRModel(cfg).parameters())
    assert np.isfinite(s1["final_loss"]) and s1["seconds"] >= 0 and s1["paper_params"] == 8.06e6
    files = {p.name for p in (tmp_path / "a").iterdir()}
    assert {"model.safetensors", "config.json", "training.json"} <= files
    assert not any(n.endswith((".pt", ".pkl", ".bin")) for n in files)
    weights = [(tmp_path / d / "model.safetensors").read_bytes() for d in ("a", "b")]
    assert weights[0] == weights[1]  # same data + seed -> identical weights, byte for byte
    assert s1["final_loss"] == s2["final_loss"]
    FRRResidual.load(tmp_path / "a")  # loads as a residual source


@pytest.mark.parametrize("problem", ["missing_expert", "missing_nominal", "nan", "missing_file", "delta_actions"])
def test_cli_bad_input_exits_2(tmp_path, split, problem, capsys):
    frames = split[0].head(50)
    path = tmp_path / "frames.parquet"
    if problem == "missing_expert":
        frames = frames.drop("expert_chunk")
    elif problem == "missing_nominal":
        frames = frames.drop("nominal_chunk")
    elif problem == "nan":
        frames = frames.with_columns(pl.col("expert_chunk").list.eval(pl.element() * float("nan")))
    elif problem == "delta_actions":  # a LIBERO-like table: 7 action values beside an 8-value state
        frames = frames.with_columns(pl.concat_list(pl.col("state").list.concat([0.0, 0.0])).alias("state"),
                                     pl.col("action").list.concat([0.0]).alias("action"))
    if problem != "missing_file":
        frames.write_parquet(path)
    assert main(["train-frr", str(path), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(path) in err and "Traceback" not in err
    expected = {"missing_expert": "expert_chunk", "missing_nominal": "nominal_chunk", "nan": "non-finite",
                "missing_file": "no such file", "delta_actions": "delta-action table needs its robot_type"}[problem]
    assert expected in err
    assert not (tmp_path / "out" / "model.safetensors").exists()


# -- the paper's pieces: selection, candidate set, 4 x 4, mask M, velocity regulariser ------------
def _random_model(cfg: FRRConfig, data=None, seed: int = 0) -> FRRModel:
    """Every weight drawn at random (also the zero-initialised ones), so candidates spread and
    the reference head points away from the nominal action; normalization from `data`."""
    torch.manual_seed(seed)
    model = FRRModel(cfg).eval()
    if data is not None:
        model.set_stats(compute_stats(data, cfg))
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0.0, 0.2)
    return model


@pytest.fixture(scope="module")
def contexts(split):
    """48 ticks spread over the training episodes."""
    train_frames, _ = split
    cfg = config_for_frames(train_frames, **TINY)
    return cfg, frames_to_data(train_frames.gather_every(train_frames.height // 48).head(48), cfg)


def _first_actions(model: FRRModel, ctx, noise) -> torch.Tensor:
    """The candidates' clipped first actions, (B, 1 + n, A), the zero residual first."""
    with torch.no_grad():
        enc = model.encode(ctx)
        mode = model.generation_mode(model.head_outputs(enc.c, ctx))
        r_hat = model.sample(enc, mode, noise)
    first = (ctx.a_nominal[:, None] + r_hat[:, :, 0].clamp(-1, 1) * model.residual_scale).clamp(model.action_low, model.action_high)
    return torch.cat([ctx.a_nominal[:, None], first], dim=1)


def test_selection_picks_the_candidate_closest_to_the_reference(contexts):
    cfg, data = contexts
    model = _random_model(cfg, data)
    ctx = data.context.index(torch.arange(1))
    noise = draw_noise(cfg, 1, torch.Generator().manual_seed(5))
    firsts = _first_actions(model, ctx, noise)[0]
    for target in range(1, cfg.n_candidates + 1):  # point the reference head at each candidate in turn
        a_n = model.to_unit(ctx.a_nominal).clamp(-0.999, 0.999)
        want = model.to_unit(firsts[target]).clamp(-0.999, 0.999)
        with torch.no_grad():
            model.heads["ref"][2].weight.zero_()
            model.heads["ref"][2].bias.copy_((torch.atanh(want) - torch.atanh(a_n))[0])
        delta, _, choice, a_ref, _ = decide(model, ctx, noise)
        assert torch.allclose(a_ref[0], want, atol=1e-5)
        assert int(choice) == target
        assert torch.allclose(delta[0], firsts[target] - ctx.a_nominal[0], atol=1e-4)


def test_zero_residual_is_always_a_candidate(contexts):
    cfg, data = contexts
    model = _random_model(cfg, data)
    with torch.no_grad():  # the reference head refers to the nominal action exactly
        model.heads["ref"][2].weight.zero_()
        model.heads["ref"][2].bias.zero_()
    ctx = data.context
    p = propose(model, ctx, torch.Generator().manual_seed(1))
    firsts = _first_actions(model, ctx, draw_noise(cfg, len(ctx.task), torch.Generator().manual_seed(1)))
    assert (firsts[:, 1:] - ctx.a_nominal[:, None]).abs().amax() > 1.0  # the sampled candidates do move
    assert (p.choice == 0).all() and (p.delta == 0).all()


def test_four_candidates_four_heun_steps(contexts, monkeypatch):
    cfg, data = contexts
    assert (FRRConfig().n_candidates, FRRConfig().heun_steps) == (4, 4)
    model = _random_model(cfg, data)
    shapes = []
    original = model.velocity
    monkeypatch.setattr(model, "velocity", lambda r_u, *a: shapes.append(tuple(r_u.shape)) or original(r_u, *a))
    p = propose(model, data.context, torch.Generator().manual_seed(0))
    B = len(data.context.task)
    assert shapes == [(B, 4, cfg.chunk_len, cfg.action_dim)] * 8  # 4 Heun steps x 2 evaluations, 4 candidates each
    assert p.choice.min() >= 0 and p.choice.max() <= 4 and len(set(p.choice.tolist())) > 1


def test_flow_mask_combines_validity_and_correction_supervision(contexts):
    cfg, data = contexts
    model = _random_model(cfg, data)
    model.cfg = dataclasses.replace(cfg, no_correction_weight=0.25)
    t = model.targets(data)
    valid = data.context.valid[..., None].expand_as(t["r_star"])
    mode = t["mode"].bool()[:, None, None].expand_as(valid)
    assert mode.any() and (~mode).any()
    assert (t["mask"][~valid] == 0).all()  # padding rows never count
    assert (t["mask"][mode & valid] == 1).all() and (t["mask"][~mode & valid] == 0.25).all()
    # a tick outside M does not move the flow loss: change its expert on the padding rows
    expert = data.expert.clone()
    expert[~data.context.valid] += 30.0
    moved = dataclasses.replace(data, expert=expert)
    losses = [model.flow_losses(model.targets(d)["r_star"], model.targets(d)["mask"], *noise, v)
              for d in (data, moved) for noise, v in [_flow_inputs(d, cfg)]]
    assert torch.equal(torch.stack(losses[0]), torch.stack(losses[1]))


def _flow_inputs(data, cfg):
    g = torch.Generator().manual_seed(0)
    shape = data.expert.shape
    eps, u = torch.randn(shape, generator=g), torch.rand(shape[0], generator=g)
    return (eps, u), torch.randn(shape, generator=g)


def test_masked_rows_do_not_contribute_and_the_regulariser_penalises_jagged_errors(contexts):
    cfg, data = contexts
    model = _random_model(cfg, data)
    g = torch.Generator().manual_seed(0)
    B, T, A = 6, cfg.chunk_len, cfg.action_dim
    target, eps = torch.randn(B, T, A, generator=g), torch.randn(B, T, A, generator=g)
    u = torch.rand(B, generator=g)
    mask = torch.ones(B, T, A)
    mask[:, 40:] = 0  # padding
    mask[2] = 0  # a tick without supervision
    smooth_err = torch.linspace(0, 1, T)[None, :, None].expand(B, T, A)  # linear along the chunk: no curvature
    v = (target - eps) + smooth_err
    flow, smooth = model.flow_losses(target, mask, eps, u, v)
    assert smooth < 1e-10 and flow > 0
    junk = v.clone()
    junk[:, 41:] += 100.0  # rows outside M (and their neighbour's curvature outside M)
    junk[2] -= 50.0
    assert torch.equal(torch.stack(model.flow_losses(target, mask, eps, u, junk)), torch.stack((flow, smooth)))
    zigzag = v + 0.1 * (-1.0) ** torch.arange(T)[None, :, None]
    flow_z, smooth_z = model.flow_losses(target, mask, eps, u, zigzag)
    assert smooth_z > 0.01


def test_the_regulariser_enters_the_loss_with_its_weight(contexts):
    cfg, data = contexts
    model = _random_model(cfg, data)
    totals = {}
    for w in (0.0, 1.0):
        model.cfg = dataclasses.replace(cfg, smooth_weight=w)
        totals[w], parts = model.loss(data, torch.Generator().manual_seed(3))
    assert parts["smooth"] > 0
    assert abs(float((totals[1.0] - totals[0.0]).detach()) - parts["smooth"]) < 1e-4 * (1 + parts["smooth"])


# -- what FRR reads: FK of the joints, perception; never the simulator's object state -------------
def test_state_comes_from_the_joints_and_fk_and_env_state_is_never_read(split):
    train_frames = split[0].drop("perception")  # the state-only model (the visual one is tested above)
    eef = np.array(train_frames["eef_pos"].to_list())
    joints = np.array(train_frames["state"].to_list())
    for kind, dim, grasp in (("joints", 9, slice(6, 9)), ("paper", 8, slice(0, 3))):
        cfg = config_for_frames(train_frames, state=kind, **TINY)
        assert cfg.state_dim == dim and cfg.visual_dim == 0 and cfg.visual_column is None
        data = frames_to_data(train_frames, cfg)
        s = data.context.history[:, -1].numpy()
        assert np.abs(s[:, grasp] - eef).max() < 1e-4  # FK grasp point = the twin's recorded one
        if kind == "paper":
            angle = np.linalg.norm(s[:, 3:6], axis=1)  # axis-angle of the gripper frame: away from the wrap at pi
            assert angle.min() > 0.5 and angle.max() < 2.5, (angle.min(), angle.max())
        else:
            assert np.array_equal(s[:, :6], joints.astype(np.float32))
        scrambled = train_frames.with_columns(pl.col("env_state").shuffle(seed=1), pl.col("eef_pos").shuffle(seed=2))
        again = frames_to_data(scrambled, cfg)
        assert all(torch.equal(a, b) for a, b in zip(data.context, again.context))


@pytest.fixture(scope="module")
def perceived(split):
    """Training frames with the SYNTHETIC perception column (truth + noise; tests/synthetic_perception.py)."""
    return synthetic_perception(split[0])


def test_visual_model_trains_on_a_perception_table_and_reads_it(perceived):
    cfg = config_for_frames(perceived, **TINY)
    assert (cfg.visual_column, cfg.visual_dim, cfg.visual_features) == ("perception", 9, 19)
    data = frames_to_data(perceived, cfg)
    res = train(data, cfg, FRRTrainConfig(steps=30, batch_size=64, seed=0), progress=False)
    assert np.isfinite(res.losses).all()
    model = _random_model(cfg, data)
    ctx = data.context.index(torch.arange(64))
    moved = ctx._replace(visual=ctx.visual + torch.tensor([0.05, 0, 0, 0, 0.05, 0, 0, 0, 0]))
    a, b = (propose(model, c, torch.Generator().manual_seed(0)) for c in (ctx, moved))
    assert not torch.equal(a.a_ref, b.a_ref)  # the perception vector is an input
    no_visual = config_for_frames(perceived, visual_column=None, **TINY)
    assert no_visual.visual_dim == 0 and no_visual.visual_features == 0


def test_per_tick_api_takes_perception_explicitly(twin, perceived):
    cfg = config_for_frames(perceived, **TINY)
    source = FRRResidual(_random_model(cfg, frames_to_data(perceived, cfg)))
    obs, chunk, age = _ticks(twin, 1)[0]
    with pytest.raises(ValueError, match="perception"):
        source.step(obs.state, chunk, age)
    vec = np.array(perceived["perception"][0].to_list(), dtype=np.float32)
    d1, a1 = source.step(obs.state, chunk, age, perception=vec)
    source.reset(0)
    d2, a2 = source.propose(replace(obs, perception=vec), chunk, age)  # the tick step's protocol
    assert np.array_equal(d1, d2) and a1 == a2 and np.isfinite(d1).all()


def test_cli_trains_on_a_perception_table_deterministically(tmp_path, perceived, capsys):
    path = tmp_path / "frames.parquet"
    perceived.write_parquet(path)
    s1 = _train_cli(path, tmp_path / "a", capsys)
    _train_cli(path, tmp_path / "b", capsys)
    assert (s1["visual_column"], s1["visual_dim"]) == ("perception", 9)
    assert (tmp_path / "a" / "model.safetensors").read_bytes() == (tmp_path / "b" / "model.safetensors").read_bytes()
    assert FRRModel.from_pretrained(tmp_path / "a").cfg.visual_dim == 9
