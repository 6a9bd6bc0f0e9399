"""H5 estimator: sklearn contract, the paper's objective, sample weights, numpy scorer."""

from __future__ import annotations

import json

import numpy as np
import polars as pl
import pytest
from sklearn.utils.estimator_checks import parametrize_with_checks
from synthetic_labels import synthetic_labels

from cerevla_data.errors import InputError
from cerevla_data.tables import FEATURE_NAMES
from cerevla_models.h5.artifact import H5Scorer, save_h5
from cerevla_models.h5.classifier import H5Classifier, h5_sample_weights


def expected_failed_checks(estimator: H5Classifier) -> dict[str, str]:
    """Checks that fail by design with the default neutral_label=0 (the paper's neutral y == 0)."""
    if estimator.neutral_label is None:
        return {}
    reason = "sklearn uses 0 as an ordinary class; H5 drops label-0 rows as neutral anchors"
    return {
        "check_classifiers_train": reason,  # y in {0, 1} leaves one class after dropping 0
        "check_classifier_not_supporting_multiclass": reason,  # y in {0, 1, 2} becomes binary
    }


# Both configurations: the default (two documented xfails, strict so the list stays exact) and
# the neutral filter switched off, which must pass every check.
@parametrize_with_checks(
    [H5Classifier(), H5Classifier(neutral_label=None)], expected_failed_checks=expected_failed_checks, xfail_strict=True
)
def test_sklearn_contract(estimator, check):
    check(estimator)


@pytest.fixture(scope="module")
def table() -> pl.DataFrame:
    return synthetic_labels(seed=3)


def _xy(table: pl.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    return table.select(FEATURE_NAMES).to_numpy(), table.get_column("label").to_numpy()


def test_sample_weights_by_hand():
    # episode 0: 3 non-neutral anchors, episode 1: 1 (plus a neutral one); classes +1: 3, -1: 1
    tiny = pl.DataFrame({"episode_index": [0, 0, 0, 1, 1], "label": [1, 1, -1, 1, 0]})
    # raw 1/(n_episode * n_class) = 1/9, 1/9, 1/3, 1/3 with mean 2/9 -> unit mean
    np.testing.assert_allclose(h5_sample_weights(tiny), [0.5, 0.5, 1.5, 1.5, 0.0])
    assert not h5_sample_weights(tiny.with_columns(label=pl.lit(0))).any()


def test_sample_weights_balance(table):
    w, y = h5_sample_weights(table), table.get_column("label").to_numpy()
    active = y != 0
    assert np.isclose(w[active].mean(), 1.0) and (w[~active] == 0).all()
    # within an episode, a harmful row outweighs a beneficial one by N_beneficial / N_harmful
    first = table.filter(pl.col("episode_index") == 0).get_column("label").to_numpy()
    w0 = w[: first.size]
    assert np.isclose(w0[first == -1][0] / w0[first == 1][0], (y == 1).sum() / (y == -1).sum())
    # each episode carries the same class-count-scaled mass: sum_e w_i * N_{y_i} is constant
    class_count = np.where(y == 1, (y == 1).sum(), (y == -1).sum())
    per_episode = table.with_columns(m=pl.Series(w * class_count)).group_by("episode_index").agg(pl.col("m").sum())
    assert np.allclose(per_episode.get_column("m").to_numpy(), per_episode.get_column("m")[0])


def test_matches_paper_objective_with_intercept_penalty(table):
    """sklearn's unpenalized intercept vs the closed form with the paper's 1e-8 * beta^2."""
    X, y = _xy(table)
    w, lam = h5_sample_weights(table), 2.5
    model = H5Classifier(alpha=lam).fit(X, y, w)
    keep = y != 0
    X, y, w = X[keep], y[keep].astype(np.float64), w[keep]
    mean = w @ X / w.sum()
    scale = np.sqrt(w @ (X - mean) ** 2 / w.sum())
    scale[scale == 0] = 1.0  # constant columns (none here) stay unscaled, as in StandardScaler
    np.testing.assert_allclose(model.mean_, mean, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(model.scale_, scale, rtol=1e-10)
    Z = np.column_stack([(X - mean) / scale, np.ones(len(y))])

    def solve(intercept_penalty: float) -> np.ndarray:
        A = Z.T @ (w[:, None] * Z) + np.diag([lam] * X.shape[1] + [intercept_penalty])
        return np.linalg.solve(A, Z.T @ (w * y))

    paper, free = solve(1e-8), solve(0.0)
    np.testing.assert_allclose(model.coef_, paper[:-1], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(model.coef_, free[:-1], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(model.intercept_, free[-1], rtol=1e-12, atol=1e-12)
    # the penalty only shrinks beta by W / (W + 1e-8): ~1e-11 relative for these 370 rows
    assert abs(model.intercept_ - paper[-1]) <= abs(free[-1]) * 1e-8 / w.sum() * 1.01 + 1e-15
    margin = Z @ paper
    np.testing.assert_allclose(model.decision_function(X), margin, atol=1e-9)


def test_neutral_rows_are_dropped(table):
    X, y = _xy(table)
    w = h5_sample_weights(table)
    keep = y != 0
    full = H5Classifier().fit(X, y, w)
    active = H5Classifier().fit(X[keep], y[keep], w[keep])
    np.testing.assert_array_equal(full.coef_, active.coef_)
    assert full.intercept_ == active.intercept_
    np.testing.assert_array_equal(full.classes_, [-1, 1])


def test_margin_and_predict(table):
    X, y = _xy(table)
    model = H5Classifier().fit(X, y, h5_sample_weights(table))
    margin = model.decision_function(X)
    np.testing.assert_array_equal(model.predict(X), np.where(margin > 0, 1, -1))
    keep = y != 0
    assert (model.predict(X[keep]) == y[keep]).mean() > 0.75  # the features carry signal
    assert margin[y == -1].mean() < 0 < margin[y == 1].mean()  # lower margin = harmful


def test_scorer_equals_estimator(tmp_path, table):
    X, y = _xy(table)
    model = H5Classifier(alpha=0.3).fit(X, y, h5_sample_weights(table))
    scorer = H5Scorer.load(save_h5(model, tmp_path / "h5.json"))
    expected = model.decision_function(X)
    np.testing.assert_allclose(scorer.score(X), expected, rtol=0, atol=1e-12)
    assert isinstance(scorer.score(X[0]), float)
    assert abs(scorer.score(X[0]) - expected[0]) <= 1e-12
    assert np.isnan(scorer.score(np.full(21, np.nan)))  # the governor handles NaN margins
    with pytest.raises(ValueError, match="shape"):
        scorer.score(np.zeros(20))


def test_scorer_rejects_other_feature_order(tmp_path, table):
    X, y = _xy(table)
    path = save_h5(H5Classifier().fit(X, y), tmp_path / "h5.json")
    doc = json.loads(path.read_text())
    doc["feature_names"][0], doc["feature_names"][1] = doc["feature_names"][1], doc["feature_names"][0]
    path.write_text(json.dumps(doc))
    with pytest.raises(InputError, match="feature names"):
        H5Scorer.load(path)
    doc["feature_names"] = list(FEATURE_NAMES)
    doc["ridge"]["coef"] = doc["ridge"]["coef"][:-1]
    path.write_text(json.dumps(doc))
    with pytest.raises(InputError, match="21 entries"):
        H5Scorer.load(path)
    path.write_text("not json")
    with pytest.raises(InputError, match="not a readable H5 artifact"):
        H5Scorer.load(path)
