"""Choose the governor thresholds (tau1, tauK, delta) on held-out labelled anchors, per Table II row.

Target trade-off: maximize harmful rejection (HR) subject to beneficial retention BR >= min_br,
ties broken by veto precision, then BR. Candidates are quantiles of each evidence term over
the non-neutral anchors. A term the row applies (its `gates`) is searched over its quantiles
only, never its open value (tau = +inf, delta = 0): a row whose chosen threshold passed every
tick would be another row under its name. A term the row leaves out is fixed open. The lowest
quantile vetoes nothing but the anchors whose evidence is non-finite (the object unseen: the
governor vetoes on them, and so does the count here), so a feasible answer (the best BR) always exists.

Besides the best point, `choose_thresholds` returns the best point at a few stricter BR floors
(`CANDIDATE_FLOORS` of the way from min_br to 1): the candidates a short closed-loop run
chooses among (`cerevla-eval tune`), since the anchors' BR / HR need not rank them as episodes do.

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
from cerevla_data.runtime.modes import CF, GATES, GOVERNED_MODES, H1, H5
from cerevla_models.consequence.governor import GovernorConfig, check_gates, veto_mask
from cerevla_models.metrics import LocalMetrics, local_decision_metrics

GOVERNED_ROWS = GOVERNED_MODES  # h1_only, h5_only, h1_h5, cerevla: each its own thresholds
CANDIDATE_FLOORS = (0.0, 0.25, 0.5, 0.75)  # candidate BR floors: min_br + f * (1 - min_br)


@dataclass(frozen=True, slots=True)
class Candidate:
    config: GovernorConfig
    metrics: LocalMetrics  # on the anchors the choice was made on
    br_floor: float


@dataclass(frozen=True, slots=True)
class ThresholdChoice:
    config: GovernorConfig
    metrics: LocalMetrics  # achieved on the anchors the choice was made on
    candidates: int  # grid points searched
    alternatives: tuple[Candidate, ...] = ()  # the best point at each candidate floor (the first is the choice)


def _grid(values: np.ndarray, points: int) -> np.ndarray:
    """Quantiles of the finite values (a non-finite one is read as the veto's side, `veto_mask`)."""
    finite = values[np.isfinite(values)]
    if not finite.size:
        raise ValueError("threshold choice needs anchors with finite evidence")
    return np.unique(np.quantile(finite, np.linspace(0.0, 1.0, points)))


def choose_thresholds(
    label: np.ndarray,
    q1: np.ndarray,
    qK: np.ndarray,
    log_cf_norm: np.ndarray,
    min_br: float = 0.9,
    points: int = 21,
    d_min: float = 0.0,
    gates: tuple[str, ...] = GATES,
    episode: np.ndarray | None = None,
) -> ThresholdChoice:
    """Grid search of `eq:veto` (the terms `gates`) over (tau1, tauK, log delta); `label` in
    {-1, 0, +1}; `episode` (per anchor) adds clustered intervals to the reported metrics."""
    gates = check_gates(gates)
    label = np.asarray(label)
    active = label != 0
    label, q1, qK, lc = label[active], *(np.asarray(v, dtype=np.float64)[active] for v in (q1, qK, log_cf_norm))
    episode = None if episode is None else np.asarray(episode)[active]
    n_pos, n_neg = int((label == 1).sum()), int((label == -1).sum())
    if not (n_pos and n_neg):
        raise ValueError("threshold choice needs beneficial and harmful anchors")
    t1 = _grid(q1, points) if H1 in gates else np.array([np.inf])
    tk = _grid(qK, points) if H5 in gates else np.array([np.inf])
    td = _grid(lc, points) if CF in gates else np.array([-np.inf])
    # non-finite evidence (the object unseen) read as the governor reads it: on the veto's side
    gate1 = np.where(np.isfinite(q1), q1, -np.inf)[:, None] < t1
    gatek = np.where(np.isfinite(qK), qK, -np.inf)[:, None] < tk
    gated = (np.where(np.isnan(lc), np.inf, lc)[:, None] >= td).astype(np.float64)  # log 0 = -inf: no change
    by_class = np.stack([label == 1, label == -1], axis=1)  # (n, 2)
    # vetoed[a, b, c, k]: anchors of class k vetoed by (t1[a], tk[b], td[c]); one matmul per tau1
    vetoed = np.empty((t1.size, tk.size, td.size, 2))
    for a in range(t1.size):
        both = (gate1[:, a, None] & gatek)[:, :, None] & by_class[:, None, :]  # (n, b, k)
        vetoed[a] = np.einsum("nbk,nc->bck", both.astype(np.float64), gated, optimize=True)
    pos, neg = vetoed[..., 0].ravel(), vetoed[..., 1].ravel()
    br, hr = 1.0 - pos / n_pos, neg / n_neg
    precision = np.divide(neg, pos + neg, out=np.full_like(neg, -1.0), where=(pos + neg) > 0)

    def best_at(floor: float) -> Candidate:
        # BR = 1 is out of reach when a beneficial anchor's evidence is non-finite: the floor caps at the best BR
        feasible = np.flatnonzero(br >= min(floor, br.max()) - 1e-12)
        best = feasible[np.lexsort((br[feasible], precision[feasible], hr[feasible]))[-1]]
        a, b, c = np.unravel_index(best, vetoed.shape[:3])
        config = GovernorConfig(tau1=float(t1[a]), tauK=float(tk[b]), delta=float(np.exp(td[c])), d_min=d_min)
        # report what the governor itself does with these values (delta is applied to the norm)
        achieved = local_decision_metrics(label, veto_mask(config, q1, qK, np.exp(lc), gates=gates), episode)
        return Candidate(config, achieved, float(floor))

    alternatives: list[Candidate] = []
    for f in CANDIDATE_FLOORS:
        c = best_at(min_br + f * (1.0 - min_br))
        if all(c.config != o.config for o in alternatives):
            alternatives.append(c)
    return ThresholdChoice(alternatives[0].config, alternatives[0].metrics, int(br.size), tuple(alternatives))


@dataclass(frozen=True)
class ThresholdsFile:
    governor: dict[str, float]  # GovernorConfig fields the file sets (the full governor's row)
    anchors: dict | None  # the feature contract of the anchors that chose them (None: unknown)
    rows: dict[str, dict[str, float]] = None  # per governed mode, its own GovernorConfig fields
    tuned_on: list | None = None  # seed ranges of the closed-loop run that chose among candidates

    def for_mode(self, mode: str) -> dict[str, float]:
        """The thresholds of a governed mode: its own row, else the file's governor section."""
        return (self.rows or {}).get(mode, self.governor)


def _governor_values(path: Path, section, where: str) -> dict[str, float]:
    if not isinstance(section, dict):
        raise InputError(path, f"expected a JSON object with a 'governor' section{where}")
    known = {f.name for f in fields(GovernorConfig)}
    unknown = sorted(set(section) - known)
    if unknown:
        raise InputError(path, f"unknown governor key(s) {', '.join(unknown)}{where}; known: {', '.join(sorted(known))}")
    values = {}
    for k, v in section.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or math.isnan(v):
            raise InputError(path, f"governor value {k}={v!r}{where} is not a number")
        values[k] = float(v)
    if not values:
        raise InputError(path, f"no governor thresholds ({', '.join(sorted(known))}){where}")
    return values


def read_thresholds(path: str | Path) -> ThresholdsFile:
    """A `choose-thresholds --out` file (its "governor" section and per-mode "rows", or a plain
    object of GovernorConfig fields): what deploy and eval both read. InputError on a missing or
    malformed file, unknown keys or modes, or non-numbers."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise InputError(path, f"not a readable thresholds file ({type(err).__name__})") from None
    if not isinstance(doc, dict):
        raise InputError(path, "expected a JSON object with a 'governor' section")
    values = _governor_values(path, doc.get("governor", doc), "")
    rows = doc.get("rows") if "governor" in doc else None
    if rows is not None and not isinstance(rows, dict):
        raise InputError(path, "'rows' must map governed modes to their thresholds")
    unknown = sorted(set(rows or {}) - set(GOVERNED_ROWS))
    if unknown:
        raise InputError(path, f"'rows' names unknown governed mode(s) {', '.join(unknown)}; known: {', '.join(GOVERNED_ROWS)}")
    rows = {m: _governor_values(path, (r or {}).get("governor") if isinstance(r, dict) else None, f" (row {m})")
            for m, r in (rows or {}).items()}
    anchors = doc.get("anchors") if "governor" in doc else None
    tune = doc.get("tune") if isinstance(doc.get("tune"), dict) else {}
    return ThresholdsFile(values, anchors if isinstance(anchors, dict) else None, rows, tune.get("seeds"))


def governor_config(section, mode: str = "cerevla", thresholds: ThresholdsFile | None = None) -> GovernorConfig:
    """A mode's GovernorConfig from a `GovernorSection` (`--governor.*`), the one precedence rule of
    every tool: the defaults, then the thresholds file (the mode's own row where it has one), then
    the thresholds given as flags."""
    if thresholds is None and section.thresholds:
        thresholds = read_thresholds(section.thresholds)
    values = thresholds.for_mode(mode) if thresholds else {}
    return GovernorConfig(**{**values, **section.explicit()})
