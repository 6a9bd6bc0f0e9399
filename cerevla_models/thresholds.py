"""Choose the governor thresholds (tau1, tauK, delta) on held-out labelled anchors.

Target trade-off: maximize harmful rejection (HR) subject to beneficial retention BR >= min_br,
ties broken by veto precision, then BR. Candidates are quantiles of each evidence term over
the non-neutral anchors, plus an "open" value per gate (tau = +inf, delta = 0), so the search
always contains the no-veto point (BR = 1) and a feasible answer exists.

Labelled anchors are ticks where the native and nominal prefixes differ, so d = 1 on them.
Use anchors the H5 model was not fitted on: in-sample margins make HR look better than it is.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from cerevla_data.errors import InputError
from cerevla_models.governor import GovernorConfig, veto_mask
from cerevla_models.metrics import LocalMetrics, local_decision_metrics


@dataclass(frozen=True, slots=True)
class ThresholdChoice:
    config: GovernorConfig
    metrics: LocalMetrics  # achieved on the anchors the choice was made on
    candidates: int  # grid points searched


def _grid(values: np.ndarray, points: int) -> np.ndarray:
    return np.unique(np.quantile(values, np.linspace(0.0, 1.0, points)))


def choose_thresholds(
    label: np.ndarray,
    q1: np.ndarray,
    qK: np.ndarray,
    log_cf_norm: np.ndarray,
    min_br: float = 0.9,
    points: int = 21,
    d_min: float = 0.0,
) -> ThresholdChoice:
    """Grid search of `eq:veto` over (tau1, tauK, log delta); `label` in {-1, 0, +1}."""
    label = np.asarray(label)
    active = label != 0
    label, q1, qK, lc = label[active], *(np.asarray(v, dtype=np.float64)[active] for v in (q1, qK, log_cf_norm))
    n_pos, n_neg = int((label == 1).sum()), int((label == -1).sum())
    if not (n_pos and n_neg):
        raise ValueError("threshold choice needs beneficial and harmful anchors")
    t1 = np.append(_grid(q1, points), np.inf)
    tk = np.append(_grid(qK, points), np.inf)
    td = np.insert(_grid(lc, points), 0, -np.inf)
    gate1, gatek = q1[:, None] < t1, qK[:, None] < tk
    gated = (lc[:, None] >= td).astype(np.float64)
    by_class = np.stack([label == 1, label == -1], axis=1)  # (n, 2)
    # vetoed[a, b, c, k]: anchors of class k vetoed by (t1[a], tk[b], td[c]); one matmul per tau1
    vetoed = np.empty((t1.size, tk.size, td.size, 2))
    for a in range(t1.size):
        both = (gate1[:, a, None] & gatek)[:, :, None] & by_class[:, None, :]  # (n, b, k)
        vetoed[a] = np.einsum("nbk,nc->bck", both.astype(np.float64), gated, optimize=True)
    pos, neg = vetoed[..., 0].ravel(), vetoed[..., 1].ravel()
    br, hr = 1.0 - pos / n_pos, neg / n_neg
    precision = np.divide(neg, pos + neg, out=np.full_like(neg, -1.0), where=(pos + neg) > 0)
    feasible = np.flatnonzero(br >= min_br)
    best = feasible[np.lexsort((br[feasible], precision[feasible], hr[feasible]))[-1]]
    a, b, c = np.unravel_index(best, vetoed.shape[:3])
    config = GovernorConfig(tau1=float(t1[a]), tauK=float(tk[b]), delta=float(np.exp(td[c])), d_min=d_min)
    # report what the governor itself does with these values (delta is applied to the norm)
    achieved = local_decision_metrics(label, veto_mask(config, q1, qK, np.exp(lc)))
    return ThresholdChoice(config, achieved, int(br.size))


@dataclass(frozen=True)
class ThresholdsFile:
    governor: dict[str, float]  # GovernorConfig fields the file sets
    anchors: dict | None  # the feature contract of the anchors that chose them (None: unknown)


def read_thresholds(path: str | Path) -> ThresholdsFile:
    """A `choose-thresholds --out` file (its "governor" section, or a plain object of
    GovernorConfig fields): what deploy and eval both read. InputError on a missing or malformed
    file, unknown keys or non-numbers."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise InputError(path, f"not a readable thresholds file ({type(err).__name__})") from None
    section = doc.get("governor", doc) if isinstance(doc, dict) else None
    if not isinstance(section, dict):
        raise InputError(path, "expected a JSON object with a 'governor' section")
    known = {f.name for f in fields(GovernorConfig)}
    unknown = sorted(set(section) - known)
    if unknown:
        raise InputError(path, f"unknown governor key(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    values = {}
    for k, v in section.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or math.isnan(v):
            raise InputError(path, f"governor value {k}={v!r} is not a number")
        values[k] = float(v)
    if not values:
        raise InputError(path, f"no governor thresholds ({', '.join(sorted(known))}) in it")
    anchors = doc.get("anchors") if "governor" in doc else None
    return ThresholdsFile(values, anchors if isinstance(anchors, dict) else None)
