"""cerevla-eval end to end: label -> fit-h5 -> a 3-episode, 3-mode paired run incl. the governed mode."""

from __future__ import annotations

from pathlib import Path

import polars as pl
import pyarrow.parquet as pq
import pytest
from lerobot_fixtures import last_json

from cerevla_data.cli import main as data_main
from cerevla_data.config.parse import parse
from cerevla_data.rollout.frames import frames_from_runs
from cerevla_data.sim.twin import Twin
from cerevla_deploy.evaluation.cli import main
from cerevla_deploy.evaluation.evaluate import EvaluateConfig, handle
from cerevla_models.cli import main as models_main

pytestmark = pytest.mark.slow
MODES = ["base", "frr", "cerevla"]


@pytest.fixture(scope="module")
def artifacts(tmp_path_factory) -> dict[str, Path]:
    """Labels from 3 frr episodes (seeds disjoint from the evaluation's) and an H5 fitted on them,
    and held-out labels of 2 other episodes for the local metrics."""
    root = tmp_path_factory.mktemp("eval")
    paths = {}
    for name, seeds in (("fit", range(500, 503)), ("held_out", range(510, 512))):
        frames = root / f"{name}_frames.parquet"
        frames_from_runs(Twin(), seeds, "frr").write_parquet(frames)
        paths[name] = root / f"{name}_labels.parquet"
        assert data_main(["label", str(frames), "--out", str(paths[name]), "--workers", "1", "--per_episode", "40"]) == 0
    assert models_main(["fit-h5", str(paths["fit"]), "--out", str(root / "h5"), "--folds", "0"]) == 0
    return {"root": root, "fit_labels": paths["fit"], "labels": paths["held_out"], "h5": root / "h5" / "h5.json"}


@pytest.fixture(scope="module")
def run(artifacts) -> dict:
    out = artifacts["root"] / "out"
    argv = ["--modes", ",".join(MODES), "--residual.type=noisy_expert", "--perception.source", "truth", "--episodes", "3", "--seed", "0", "--out", str(out),
            "--h5", str(artifacts["h5"]), "--labels", str(artifacts["labels"]), "--governor.delta", "1e-3", "--json"]
    summary = handle(parse(EvaluateConfig, argv, "cerevla-eval"))  # the handler's summary is what --json prints
    return {"out": out, "summary": summary, "episodes": pl.read_parquet(out / "episodes.parquet")}


def test_outputs_exist(run):
    names = {"episodes.parquet", "report.md", "success.png", "recovery_harm.png"}
    assert names <= {p.name for p in run["out"].iterdir()}
    assert all((run["out"] / n).stat().st_size > 0 for n in names)


def test_episode_table(run):
    ep = run["episodes"]
    assert ep.columns == ["mode", "seed", "success", "ticks", "vetoes", "action_d3", "eef_jerk", "span_s", "command_jerk",
                          "accel_rms", "overhead_ms", "overhead_p50_ms", "replans", "triggers"]
    assert ep.height == 9 and ep.equals(ep.sort("mode", "seed"))
    meta = pq.read_schema(run["out"] / "episodes.parquet").metadata  # named for `cerevla-eval suite`
    assert (meta[b"cerevla.task"], meta[b"cerevla.perception"]) == (b"so101_orange_basket", b"truth")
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
        assert got["success"] == pytest.approx(sum(other.values()) / 3)  # a fraction, as --json promises
        r, h = 100 * n01 / 3, 100 * n10 / 3
        assert f"| {r:.2f}/{h:.2f}/{r - h:+.2f} |" in report


def test_json_names_the_perception_and_residual_that_ran(run):
    s = run["summary"]
    assert s["perception"] == "truth" and s["residual"] == "noisy_expert" and s["residual_stand_in"] is True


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
    argv = ["--modes", "base,cerevla", "--residual.type=noisy_expert", "--perception.source", "truth", "--episodes", "2", "--seed", "0", "--out", str(out),
            "--h5", str(artifacts["h5"]), "--governor.delta", "1e-3", "--workers", "2", "--json"]
    assert main(argv) == 0
    timing = ["overhead_ms", "overhead_p50_ms"]
    two = pl.read_parquet(out / "episodes.parquet").drop(timing)
    one = run["episodes"].filter(pl.col("mode").is_in(["base", "cerevla"]) & (pl.col("seed") < 2)).drop(timing)
    assert two.equals(one)
    assert "BR / HR / veto precision omitted" in (out / "report.md").read_text()


