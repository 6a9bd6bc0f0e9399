"""`cerevla-models fit-h5` and `choose-thresholds` end to end on synthetic labels tables."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from synthetic_labels import synthetic_labels, write_labels

from cerevla_data.tables import FEATURE_NAMES
from cerevla_models.cli import main
from cerevla_models.consequence.governor import GovernorConfig
from cerevla_models.h5.artifact import H5Scorer
from cerevla_models.h5.classifier import H5Classifier, h5_sample_weights


@pytest.fixture(scope="module")
def table() -> pl.DataFrame:
    return synthetic_labels(seed=5)


@pytest.fixture
def labels_path(tmp_path, table) -> Path:
    return write_labels(table, tmp_path / "labels.parquet")


def _last_json(capsys) -> dict:
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_fit_writes_artifact_and_report(tmp_path, labels_path, table, capsys):
    argv = ["fit-h5", str(labels_path), "--out", str(tmp_path / "h5"), "--folds", "4", "--alpha", "0.5", "--json"]
    assert main(argv) == 0
    summary = _last_json(capsys)
    cv = summary["cv"]
    assert cv["folds"] == 4 and cv["tau_k"] == 0.0
    assert cv["roc_auc"] > 0.8 and 0 < cv["br"] <= 1 and 0 < cv["hr"] <= 1 and 0 < cv["veto_precision"] <= 1
    y = table.get_column("label").to_numpy()
    assert cv["n_beneficial"] == (y == 1).sum() and cv["n_harmful"] == (y == -1).sum()
    assert summary["fitted_rows"] == (y != 0).sum() and summary["neutral"] == (y == 0).sum()

    artifact = tmp_path / "h5" / "h5.json"
    doc = json.loads(artifact.read_text())  # plain JSON, no pickle
    assert doc["feature_names"] == list(FEATURE_NAMES) and doc["ridge"]["alpha"] == 0.5
    assert doc["cv"] == cv and len(doc["scaler"]["mean"]) == len(doc["ridge"]["coef"]) == 21

    X = table.select(FEATURE_NAMES).to_numpy()
    model = H5Classifier(alpha=0.5).fit(X, y, h5_sample_weights(table))
    scorer = H5Scorer.load(artifact)
    np.testing.assert_allclose(scorer.score(X), model.decision_function(X), rtol=0, atol=1e-12)
    assert scorer.meta["cv"] == cv


def test_anchors_without_the_orange_in_view_are_left_out(tmp_path, table, capsys):
    """Unseen orange at an anchor: its perceived features are NaN / null, the governor vetoes there
    online, and H5 is fitted on the other anchors (the same fit as on them alone)."""
    unseen = pl.int_range(pl.len()) % 7 == 3
    gap = table.with_columns(pl.when(unseen).then(float("nan")).otherwise(pl.col("dist_obj_eef")).name.keep(),
                             pl.when(unseen).then(None).otherwise(pl.col("h1_score")).name.keep())
    argv = ["fit-h5", str(write_labels(gap, tmp_path / "gap.parquet")), "--out", str(tmp_path / "gap"), "--folds", "0", "--json"]
    assert main(argv) == 0
    n_unseen = int(gap.select(unseen).to_series().sum())
    assert _last_json(capsys)["no_evidence"] == n_unseen > 0
    seen = table.filter(~(pl.int_range(pl.len()) % 7 == 3))
    assert main(["fit-h5", str(write_labels(seen, tmp_path / "seen.parquet")), "--out", str(tmp_path / "seen"), "--folds", "0", "--json"]) == 0
    capsys.readouterr()
    coef = [json.loads((tmp_path / d / "h5.json").read_text())["ridge"]["coef"] for d in ("gap", "seen")]
    np.testing.assert_array_equal(*coef)
    everywhere = table.with_columns(h1_score=pl.lit(None, dtype=pl.Float64))
    assert main(["fit-h5", str(write_labels(everywhere, tmp_path / "none.parquet")), "--out", str(tmp_path / "none")]) == 2
    assert "no anchor has the orange in view" in capsys.readouterr().err


def test_folds_capped_by_episodes(tmp_path, capsys):
    path = write_labels(synthetic_labels(n_episodes=3, anchors=(30, 60), seed=2), tmp_path / "small.parquet")
    assert main(["fit-h5", str(path), "--out", str(tmp_path), "--json"]) == 0
    assert _last_json(capsys)["cv"]["folds"] == 3
    assert main(["fit-h5", str(path), "--out", str(tmp_path), "--folds", "0", "--json"]) == 0
    assert _last_json(capsys)["cv"] is None


def _swap(table: pl.DataFrame, a: str, b: str) -> pl.DataFrame:
    cols = table.columns
    i, j = cols.index(a), cols.index(b)
    cols[i], cols[j] = cols[j], cols[i]
    return table.select(cols)


def _insert_before(table: pl.DataFrame, anchor: str, name: str) -> pl.DataFrame:
    cols = table.columns
    i = cols.index(anchor)
    return table.with_columns(pl.lit(0.0).alias(name)).select([*cols[:i], name, *cols[i:]])


def _with_nan(table: pl.DataFrame) -> pl.DataFrame:
    third_row = pl.int_range(pl.len()) == 3
    return table.with_columns(pl.when(third_row).then(float("nan")).otherwise(pl.col("alpha_mean_25")).name.keep())


BAD_TABLES = {
    "missing": (lambda t: t.drop("closure_error"), "missing feature column"),
    "misordered": (lambda t: _swap(t, "alpha_mean_10", "alpha_mean_50"), "out of order"),
    "extra_inside": (lambda t: _insert_before(t, "episode_progress", "junk"), "out of order"),
    "extra_feature": (lambda t: t.with_columns(stage_onehot_grasp=pl.lit(0.0)), "unexpected feature column"),
    "nan": (_with_nan, "non-finite"),
    "all_neutral": (lambda t: t.with_columns(label=pl.lit(0, dtype=pl.Int8)), "no non-neutral rows"),
    "one_class": (lambda t: t.filter(pl.col("label") >= 0), "only one class"),
    "bad_label": (lambda t: t.with_columns(label=pl.col("label") * 2), "outside"),
}


@pytest.mark.parametrize("case", BAD_TABLES)
def test_refuses_bad_tables(tmp_path, table, capsys, case):
    make, problem = BAD_TABLES[case]
    path = write_labels(make(table), tmp_path / f"{case}.parquet")
    assert main(["fit-h5", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(path) in err and problem in err
    assert not (tmp_path / "out" / "h5.json").exists()


@pytest.mark.parametrize(
    ("content", "problem"),
    [
        (b"version https://git-lfs.github.com/spec/v1\noid sha256:00\n", "Git LFS pointer"),
        (b"PAR1 not really", "cannot read as Parquet"),
    ],
)
def test_refuses_non_parquet(tmp_path, capsys, content, problem):
    path = tmp_path / "labels.parquet"
    path.write_bytes(content)
    assert main(["fit-h5", str(path), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and problem in err
    assert main(["fit-h5", str(tmp_path / "absent.parquet"), "--out", str(tmp_path)]) == 2
    assert "no such file" in capsys.readouterr().err


def test_choose_thresholds_cli(tmp_path, labels_path, capsys):
    assert main(["fit-h5", str(labels_path), "--out", str(tmp_path)]) == 0
    held_out = write_labels(synthetic_labels(seed=6), tmp_path / "held.parquet")
    out = tmp_path / "governor.json"
    h5 = str(tmp_path / "h5.json")
    argv = ["choose-thresholds", str(held_out), "--h5", h5, "--min_br", "0.9", "--out", str(out), "--json"]
    assert main(argv) == 0
    summary = _last_json(capsys)
    assert summary["metrics"]["br"] >= 0.9 and summary["metrics"]["hr"] > 0.3
    config = GovernorConfig(**json.loads(out.read_text())["governor"])  # loadable by the deploy side
    assert config.delta >= 0 and config == GovernorConfig(**summary["governor"])
    assert main(["choose-thresholds", str(held_out), "--h5", str(tmp_path / "nope.json")]) == 2
