"""The H5 artifact: a JSON file (no pickle) and the numpy-only scorer the deploy runtime loads.

JSON floats are written with `repr`, which round-trips float64 exactly, so the scorer
reproduces the fitted estimator's `decision_function` to rounding.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from cerevla_data.atomic import write_json
from cerevla_data.errors import InputError
from cerevla_data.tables import FEATURE_NAMES

if TYPE_CHECKING:  # the scorer must load without scikit-learn
    from cerevla_models.h5.classifier import H5Classifier

FORMAT = "cerevla.h5"
VERSION = 1


def save_h5(estimator: H5Classifier, target: str | Path, **extra: Any) -> Path:
    """Write the fitted estimator's parameters (plus `extra` JSON-able sections) atomically."""
    artifact = {
        "format": FORMAT,
        "version": VERSION,
        "feature_names": list(FEATURE_NAMES),
        "classes": estimator.classes_.tolist(),
        "scaler": {"mean": estimator.mean_.tolist(), "scale": estimator.scale_.tolist()},
        "ridge": {"coef": estimator.coef_.tolist(), "intercept": estimator.intercept_, "alpha": estimator.alpha},
        **extra,
    }
    return write_json(artifact, target)


class H5Scorer:
    """Signed H5 margin from the artifact: ``((x - mean) / scale) . coef + intercept``."""

    __slots__ = ("mean", "scale", "coef", "intercept", "meta")

    def __init__(self, mean: np.ndarray, scale: np.ndarray, coef: np.ndarray, intercept: float, meta: dict):
        self.mean, self.scale, self.coef = mean, scale, coef
        self.intercept = intercept
        self.meta = meta  # the artifact's other sections (CV report, provenance)

    @classmethod
    def load(cls, path: str | Path) -> H5Scorer:
        try:
            doc = json.loads(Path(path).read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
            raise InputError(path, f"not a readable H5 artifact ({err.__class__.__name__}: {err})") from None
        if not isinstance(doc, dict) or doc.get("format") != FORMAT or doc.get("version") != VERSION:
            raise InputError(path, f"not a {FORMAT} v{VERSION} artifact")
        if tuple(doc.get("feature_names", ())) != FEATURE_NAMES:
            raise InputError(path, "artifact feature names/order differ from cerevla_data.tables.FEATURE_NAMES")
        try:
            raw = (doc["scaler"]["mean"], doc["scaler"]["scale"], doc["ridge"]["coef"])
            params = [np.asarray(v, dtype=np.float64) for v in raw]
            intercept = float(doc["ridge"]["intercept"])
        except (KeyError, TypeError, ValueError) as err:
            raise InputError(path, f"malformed H5 parameters ({err.__class__.__name__}: {err})") from None
        if any(p.shape != (len(FEATURE_NAMES),) for p in params):
            raise InputError(path, f"scaler/ridge parameters must have {len(FEATURE_NAMES)} entries each")
        if not (all(np.isfinite(p).all() for p in params) and np.isfinite(intercept) and (params[1] > 0).all()):
            raise InputError(path, "non-finite parameter or non-positive scale")
        meta = {k: v for k, v in doc.items() if k not in ("scaler", "ridge")}
        return cls(*params, intercept, meta)

    def score(self, features: np.ndarray) -> float | np.ndarray:
        """Margin for one 21-vector (float) or an (n, 21) array; NaN features give NaN."""
        x = np.asarray(features, dtype=np.float64)
        if x.shape[-1:] != self.coef.shape or x.ndim > 2:
            raise ValueError(f"expected features of shape (21,) or (n, 21), got {x.shape}")
        margin = ((x - self.mean) / self.scale) @ self.coef + self.intercept
        return float(margin) if x.ndim == 1 else margin
