"""`cerevla-models fit-h5 labels.parquet --out DIR`: grouped CV report, then fit on all rows -> DIR/h5.json."""

from __future__ import annotations

import argparse
import re
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import polars as pl
from sklearn.metrics import roc_auc_score
from sklearn.model_selection import GroupKFold
from tqdm import tqdm

from cerevla_data.cli.runner import add_common
from cerevla_data.errors import InputError
from cerevla_data.tables import FEATURE_NAMES
from cerevla_data.tables_io import read_table
from cerevla_models.h5.artifact import save_h5
from cerevla_models.h5.classifier import H5Classifier, h5_sample_weights
from cerevla_models.h5.contract import contract_from_labels
from cerevla_models.metrics import local_decision_metrics

# Name families with several members (stage_onehot_*, alpha_mean_*, ...): a column of such a
# family that is not one of the 21 is an extra feature from another producer version.
_FAMILIES = [f for f, n in Counter(name.rsplit("_", 1)[0] for name in FEATURE_NAMES).items() if n > 1]
_FEATURE_LIKE = re.compile(rf"^({'|'.join(map(re.escape, _FAMILIES))})_[^_]+$")


@dataclass(frozen=True)
class Labels:
    path: Path
    table: pl.DataFrame
    features: np.ndarray  # (n, 21) float64, columns in FEATURE_NAMES order
    label: np.ndarray  # (n,) in {-1, 0, +1}


def _check_feature_columns(columns: list[str], path: Path) -> None:
    missing = [name for name in FEATURE_NAMES if name not in columns]
    if missing:
        raise InputError(path, f"missing feature column(s): {', '.join(missing)}")
    start = columns.index(FEATURE_NAMES[0])
    block = columns[start : start + len(FEATURE_NAMES)]
    for i, (want, got) in enumerate(zip(FEATURE_NAMES, block)):
        if want != got:
            raise InputError(path, f"feature columns out of order: position {i} is {got!r}, expected {want!r}")
    extra = [c for c in columns if c not in FEATURE_NAMES and _FEATURE_LIKE.match(c)]
    if extra:
        raise InputError(path, f"unexpected feature column(s): {', '.join(extra)}")


def read_labels(path: str | Path) -> Labels:
    """Read and validate a labels table; every problem is an InputError naming the file."""
    path = Path(path)
    table = read_table(path)
    missing = [c for c in ("episode_index", "label") if c not in table.columns]
    if missing:
        raise InputError(path, f"missing column(s): {', '.join(missing)}")
    _check_feature_columns(table.columns, path)
    for name in FEATURE_NAMES:
        dtype = table.schema[name]
        if not (dtype.is_numeric() or dtype == pl.Boolean):
            raise InputError(path, f"feature column {name!r} has non-numeric type {dtype}")
    feats = table.select(pl.col(FEATURE_NAMES).cast(pl.Float64))
    bad = feats.select(pl.col(FEATURE_NAMES).is_finite().not_().fill_null(True).sum()).row(0, named=True)
    bad = {k: v for k, v in bad.items() if v}
    if bad:
        raise InputError(path, "non-finite or null features: " + ", ".join(f"{k} ({v} rows)" for k, v in bad.items()))
    if not table.schema["label"].is_integer():
        raise InputError(path, f"column 'label' must be integer, got {table.schema['label']}")
    if not table.select(pl.col("label").is_in([-1, 0, 1]).fill_null(False).all()).item():
        raise InputError(path, "column 'label' has values outside {-1, 0, +1} or nulls")
    return Labels(path, table, feats.to_numpy(), table.get_column("label").to_numpy())


def require_both_classes(labels: Labels) -> None:
    if not (labels.label != 0).any():
        raise InputError(labels.path, "no non-neutral rows (every label is 0)")
    if not ((labels.label == 1).any() and (labels.label == -1).any()):
        raise InputError(labels.path, "only one class among the non-neutral rows; H5 needs harmful and beneficial")


def cross_validate(labels: Labels, folds: int, alpha: float, tau_k: float) -> dict:
    """Out-of-fold H5 margins, episodes never split across folds; metrics pooled over folds."""
    active = labels.label != 0
    table, X, y = labels.table.filter(pl.Series(active)), labels.features[active], labels.label[active]
    groups = table.get_column("episode_index").to_numpy()
    n_splits = min(folds, np.unique(groups).size)
    if n_splits < 2:
        raise InputError(labels.path, "grouped CV needs non-neutral anchors from 2+ episodes (or --folds 0)")
    margin = np.empty(y.size)
    splits = GroupKFold(n_splits=n_splits).split(X, y, groups)
    for i, (train, test) in enumerate(tqdm(splits, total=n_splits, desc="fit-h5 cv", disable=None)):
        if np.unique(y[train]).size < 2:
            raise InputError(labels.path, f"CV fold {i}: training episodes hold one class only; use fewer --folds")
        weights = h5_sample_weights(table[train])  # renormalized on the training episodes
        margin[test] = H5Classifier(alpha=alpha).fit(X[train], y[train], weights).decision_function(X[test])
    report = local_decision_metrics(y, margin < tau_k).as_dict()
    return {"folds": n_splits, "tau_k": tau_k, "roc_auc": float(roc_auc_score(y, margin)), **report}


def handle(args: argparse.Namespace) -> dict:
    if args.folds < 0 or args.folds == 1:
        raise InputError(None, f"--folds must be 0 (no CV) or at least 2, got {args.folds}")
    labels = read_labels(args.labels)
    require_both_classes(labels)
    cv = cross_validate(labels, args.folds, args.alpha, args.tau_k) if args.folds else None
    model = H5Classifier(alpha=args.alpha).fit(labels.features, labels.label, h5_sample_weights(labels.table))
    y = labels.label
    training = {
        "source": labels.path.name,
        "rows": int(y.size),
        "fitted_rows": int((y != 0).sum()),
        "episodes": labels.table.filter(pl.col("label") != 0).get_column("episode_index").n_unique(),
        "beneficial": int((y == 1).sum()),
        "harmful": int((y == -1).sum()),
        "neutral": int((y == 0).sum()),
        "sample_weights": "inverse per-episode count x balanced class frequency, unit mean",
    }
    out = save_h5(model, Path(args.out) / "h5.json", cv=cv, training=training, contract=contract_from_labels(labels.path))
    if not args.json:
        print(f"wrote {out}: fitted on {training['fitted_rows']} rows ({training['beneficial']} beneficial, "
              f"{training['harmful']} harmful; {training['neutral']} neutral left out) from {training['episodes']} episodes")
        if cv:
            print(f"grouped {cv['folds']}-fold CV by episode at tau_K = {cv['tau_k']}: BR {cv['br']:.3f}, HR {cv['hr']:.3f}, "
                  f"veto precision {cv['veto_precision']:.3f}, ROC AUC {cv['roc_auc']:.3f}")
    return {"out": str(out), "alpha": args.alpha, "cv": cv, **training}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fit-h5", help="fit the H5 interval classifier on a labels table", description=__doc__)
    p.add_argument("labels", type=Path, help="labels.parquet from `cerevla-data label`")
    p.add_argument("--out", type=Path, required=True, help="output folder; writes h5.json")
    p.add_argument("--folds", type=int, default=5, help="GroupKFold folds by episode, capped by #episodes; 0 skips CV")
    p.add_argument("--alpha", type=float, default=1.0, help="ridge penalty lambda on standardized weights")
    p.add_argument("--tau_k", type=float, default=0.0, help="veto threshold on the margin for the CV report")
    add_common(p)
    p.set_defaults(func=handle)