def test_a_seed_list_runs_those_seeds_as_one_paired_table(run, tmp_path, capsys):
    out = tmp_path / "list"
    argv = ["--modes", "base,frr", "--residual.type=noisy_expert", "--perception.source", "truth", "--seeds", "2,0",
            "--out", str(out), "--json"]
    assert main(argv) == 0
    summary = last_json(capsys.readouterr().out)
    assert summary["seed_ranges"] == [[0, 0], [2, 2]] and summary["seeds"] == [0, 2]
    timing = ["overhead_ms", "overhead_p50_ms"]
    listed = pl.read_parquet(out / "episodes.parquet").drop(timing)
    assert listed.equals(run["episodes"].filter(pl.col("mode").is_in(["base", "frr"]) & pl.col("seed").is_in([0, 2])).drop(timing))
    assert "seeds 0, 2 (2 paired episodes per mode)" in (out / "report.md").read_text()


def test_an_interrupted_run_resumes_where_it_stopped(tmp_path, monkeypatch, capsys):
    """Ctrl-C after 3 of 6 episodes keeps those 3; `--resume` runs only the other 3, and the table
    is the uninterrupted run's. Other flags refuse the partial table in one line."""
    from cerevla_deploy.evaluation import evaluate as ev

    def argv(out, modes="base,frr"):
        return ["--modes", modes, "--residual.type=noisy_expert", "--perception.source", "truth", "--episodes", "3",
                "--seed", "0", "--out", str(out), "--json"]

    assert main(argv(tmp_path / "whole")) == 0
    original, calls = ev._Worker.run, []

    def interrupted(self, mode, seed):
        if len(calls) == 3:
            raise KeyboardInterrupt
        calls.append((mode, seed))
        return original(self, mode, seed)

    monkeypatch.setattr(ev._Worker, "run", interrupted)
    out = tmp_path / "resumed"
    assert main(argv(out)) == 130
    assert "interrupted" in capsys.readouterr().err
    partial = out / ev.PARTIAL
    assert pl.read_parquet(partial).height == 3 and not (out / "episodes.parquet").exists()
    assert main([*argv(out, "base,frequent"), "--resume"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and ev.PARTIAL in err[0] and "other flags" in err[0]
    calls.clear()
    monkeypatch.setattr(ev._Worker, "run", lambda self, m, s: calls.append((m, s)) or original(self, m, s))
    assert main([*argv(out), "--resume"]) == 0
    assert sorted(calls) == [("base", 2), ("frr", 1), ("frr", 2)] and not partial.exists()
    timing = ["overhead_ms", "overhead_p50_ms"]
    resumed = pl.read_parquet(out / "episodes.parquet").drop(timing)
    assert resumed.equals(pl.read_parquet(tmp_path / "whole" / "episodes.parquet").drop(timing))


@pytest.mark.parametrize("argv, problem", [
    (["--modes", "base,cerevla", "--residual.type=noisy_expert"], "needs --h5"),
    (["--modes", "base,frr"], "need a residual"),
    (["--modes", "base,nope"], "unknown mode"),
    (["--modes", "base,base"], "repeated"),
    (["--modes", "base", "--episodes", "0"], "must be >= 1"),
    (["--modes", "base", "--task", "nope"], "unknown task"),
    (["--modes", "base", "--labels", "x.parquet"], "add cerevla"),
    (["--modes", "base,frr", "--residual.type=frr", "--residual.path=/no/such/ckpt"], "no such FRR checkpoint folder"),
    (["--modes", "base,frr", "--residual.type=magic"], "choose from 'none', 'frr', 'noisy_expert'"),
    (["--modes", "base", "--seeds", "3-x"], "is not a seed or an inclusive range"),
    (["--modes", "base", "--seeds", "5-3"], "runs backwards"),
    (["--modes", "base", "--seeds", "1-3,2"], "listed twice"),
])
def test_bad_input_exits_2_with_one_line(tmp_path, capsys, argv, problem):
    assert main([*argv, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert problem in err and len(err.splitlines()) == 1 and not (tmp_path / "o").exists()


def test_local_metrics_refuse_in_sample_anchors(artifacts, tmp_path, capsys):
    """BR / HR / veto precision on the anchors that fitted H5 (or chose the thresholds) are refused."""
    argv = ["--modes", "cerevla", "--residual.type=noisy_expert", "--episodes", "1", "--h5", str(artifacts["h5"]),
            "--out", str(tmp_path / "o")]
    assert main([*argv, "--labels", str(artifacts["fit_labels"])]) == 2
    assert "fitted the H5 artifact" in capsys.readouterr().err
    thr = tmp_path / "thr.json"
    assert models_main(["choose-thresholds", str(artifacts["labels"]), "--h5", str(artifacts["h5"]), "--out", str(thr)]) == 0
    assert main([*argv, "--governor.thresholds", str(thr), "--labels", str(artifacts["labels"])]) == 2
    assert "chose the thresholds" in capsys.readouterr().err


def test_h5_contract_sets_the_h1_default_and_refuses_another(artifacts, tmp_path, capsys):
    import json

    contract = json.loads(artifacts["h5"].read_text())["contract"]
    assert contract["h1"] == "geometric" and contract["k"] == 5 and contract["time_limit"] == 600
    argv = ["--modes", "cerevla", "--residual.type=noisy_expert", "--episodes", "1", "--h5", str(artifacts["h5"]),
            "--out", str(tmp_path / "o")]
    bad = tmp_path / "rssm_h5.json"
    bad.write_text(json.dumps({**json.loads(artifacts["h5"].read_text()), "contract": {**contract, "h1": "rssm:/x"}}))
    assert main([*argv[:-4], "--h5", str(bad), "--governor.h1", "geometric", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "h1='rssm:/x'" in err and "h1='geometric'" in err and len(err.strip().splitlines()) == 1
    assert main([*argv[:-4], "--h5", str(bad), "--out", str(tmp_path / "o")]) == 2  # the default is the artifact's
    assert "RSSM checkpoint" in capsys.readouterr().err


def test_bad_h5_exits_2(tmp_path, capsys):
    bad = tmp_path / "h5.json"
    bad.write_text("{not json")
    assert main(["--modes", "cerevla", "--residual.type=noisy_expert", "--h5", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "not a readable H5 artifact" in capsys.readouterr().err


@pytest.mark.parametrize("native", ["frr_mod", "frr"])
def test_motion_deltas_use_the_common_success_subset(native):
    """Against frr_mod (the governor's reference) when it ran, else native FRR."""
    from cerevla_deploy.evaluation.report import common_success, governed_row, native_reference

    rows = []
    for mode, ticks, success in ((native, [100, 200, 600], [True, True, False]),
                                 ("cerevla", [90, 600, 300], [True, False, True])):
        for seed, (t, s) in enumerate(zip(ticks, success)):
            rows.append({"mode": mode, "seed": seed, "success": s, "ticks": t, "vetoes": 0, "action_d3": 1.0,
                         "eef_jerk": 1.0, "overhead_ms": 0.1, "overhead_p50_ms": 0.1})
    episodes = pl.DataFrame(rows)
    assert common_success(episodes, (native, "cerevla")) == [0]
    assert native_reference([native, "cerevla"]) == native
    row = governed_row(episodes, None, reference=native_reference([native, "cerevla"]))
    assert row["common_success"] == 1 and row["steps_delta"] == pytest.approx(-10.0)  # 90 vs 100 on seed 0 only


def test_report_has_table3_over_successful_episodes(run):
    report = (run["out"] / "report.md").read_text()
    assert "## Table III" in report and "Acceleration RMS" in report
    ep = run["episodes"]
    assert ep.select(pl.col("span_s", "command_jerk", "accel_rms").is_finite().all()).row(0) == (True, True, True)
    motion = run["summary"]["motion"]
    ok = ep.filter((pl.col("mode") == "base") & pl.col("success"))
    assert motion["base"]["ticks_mean"] == pytest.approx(ok["ticks"].mean())
    assert run["summary"]["cerevla"]["common_success"] <= 3


def test_report_command_reads_run_logs(tmp_path, capsys):
    """`cerevla-eval report RUN_DIR`: Table III from MCAP logs; a real-robot log needs --outcomes."""
    import json

    from cerevla_deploy.control.cli import main as deploy_main

    runs = tmp_path / "runs"
    for seed in (1, 2):
        assert deploy_main(["run", "--robot.type=sim", f"--seed={seed}", "--mode=base", "--realtime=false",
                            "--perception.source=truth",
                            f"--log.dir={runs}", f"--log.name=trial{seed}"]) == 0
    assert main(["report", str(runs), "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    trials = pl.read_parquet(runs / "trials.parquet")
    assert trials["run"].to_list() == ["trial1", "trial2"] and trials["success"].all()
    assert out["motion"]["base"]["ticks_mean"] == pytest.approx(trials["ticks"].mean())
    assert (runs / "robot_report.md").is_file()
    summary = runs / "trial2.summary.json"  # as a real robot writes it: the robot does not know the outcome
    summary.write_text(json.dumps({**json.loads(summary.read_text()), "success": None}))
    assert main(["report", str(runs)]) == 2
    assert "--outcomes" in capsys.readouterr().err
    (tmp_path / "outcomes.csv").write_text("run,success\ntrial2,false\n")
    assert main(["report", str(runs), "--outcomes", str(tmp_path / "outcomes.csv"), "--json"]) == 0
    capsys.readouterr()
    assert pl.read_parquet(runs / "trials.parquet")["success"].to_list() == [True, False]


def test_seeds_are_recorded_and_overlaps_refused(artifacts, tmp_path, capsys):
    """Disjointness is a fact about episode seeds, not file names: labels re-collected from seeds that
    fitted H5 are refused by choose-thresholds, and an evaluation on seeds an artifact came from refuses."""
    import json

    from cerevla_models.h5.contract import contract_from_labels

    assert json.loads(artifacts["h5"].read_text())["contract"]["seeds"] == [[500, 502]]
    assert contract_from_labels(artifacts["labels"])["seeds"] == [[510, 511]]
    again = tmp_path / "again_frames.parquet"  # the same seeds in another file: another fingerprint
    frames_from_runs(Twin(), range(502, 504), "frr").write_parquet(again)
    labels = tmp_path / "again_labels.parquet"
    assert data_main(["label", str(again), "--out", str(labels), "--workers", "1", "--per_episode", "20"]) == 0
    assert models_main(["choose-thresholds", str(labels), "--h5", str(artifacts["h5"]), "--out", str(tmp_path / "t.json")]) == 2
    err = capsys.readouterr().err
    assert "share 1 episode seed(s)" in err and "(502)" in err and len(err.strip().splitlines()) == 1
    argv = ["--modes", "base,cerevla", "--residual.type=noisy_expert", "--episodes", "3", "--h5", str(artifacts["h5"]),
            "--out", str(tmp_path / "o")]
    assert main([*argv, "--seed", "501"]) == 2  # 501..503 overlaps the H5's 500..502
    err = capsys.readouterr().err
    assert "the H5's training labels share 2 episode seed(s)" in err and "(501-502)" in err
    assert main([*argv, "--seed", "508", "--labels", str(artifacts["labels"])]) == 2  # 508..510 vs labels 510..511
    assert "these held-out labels share 1" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_per_row_thresholds_reach_their_modes(artifacts, tmp_path):
    """choose-thresholds writes one choice per governed row; the evaluation runs each row with its own."""
    import json

    from cerevla_deploy.evaluation.evaluate import EvalConfig
    from cerevla_models.consequence.governor import GovernorConfig
    from cerevla_models.consequence.thresholds import read_thresholds

    thr = tmp_path / "thr.json"
    assert models_main(["choose-thresholds", str(artifacts["labels"]), "--h5", str(artifacts["h5"]), "--out", str(thr),
                        "--min_br", "0.8"]) == 0
    doc = json.loads(thr.read_text())
    assert set(doc["rows"]) == {"h1_only", "h5_only", "h1_h5", "cerevla"} and doc["governor"] == doc["rows"]["cerevla"]["governor"]
    assert doc["rows"]["h5_only"]["governor"]["tau1"] == float("inf") and doc["rows"]["h1_only"]["governor"]["tauK"] == float("inf")
    for row in doc["rows"].values():
        assert row["candidates"][0]["governor"] == row["governor"]
    out = tmp_path / "o"
    argv = ["--modes", "h5_only,cerevla", "--residual.type=noisy_expert", "--perception.source", "truth", "--episodes", "1",
            "--seed", "0", "--h5", str(artifacts["h5"]), "--governor.thresholds", str(thr), "--out", str(out), "--json"]
    summary = handle(parse(EvaluateConfig, argv, "cerevla-eval"))
    assert summary["governors"]["h5_only"] == doc["rows"]["h5_only"]["governor"]
    assert summary["governors"]["cerevla"] == doc["rows"]["cerevla"]["governor"]
    f = read_thresholds(thr)
    assert GovernorConfig(**f.for_mode("h1_only")) == GovernorConfig(**doc["rows"]["h1_only"]["governor"])
    cfg = EvalConfig("so101_orange_basket", "noisy_expert", "h5", None, GovernorConfig(**f.governor))
    assert cfg.governor_for("h5_only") == cfg.governor  # without rows every mode runs the file's governor


def test_tune_chooses_each_rows_candidate_in_closed_loop(artifacts, tmp_path, capsys):
    """`cerevla-eval tune` runs every candidate beside frr_mod on tune seeds, keeps per row the best
    paired Net, records the figures and seeds; an evaluation on those seeds then refuses the file."""
    import json

    thr = tmp_path / "thr.json"
    assert models_main(["choose-thresholds", str(artifacts["labels"]), "--h5", str(artifacts["h5"]), "--out", str(thr),
                        "--rows", "h5_only,cerevla"]) == 0
    out = tmp_path / "tune"
    argv = ["tune", "--governor.thresholds", str(thr), "--modes", "h5_only,cerevla", "--residual.type=noisy_expert", "--perception.source",
            "truth", "--episodes", "2", "--seed", "40", "--h5", str(artifacts["h5"]), "--out", str(out)]
    assert main(argv) == 0
    doc = json.loads((out / "thresholds.json").read_text())
    assert doc["tune"]["seeds"] == [[40, 41]] and doc["tune"]["reference"] == "frr_mod"
    episodes = pl.read_parquet(out / "episodes.parquet")
    for row in ("h5_only", "cerevla"):
        cands = doc["rows"][row]["candidates"]
        nets = [c["closed_loop"]["net"] for c in cands]
        best = max(range(len(nets)), key=lambda i: (nets[i], -i))
        assert doc["rows"][row]["governor"] == cands[best]["governor"] and "closed loop" in doc["rows"][row]["selected_by"]
        assert doc["rows"][row]["metrics"] == cands[best]["metrics"]
        assert set(episodes.filter(pl.col("mode").str.starts_with(f"{row}#"))["mode"]) == {f"{row}#{i}" for i in range(len(cands))}
    assert doc["governor"] == doc["rows"]["cerevla"]["governor"]
    capsys.readouterr()
    assert main(["--modes", "cerevla", "--residual.type=noisy_expert", "--episodes", "1", "--seed", "41", "--h5",
                 str(artifacts["h5"]), "--governor.thresholds", str(out / "thresholds.json"), "--out", str(tmp_path / "o")]) == 2
    assert "closed-loop run that chose the thresholds share 1" in capsys.readouterr().err


def test_governed_collection_is_the_next_round_of_labels(artifacts, tmp_path):
    """Collected under cerevla with an H5, the dataset, its frames and its labels name the mode,
    the learned alpha and round (the H5's + 1); collected under frr, alpha 1 and round 0."""
    from cerevla_models.h5.contract import collection, contract_from_labels

    ds = tmp_path / "gov"
    assert data_main(["collect", "--mode", "cerevla", "--residual.type=noisy_expert", "--perception.source", "truth", "--h5",
                      str(artifacts["h5"]), "--episodes", "1", "--seed", "900", "--out", str(ds)]) == 0
    labels = tmp_path / "gov_labels.parquet"
    assert data_main(["label", str(ds), "--out", str(labels), "--workers", "1", "--per_episode", "10"]) == 0
    contract = contract_from_labels(labels)
    assert contract["collection"] == {"mode": "cerevla", "alpha": "learned", "round": 1}
    assert contract["seeds"] == [[900, 900]]
    assert collection({"cerevla.mode": "frr"}) == {"mode": "frr", "alpha": 1.0, "round": 0}
    assert collection({"cerevla.mode": "base"})["alpha"] is None and collection({}) is None
    assert data_main(["collect", "--mode", "cerevla", "--residual.type=noisy_expert", "--episodes", "1",
                      "--out", str(tmp_path / "x")]) == 2  # a governed collection needs its H5


def test_error_model_calibrated_on_the_governed_mode_it_stands_in_for(artifacts, tmp_path, gl, capsys):
    """calibrate-error-model runs the governed mode with its H5 (the estimator as the governor's
    perception) and records what governed it; a governed mode without --h5 is one line."""
    import json

    from cerevla_data.perception.error_model import read_error_model

    out = tmp_path / "em.json"
    assert data_main(["calibrate-error-model", "--episodes", "1", "--seed", "7", "--modes", "cerevla", "--residual.type=noisy_expert", "--h5", str(artifacts["h5"]), "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    calibration = read_error_model(out).calibration
    assert calibration["modes"] == ["cerevla"] and calibration["residual"] == "noisy_expert"
    assert calibration["governors"]["cerevla"]["h5"] == str(artifacts["h5"]) and summary["ticks"] > 50
    assert data_main(["calibrate-error-model", "--episodes", "1", "--modes", "base,h5_only",
                      "--out", str(tmp_path / "x.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert "h5_only are governed: they need --h5" in err and "\n" not in err
