"""`cerevla-models export`: the ONNX graphs of FRR's proposal and the RSSM H1 tick against the
eager checkpoints on the recorded ticks of the shipped sample (1,612 ticks, 6 episodes), the
backend choice of the loaders, stale graphs, and the command's bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import torch

from cerevla_data.cli import main as data_main
from cerevla_data.errors import InputError
from cerevla_data.labels.h1 import relations, score_h1
from cerevla_data.sim.twin import Twin
from cerevla_data.tables_io import column_matrix
from cerevla_data.tables_io import read_table
from cerevla_models.cli import main
from cerevla_models.frr import FRRModel, FRRResidual, config_for_frames, decide, draw_noise, frames_to_data
from cerevla_models.frr.dataset import compute_stats
from cerevla_models.rssm import RSSMConfig, RSSMH1, RSSMTrainConfig
from cerevla_models.rssm.training import prepare, train, visual_config
from episode_ticks import base_ticks
from synthetic_perception import synthetic_perception

SAMPLE = Path(__file__).resolve().parents[1] / "datasets" / "so101_orange_basket_frr_sample"


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def frames(tmp_path_factory) -> pl.DataFrame:
    """The shipped sample through `cerevla-data convert`, plus the SYNTHETIC perception column."""
    path = tmp_path_factory.mktemp("export") / "frames.parquet"
    assert data_main(["convert", str(SAMPLE), "--out", str(path)]) == 0
    return synthetic_perception(read_table(path))


@pytest.fixture(scope="module")
def frr_dir(frames, tmp_path_factory) -> Path:
    """A default-size visual FRR with the sample's statistics and random weights everywhere (an
    untrained one always keeps the zero residual, which would make selection trivial), exported."""
    cfg = config_for_frames(frames)
    torch.manual_seed(0)
    model = FRRModel(cfg)
    model.set_stats(compute_stats(frames_to_data(frames, cfg), cfg))
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0.0, 0.1)
    out = tmp_path_factory.mktemp("frr")
    model.save_pretrained(out)
    assert main(["export", str(out)]) == 0
    return out


def test_frr_graph_matches_eager_on_the_recorded_ticks(frames, frr_dir):
    model = FRRModel.from_pretrained(frr_dir)
    ctx = frames_to_data(frames, model.cfg).context
    n = len(ctx.task)
    assert n >= 1000
    noise = draw_noise(model.cfg, n, torch.Generator().manual_seed(0))
    with torch.inference_mode():
        delta, alpha, choice, *_ = decide(model, ctx, noise)
    graph = FRRResidual.load(frr_dir).backend
    assert graph.name == "onnx"
    out = [graph(ctx.index(torch.tensor([i])), noise[i : i + 1]) for i in range(n)]
    g_choice = torch.cat([p.choice for p in out])
    g_delta, g_alpha = torch.cat([p.delta for p in out]), torch.cat([p.alpha for p in out])
    counts = torch.bincount(choice, minlength=5)
    print(f"\n{n} ticks, choices {counts.tolist()}: max |delta| diff {float((g_delta - delta).abs().max()):.2e}, "
          f"max |alpha| diff {float((g_alpha - alpha).abs().max()):.2e}")
    assert (counts > 0).sum() >= 3  # selection is not trivial on these ticks
    assert torch.equal(g_choice, choice)
    assert float((g_delta - delta).abs().max()) <= 1e-5 and float((g_alpha - alpha).abs().max()) <= 1e-5


def _episode_ticks(n: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray, int, np.ndarray]]:
    """(joints, cached chunk, plan age, perception) of a base twin episode; perception is a
    SYNTHETIC stand-in (truth + noise) as in tests/synthetic_perception.py."""
    rng, out = np.random.default_rng(seed), []
    for obs, chunk, age in base_ticks(Twin(), n, seed):
        orange = obs.env_state[:3] + rng.normal(0, 0.005, 3)
        out.append((obs.state, chunk, age, np.r_[orange, 0.9, np.zeros(4), 0.0]))
    return out


def test_frr_residual_backends_agree_per_tick(frr_dir):
    ticks = _episode_ticks(60)
    runs = {}
    for backend in ("torch", "onnx"):
        source = FRRResidual.load(frr_dir, backend=backend)
        assert source.backend.name == backend
        source.reset(7)
        runs[backend] = [source.step(q, chunk, age, perception=p) + (int(source.last.choice[0]),) for q, chunk, age, p in ticks]
    for (d_t, a_t, c_t), (d_o, a_o, c_o) in zip(runs["torch"], runs["onnx"]):
        assert c_t == c_o and np.abs(d_t - d_o).max() <= 1e-5 and abs(a_t - a_o) <= 1e-5


def test_stale_or_missing_graph(frr_dir, tmp_path):
    stale = tmp_path / "ck"
    stale.mkdir()
    for f in frr_dir.iterdir():
        (stale / f.name).write_bytes(f.read_bytes())
    model = FRRModel.from_pretrained(stale)
    with torch.no_grad():
        model.heads["alpha"][2].bias.add_(1.0)
    model.save_pretrained(stale)  # retrained weights, old graph
    assert FRRResidual.load(stale).backend.name == "torch"
    with pytest.raises(InputError, match="export"):
        FRRResidual.load(stale, backend="onnx")
    (stale / "frr.onnx").unlink()
    assert FRRResidual.load(stale).backend.name == "torch"
    with pytest.raises(ValueError, match="backend"):
        FRRResidual.load(stale, backend="tensorrt")


def test_export_cli(frr_dir, tmp_path, capsys):
    assert main(["export", str(frr_dir), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["kind"] == "frr" and summary["graphs"] == [str(frr_dir / "frr.onnx")]
    assert not any(p.suffix in (".pt", ".pkl", ".bin", ".pt2") for p in frr_dir.iterdir())
    for bad in (tmp_path / "missing", tmp_path):
        assert main(["export", str(bad)]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and str(bad) in err and "Traceback" not in err
    (tmp_path / "model.safetensors").write_bytes(b"not safetensors")
    (tmp_path / "config.json").write_text("{}")
    assert main(["export", str(tmp_path)]) == 2
    assert "unreadable" in capsys.readouterr().err


@pytest.fixture(scope="module")
def rssm_dir(frames, tmp_path_factory) -> Path:
    """A default-size visual RSSM, briefly trained on the sample, exported by the command."""
    cfg = RSSMConfig(**visual_config(frames))
    out = tmp_path_factory.mktemp("rssm")
    train(prepare(frames, cfg), cfg, RSSMTrainConfig(steps=30, seed=0), progress=False).model.save_pretrained(out)
    assert main(["export", str(out)]) == 0
    return out


def _per_tick(provider: RSSMH1, frames: pl.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """Both branches' relation changes over every episode, as the governed loop calls them."""
    d_n, d_s = [], []
    for _, episode in frames.group_by("episode_index", maintain_order=True):
        provider.reset()
        for row in episode.iter_rows(named=True):
            n, s = provider.relation_change_tick({k: v for k, v in row.items() if k not in ("action", "env_state")})
            d_n.append(n)
            d_s.append(s)
            provider.record_executed(np.asarray(row["action"]))
    return np.array(d_n), np.array(d_s)


