"""H5, the interval classifier of `eq:h5_ridge`: standardized features, weighted ridge on y in {-1,+1}.

`H5Classifier` is a scikit-learn estimator built from sklearn's own pieces (a `Pipeline` of
`StandardScaler` and `Ridge`); `h5_sample_weights` computes the paper's weights from a labels
table. The deploy runtime does not load this module: it reads the JSON artifact with the
numpy-only `cerevla_models.h5.artifact.H5Scorer`.
"""

from __future__ import annotations

import numpy as np
import polars as pl
from sklearn.base import BaseEstimator, ClassifierMixin
from sklearn.linear_model import Ridge
from sklearn.pipeline import Pipeline
from sklearn.preprocessing import StandardScaler
from sklearn.utils.multiclass import type_of_target
from sklearn.utils.validation import _check_sample_weight, check_is_fitted, validate_data


class H5Classifier(ClassifierMixin, BaseEstimator):
    """Weighted ridge classification surrogate on standardized features (`eq:h5_ridge`).

    The paper minimises ``sum_i w_i (y_i - w.x_i - b)^2 + alpha ||w||^2 + 1e-8 b^2`` over the
    non-neutral rows. sklearn's `Ridge(fit_intercept=True)` solves the same problem with the
    intercept unpenalized, and the difference is negligible: the features are standardized with
    the same sample weights, so their weighted column means are zero, the intercept decouples
    from ``w`` and the stationarity condition gives ``b = sum_i w_i (y_i - w.x_i) / (W + 1e-8)``
    with ``W = sum_i w_i``. The ``1e-8`` term therefore leaves ``w`` unchanged and scales ``b``
    by ``W / (W + 1e-8)``: a relative change of ``1e-8 / n`` for unit-mean weights on n rows
    (tested against a closed-form solve that includes the term).

    Standardization uses the sample weights too, so that a weight means "this row counts w
    times" for the scaler and the ridge alike (zero weight = row absent, integer weight =
    repeated row, as sklearn's sample-weight checks require).

    Parameters
    ----------
    alpha : float
        Ridge penalty ``lambda`` on the standardized weights.
    neutral_label : label or None
        Rows with this label are dropped before fitting (the paper's neutral ``y == 0``
        anchors). ``None`` keeps every row (used by sklearn's generic checks, which use 0 as
        an ordinary class label).

    Attributes
    ----------
    classes_ : ndarray of shape (2,)
        ``classes_[0]`` (harmful, -1 on the labels table) gets target -1, ``classes_[1]`` +1.
    pipeline_ : Pipeline
        The fitted ``StandardScaler`` -> ``Ridge``.
    mean_, scale_, coef_ : ndarray of shape (n_features,)
    intercept_ : float
    """

    def __init__(self, alpha: float = 1.0, neutral_label: object = 0):
        self.alpha = alpha
        self.neutral_label = neutral_label

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.classifier_tags.multi_class = False  # the surrogate target is a sign
        return tags

    def fit(self, X, y, sample_weight=None) -> H5Classifier:
        X, y = validate_data(self, X, y, dtype=np.float64, y_numeric=False)
        sample_weight = _check_sample_weight(sample_weight, X, dtype=np.float64)
        if self.neutral_label is not None:
            keep = y != self.neutral_label
            X, y, sample_weight = X[keep], y[keep], sample_weight[keep]
        y_type = type_of_target(y, input_name="y", raise_unknown=True)
        if y_type != "binary":
            raise ValueError(
                f"Only binary classification is supported. The type of the target is {y_type}; "
                "H5 needs both classes (harmful and beneficial) among the non-neutral rows."
            )
        self.classes_, y_index = np.unique(y, return_inverse=True)
        target = np.where(y_index == 1, 1.0, -1.0)
        self.pipeline_ = Pipeline([("scaler", StandardScaler()), ("ridge", Ridge(alpha=self.alpha))])
        # A constant feature (closure_error on a task without articulated objects) can get a
        # weighted variance of -1e-17; sklearn marks it constant (scale 1) but numpy warns first.
        with np.errstate(invalid="ignore"):
            self.pipeline_.fit(X, target, scaler__sample_weight=sample_weight, ridge__sample_weight=sample_weight)
        scaler, ridge = self.pipeline_.named_steps["scaler"], self.pipeline_.named_steps["ridge"]
        self.mean_, self.scale_ = scaler.mean_, scaler.scale_
        self.coef_, self.intercept_ = ridge.coef_, float(ridge.intercept_)
        return self

    def decision_function(self, X) -> np.ndarray:
        """Signed margin ``q^{H_K}``: lower means stronger evidence of a harmful prefix."""
        check_is_fitted(self)
        X = validate_data(self, X, dtype=np.float64, reset=False)
        return self.pipeline_.predict(X)

    def predict(self, X) -> np.ndarray:
        margin = self.decision_function(X)  # checks fitted state first
        return self.classes_[(margin > 0).astype(np.intp)]


def h5_sample_weights(labels: pl.DataFrame, label: str = "label", group: str = "episode_index") -> np.ndarray:
    """Per-row weights of `eq:h5_ridge`: inverse per-episode count x balanced class frequency.

    Counts are over non-neutral rows (the rows the classifier sees): a row weighs
    1 / (anchors in its episode x rows in its class), so an episode with many anchors counts no
    more than one with few and the rarer class is up-weighted. The result is normalized to unit
    mean over the non-neutral rows; neutral rows get 0.
    """
    active = pl.col(label) != 0
    raw = pl.when(active).then(1.0 / (active.sum().over(group) * pl.len().over(label))).otherwise(0.0)
    unit_mean = (raw / raw.filter(active).mean()).fill_null(0.0)  # null: no non-neutral row at all
    return labels.select(unit_mean.alias("weight")).to_series().to_numpy()
