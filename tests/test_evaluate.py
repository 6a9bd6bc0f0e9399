"""cerevla-eval end to end: label -> fit-h5 -> a 3-episode, 3-mode paired run incl. the governed mode."""

from __future__ import annotations

from pathlib import Path

import polars as pl
import pytest

from cerevla_data.cli import main as data_main
from cerevla_data.sim.frames import frames_from_runs
from cerevla_data.sim.twin import Twin
from cerevla_deploy.evaluate import build, handle, main
from cerevla_models.cli import main as models_main

pytestmark = pytest.mark.slow
MODES = ["base", "frr", "cerevla"]


@pytest.fixture(scope="module")
def artifacts(tmp_path_factory) -> dict[str, Path]:
    """Labels from 3 frr episodes (seeds disjoint from the evaluation's) and an H5 fitted on them."""
    root = tmp_path_factory.mktemp("eval")
    frames = root / "frames.parquet"
    frames_from_runs(Twin(), range(500, 503), "frr").write_parquet(frames)
    labels = root / "labels.parquet"
    assert data_main(["label", str(frames), "--out", str(labels), "--workers", "1", "--per-episode", "40"]) == 0
    assert models_main(["fit-h5", str(labels), "--out", str(root / "h5"), "--folds", "0"]) == 0
    return {"root": root, "labels": labels, "h5": root / "h5" / "h5.json"}


@pytest.fixture(scope="module")
def run(artifacts) -> dict:
    out = artifacts["root"] / "out"
    argv = ["--modes", ",".join(MODES), "--episodes", "3", "--seed", "0", "--out", str(out),
            "--h5", str(artifacts["h5"]), "--labels", str(artifacts["labels"]), "--governor.delta", "1e-3", "--json"]
    summary = handle(build().parse_args(argv))  # the handler's summary is what --json prints
    return {"out": out, "summary": summary, "episodes": pl.read_parquet(out / "episodes.parquet")}


def test_outputs_exist(run):
    names = {"episodes.parquet", "report.md", "success.png", "recovery_harm.png"}
    assert names <= {p.name for p in run["out"].iterdir()}
    assert all((run["out"] / n).stat().st_size > 0 for n in names)


def test_episode_table(run):
    ep = run["episodes"]
    assert ep.columns == ["mode", "seed", "success", "ticks", "vetoes", "action_d3", "eef_jerk", "overhead_ms", "overhead_p50_ms"]
    assert ep.height == 9 and ep.equals(ep.sort("mode", "seed"))
    for mode in MODES:
        assert ep.filter(pl.col("mode") == mode)["seed"].to_list() == [0, 1, 2]
    gov, other = ep.filter(pl.col("mode") == "cerevla"), ep.filter(pl.col("mode") != "cerevla")
    assert gov["vetoes"].sum() > 0 and gov["overhead_ms"].null_count() == 0
    assert other["vetoes"].sum() == 0 and other["overhead_ms"].null_count() == other.height
    assert ep.select(pl.col("action_d3", "eef_jerk").is_finite().all()).row(0) == (True, True)


def test_paired_counts_match_a_hand_count(run):
    ep = run["episodes"]
    base = dict(ep.filter(pl.col("mode") == "base").select("seed", "success").iter_rows())
    report = (run["out"] / "report.md").read_text()
    for mode in ("frr", "cerevla"):
        other = dict(ep.filter(pl.col("mode") == mode).select("seed", "success").iter_rows())
        n01 = sum(not base[s] and other[s] for s in base)
        n10 = sum(base[s] and not other[s] for s in base)
        got = run["summary"]["modes"][mode]
        assert (got["n01"], got["n10"], got["n"]) == (n01, n10, 3)
        r, h = 100 * n01 / 3, 100 * n10 / 3
        assert f"| {r:.2f}/{h:.2f}/{r - h:+.2f} |" in report


def test_report_tables(run):
    report = (run["out"] / "report.md").read_text()
    for name in ("Base", "FRR", "CereVLA"):
        assert f"\n| {name} | " in report
    assert "| Base | " in report and " | -- | 3 |" in report  # base has no R/H/Net against itself
    gov = run["summary"]["cerevla"]
    assert "| H1 geometric + H5 |" in report and gov["br"] is not None and 0 <= gov["hr"] <= 100
    assert gov["overhead_ms"] > 0


def test_two_workers_give_the_one_worker_episodes_table(artifacts, run, tmp_path, capsys):
    out = tmp_path / "w2"
    argv = ["--modes", "base,cerevla", "--episodes", "2", "--seed", "0", "--out", str(out),
            "--h5", str(artifacts["h5"]), "--governor.delta", "1e-3", "--workers", "2", "--json"]
    assert main(argv) == 0
    timing = ["overhead_ms", "overhead_p50_ms"]
    two = pl.read_parquet(out / "episodes.parquet").drop(timing)
    one = run["episodes"].filter(pl.col("mode").is_in(["base", "cerevla"]) & (pl.col("seed") < 2)).drop(timing)
    assert two.equals(one)
    assert "BR / HR / veto precision omitted" in (out / "report.md").read_text()


@pytest.mark.parametrize("argv, problem", [
    (["--modes", "base,cerevla"], "needs --h5"),
    (["--modes", "base,nope"], "unknown mode"),
    (["--modes", "base,base"], "repeated"),
    (["--modes", "base", "--episodes", "0"], "must be >= 1"),
    (["--modes", "base", "--task", "nope"], "unknown task"),
    (["--modes", "base", "--labels", "x.parquet"], "add cerevla"),
    (["--modes", "base,frr", "--residual", "frr:/no/such/ckpt"], "train-frr checkpoint"),
    (["--modes", "base,frr", "--residual", "magic"], "noisy_expert or frr:DIR"),
])
def test_bad_input_exits_2_with_one_line(tmp_path, capsys, argv, problem):
    assert main([*argv, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert problem in err and len(err.splitlines()) == 1 and not (tmp_path / "o").exists()


def test_bad_h5_exits_2(tmp_path, capsys):
    bad = tmp_path / "h5.json"
    bad.write_text("{not json")
    assert main(["--modes", "cerevla", "--h5", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "not a readable H5 artifact" in capsys.readouterr().err