def test_rssm_graphs_match_eager_scores(frames, rssm_dir):
    eager, graph = RSSMH1.from_dir(rssm_dir, backend="torch"), RSSMH1.from_dir(rssm_dir)
    assert (eager.backend.name, graph.backend.name) == ("torch", "onnx")
    assert "env_state" not in graph.requires and "perception" in graph.requires
    frames = frames.sort("episode_index", "frame_index")
    (n_t, s_t), (n_o, s_o) = _per_tick(eager, frames), _per_tick(graph, frames)
    r = relations(column_matrix(frames, "eef_pos"), column_matrix(frames, "env_state"))
    stage = frames["stage"].to_numpy()
    q_t, q_o = score_h1(r, stage, n_t, s_t)[0], score_h1(r, stage, n_o, s_o)[0]
    diff = np.abs(q_t - q_o)
    print(f"\nRSSM H1 on {len(q_t)} ticks: |q| median {np.median(np.abs(q_t)):.2e}; graph - eager: max {diff.max():.2e}, "
          f"p99 {np.percentile(diff, 99):.2e}; d_r max {max(np.abs(n_t - n_o).max(), np.abs(s_t - s_o).max()):.2e} m")
    assert len(q_t) >= 1000 and np.abs(q_t).max() > 1e-4
    assert diff.max() <= 1e-6
    batch = eager.relation_change(frames)  # the batch path (torch) agrees with both per-tick paths
    np.testing.assert_allclose(np.c_[n_o, s_o], np.c_[batch[0], batch[1]], atol=1e-5, rtol=0)


def test_rssm_export_cli_and_stale_graph(rssm_dir, capsys, tmp_path):
    assert main(["export", str(rssm_dir), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["kind"] == "rssm" and len(summary["graphs"]) == 2
    stale = tmp_path / "ck"
    stale.mkdir()
    for f in rssm_dir.iterdir():
        (stale / f.name).write_bytes(f.read_bytes())
    stats = json.loads((stale / "normalization.json").read_text())
    stats["drel_std"] = [2 * v for v in stats["drel_std"]]
    (stale / "normalization.json").write_text(json.dumps(stats))  # other statistics, old graphs
    assert RSSMH1.from_dir(stale).backend.name == "torch"
    with pytest.raises(InputError, match="export"):
        RSSMH1.from_dir(stale, backend="onnx")
