"""FRR: training on twin frames, expert-distance of its corrections, checkpoints, determinism,
non-finite fallback, the residual-source protocol and the `train-frr` command."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import torch

from cerevla_data.cli import main as data_main
from cerevla_data.sim.frames import frames_from_runs
from cerevla_data.sim.policies import ScriptedNominal
from cerevla_data.sim.rollout import Runner
from cerevla_data.sim.twin import Twin
from cerevla_data.sim.view import TwinView
from cerevla_models.cli import main
from cerevla_models.frr import (FRRConfig, FRRModel, FRRResidual, FRRTrainConfig, config_for_frames,
                                frames_to_data, propose, train)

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


def _ticks(twin: Twin, n: int, seed: int = 0) -> list[tuple]:
    """(obs, chunk, plan_age) of the first n ticks of a base episode: propose() inputs."""
    nominal, view = ScriptedNominal(twin), TwinView()
    obs = view(twin.reset(seed))
    nominal.reset(seed)
    out, chunk = [], None
    for t in range(n):
        age = t % nominal.replan_every
        if age == 0:
            chunk = nominal.chunk(obs)
        out.append((obs, chunk, age))
        obs = view(twin.step(chunk[age]))
    return out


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
    rate = float((frr[changed] < zero[changed]).float().mean())
    print(f"held-out ticks {len(zero)}: corrected {float(changed.float().mean()):.2f}, "
          f"closer to the expert on {rate:.2f} of those; mean distance {float(zero.mean()):.2f} -> {float(frr.mean()):.2f}")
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
    assert s1["params"] == sum(p.numel() for p in FRRModel(FRRConfig()).parameters())
    assert np.isfinite(s1["final_loss"]) and s1["seconds"] >= 0 and s1["paper_params"] == 8.06e6
    files = {p.name for p in (tmp_path / "a").iterdir()}
    assert {"model.safetensors", "config.json", "training.json"} <= files
    assert not any(n.endswith((".pt", ".pkl", ".bin")) for n in files)
    weights = [(tmp_path / d / "model.safetensors").read_bytes() for d in ("a", "b")]
    assert weights[0] == weights[1]  # same data + seed -> identical weights, byte for byte
    assert s1["final_loss"] == s2["final_loss"]
    FRRResidual.load(tmp_path / "a")  # loads as a residual source


@pytest.mark.parametrize("problem", ["missing_expert", "missing_nominal", "nan", "missing_file"])
def test_cli_bad_input_exits_2(tmp_path, split, problem, capsys):
    frames = split[0].head(50)
    path = tmp_path / "frames.parquet"
    if problem == "missing_expert":
        frames = frames.drop("expert_chunk")
    elif problem == "missing_nominal":
        frames = frames.drop("nominal_chunk")
    elif problem == "nan":
        frames = frames.with_columns(pl.col("expert_chunk").list.eval(pl.element() * float("nan")))
    if problem != "missing_file":
        frames.write_parquet(path)
    assert main(["train-frr", str(path), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(path) in err and "Traceback" not in err
    expected = {"missing_expert": "expert_chunk", "missing_nominal": "nominal_chunk", "nan": "non-finite",
                "missing_file": "no such file"}[problem]
    assert expected in err
    assert not (tmp_path / "out" / "model.safetensors").exists()
